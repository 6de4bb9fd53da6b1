"""Picks, clicks and goals over LCM (issue 23): the messages, the diagram's LCM interface over
memq:// in this process, the examples over udpm (ttl=0) across processes, and bad input."""

from __future__ import annotations

import filecmp
import math
import os
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from drake import lcmt_point, lcmt_point_cloud
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.lcm import LcmInterfaceSystem, LcmSubscriberSystem

from diagram.build import build_diagram
from diagram.cameras import camera_intrinsics, project_to_pixel
from diagram.config import Config
from diagram.ground_truth import visible_surface_point
from diagram.lcm.pickreach_lcm import pick_t, status_t
from diagram.systems.lcm_bridge import lcm_notices, lcm_ttl
from diagram.systems.lcm_messages import (
    click_bytes,
    cloud_message_xyz,
    command_bytes,
    goal_in_bytes,
    utime,
)
from diagram.types import Click

ROOT = Path(__file__).resolve().parent.parent
LCM_DIR = ROOT / "diagram" / "lcm"
WIDTH, HEIGHT = 320, 176
CLOUD_BUDGET = 5000          # 320x176: stride 4 (80x44 = 3520 pixels; stride 3 gives 6313)


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


# ---------------------------------------------------------------- the messages themselves

def test_committed_messages_equal_a_fresh_lcm_gen(tmp_path):
    lcm_gen = shutil.which("lcm-gen") or shutil.which("lcm-gen", path=str(Path(
        sys.executable).parent))
    if lcm_gen is None:
        pytest.skip("lcm-gen is not installed (pip install lcm: the test extra has it)")
    sources = sorted(str(p) for p in LCM_DIR.glob("*.lcm"))
    subprocess.run([lcm_gen, "-p", "--ppath", str(tmp_path), *sources], check=True)
    fresh, committed = tmp_path / "pickreach_lcm", LCM_DIR / "pickreach_lcm"
    names = sorted(p.name for p in fresh.glob("*.py"))
    assert names == sorted(p.name for p in committed.glob("*.py"))
    mismatch = [n for n in names if not filecmp.cmp(fresh / n, committed / n, shallow=False)]
    assert not mismatch, f"run `make lcm-gen`: {mismatch} differ from lcm-gen's output"


def test_the_url_s_ttl_decides_the_warning():
    assert lcm_ttl("udpm://239.255.76.67:7667?ttl=0") == 0
    assert lcm_ttl("udpm://239.255.76.67:7667") == 0
    assert lcm_ttl("udpm://239.255.76.67:7667?ttl=1") == 1
    assert lcm_ttl("memq://") is None
    local = Config().lcm
    assert not lcm_notices(local)
    on = Config().with_overrides(lcm={"enabled": True, "commands": True}).lcm
    text = "\n".join(lcm_notices(on))
    assert "any process on this machine can now move the arm" in text and "WARNING" not in text
    far = Config().with_overrides(lcm={"enabled": True, "url": "udpm://239.255.76.67:7667?ttl=1"})
    assert "WARNING: LCM ttl=1: other machines" in "\n".join(lcm_notices(far.lcm))


def test_lcm_echo_prints_one_decoded_line_per_message(capsys):
    from examples import lcm_echo

    types = lcm_echo._types()
    line = lcm_echo.describe(click_bytes(12.5, 40.0, 0.3, preview=True, seq=7), types)
    assert line.startswith("click_t {header: {seq: 7, utime: 300000, frame_name: ''}")
    assert "u: 12.5, v: 40, mode: 'point', preview: True" in line and "\n" not in line
    assert "not decodable" in lcm_echo.describe(click_bytes(1, 2, None)[:-5], types)
    assert "unknown type" in lcm_echo.describe(b"12345678abc", types)
    with pytest.raises(SystemExit) as e:
        lcm_echo.main(["--help"])
    assert e.value.code == 0 and "CHANNEL" in capsys.readouterr().out


# ---------------------------------------------------------------- in-process over memq://

class Bus:
    """A memq:// DrakeLcm shared by the diagram and the test, recording what is published."""

    def __init__(self) -> None:
        self.lcm = DrakeLcm("memq://")
        self.picks: list = []
        self.status: list = []
        self.clouds: list = []
        self.lcm.Subscribe("PICKREACH_PICK", lambda b: self.picks.append(pick_t.decode(b)))
        self.lcm.Subscribe("PICKREACH_STATUS", lambda b: self.status.append(status_t.decode(b)))
        self.lcm.Subscribe("DRAKE_POINT_CLOUD_STEREO",
                           lambda b: self.clouds.append(lcmt_point_cloud.decode(b)))


