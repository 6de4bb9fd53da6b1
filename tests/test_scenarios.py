"""Operator scenarios: the example built exactly as ``hmi_reach`` builds it (a real Meshcat on a
free port, the pick page on a free port with its publisher, the selector, the reach, the hand),
deterministic mode, driven through the page's own HTTP API in sequences of clicks and
commands. At every step: the outcome the operator would see, and the physical bounds on every
goal (peak arm-cabin force, penetration), and no exception in any event.

Stereo at 640x360 and 5 Hz (the picks and fits are checked at full resolution elsewhere; what
matters here is the sequence; the rate is tests/conftest.py's OPERATOR_STEREO_RATE). About a
minute and a half on 2 cores.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from benchmarks.bench_collision import TARGETS
from diagram.config import Config
from examples.operator import Operator
from examples.session import OperatorSession
from tests.conftest import OPERATOR_STEREO_RATE

pytestmark = pytest.mark.timeout(600)

MAX_FORCE = 30.0          # N, on every goal
MAX_PENETRATION = 0.003   # m


def scenario_config(**sections) -> Config:
    """hmi_reach's config at 640x360 and 5 Hz (tests/conftest.py's OPERATOR_STEREO_RATE),
    Meshcat and the page on free ports."""
    return Config().with_overrides(stereo={"width": 640, "height": 360, "renderer": "vtk",
                                           "rate_hz": OPERATOR_STEREO_RATE},
                                   meshcat={"port": 0}, server={"port": 0,
                                                                "linger_after_error": 0.0},
                                   **sections)


@pytest.fixture
def operator():
    out, err = io.StringIO(), io.StringIO()
    session = OperatorSession(scenario_config(), deterministic=True, port=0, stream=out,
                              err_stream=err)
    session.start()
    op = Operator(session)
    session.run_until(0.4)              # the first frames are on the page
    yield op
    op.close()
    session.close()
    assert session.error is None, session.error


def assert_bounded(outcome) -> None:
    """The physical bounds every goal keeps, and a named outcome."""
    assert outcome.outcome != "timeout", outcome.to_dict()
    assert outcome.outcome != "crashed", outcome.reason
    assert outcome.peak_force <= MAX_FORCE, (
        f"{outcome.target} ({outcome.mode}): peak {outcome.peak_force:.1f} N in phase "
        f"{outcome.peak_force_phase} between {outcome.peak_force_pair}")
    assert outcome.penetration <= MAX_PENETRATION, outcome.to_dict()
    if outcome.outcome in ("rejected", "refused", "blocked", "missed"):
        assert outcome.reason, outcome.to_dict()


def test_point_handle_open_wheel_stop_undo_open_undo_refused_point_as_the_operator_does_it(
        operator):
    """The issue's sequence, through the page's API, with Meshcat drawing every step. The
    handle grasp comes before the wheel's: with the hand open on the rim, the forearm hides
    the shifter from the cameras (a handle click there is rejected: no sphere there)."""
    op, session = operator, operator.session
    meshcat = session.meshcat
    markers = session.built.systems["markers"]

    hub = op.click_and_follow("steering_wheel_hub")
    print(hub.to_dict())
    assert_bounded(hub)
    assert hub.outcome == "holding"
    status = op.status()
    assert status["arm"]["phase"] == "holding" and status["arm"]["goal_seq"] == hub.seq

    handle = op.click_and_follow("shifter_handle", "handle")
    print(handle.to_dict())
    assert_bounded(handle)
    assert handle.outcome == "grasped", handle.to_dict()
    assert handle.pick["fit"]["shape"] == "sphere"
    assert meshcat.HasPath(markers.path("fit/outline/2"))
    assert not any("contact" in line and "palm 0.0 N, fingers 0.0 N" in line
                   for line in handle.lines), handle.lines

    answer = op.command("open")
    assert answer["accepted"], answer
    session.run_until(session.time + 1.5)
    assert op.status()["hand"]["state"] == "open"

    wheel = op.click_and_follow("steering_wheel", "wheel")
    print(wheel.to_dict())
    assert_bounded(wheel)
    assert wheel.outcome == "grasped", wheel.to_dict()
    assert wheel.pick["fit"]["accepted"] and wheel.pick["fit"]["shape"] == "torus"
    # The fitted torus is drawn in Meshcat (the draw that used to kill the demo).
    assert meshcat.HasPath(markers.path("fit/outline/0"))
    assert any("torus fit accepted" in line for line in wheel.lines), wheel.lines
    assert any("hand: grasped" in line for line in wheel.lines), wheel.lines
    assert op.status()["hand"]["state"] == "grasped"

    assert op.command("stop")["accepted"]
    session.run_until(session.time + 0.5)
    assert op.status()["arm"]["phase"] == "stopped"
    # Undo with the hand closed on the wheel does nothing, and says why.
    assert op.command("undo")["accepted"]
    session.run_until(session.time + 0.5)
    arm = op.status()["arm"]
    assert "open the hand first" in arm["reason"], arm["reason"]
    # Open, then undo: back in joint space to the pose held before the wheel's goal.
    assert op.command("open")["accepted"]
    session.run_until(session.time + 1.5)
    assert op.command("undo")["accepted"]
    session.run_until(session.time + 5.0)
    arm = op.status()["arm"]
    assert not arm["blocked"], arm["reason"]
    assert arm["reason"].startswith(f"undo: back to the pose the arm held before goal seq "
                                    f"{wheel.seq}") and arm["reason"].endswith("there"), arm
    assert any("undo: back to the pose" in line for line in session.log.lines)

    p, n = TARGETS["dashboard behind the rim, low (rim, column)"]
    refused = op.click_and_follow(p, name="dashboard behind the rim, low")
    print(refused.to_dict())
    assert_bounded(refused)
    assert refused.outcome == "refused", refused.to_dict()
    assert refused.pick["accepted"]         # the selector's outcome: accepted ...
    status = op.status()                    # ... and the reach's: refused, its own reason
    outcome = [o for o in status["goal_outcomes"] if o["seq"] == refused.seq]
    assert outcome and outcome[0]["outcome"] == "refused"
    assert "before moving" in outcome[0]["reason"]
    assert status["arm"]["refused_seq"] == refused.seq
    assert any(f"goal #{refused.seq} refused" in line for line in refused.lines)

    dash = op.click_and_follow("dashboard")
    print(dash.to_dict())
    assert_bounded(dash)
    assert dash.outcome == "holding", dash.to_dict()
    assert session.error is None


def test_with_the_wheel_grasped_a_refused_goal_keeps_the_grasp_and_the_hub_is_then_reached(
        operator):
    """Wheel grasp, then a point the reach refuses, then the hub. Before: the refused goal
    opened the hand (it followed the newest goal's seq, not the one the arm holds) and let go
    of the rim; and every goal after a wheel grasp was refused before moving, the closed
    fingers 12.7 mm apart under the check's 13 mm bound ("reaching it puts r_finger_a_link
    and r_finger_b_link 13 mm apart"), though the hand opens before the arm moves."""
    op, session = operator, operator.session
    wheel = op.click_and_follow("steering_wheel", "wheel")
    assert_bounded(wheel)
    assert wheel.outcome == "grasped", wheel.to_dict()

    p, _ = TARGETS["dashboard behind the rim, low (rim, column)"]
    refused = op.click_and_follow(p, name="dashboard behind the rim, low")
    assert_bounded(refused)
    assert refused.outcome == "refused", refused.to_dict()
    assert "r_finger_a_link and r_finger_b_link" not in refused.reason, refused.reason
    session.run_until(session.time + 1.0)
    status = op.status()
    assert status["hand"]["state"] == "grasped" and status["hand"]["goal_seq"] == wheel.seq
    assert status["arm"]["active_seq"] == wheel.seq and status["arm"]["phase"] == "holding"

    hub = op.click_and_follow("steering_wheel_hub")
    print(hub.to_dict())
    assert_bounded(hub)
    assert hub.outcome == "holding", hub.to_dict()


def test_a_preview_resolves_as_executing_it_would_and_says_whether_it_will_be_taken(operator):
    """Wheel mode: the preview is the fitted grasp, not the plane-fit point, and carries the
    reach's verdict; a refused target previews as refused, with the reason the reach gives."""
    op, session = operator, operator.session
    at = op.pixel_of("steering_wheel")
    preview = op.click("steering_wheel", "wheel", preview=True, at=at)
    assert preview["preview"] and preview["accepted"], preview
    assert preview["fit"]["accepted"]
    session.run_until(session.time + 0.2)
    verdict = op.status()["preview_verdict"]
    assert verdict["seq"] == preview["preview_seq"] and verdict["taken"] is True, verdict
    # Nothing moved, and no pick number was taken.
    assert op.status()["arm"]["goal_seq"] == 0 and op.status()["last_pick"] is None

    executed = op.click_and_follow("steering_wheel", "wheel", at=at)    # Enter
    assert executed.outcome == "grasped", executed.to_dict()
    np.testing.assert_allclose(executed.pick["point"]["xyz"], preview["point"]["xyz"],
                               atol=1e-9)
    goal = np.array(op.status()["goal"])
    np.testing.assert_allclose(goal, verdict["goal_pelvis"], atol=0.02)

    p, _ = TARGETS["dashboard behind the rim, low (rim, column)"]
    bad = op.click(p, preview=True)
    assert bad["accepted"], bad
    session.run_until(session.time + 0.2)
    verdict = op.status()["preview_verdict"]
    assert verdict["seq"] == bad["preview_seq"] and verdict["taken"] is False
    assert "refuse it before moving" in verdict["reason"]


def test_an_exception_in_an_event_stops_the_loop_with_its_traceback_and_the_page_says_so(
        operator, monkeypatch):
    """Fault injection into the running example: a marker draw that raises."""
    from diagram.systems.markers import MeshcatMarkers

    op, session = operator, operator.session

    def broken(self, *args, **kwargs):
        raise RuntimeError("injected fault in a marker draw")

    monkeypatch.setattr(MeshcatMarkers, "_draw_fit", broken)
    u, v, stamp = op.pixel_of("steering_wheel")
    code, _ = op.post("/api/click", {"u": u, "v": v, "stamp": stamp, "mode": "wheel"})
    assert code in (200, 202)     # answered, or not: the simulation may die before it does
    assert not session.run_until(session.time + 2.0)
    assert "injected fault" in session.error and "Traceback" in session.error
    stopped = op.status()["stopped"]
    assert stopped.startswith("the simulation stopped at t=") and "injected fault" in stopped
    assert not session.advance()            # and it stays stopped
    session.error = None                    # seen: the fixture's check is for unseen ones


@pytest.mark.parametrize("seed", [3])
def test_a_seeded_random_sequence_of_clicks_keeps_every_bound(operator, seed):
    """The short slice of benchmarks/bench_sequences.py: a seeded random sequence of named
    targets and modes, every click a named outcome, every goal within the bounds."""
    from benchmarks.bench_sequences import random_sequence

    op = operator
    for target, mode in random_sequence(seed, 3):
        outcome = op.click_and_follow(target, mode)
        print(outcome.to_dict())
        assert_bounded(outcome)


def test_hmi_reach_exits_1_with_the_traceback_when_an_event_raises(monkeypatch, tmp_path, capsys):
    """The running example itself (its main): a fault in a periodic draw ends it with exit
    status 1 and the traceback in the terminal, not a hang or a C++ terminate."""
    from diagram.systems.markers import MeshcatMarkers
    from examples import hmi_reach

    original = MeshcatMarkers._commands

    def broken(self, context, *args, **kwargs):
        if context.get_time() > 0.5:
            raise RuntimeError("injected fault at t > 0.5 s")
        return original(self, context, *args, **kwargs)

    monkeypatch.setattr(MeshcatMarkers, "_commands", broken)
    config = tmp_path / "linger0.yaml"
    config.write_text("server:\n  linger_after_error: 0.0\n")
    status = hmi_reach.main(["--duration", "3", "--port", "0", "--meshcat-port", "0",
                             "--resolution", "320x176", "--deterministic", "--config",
                             str(config)])
    out = capsys.readouterr()
    assert status == 1
    assert "Traceback" in out.err and "injected fault at t > 0.5 s" in out.err
    period = Config().meshcat.publish_period       # the markers' first draw after 0.5 s
    assert f"the simulation stopped at t={(np.floor(0.5 / period + 1e-9) + 1) * period:.2f} s" \
        in out.err, out.err
