"""Real-time mode (issue 14): a loaded pipeline drops stereo frames instead of slowing the world;
deterministic mode drops none and repeats itself bit for bit; the GL renderer under Xvfb gives
clouds as accurate as VTK's."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

import diagram.systems.stereo_frame as stereo_frame
from diagram.build import build_diagram
from diagram.cameras import camera_intrinsics, project_to_pixel
from diagram.config import Config
from diagram.ground_truth import visible_surface_point
from diagram.systems.click_pick import robust_pick
from diagram.systems.frame_gate import WallClock
from diagram.types import Click
from tests.conftest import full_config

SMALL = {"width": 480, "height": 256}
CHUNK = 0.05                    # s of simulated time between the loop's looks, as hmi_reach
SLOW_MATCH = 0.4                # s the slowed matcher takes at least (4 stereo periods)


def _slow_matcher(monkeypatch) -> None:
    """The real match_stereo, made slow on purpose: a loaded matcher."""
    real = stereo_frame.match_stereo

    def slow(*args, **kwargs):
        time.sleep(SLOW_MATCH)
        return real(*args, **kwargs)

    monkeypatch.setattr(stereo_frame, "match_stereo", slow)


def _run(built, context, until: float, clock: WallClock | None = None, seen=None):
    """Advance in CHUNK steps as the examples' loop does; collect each new frame once."""
    sim = _run.sims[id(built)]
    stereo = built.systems["stereo"]
    sc = stereo.GetMyContextFromRoot(context)
    while context.get_time() < until - 1e-9:
        sim.AdvanceTo(min(context.get_time() + CHUNK, until))
        if clock is not None:
            clock.pace(sim)
        if seen is not None:
            frame = stereo.frame(sc)
            if not seen or seen[-1][1].index != frame.index:
                seen.append((context.get_time(), frame))


_run.sims = {}


def _start(built, clock: WallClock | None = None):
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    if clock is not None:
        clock.attach(sim)
    _run.sims[id(built)] = sim
    return context


@pytest.mark.timeout(120)
@pytest.mark.parametrize("when_free", [True, False], ids=["capture-when-free", "period-grid"])
def test_real_time_mode_under_a_slow_matcher_drops_frames_keeps_capture_stamps_and_a_click_resolves(
        monkeypatch, when_free):
    _slow_matcher(monkeypatch)
    cfg = full_config(stereo={**SMALL, "capture_when_free": when_free})
    clock = WallClock(cfg.realtime)
    built = build_diagram(cfg, pipelined_stereo=True, wall_clock=clock)
    stereo, selector = built.systems["stereo"], built.systems["selector"]
    try:
        context = _start(built, clock)
        seen: list = []
        _run(built, context, 3.0, clock, seen)
        stats = stereo.stats(stereo.GetMyContextFromRoot(context))
        period = 1.0 / cfg.stereo.rate_hz
        ticks = round(3.0 / period) - 1      # the one at 3.0 s fires at the next advance
        print(f"real time, matcher >= {SLOW_MATCH} s: {stats}, clock {clock.stats}, "
              f"{len(seen)} frames seen")
        # The simulation did not wait for the matcher: most capture ticks were counted drops
        # (on the period grid, every tick was a capture or a drop).
        # (Unless the machine was too busy to keep the wall clock: a slip re-bases the clock,
        # and which ticks find the matcher busy then depends on the machine, not on the code.)
        slipped = clock.stats["slips"] > 0
        assert slipped or stats.dropped_busy >= ticks // 2
        if not when_free:
            assert stats.captured - 1 + stats.dropped == ticks
        assert 2 <= stats.published <= stats.captured
        # Stamps stay capture stamps, seen after they were taken: on the period grid, or
        # (capture when free) on the poll grid, each a period or more after the last.
        grid = period if not when_free else cfg.stereo.poll_period
        stamps = [frame.cloud.header.stamp for _, frame in seen]
        for (seen_at, _), stamp in zip(seen[1:], stamps[1:], strict=True):
            assert abs(stamp / grid - round(stamp / grid)) < 1e-6
            assert stamp < seen_at
        assert min(np.diff(stamps)) >= period - 1e-9
        if when_free:
            # Made up as soon as the matcher was free: captures come a match apart (the
            # matcher takes SLOW_MATCH of wall time, the simulation keeps pace with it), not
            # rounded up to the next period tick; some stamp is off the period grid.
            assert slipped or any(abs(s / period - round(s / period)) > 1e-6
                                  for s in stamps[1:])
        # A click on the latest image resolves in that very cloud.
        _, frame = seen[-1]
        X_WC = frame.X_WC
        k = camera_intrinsics(cfg.stereo)
        u, v, _ = project_to_pixel(X_WC, visible_surface_point("dashboard", X_WC.translation()),
                                   k)
        click = Click(float(u), float(v), frame.cloud.header.stamp, "test")
        ticket = built.click_queue.put(click)
        _run(built, context, context.get_time() + 0.2, clock)
        result = ticket.wait(0)
        assert result is not None and result["accepted"], result
        pick = selector.status_output_port().Eval(
            selector.GetMyContextFromRoot(context)).recent[-1]
        assert pick.point.header.stamp == frame.cloud.header.stamp
        expected = robust_pick(frame.cloud, click, cfg.selector, cfg.stereo.block_size)
        np.testing.assert_array_equal(pick.point.point, expected.point.point)
    finally:
        built.close()


