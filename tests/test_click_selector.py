"""ClickToPointSelector: stamped picks in the clicked cloud, robust against single pixels,
stale images, bad clicks."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram
from diagram.cameras import camera_intrinsics, pixel_points, project_to_pixel
from diagram.click_queue import ClickQueue
from diagram.config import Config, SelectorConfig
from diagram.ground_truth import ground_truth, visible_surface_point
from diagram.systems.click_pick import robust_pick, single_pixel_pick
from diagram.systems.stereo_frame import LEFT_FRAME
from diagram.types import CameraIntrinsics, Click, Header, OrganizedCloud

pytestmark = pytest.mark.timeout(300)


def picking_config(width=1024, height=544, stereo=None, **sections) -> Config:
    cfg = dataclasses.replace(Config(), with_reach=False)
    return cfg.with_overrides(meshcat={"enabled": False},
                              stereo={"width": width, "height": height, **(stereo or {})},
                              **sections)


def target_pixel(built, context, name: str) -> tuple[float, float, np.ndarray]:
    plant = built.plant
    X_WC = plant.GetFrameByName(LEFT_FRAME).CalcPoseInWorld(plant.GetMyContextFromRoot(context))
    p_W = visible_surface_point(name, X_WC.translation())
    u, v, _ = project_to_pixel(X_WC, p_W, camera_intrinsics(built.config.stereo))
    return u, v, p_W


def true_points(built, context, X_WC) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth for a cloud captured at camera pose X_WC: every left pixel's point (left
    optical frame) and the label image."""
    z, labels = ground_truth(built.render_scene_graph, context, built.config.stereo, X_WC)
    return pixel_points(z, camera_intrinsics(built.config.stereo)), labels


def test_scheduled_click_on_shifter_handle_gives_stamped_point_within_1cm():
    probe = build_diagram(picking_config())
    u, v, p_W = target_pixel(probe, probe.create_context(), "shifter_handle")
    built = build_diagram(picking_config(), scheduled_clicks=[(0.55, Click(u, v, 0.3, "test"))])
    context = built.create_context()
    Simulator(built.diagram, context).AdvanceTo(0.6)
    sel = built.systems["selector"]
    picked = sel.picked_point_output_port().Eval(sel.GetMyContextFromRoot(context))
    status = sel.status_output_port().Eval(sel.GetMyContextFromRoot(context))
    assert status.last.to_dict()["accepted"], status
    assert picked.seq == 1
    assert picked.header.frame_id == LEFT_FRAME
    assert picked.header.stamp == pytest.approx(0.3)       # the clicked image's capture time
    stereo = built.systems["stereo"]
    X_WC = stereo.frame(stereo.GetMyContextFromRoot(context)).X_WC   # pose at capture (0.5 s)
    xyz_true, _ = true_points(built, context, X_WC)
    p_true = xyz_true[int(round(v)), int(round(u))]
    err = np.linalg.norm(picked.point - p_true)
    print(f"shifter pick: {picked.point} vs {p_true}: {err * 1000:.1f} mm, "
          f"support {status.last.to_dict()['support']}, "
          f"±{status.last.to_dict()['uncertainty'] * 1000:.2f} mm")
    assert err < 0.01


