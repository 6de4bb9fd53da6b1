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
from diagram.systems.click_selector import robust_pick, single_pixel_pick
from diagram.systems.stereo_depth import LEFT_FRAME
from diagram.types import Click, Header, OrganizedCloud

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
    z, labels = ground_truth(built.scene_graph, context, built.config.stereo, X_WC)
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
    assert picked.seq == status.num_accepted     # the integrator sees the newest accepted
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