def _deterministic_run(cfg: Config):
    built = build_diagram(cfg, pipelined_stereo=True)
    stereo, plant = built.systems["stereo"], built.plant
    try:
        context = _start(built)
        X_WC = stereo.frame(stereo.GetMyContextFromRoot(context)).X_WC
        k = camera_intrinsics(cfg.stereo)
        u, v, _ = project_to_pixel(X_WC, visible_surface_point(
            "shifter_handle", X_WC.translation()), k)
        built.click_queue.put(Click(float(u), float(v), 0.0, "test"))
        seen: list = []
        arm = []
        pc = plant.GetMyContextFromRoot(context)
        while context.get_time() < 2.0 - 1e-9:
            _run(built, context, context.get_time() + 0.1, None, seen)
            arm.append(plant.GetPositions(pc).copy())
        stats = stereo.stats(stereo.GetMyContextFromRoot(context))
        return [f.cloud for _, f in seen], np.array(arm), stats
    finally:
        stereo.close()


@pytest.mark.timeout(150)
def test_deterministic_mode_two_runs_give_bit_identical_clouds_and_arm_trajectories():
    cfg = full_config(stereo=SMALL)
    (clouds_a, arm_a, stats_a), (clouds_b, arm_b, stats_b) = (
        _deterministic_run(cfg), _deterministic_run(cfg))
    print(f"deterministic: {stats_a}")
    assert stats_a == stats_b and stats_a.dropped == 0
    # Every tick captured (t = 0, 0.1, ...), each published one period later.
    assert stats_a.captured == round(stats_a.last_capture * cfg.stereo.rate_hz) + 1
    assert stats_a.published == stats_a.captured - 1
    assert len(clouds_a) == len(clouds_b) >= 15
    for a, b in zip(clouds_a, clouds_b, strict=True):
        assert a.header.stamp == b.header.stamp
        np.testing.assert_array_equal(a.disparity, b.disparity)   # NaNs in the same places
    np.testing.assert_array_equal(arm_a, arm_b)
    assert np.abs(arm_a[-1] - arm_a[0]).max() > 0.05               # the arm did move


_DEPTH_ERROR_SCRIPT = r"""
import json, sys
import numpy as np
from pydrake.systems.analysis import Simulator
from diagram.build import build_diagram
from diagram.config import Config
from diagram.ground_truth import ground_truth
cfg = Config(with_selector=False, with_reach=False).with_overrides(
    meshcat={"enabled": False}, stereo={"width": 640, "height": 360, "renderer": sys.argv[1]})
built = build_diagram(cfg)
context = built.create_context()
Simulator(built.diagram, context).AdvanceTo(0.25)
stereo = built.systems["stereo"]
frame = stereo.frame(stereo.GetMyContextFromRoot(context))
z_true, _ = ground_truth(built.render_scene_graph, context, cfg.stereo, frame.X_WC)
z = frame.cloud.xyz[..., 2]
ok = np.isfinite(z) & np.isfinite(z_true) & (z_true < 2.0)
err = np.abs(z[ok] - z_true[ok])
print(json.dumps({"median_mm": float(np.median(err)) * 1000, "valid": float(ok.mean()),
                  "render_ms": frame.timing["render"] * 1000}))
"""


def _free_display() -> int:
    for n in range(90, 140):
        if not os.path.exists(f"/tmp/.X{n}-lock") and not os.path.exists(f"/tmp/.X11-unix/X{n}"):
            return n
    raise RuntimeError("no free X display number in :90..:139")


@pytest.mark.timeout(180)
def test_gl_renderer_under_xvfb_gives_depth_error_within_10_percent_of_vtk():
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb; .ci/run installs it)")
    display = _free_display()
    server = subprocess.Popen([xvfb, f":{display}", "-screen", "0", "1280x1024x24",
                               "-nolisten", "tcp"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 10
        while not os.path.exists(f"/tmp/.X11-unix/X{display}"):
            if server.poll() is not None or time.monotonic() > deadline:
                pytest.skip(f"Xvfb :{display} did not start: "
                            f"{server.stderr.read().decode(errors='replace')[-300:]}")
            time.sleep(0.05)
        results = {}
        for renderer in ("vtk", "gl"):
            env = dict(os.environ)
            env.pop("DISPLAY", None)
            if renderer == "gl":
                env["DISPLAY"] = f":{display}"
            out = subprocess.run([sys.executable, "-c", _DEPTH_ERROR_SCRIPT, renderer],
                                 env=env, capture_output=True, text=True, timeout=150,
                                 cwd=os.path.dirname(os.path.dirname(__file__)))
            assert out.returncode == 0, out.stderr[-2000:]
            results[renderer] = json.loads(out.stdout.strip().splitlines()[-1])
        print("depth error against Drake's depth render:", results)
        vtk, gl = results["vtk"], results["gl"]
        assert abs(gl["median_mm"] - vtk["median_mm"]) <= 0.10 * vtk["median_mm"]
        assert gl["valid"] >= 0.9 * vtk["valid"]
    finally:
        server.terminate()
        server.wait(timeout=10)