def test_robust_pick_beats_a_single_pixel_on_textured_surfaces():
    # The default camera noise (1.5 grey levels); benchmarks/bench_picking.py has other levels.
    cfg = picking_config()
    assert cfg.stereo.noise_std > 0
    built = build_diagram(cfg)
    context = built.create_context()
    Simulator(built.diagram, context).AdvanceTo(0.05)
    stereo = built.systems["stereo"]
    frame = stereo.frame(stereo.GetMyContextFromRoot(context))
    cloud = frame.cloud
    xyz_true, labels = true_points(built, context, frame.X_WC)
    textured = np.isin(labels, [int(built.plant.GetBodyByName(b).index())
                                for b in ("dashboard", "steering_wheel")])
    # Keep clicks away from object borders, where "the true point" of a pixel is ill-defined.
    textured = cv2.erode(textured.astype(np.uint8), np.ones((21, 21), np.uint8)) > 0
    rng = np.random.default_rng(11)
    vs, us = np.nonzero(textured)
    cfg_sel = built.config.selector
    robust_err, single_err, single_rejected = [], [], 0
    for i in rng.permutation(len(us)):
        click = Click(float(us[i]), float(vs[i]), cloud.header.stamp, "test")
        r, s1 = robust_pick(cloud, click, cfg_sel), single_pixel_pick(cloud, click)
        single_rejected += r.accepted and not s1.accepted
        if not (r.accepted and s1.accepted):
            continue
        p_true = xyz_true[vs[i], us[i]]
        robust_err.append(np.linalg.norm(r.point.point - p_true))
        single_err.append(np.linalg.norm(s1.point.point - p_true))
        if len(robust_err) == 200:
            break
    robust_med, single_med = np.median(robust_err), np.median(single_err)
    print(f"{len(robust_err)} clicks: median error robust {robust_med * 1000:.2f} mm, "
          f"single pixel {single_med * 1000:.2f} mm ({single_med / robust_med:.1f}x); "
          f"{single_rejected} more clicks had no single-pixel point at all")
    assert len(robust_err) >= 50
    assert robust_med * 2 <= single_med


def test_click_on_an_image_2s_old_resolves_in_that_cloud_with_its_stamp():
    cfg = picking_config(640, 360, neck_scan={"enabled": True, "amplitude": 0.2, "period": 4.0})
    probe = build_diagram(cfg)
    u, v, _ = target_pixel(probe, probe.create_context(), "steering_wheel")
    clicks = [(2.5, Click(u, v, 0.5, "test"))]
    built = build_diagram(cfg, scheduled_clicks=clicks)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sel = built.systems["selector"]
    stereo = built.systems["stereo"]
    sim.AdvanceTo(0.55)
    cloud_05 = stereo.frame(stereo.GetMyContextFromRoot(context)).cloud
    assert cloud_05.header.stamp == pytest.approx(0.5)
    expected = robust_pick(cloud_05, Click(u, v, 0.5), cfg.selector)
    assert expected.accepted
    sim.AdvanceTo(2.51)
    newest = stereo.frame(stereo.GetMyContextFromRoot(context)).cloud
    assert newest.header.stamp == pytest.approx(2.5)
    old = sel.status_output_port().Eval(sel.GetMyContextFromRoot(context)).last.to_dict()
    assert old["accepted"] and old["stamp"] == pytest.approx(0.5)
    assert old["frame"] == LEFT_FRAME
    np.testing.assert_allclose(old["point"]["xyz"], expected.point.point)
    # The same pixel in the newest cloud (the neck has moved) is somewhere else, or nothing.
    now = robust_pick(newest, Click(u, v, 2.5), cfg.selector)
    if now.accepted:
        moved = np.linalg.norm(now.point.point - expected.point.point)
        print(f"same pixel, clouds 2 s apart with the neck scanning: {moved * 1000:.0f} mm apart")
        assert moved > 0.02
    else:
        # Rejected for what is (not) under the pixel in that cloud, not for its stamp.
        assert "pixel" in now.reason and "stamped" not in now.reason, now.reason