def _config(**lcm) -> Config:
    return Config().with_overrides(
        meshcat={"enabled": False}, stereo={"width": WIDTH, "height": HEIGHT},
        lcm={"enabled": True, "cloud_max_points": CLOUD_BUDGET, **lcm})


def _shifter_pixel(built, context) -> tuple[float, float]:
    plant = built.plant
    X_WC = plant.GetFrameByName("left_camera_optical_frame").CalcPoseInWorld(
        plant.GetMyContextFromRoot(context))
    u, v, _ = project_to_pixel(X_WC, visible_surface_point("shifter_handle", X_WC.translation()),
                               camera_intrinsics(built.config.stereo))
    return float(u), float(v)


@pytest.fixture(scope="module")
def picks_run():
    """Three scheduled clicks (two accepted, one outside the image), run to 1.0 s."""
    bus = Bus()
    probe = build_diagram(_config(enabled=False))
    u, v = _shifter_pixel(probe, probe.create_context())
    clicks = [(0.3, Click(u, v, 0.2, "test")), (0.3, Click(5000.0, 10.0, 0.2, "test")),
              (0.62, Click(u + 3, v, 0.5, "test"))]
    built = build_diagram(_config(), lcm=bus.lcm, scheduled_clicks=clicks)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    sim.AdvanceTo(1.0)
    bus.lcm.HandleSubscriptions(0)
    yield built, context, bus
    built.close()


def test_each_click_gives_exactly_one_pick_message_with_its_seq_stamp_and_point(picks_run):
    built, context, bus = picks_run
    selector = built.systems["selector"]
    status = selector.status_output_port().Eval(built.subcontext("selector", context))
    results = status.since(0)
    assert [r.seq for r in results] == [1, 2, 3]
    assert [m.header.seq for m in bus.picks] == [1, 2, 3]        # once each, in order
    for r, m in zip(results, bus.picks, strict=True):
        assert m.accepted == r.accepted and m.reason == r.reason
        assert tuple(m.pixel) == tuple(r.pixel) and m.source == "test" and not m.preview
        if r.accepted:
            assert m.header.frame_name == "left_camera_optical_frame"
            assert m.header.utime == utime(r.point.header.stamp)
            assert [_bits(x) for x in m.point] == [_bits(x) for x in r.point.point]
            assert [_bits(x) for x in m.normal] == [_bits(x) for x in r.normal]
            assert m.support == r.support and _bits(m.sigma_z) == _bits(r.uncertainty)
    assert bus.picks[0].header.utime == 200_000 and bus.picks[2].header.utime == 500_000


def test_a_rejected_click_gives_one_pick_message_with_its_reason(picks_run):
    _, _, bus = picks_run
    rejected = [m for m in bus.picks if not m.accepted]
    assert len(rejected) == 1
    m = rejected[0]
    assert m.header.seq == 2 and "outside the 320x176 image" in m.reason
    assert m.header.utime == 200_000 and all(math.isnan(x) for x in m.point)


def test_the_cloud_message_holds_the_clouds_valid_points_at_the_stated_stride_in_world(
        picks_run):
    built, context, bus = picks_run
    stereo = built.systems["stereo"]
    frame = stereo.frame(stereo.GetMyContextFromRoot(context))
    msg = bus.clouds[-1]
    # The publish at 1.0 s ends the step before the capture at 1.0 s: it carries 0.9 s's.
    assert msg.utime == utime(frame.cloud.header.stamp) == 900_000
    assert msg.frame_name == "world" and msg.flags == lcmt_point_cloud.IS_STRICTLY_FINITE
    xyz, rgb = cloud_message_xyz(msg)
    stride = 4
    grid = frame.cloud.xyz[::stride, ::stride].reshape(-1, 3)
    valid = np.isfinite(grid[:, 2])
    assert len(xyz) == int(valid.sum()) > 500
    expected = frame.X_WC.multiply(grid[valid].astype(float).T).T
    np.testing.assert_allclose(xyz, expected, rtol=0, atol=2e-6)   # float32 of world metres
    np.testing.assert_array_equal(rgb, frame.cloud.rgb[::stride, ::stride].reshape(-1, 3)[
        valid])


def test_status_and_goal_follow_the_reach_at_their_rate(picks_run):
    built, context, bus = picks_run
    assert [m.header.utime for m in bus.status] == [100_000 * k for k in range(11)]
    last = bus.status[-1]
    reach = built.systems["reach"].status_output_port().Eval(built.subcontext("reach", context))
    assert last.pick_seq == 3 and last.num_accepted == 2 and last.num_rejected == 1
    assert last.goal_seq == reach.goal_seq == 3 and last.phase != "idle"
    assert not last.commands_enabled


