"""Grasp in context: a click on the wheel or the shifter seeds a fit of its known shape to the
stereo cloud, the grasp pose follows from the fit, and the hand closes on the object."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram
from diagram.cameras import camera_intrinsics, project_to_pixel
from diagram.config import Config
from diagram.systems import shape_fit
from diagram.types import Click, OperatorCommand
from models import geometry as g

pytestmark = pytest.mark.timeout(300)

CLICK_AT = 0.5
SIZE = {"width": 640, "height": 360}


def _config() -> Config:
    return Config().with_overrides(meshcat={"enabled": False}, stereo=SIZE)


def _camera(cfg: Config):
    probe = build_diagram(cfg)
    pc = probe.plant.GetMyContextFromRoot(probe.create_context())
    return probe.plant.GetFrameByName("left_camera_optical_frame").CalcPoseInWorld(pc)


def _pixel_on(X_WC, centre, radius, cfg):
    """The pixel of the point of a round surface (centre, radius) that faces the camera."""
    d = X_WC.translation() - centre
    u, v, _ = project_to_pixel(X_WC, centre + radius * d / np.linalg.norm(d),
                               camera_intrinsics(cfg.stereo))
    return u, v


def _rim_pixel(X_WC, cfg, angle=-math.pi / 2):
    return _pixel_on(X_WC, np.array(g.wheel_point(angle)), g.WHEEL_TUBE_RADIUS, cfg)


def _handle_pixel(X_WC, cfg):
    return _pixel_on(X_WC, np.array(g.shifter_handle_center()), g.SHIFTER_HANDLE_RADIUS, cfg)


def _first_cloud(cfg):
    built = build_diagram(cfg.with_overrides(with_reach=False))
    context = built.create_context()
    Simulator(built.diagram, context).Initialize()
    stereo = built.systems["stereo"]
    return stereo.point_cloud_output_port().Eval(stereo.GetMyContextFromRoot(context))


def test_one_rim_click_fits_the_wheel_within_5_mm_and_2_degrees_and_three_clicks_too():
    cfg = _config()
    X_WC = _camera(cfg)
    X_CW = X_WC.inverse()
    cloud = _first_cloud(cfg)
    c_true = X_CW @ np.array(g.WHEEL_CENTER)
    a_true = X_CW.rotation() @ np.array(g.wheel_axis())
    a_true *= np.sign(a_true @ -c_true)              # the wheel's axis towards the camera
    seeds = []
    for angle in (-math.pi / 2, -2.4, 0.4):
        u, v = _rim_pixel(X_WC, cfg, angle)
        seeds.append(cloud.xyz[round(v), round(u)].astype(float))
    assert np.all(np.isfinite(seeds))
    radius = 2 * (g.WHEEL_RIM_RADIUS + g.WHEEL_TUBE_RADIUS) + cfg.grasp.roi_margin
    for k in (1, 3):
        pts, normals = shape_fit.region_of_interest(cloud, np.array(seeds[:k]), radius)
        fit = shape_fit.fit_torus(pts, normals, np.array(seeds[:k]), g.WHEEL_RIM_RADIUS,
                                  g.WHEEL_TUBE_RADIUS)
        centre_err = np.linalg.norm(fit.center - c_true)
        axis_err = shape_fit.angle_between_deg(fit.axis, a_true)
        print(f"{k} seed(s): centre {centre_err * 1000:.2f} mm, axis {axis_err:.2f}°, "
              f"residual {fit.residual * 1000:.2f} mm, {fit.inliers} inliers, free radius "
              f"{fit.free_radius * 1000:.1f} mm")
        assert fit.accepted, fit.reason
        assert centre_err <= 0.005 and axis_err <= 2.0
        assert abs(fit.free_radius - g.WHEEL_RIM_RADIUS) <= 0.01
        assert float(fit.axis @ -fit.center) > 0          # towards the camera


def test_a_handle_click_fits_the_ball_within_3_mm_and_a_dashboard_click_finds_no_torus():
    cfg = _config()
    X_WC = _camera(cfg)
    cloud = _first_cloud(cfg)
    u, v = _handle_pixel(X_WC, cfg)
    seed = cloud.xyz[round(v), round(u)].astype(float)
    pts, normals = shape_fit.region_of_interest(
        cloud, seed[None], 2 * g.SHIFTER_HANDLE_RADIUS + cfg.grasp.roi_margin)
    fit = shape_fit.fit_sphere(pts, normals, seed, g.SHIFTER_HANDLE_RADIUS)
    err = np.linalg.norm(fit.center - X_WC.inverse() @ np.array(g.shifter_handle_center()))
    print(f"ball: centre {err * 1000:.2f} mm, {fit.inliers} inliers")
    assert fit.accepted, fit.reason
    assert err <= 0.003

    u, v, _ = project_to_pixel(X_WC, np.array([g.DASH_FACE_X, -0.28, 0.86]),
                               camera_intrinsics(cfg.stereo))
    seed = cloud.xyz[round(v), round(u)].astype(float)
    pts, normals = shape_fit.region_of_interest(
        cloud, seed[None], 2 * (g.WHEEL_RIM_RADIUS + g.WHEEL_TUBE_RADIUS) + 0.03)
    fit = shape_fit.fit_torus(pts, normals, seed[None], g.WHEEL_RIM_RADIUS, g.WHEEL_TUBE_RADIUS)
    print("dashboard as a wheel:", fit.reason)
    assert not fit.accepted and "torus" in fit.reason


def _grasp_run(mode: str, pixel, extra_clicks=()):
    cfg = _config()
    u, v = pixel
    clicks = [(CLICK_AT, Click(u, v, 0.4, "test", mode=mode)), *extra_clicks]
    built = build_diagram(cfg, scheduled_clicks=clicks)
    context = built.create_context()
    return built, context, Simulator(built.diagram, context)


def _statuses(built, context):
    reach, hand = built.systems["reach"], built.systems["hand"]
    return (reach.status_output_port().Eval(reach.GetMyContextFromRoot(context)),
            hand.status_output_port().Eval(hand.GetMyContextFromRoot(context)))


@pytest.mark.parametrize("mode", ["wheel", "handle"])
def test_a_grasp_click_reaches_closes_on_both_sides_and_opens_back_to_the_pregrasp(mode):
    cfg = _config()
    X_WC = _camera(cfg)
    pixel = _rim_pixel(X_WC, cfg) if mode == "wheel" else _handle_pixel(X_WC, cfg)
    built, context, sim = _grasp_run(mode, pixel)
    t, grasped_at = 0.0, None
    while t < CLICK_AT + 8.0 and grasped_at is None:
        t += 0.1
        sim.AdvanceTo(t)
        reach_status, hand_status = _statuses(built, context)
        if hand_status.state == "grasped":
            grasped_at = t
        assert reach_status.phase != "blocked", reach_status.reason
        assert hand_status.state != "missed", hand_status.reason
    selector = built.systems["selector"]
    pick = selector.status_output_port().Eval(selector.GetMyContextFromRoot(context)).last
    monitor = built.systems["contact_monitor"]
    stats = monitor.stats_output_port().Eval(monitor.GetMyContextFromRoot(context))
    print(f"{mode}: fit {pick.fit['residual'] * 1000:.2f} mm RMS, {pick.fit['inliers']} "
          f"inliers; grasped {grasped_at - CLICK_AT if grasped_at else None} s after the click "
          f"with {hand_status.finger_forces} N; peak arm force {stats.run_max_force:.1f} N, "
          f"deepest {stats.run_max_depth * 1000:.2f} mm {stats.run_depth_pair}")
    assert pick.accepted and pick.mode == mode and pick.fit["accepted"]
    assert grasped_at is not None, (reach_status.phase, hand_status)
    assert reach_status.grasp == mode and reach_status.phase in ("contact", "holding")
    assert hand_status.closed_on_object and all(hand_status.touching)
    assert stats.run_max_force <= 40.0
    assert stats.run_max_depth <= 0.003

    # Open: the fingers open and the palm backs off to the pre-grasp pose.
    built.click_queue.put(OperatorCommand("open", source="test"))
    end = t + 4.0
    while t < end:
        t += 0.1
        sim.AdvanceTo(t)
        reach_status, hand_status = _statuses(built, context)
        if reach_status.phase == "retreated":
            break
    print(f"open: {reach_status.phase} at {t - end + 4.0:.1f} s, hand {hand_status.state} "
          f"{hand_status.angle:.2f} rad")
    assert hand_status.state == "open"
    assert reach_status.phase == "retreated", reach_status.reason
    gap = np.linalg.norm(np.subtract(reach_status.hand_pelvis, reach_status.pregrasp_pelvis))
    assert gap <= cfg.reach.pregrasp_tolerance


def test_a_wheel_click_on_the_dashboard_is_rejected_and_the_arm_keeps_its_goal():
    cfg = _config()
    X_WC = _camera(cfg)
    u, v, _ = project_to_pixel(X_WC, np.array([g.DASH_FACE_X, -0.28, 0.86]),
                               camera_intrinsics(cfg.stereo))
    hu, hv = _handle_pixel(X_WC, cfg)
    built, context, sim = _grasp_run("point", (hu, hv),
                                     [(CLICK_AT + 0.1, Click(u, v, 0.4, "test", mode="wheel"))])
    sim.AdvanceTo(CLICK_AT + 0.3)
    selector = built.systems["selector"]
    status = selector.status_output_port().Eval(selector.GetMyContextFromRoot(context))
    first, second = status.recent[-2:]
    reach_status, _ = _statuses(built, context)
    print("rejected:", second.reason)
    assert first.accepted and not second.accepted
    assert second.reason.startswith("wheel fit rejected") and "torus" in second.reason
    assert second.fit is not None and not second.fit["accepted"]
    assert reach_status.goal_seq == 1 and reach_status.grasp == ""