def test_bad_clicks_are_rejected_clearly_and_the_loop_keeps_running():
    cfg = picking_config(640, 360)
    probe = build_diagram(cfg)
    u, v, _ = target_pixel(probe, probe.create_context(), "shifter_handle")
    queue = ClickQueue()
    built = build_diagram(cfg, click_queue=queue)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sel = built.systems["selector"]
    sim.AdvanceTo(0.25)
    cases = [
        (Click(5000.0, 10.0, 0.2), "outside the 640x360 image"),
        (Click(-1.0, 10.0, 0.2), "outside"),
        (Click(float("nan"), 10.0, 0.2), "must be finite"),
        (Click(5.0, 5.0, 0.2), "invalid (red)"),            # the unmatched left border
        (Click(u, v, 123.0), "no cloud stamped 123.0000 s"),
        (Click(u, v, float("inf")), "finite"),
        (Click("12", v, 0.2), "must be a number"),
        (Click(u, v, 0.2), ""),
    ]
    tickets = [queue.put(c) for c, _ in cases]
    t = 0.25
    for _ in range(10):
        t += 0.02
        sim.AdvanceTo(t)
        if all(tk.done() for tk in tickets):
            break
    for ticket, (_, fragment) in zip(tickets, cases, strict=True):
        result = ticket.wait(0)
        assert result is not None
        if fragment:
            assert not result["accepted"], result
            assert fragment in result["reason"], result["reason"]
        else:
            assert result["accepted"], result
    sim.AdvanceTo(t + 0.5)
    status = sel.status_output_port().Eval(sel.GetMyContextFromRoot(context))
    assert status.num_accepted == 1 and status.num_rejected == len(cases) - 1
    assert [r.seq for r in status.recent] == list(range(1, len(cases) + 1))


def test_selector_rejects_bad_configuration_with_the_value():
    from diagram.systems.click_selector import ClickToPointSelector

    with pytest.raises(ValueError, match="min_support=0"):
        ClickToPointSelector(config=SelectorConfig(min_support=0))


def _selector_rig(**stereo):
    cfg = picking_config(640, 360, stereo=stereo or None)
    queue = ClickQueue()
    built = build_diagram(cfg, click_queue=queue)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    sel = built.systems["selector"]
    return built, queue, context, sim, sel, sel.GetMyContextFromRoot(context)


def test_an_update_that_is_not_committed_consumes_no_click():
    built, queue, context, sim, sel, sc = _selector_rig()
    sim.AdvanceTo(0.15)
    stamp = built.systems["stereo"].frame(built.systems["stereo"].GetMyContextFromRoot(
        context)).cloud.header.stamp
    tickets = [queue.put(Click(300.0 + 10 * i, 200.0, stamp, "test")) for i in range(3)]
    # Computed twice on copies of the state, never committed: the clicks stay queued.
    for _ in range(2):
        state = sel.GetMyMutableContextFromRoot(context.Clone()).get_mutable_state()
        sel.CalcForcedUnrestrictedUpdate(sc, state)
        seen = state.get_abstract_state().get_value(1).get_value()
        assert seen.seq == 3 and seen.clicks_taken == tickets[-1].index
    assert len(queue) == 3 and not any(t.done() for t in tickets)
    assert sel.status_output_port().Eval(sc).seq == 0
    # The simulator commits the update; the publish answers every ticket, once.
    sim.AdvanceTo(0.17)
    status = sel.status_output_port().Eval(sc)
    assert status.seq == 3 and len(queue) == 0
    assert [t.wait(0)["seq"] for t in tickets] == [1, 2, 3]


def test_every_pick_of_a_burst_is_kept_in_order_and_logged_once():
    from examples.common import EventLog

    built, queue, context, sim, sel, sc = _selector_rig()
    sim.AdvanceTo(0.15)
    stamp = built.systems["stereo"].frame(built.systems["stereo"].GetMyContextFromRoot(
        context)).cloud.header.stamp
    clicks = [Click(200.0 + 5 * i, 150.0 + 3 * i, stamp, "test") for i in range(40)]
    clicks += [Click(1023.6, 100.0, stamp, "test"), Click(300.0, 200.0, -5.0, "test")]
    for c in clicks:
        queue.put(c)
    sim.AdvanceTo(0.25)                      # several selector periods in one chunk
    status = sel.status_output_port().Eval(sc)
    assert [r.seq for r in status.since(0)] == list(range(1, len(clicks) + 1))
    assert [r.pixel for r in status.since(0)] == [(c.u, c.v) for c in clicks]
    picked = sel.picked_point_output_port().Eval(sc)
    # The integrator sees the newest accepted pick, numbered as its result (one click, one
    # number: "pick #N" and "goal seq N" are the same click).
    assert picked.seq == max(r.seq for r in status.since(0) if r.accepted)
    assert sel.approach_target_output_port().Eval(sc).seq == picked.seq
    import io

    out = io.StringIO()
    log = EventLog(out)
    log.update(0.25, status, None)
    log.update(0.30, status, None)           # nothing new: nothing printed again
    lines = out.getvalue().splitlines()
    assert len(lines) == len(clicks)
    assert "outside the 640x360 image" in lines[-2] and "no cloud stamped -5.0000" in lines[-1]