def test_pick_messages_decode_in_drakes_lcm_subscriber_system(picks_run):
    """lcm-gen's Python works with LcmSubscriberSystem.Make (a Drake consumer of our picks)."""
    _, _, bus = picks_run
    builder = DiagramBuilder()
    lcm = DrakeLcm("memq://")
    builder.AddSystem(LcmInterfaceSystem(lcm))
    sub = builder.AddSystem(LcmSubscriberSystem.Make("PICKREACH_PICK", pick_t, lcm))
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    lcm.Publish("PICKREACH_PICK", bus.picks[2].encode())
    sim.AdvanceTo(0.01)
    got = sub.get_output_port().Eval(sub.GetMyContextFromRoot(sim.get_context()))
    assert got.header.seq == 3 and got.point == bus.picks[2].point


# ---------------------------------------------------------------- commands in, and bad input

@pytest.fixture(scope="module")
def commands_run():
    """The click, command and goal channels, good and bad messages, and a flood."""
    bus = Bus()
    built = build_diagram(_config(commands=True), lcm=bus.lcm)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    u, v = _shifter_pixel(built, context)
    lcm = bus.lcm
    sim.AdvanceTo(0.45)
    good = click_bytes(u, v, 0.4, seq=1)
    send = [("PICKREACH_CLICK", good),
            ("PICKREACH_CLICK", good[:-7]),                                   # truncated
            ("PICKREACH_CLICK", lcmt_point().encode()),                       # wrong type
            ("PICKREACH_CLICK", click_bytes(math.nan, v, 0.4)),               # NaN pixel
            ("PICKREACH_CLICK", click_bytes(u, v, 0.05)),                     # no such image
            ("PICKREACH_COMMAND", command_bytes("dance")),                    # unknown
            ("PICKREACH_GOAL_IN", goal_in_bytes("pelvis", None, [0.5, math.nan, 0.2],
                                                [1, 0, 0])),                  # NaN point
            ("PICKREACH_GOAL_IN", goal_in_bytes("nowhere", 0.4, [0.5, 0, 0.2], [1, 0, 0])),
            ("PICKREACH_GOAL_IN", goal_in_bytes("left_camera_optical_frame", 99.0, [0, 0, 0.5],
                                                [0, 0, -1]))]                 # future
    for channel, data in send:
        lcm.Publish(channel, data)
    sim.AdvanceTo(0.6)
    before_flood = (list(bus.picks), bus.status[-1])
    for k in range(1000):
        lcm.Publish("PICKREACH_CLICK", click_bytes(u, v, 0.5, seq=k))
    wall = time.perf_counter()
    sim.AdvanceTo(1.2)
    flood_wall = time.perf_counter() - wall
    lcm.Publish("PICKREACH_COMMAND", command_bytes("stop"))
    sim.AdvanceTo(1.5)
    lcm.HandleSubscriptions(0)
    yield built, context, bus, before_flood, flood_wall
    built.close()


def test_a_click_over_lcm_is_resolved_as_a_page_click_and_answered_on_pick(commands_run):
    _, _, bus, (picks, _), _ = commands_run
    first = picks[0]
    assert first.accepted and first.source == "lcm" and first.header.seq == 1
    assert first.header.utime == 400_000


def test_malformed_and_out_of_range_messages_are_counted_and_answered(commands_run):
    _, _, bus, (picks, status), _ = commands_run
    # Truncated bytes, the wrong type and an unknown command: counted, the last one named.
    assert status.commands_enabled and status.lcm_received == 9
    assert status.lcm_malformed == 3 and status.lcm_forwarded == 6
    assert "unknown command 'dance'" in status.lcm_last_error
    # The others reach the selector and are answered with a reason, in order.
    reasons = [m.reason for m in picks[1:6]]
    assert [m.accepted for m in picks[:6]] == [True] + [False] * 5
    assert "u=nan must be finite" in reasons[0]
    assert "no cloud stamped 0.0500" in reasons[1]
    assert "goal rejected: point=" in reasons[2] and picks[3].mode == "goal"
    assert "goal rejected" in reasons[3] and "nowhere" in reasons[3]
    assert "goal rejected" in reasons[4] and "99" in reasons[4]