def test_a_stamp_within_the_tolerance_finds_its_cloud_and_messages_tell_stamps_apart():
    built, queue, context, sim, sel, sc = _selector_rig()
    sim.AdvanceTo(0.35)
    near = queue.put(Click(320.0, 200.0, 0.3 + 0.0004, "test"))
    far = queue.put(Click(320.0, 200.0, 0.3 + 0.0101, "test"))
    sim.AdvanceTo(0.39)
    assert "stamped" not in near.wait(0)["reason"]
    assert "no cloud stamped 0.3101 s" in far.wait(0)["reason"]


def test_pixel_halves_round_up_as_documented():
    k = camera_intrinsics(picking_config(64, 64).stereo)
    xyz = np.full((64, 64, 3), np.nan, np.float32)
    xyz[10, 3] = (0.0, 0.0, 1.0)               # only pixel (column 3, row 10) has a point
    cloud = OrganizedCloud(Header(0.0, LEFT_FRAME), xyz, np.zeros((64, 64, 3), np.uint8), k)
    assert single_pixel_pick(cloud, Click(2.5, 9.5)).accepted       # [2.5, 3.5) is pixel 3
    assert not single_pixel_pick(cloud, Click(3.5, 10.0)).accepted  # pixel 4
    assert not single_pixel_pick(cloud, Click(2.4999, 10.0)).accepted


def test_the_first_stereo_frame_is_made_once_at_the_start():
    built, queue, context, sim, sel, sc = _selector_rig()
    stereo = built.systems["stereo"]
    sctx = stereo.GetMyContextFromRoot(context)
    assert stereo.frame(sctx).index == 0            # right after Initialize()
    sim.AdvanceTo(0.05)
    assert stereo.frame(sctx).index == 0            # not rendered again at t = 0
    sim.AdvanceTo(0.1 + 1e-6)
    assert stereo.frame(sctx).index == 1 and stereo.frame(sctx).cloud.header.stamp == 0.1


def test_the_history_keeps_disparity_not_xyz_and_restores_the_very_cloud():
    built, queue, context, sim, sel, sc = _selector_rig()
    sim.AdvanceTo(0.55)
    stereo = built.systems["stereo"]
    shown = stereo.frame(stereo.GetMyContextFromRoot(context)).cloud
    full = shown.xyz.nbytes + shown.rgb.nbytes
    kept = sel.history_nbytes(sc)
    n = 6                                          # clouds at 0, 0.1, ..., 0.5 s
    print(f"history of {n} clouds: {kept / 1e6:.1f} MB, {kept / (n * full):.0%} of xyz + rgb")
    assert kept <= 0.5 * n * full
    u, v, _ = target_pixel(built, context, "shifter_handle")
    ticket = queue.put(Click(u, v, shown.header.stamp, "test"))
    sim.AdvanceTo(0.57)
    result = ticket.wait(0)
    assert result["accepted"], result
    expected = robust_pick(shown, Click(u, v, shown.header.stamp), built.config.selector)
    assert result["point"]["xyz"] == [float(x) for x in expected.point.point]   # bit for bit


# ------------------------------------------------------------------------------ surface normals
def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    cos = float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _synthetic_plane_trial(rng, nu, nv, pitch, noise, blur=1, along_ray=False):
    """One noisy nu×nv grid on a random plane ~0.5-1 m in front of a camera at the origin:
    (fit_plane's PlaneFit, the true normal). ``blur`` > 1 correlates the errors in blur×blur
    patches (a box filter, scaled back to std ``noise``): blur² points per independent one."""
    from diagram.systems.click_pick import fit_plane

    n = np.array([rng.normal(0, 0.5), rng.normal(0, 0.5), -1.0])
    n /= np.linalg.norm(n)
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    a, b = np.meshgrid(np.arange(nu) - (nu - 1) / 2, np.arange(nv) - (nv - 1) / 2)
    origin = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.0)])
    pts = origin + pitch * (a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2)

    def field():
        w = rng.normal(0.0, 1.0, (nv, nu))
        if blur > 1:
            w = cv2.blur(w, (blur, blur), borderType=cv2.BORDER_REFLECT) * blur
        return noise * w.reshape(-1)

    if along_ray:        # stereo-like: depth errors along each point's viewing ray
        pts = pts + field()[:, None] * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    else:                # isotropic: the least-squares plane's own assumption
        pts = pts + np.stack([field(), field(), field()], axis=1)
    return fit_plane(pts, 3.0, float(blur) ** 2), n


def test_plane_normal_sigma_matches_a_monte_carlo_on_synthetic_planes():
    # σθ = σr/√N_eff·√(1/spread₁² + 1/spread₂²) is the RMS angle error: |error|/σθ should have
    # an RMS of 1 and a median of 0.83 (square patch, Rayleigh) to 0.67 (long strip).
    rng = np.random.default_rng(7)
    cases = [  # (label, nu, nv, pitch m, noise m, blur, along_ray)
        ("21x21 iid", 21, 21, 0.0015, 0.002, 1, False),
        ("8x8 iid", 8, 8, 0.003, 0.001, 1, False),
        ("41x9 strip iid", 41, 9, 0.002, 0.001, 1, False),
        ("51x51 correlated 5x5", 51, 51, 0.0012, 0.002, 5, False),
        ("51x51 correlated 7x7, along rays", 51, 51, 0.0012, 0.002, 7, True),
    ]
    for label, nu, nv, pitch, noise, blur, along_ray in cases:
        ratios, sigmas = [], []
        for _ in range(300):
            fit, n_true = _synthetic_plane_trial(rng, nu, nv, pitch, noise, blur, along_ray)
            assert fit is not None and fit.normal @ fit.centroid < 0     # towards the camera
            ratios.append(_angle_deg(fit.normal, n_true) / fit.sigma_deg)
            sigmas.append(fit.sigma_deg)
        median, rms = float(np.median(ratios)), float(np.sqrt(np.mean(np.square(ratios))))
        print(f"{label}: median |angle error|/σθ {median:.2f}, RMS {rms:.2f} "
              f"(median σθ {np.median(sigmas):.2f}°)")
        assert 0.5 <= median <= 1.2, (label, median)
        assert 0.7 <= rms <= 1.35, (label, rms)


def _plane_cloud(normal, distance, width=160, height=120, noise=0.0, seed=0, stamp=0.0):
    """An organized cloud of the plane normal·p = distance (camera at the origin), depth
    errors of ``noise`` m along the rays."""
    k = CameraIntrinsics(width, height, 150.0, 150.0, (width - 1) / 2, (height - 1) / 2)
    v, u = np.mgrid[0:height, 0:width]
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], axis=2)
    t = distance / (rays @ np.asarray(normal, float))
    z = t + np.random.default_rng(seed).normal(0.0, noise, t.shape)
    xyz = (rays * z[..., None]).astype(np.float32)
    return OrganizedCloud(Header(stamp, LEFT_FRAME), xyz, np.zeros((height, width, 3), np.uint8), k)