def test_a_flood_of_1000_clicks_is_counted_and_the_loop_survives(commands_run):
    built, context, bus, (before, status0), flood_wall = commands_run
    last = bus.status[-1]
    taken = last.lcm_forwarded - status0.lcm_forwarded
    dropped = last.lcm_dropped - status0.lcm_dropped
    assert last.lcm_received - status0.lcm_received == 1001       # the flood and a stop
    assert taken + dropped == 1001 and dropped >= 900
    assert "dropped" in last.lcm_last_error or last.lcm_dropped == dropped
    new = bus.picks[len(before):]
    assert len(new) == taken - 1 and [m.header.seq for m in new] == list(
        range(before[-1].header.seq + 1, before[-1].header.seq + 1 + len(new)))
    assert all(m.accepted for m in new)
    # The loop went on: simulated time advanced, the stop came through, status still flows.
    assert context.get_time() == pytest.approx(1.5)
    assert last.last_command == "stop" and last.command_source == "lcm"
    assert bus.status[-1].header.utime == 1_500_000
    print(f"flood: {taken} taken, {dropped} dropped, 0.6 simulated s in {flood_wall:.2f} s")


# ---------------------------------------------------------------- across processes (udpm)

def _udpm_url() -> str:
    # A port of this test run's own, so that other runs on the machine are not heard.
    return f"udpm://239.255.76.67:{20000 + os.getpid() % 20000}?ttl=0"


class Listener:
    """A DrakeLcm on ``url`` recording decoded picks and status, waited on with bounded
    timeouts (never a sleep)."""

    def __init__(self, url: str) -> None:
        self.lcm = DrakeLcm(url)
        self.picks: list = []
        self.status: list = []
        self.lcm.Subscribe("PICKREACH_PICK", lambda b: self.picks.append(pick_t.decode(b)))
        self.lcm.Subscribe("PICKREACH_STATUS", lambda b: self.status.append(status_t.decode(b)))

    def wait(self, what, timeout: float, procs=()):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = what()
            if found:
                return found
            for p in procs:
                if p.poll() is not None:
                    raise AssertionError(f"{p.args} ended with {p.returncode}: "
                                         f"{p.stdout.read() if p.stdout else ''}")
            self.lcm.HandleSubscriptions(100)
        return what()


def _spawn(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(*procs) -> list[str]:
    out = []
    for p in procs:
        if p.poll() is None:
            p.terminate()
        try:
            text, _ = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            text, _ = p.communicate()
        out.append(text)
    return out


@pytest.mark.timeout(240)
def test_another_process_hears_the_picks_and_follow_picks_drives_the_arm_there():
    """scripted_reach --lcm --lcm-commands runs; this process hears its scripted pick (a
    pixel outside the image: rejected, with its reason) and previews the shifter handle's
    pixel over LCM (no goal is made of a preview); follow_picks, a third process, hears the
    preview and sends the hand there on PICKREACH_GOAL_IN; the palm touches it."""
    url = _udpm_url()
    listener = Listener(url)
    # 640x360, as the reach's own tests (test_approach): the palm within 10 mm of the pick.
    probe = build_diagram(_config(enabled=False).with_overrides(stereo={"width": 640,
                                                                         "height": 360}))
    u, v = _shifter_pixel(probe, probe.create_context())
    app = _spawn("examples.scripted_reach", "--lcm", "--lcm-commands", "--lcm-url", url,
                 "--resolution", "640x360", "--pick", "-20", "10", "--at", "0.2",
                 "--duration", "30", "--no-progress")
    follow = _spawn("examples.follow_picks", "--lcm-url", url, "--count", "1",
                    "--timeout", "200")
    try:
        first = listener.wait(lambda: [m for m in listener.picks if m.header.seq == 1], 120,
                              (app,))
        assert first, "no PICKREACH_PICK from scripted_reach"
        assert not first[0].accepted and "outside the 640x360 image" in first[0].reason
        assert first[0].source == "script"
        listener.lcm.Publish("PICKREACH_CLICK", click_bytes(u, v, None, preview=True))
        preview = listener.wait(lambda: [m for m in listener.picks if m.preview], 30, (app,))
        assert preview and preview[0].accepted, preview and preview[0].reason
        goal = listener.wait(lambda: [m for m in listener.picks if m.mode == "goal"], 30,
                             (app,))
        assert goal and goal[0].accepted, goal and goal[0].reason
        assert goal[0].point == preview[0].point and goal[0].source == "lcm"
        assert goal[0].header.utime == preview[0].header.utime

        def touched():
            return [s for s in listener.status if s.goal_seq == goal[0].header.seq
                    and s.phase in ("contact", "holding")]
        reached = listener.wait(touched, 150, (app,))
        assert reached, listener.status[-1].phase if listener.status else "no status"
        assert reached[0].palm_error <= 0.01
        assert follow.wait(timeout=30) == 0
    finally:
        app_out, follow_out = _stop(app, follow)
    print(app_out[-2000:], follow_out[-2000:])
    assert "any process on this machine can now move the arm" in app_out
    assert "goal #" in follow_out and "accepted" in follow_out