def test_plane_fit_normal_points_to_the_camera_and_fallbacks_use_the_camera_ray():
    from diagram.systems.click_pick import CAMERA_RAY, PLANE_FIT

    n_true = np.array([0.3, -0.4, -1.0]) / np.linalg.norm([0.3, -0.4, -1.0])
    for sign in (1.0, -1.0):        # the same plane written with either normal
        cloud = _plane_cloud(sign * n_true, sign * -0.8, noise=0.002)
        r = robust_pick(cloud, Click(90.0, 50.0), SelectorConfig())
        assert r.accepted and r.normal_source == PLANE_FIT
        assert r.normal @ r.point.point < 0
        assert _angle_deg(r.normal, n_true) < min(1.0, 3 * r.normal_sigma_deg)
        d = r.to_dict()
        assert d["normal"] == [float(x) for x in r.normal] and d["normal_source"] == PLANE_FIT
        assert d["normal_sigma_deg"] == r.normal_sigma_deg > 0
        print(f"synthetic plane: normal off by {_angle_deg(r.normal, n_true):.2f}°, "
              f"σ {r.normal_sigma_deg:.2f}°")

    def is_camera_ray(result):
        p = result.point.point
        assert result.accepted and result.normal_source == CAMERA_RAY
        assert result.normal_sigma_deg is None
        np.testing.assert_allclose(result.normal, -p / np.linalg.norm(p), atol=1e-12)
        assert result.to_dict()["normal_source"] == CAMERA_RAY

    full = _plane_cloud(n_true, -0.8)
    is_camera_ray(single_pixel_pick(full, Click(90.0, 50.0)))
    # Fewer than 6 points: the centroid, no plane.
    few = np.full_like(full.xyz, np.nan)
    few[50, 88:93] = full.xyz[50, 88:93]
    cloud = dataclasses.replace(full, xyz=few)
    is_camera_ray(robust_pick(cloud, Click(90.0, 50.0), SelectorConfig(min_support=3)))
    # One row of pixels: the points lie on a line.
    row = np.full_like(full.xyz, np.nan)
    row[50, 80:101] = full.xyz[50, 80:101]
    is_camera_ray(robust_pick(dataclasses.replace(full, xyz=row), Click(90.0, 50.0),
                              SelectorConfig()))
    # A rejected pick has no normal.
    rejected = robust_pick(full, Click(-5.0, 50.0), SelectorConfig())
    assert not rejected.accepted and rejected.normal is None
    assert rejected.to_dict()["normal"] is None


def test_approach_target_port_carries_the_picked_point_with_its_normal_and_standoff():
    from pydrake.common.value import AbstractValue

    from diagram.systems.click_pick import CAMERA_RAY, PLANE_FIT
    from diagram.systems.click_selector import ClickToPointSelector

    n_true = np.array([0.2, 0.5, -1.0]) / np.linalg.norm([0.2, 0.5, -1.0])
    cloud = _plane_cloud(n_true, -0.7, noise=0.001, stamp=0.5)
    clicks = [(0.0, Click(70.0, 60.0, 0.5, "test")), (0.02, Click(-5.0, 60.0, 0.5, "test")),
              (0.04, Click(1.0, 1.0, 0.5, "test"))]
    sel = ClickToPointSelector(config=SelectorConfig(), scheduled_clicks=clicks, standoff=0.12)
    context = sel.CreateDefaultContext()
    sel.point_cloud_input_port().FixValue(context, AbstractValue.Make(cloud))
    before = sel.approach_target_output_port().Eval(context)
    assert before.seq == 0 and before.standoff == 0.12 and before.normal_source == CAMERA_RAY
    sim = Simulator(sel, context)
    # Accepted, rejected, accepted: the goal keeps the number of the pick it was made of.
    for t, expected_seq in ((0.01, 1), (0.03, 1), (0.05, 3)):
        sim.AdvanceTo(t)
        picked = sel.picked_point_output_port().Eval(context)
        target = sel.approach_target_output_port().Eval(context)
        status = sel.status_output_port().Eval(context)
        assert picked.seq == target.seq == expected_seq
        assert target.header == picked.header == Header(0.5, LEFT_FRAME)   # the cloud's
        np.testing.assert_array_equal(target.point, picked.point)
        last_accepted = [r for r in status.recent if r.accepted][-1]
        np.testing.assert_array_equal(target.normal, last_accepted.normal)
        assert target.normal_source == last_accepted.normal_source == PLANE_FIT
        assert target.normal_sigma_deg == last_accepted.normal_sigma_deg
        assert target.standoff == 0.12 and status.approach is target
        assert target.normal @ target.point < 0
        assert _angle_deg(target.normal, n_true) < 1.0
    assert status.num_rejected == 1
    with pytest.raises(ValueError, match="standoff=-0.1"):
        ClickToPointSelector(config=SelectorConfig(), standoff=-0.1)


def test_normal_of_picks_on_the_flat_dashboard_is_within_3_degrees_of_the_model():
    # The dashboard's rear face is the plane x = DASH_FACE_X of the vehicle (= world) frame,
    # its normal -x (towards the robot); in the left camera's optical frame at the capture
    # pose X_WC that is R_CW·(-x).
    from diagram.systems.click_pick import NORMAL_WINDOW
    from models import geometry

    cfg = picking_config()                      # 1024x544, the default
    queue = ClickQueue()
    built = build_diagram(cfg, click_queue=queue)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()                            # the first cloud, captured at t = 0
    stereo, sel = built.systems["stereo"], built.systems["selector"]
    frame = stereo.frame(stereo.GetMyContextFromRoot(context))
    u, v, p_W = target_pixel(built, context, "dashboard")
    assert p_W[0] == pytest.approx(geometry.DASH_FACE_X)
    n_C = frame.X_WC.rotation().inverse().multiply(np.array([-1.0, 0.0, 0.0]))
    xyz_true, labels = true_points(built, context, frame.X_WC)
    with np.errstate(invalid="ignore"):           # inf depth where nothing is rendered
        p_true_W = xyz_true @ frame.X_WC.rotation().matrix().T + frame.X_WC.translation()
    face = ((labels == int(built.plant.GetBodyByName("dashboard").index()))
            & (np.abs(p_true_W[..., 0] - geometry.DASH_FACE_X) < 1e-3))
    # The target and offsets from it whose whole normal window lies on the face (the truth)
    # and has stereo points (no red: the arm occludes parts of the face from one camera).
    radius = round(NORMAL_WINDOW * cfg.selector.window_radius)
    valid = frame.cloud.valid_mask()
    chosen = []
    for du, dv in [(0, 0), (-40, 0), (0, 30), (0, 60), (40, 0), (-30, 40), (30, 60), (0, -30),
                   (-30, 90), (0, 90)]:
        iu, iv = int(round(u + du)), int(round(v + dv))
        window = np.s_[max(iv - radius, 0):iv + radius + 1, max(iu - radius, 0):iu + radius + 1]
        if face[window].all() and valid[window].mean() >= 0.9 and len(chosen) < 5:
            chosen.append((du, dv))
    assert len(chosen) >= 3 and chosen[0] == (0, 0), chosen
    tickets = [queue.put(Click(u + du, v + dv, frame.cloud.header.stamp, "test"))
               for du, dv in chosen]
    sim.AdvanceTo(0.05)
    sc = sel.GetMyContextFromRoot(context)
    status = sel.status_output_port().Eval(sc)
    for (du, dv), ticket, result in zip(chosen, tickets, status.since(0), strict=True):
        assert ticket.wait(0)["accepted"] and result.accepted, result
        error = _angle_deg(result.normal, n_C)
        ray_error = _angle_deg(-result.point.point, n_C)
        print(f"dashboard click {du:+4d},{dv:+4d} px from the target: normal off by "
              f"{error:.2f}° (σ {result.normal_sigma_deg:.2f}°, {result.normal_source}); the "
              f"camera ray would be off by {ray_error:.1f}°")
        assert result.normal_source == "plane fit"
        assert error < 3.0
    # The port carries the newest accepted pick: the same seq, point and stamp as picked_point.
    picked = sel.picked_point_output_port().Eval(sc)
    target = sel.approach_target_output_port().Eval(sc)
    assert target.seq == picked.seq == len(chosen)
    assert target.header == picked.header and target.header.stamp == frame.cloud.header.stamp
    np.testing.assert_array_equal(target.point, picked.point)
    np.testing.assert_array_equal(target.normal, status.last.normal)
    assert target.standoff == 0.08
