"""Reaches in sequences, not only from the start pose (issue 22): after a touch the arm goes back
to the start pose by a collision-checked joint-space way (the shifter's straight way there
passes through the rim: 881 N), undo returns to the pose before the last goal, and a refused
goal says its own reason, also while the arm is blocked. Every goal of every sequence: peak arm
force at most 30 N and penetration at most 3 mm (ContactMonitor, per goal), and its outcome.

The rig is benchmarks/reach_rig.py's with the defaults of the reach (the plan-before-execute
check, the damper, the path planner) and no stereo: goals are the true surface points and
normals (diagram/ground_truth.py), so the sequences run in seconds; one pipeline test clicks
through the stereo cloud at 640x360 as examples/scripted_reach.py does, and one runs the
example as the operator does (benchmarks/bench_sequences.py's run_sequence, 640x360)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.reach_rig import Rig
from diagram.ground_truth import visible_surface_normal, visible_surface_point
from diagram.types import ApproachTarget, Header, OperatorCommand
from models import geometry as g
from tests.conftest import OPERATOR_STEREO_RATE

pytestmark = pytest.mark.timeout(300)

PEAK_FORCE = 30.0         # N, every goal
PENETRATION = 0.003       # m, every goal
PHASES = ("depart", "pregrasp", "approach", "contact", "holding", "release", "retreated",
          "undo", "blocked", "idle", "arrived", "stopped")


def _rig() -> Rig:
    rig = Rig(approach="normal", feasibility_check=True, repulsion=True)
    rig.monitor = rig.built.systems["contact_monitor"]
    rig.mc = rig.monitor.GetMyContextFromRoot(rig.context)
    rig.hand_ctrl = rig.built.systems["hand"]
    rig.hc = rig.hand_ctrl.GetMyContextFromRoot(rig.context)
    rig.cam = rig.built.plant.GetFrameByName("left_camera_optical_frame").CalcPoseInWorld(
        rig.pc).translation()
    rig.sim.AdvanceTo(0.1)
    return rig


def _stats(rig):
    return rig.monitor.stats_output_port().Eval(rig.mc)


def _until(rig, done, seconds: float):
    """Steps 0.1 s at a time until ``done(status)`` or ``seconds`` have passed."""
    t0 = rig.context.get_time()
    while rig.context.get_time() - t0 < seconds - 1e-9:
        rig.sim.AdvanceTo(rig.context.get_time() + 0.1)
        if done(rig.status()):
            break
    return rig.status()


def _reach(rig, name: str, seconds: float = 10.0):
    """A goal on the named target's visible point (true normal): its status once it holds,
    is blocked or refused, and its contact stats."""
    rig.goal(visible_surface_point(name, rig.cam), frame="world",
             normal=visible_surface_normal(name, rig.cam))
    seq = rig.seq
    status = _until(rig, lambda s: s.goal_seq == seq and (
        s.phase in ("holding", "blocked") or s.rejected), seconds)
    return status, _stats(rig)


def _check_goal(name, status, stats, outcome="holding"):
    print(f"{name}: {status.phase} ({status.reason[:90]}); peak {stats.goal_max_force:.1f} N "
          f"{stats.goal_force_pair} in {stats.goal_force_phase or '-'}, deepest "
          f"{stats.goal_max_depth * 1000:.2f} mm; way {status.way and status.way['reason']}")
    assert status.phase == outcome, (name, status.reason)
    if outcome != "refused":
        assert stats.goal_seq == status.active_seq
    assert stats.goal_max_force <= PEAK_FORCE, (name, stats)
    assert stats.goal_max_depth <= PENETRATION, (name, stats)
    if stats.goal_max_force > 0:
        assert stats.goal_force_phase in PHASES and len(stats.goal_force_pair) == 2


def test_shifter_then_wheel_goes_home_by_a_checked_way_and_never_presses_the_rim():
    """Before: from the shifter, the depart's last step already drove Jᵀ towards the wheel's
    pre-grasp and the straight joint-space retreat to the start pose swept r_hand_link into
    the rim in phase pregrasp: 881 N (stereo clicks) / 944 N (this rig), while from the start
    pose the wheel takes 8-18 N."""
    rig = _rig()
    status, stats = _reach(rig, "shifter_handle")
    _check_goal("shifter", status, stats)
    status, stats = _reach(rig, "steering_wheel")
    _check_goal("wheel", status, stats)
    assert status.way is not None and status.way["to"] == "the start pose"
    assert status.way["found"] and status.way["checked"]
    assert not status.way["straight"]        # the straight line passes the rim: planned
    assert _stats(rig).run_max_force <= PEAK_FORCE


def test_dashboard_shifter_wheel_hub_each_held_gently():
    rig = _rig()
    for name in ("dashboard", "shifter_handle", "steering_wheel", "steering_wheel_hub"):
        status, stats = _reach(rig, name)
        _check_goal(name, status, stats)
        assert not status.rejected and status.feasibility["feasible"]


def test_a_goal_on_the_robots_own_arm_is_refused_with_that_reason():
    """After the dashboard the forearm hides the shifter from the camera: a click at the
    shifter's pixel picks r_larm (scripted_reach's --target dashboard --target shifter_handle).
    Before, the check searched postures for a point inside the forearm and refused with "puts
    steering_wheel and r_hand_link 20 mm into each other"; that point is the arm's own."""
    rig = _rig()
    status, stats = _reach(rig, "dashboard")
    _check_goal("dashboard", status, stats)
    plant = rig.built.plant
    body = plant.GetBodyByName("r_larm")
    geometry = plant.GetCollisionGeometriesForBody(body)[0]
    X_BG = rig.built.scene_graph.model_inspector().GetPoseInFrame(geometry)
    forearm = (body.EvalPoseInWorld(rig.pc) @ X_BG).translation()     # inside the forearm
    rig.goal(forearm, frame="world", normal=rig.cam - forearm)
    status = _until(rig, lambda s: s.goal_seq == rig.seq, 0.2)
    print(status.reason)
    assert status.rejected and status.refused_seq == rig.seq == status.goal_seq
    assert "on the robot's own r_larm" in status.reason
    assert status.refused_reason == status.reason
    assert status.active_seq == rig.seq - 1 and status.phase == "holding"


def test_a_goal_refused_while_blocked_reports_its_own_reason_and_the_block_keeps_its_goal():
    """A touch in the air, 5 cm below the palm, ends blocked (no contact beyond the point);
    then a goal with a stale stamp and one with no collision-free pre-grasp are refused:
    ``reason`` is each refusal's, not the block's, refused_seq/refused_reason name it, and
    the block still belongs to its own goal (blocked_seq). A goal taken after that clears
    both and is held."""
    rig = _rig()
    hand = np.array(rig.built.plant.GetFrameByName("r_palm").CalcPoseInWorld(
        rig.pc).translation())
    rig.goal(hand + np.array([0.0, 0.0, -0.05]), frame="world", normal=(0.0, 0.0, 1.0))
    blocked = _until(rig, lambda s: s.blocked, 12.0)
    stats = _stats(rig)
    _check_goal("in the air", blocked, stats, outcome="blocked")
    assert blocked.blocked_seq == 1 and blocked.reason == blocked.blocked_reason
    block_reason = blocked.reason

    rig.goal(hand, frame="left_camera_optical_frame", stamp=-1.0)   # before the cache
    stale = _until(rig, lambda s: s.goal_seq == 2, 0.2)
    print("stale:", stale.reason)
    assert stale.rejected and stale.refused_seq == 2 and stale.goal_seq == 2
    assert stale.reason == stale.refused_reason and stale.reason.startswith(
        "goal seq 2 rejected")
    assert block_reason not in stale.reason
    assert stale.blocked and stale.blocked_seq == 1 and stale.blocked_reason == block_reason

    # The dashboard behind the wheel (tests/test_collision.py): no collision-free pre-grasp.
    rig.goal(np.array([0.58, -0.05, 0.80]), frame="world", normal=(-1.0, 0.0, 0.0))
    refused = _until(rig, lambda s: s.goal_seq == 3, 2.0)
    print("refused:", refused.reason)
    assert refused.rejected and refused.refused_seq == 3
    assert "rejected before moving: no collision-free" in refused.reason
    assert refused.reason == refused.refused_reason and block_reason not in refused.reason
    assert refused.blocked and refused.blocked_seq == 1
    assert _stats(rig).goal_max_force <= PEAK_FORCE

    status, stats = _reach(rig, "shifter_handle")
    _check_goal("shifter after the block", status, stats)
    assert not status.rejected and not status.blocked and status.reason == ""
    assert status.refused_seq == 3 and "no collision-free" in status.refused_reason
    assert status.way is not None and status.way["to"] == "the start pose"


def _handle_goal(rig) -> None:
    """A handle grasp from above on the shifter ball (the true sphere, as the fit gives it)."""
    rig.seq += 1
    up = np.array([0.0, 0.0, 1.0])
    p = np.array(g.shifter_handle_center()) + g.SHIFTER_HANDLE_RADIUS * up
    rig.reach.goal_input_port().FixValue(rig.rc, ApproachTarget(
        Header(rig.context.get_time(), "world"), p, up, seq=rig.seq, grasp="handle"))


def _command(rig, kind: str) -> None:
    rig.commands = getattr(rig, "commands", 0) + 1
    cmd = OperatorCommand(kind, rig.commands, "test")
    rig.reach.operator_command_input_port().FixValue(rig.rc, cmd)
    rig.hand_ctrl.operator_command_input_port().FixValue(rig.hc, cmd)


def test_undo_after_a_released_grasp_returns_to_the_pose_before_the_last_goal_not_its_grasp():
    """Handle grasp, open, the wheel, undo. Before: undo re-sent the goal before the current
    one, the handle grasp: its approach again, and the reach ended BLOCKED ("no progress: the
    error went from 15.6 to 13.0 mm ...; a local minimum of the repulsion near shifter,
    utorso"). Now undo drives the arm in joint space (a checked way) back to the pose it held
    before the wheel goal: retreated over the handle, the hand open; a second undo swaps back
    to the pose the first one left (holding the rim: where its depart ended, the standoff out
    from the rim; arriving on the rim in joint space pressed 75 N); a third back over the
    handle."""
    rig = _rig()
    _handle_goal(rig)
    hand = lambda: rig.hand_ctrl.status_output_port().Eval(rig.hc)  # noqa: E731
    _until(rig, lambda s: hand().state == "grasped", 10.0)
    assert hand().state == "grasped", (rig.status().reason, hand())
    assert _stats(rig).goal_max_force <= PEAK_FORCE
    _command(rig, "open")
    status = _until(rig, lambda s: s.phase == "retreated" or s.blocked, 6.0)
    _check_goal("handle grasp, open", status, _stats(rig), outcome="retreated")
    retreated = rig.reach.command(rig.rc)
    status, stats = _reach(rig, "steering_wheel")       # from over the handle, under the rim
    _check_goal("wheel after the grasp", status, stats)

    _command(rig, "undo")
    rig.sim.AdvanceTo(rig.context.get_time() + 0.1)
    moving = rig.status()
    assert moving.mode == "reaching" and moving.phase in ("depart", "undo"), moving
    assert moving.reason.startswith("undo: back to the pose the arm held before goal seq 2")
    status = _until(rig, lambda s: s.phase not in ("depart", "undo"), 10.0)
    print("undo:", status.mode, status.phase, status.reason, status.way)
    assert status.mode == "arrived" and status.phase == "retreated" and not status.blocked
    assert status.grasp == "handle" and status.active_seq == 1 and hand().state == "open"
    assert status.way["checked"] and status.way["found"]
    assert status.reason.endswith(": there") and status.undo == status.reason
    assert np.max(np.abs(rig.reach.command(rig.rc) - retreated)) < 0.1
    _check_goal("undo", status, _stats(rig), outcome="retreated")

    _command(rig, "undo")           # swaps back: to the rim, where its depart ended
    status = _until(rig, lambda s: s.phase != "undo", 10.0)
    print("second undo:", status.mode, status.phase, status.reason)
    assert status.mode == "arrived" and status.phase == "retreated" and status.active_seq == 2
    assert "when undo came (goal seq 2, holding)" in status.reason
    along = np.subtract(status.hand_pelvis, status.goal_pelvis) @ status.normal_pelvis
    assert along > 0.05                     # the standoff out from the rim, not on it
    _check_goal("second undo", status, _stats(rig), outcome="retreated")

    _command(rig, "undo")                              # and back over the handle
    status = _until(rig, lambda s: s.phase not in ("depart", "undo"), 10.0)
    _check_goal("third undo", status, _stats(rig), outcome="retreated")
    assert _stats(rig).run_max_force <= PEAK_FORCE and _stats(rig).run_max_depth <= PENETRATION


def test_undo_before_any_goal_does_nothing_and_after_the_first_goes_back_to_the_start_idle():
    rig = _rig()
    q_start = rig.reach.command(rig.rc)
    _command(rig, "undo")
    rig.sim.AdvanceTo(rig.context.get_time() + 0.1)
    assert rig.status().reason == "undo: nothing to return to: no goal has been taken yet"
    assert rig.status().mode == "idle"
    status, stats = _reach(rig, "shifter_handle")
    _check_goal("shifter", status, stats)
    _command(rig, "undo")
    status = _until(rig, lambda s: s.phase not in ("depart", "undo"), 10.0)
    print("undo:", status.mode, status.phase, status.reason)
    assert status.mode == "idle" and status.phase == "idle" and status.active_seq == 0
    assert status.goal_pelvis is None and status.goal_seq == 1
    assert np.max(np.abs(rig.reach.command(rig.rc) - q_start)) < 0.1
    assert _stats(rig).goal_max_force <= PEAK_FORCE


def test_undo_with_the_hand_closed_on_a_grasp_does_nothing_and_says_so():
    rig = _rig()
    _handle_goal(rig)
    _until(rig, lambda s: s.phase in ("contact", "holding"), 10.0)
    command = rig.reach.command(rig.rc)
    _command(rig, "undo")
    rig.sim.AdvanceTo(rig.context.get_time() + 0.2)
    status = rig.status()
    assert "open the hand first" in status.reason and status.phase in ("contact", "holding")
    np.testing.assert_allclose(rig.reach.command(rig.rc), command, atol=0.02)


def test_scripted_shifter_then_wheel_through_the_stereo_cloud():
    """The issue's reproduction, in-process at 640x360: both held, the report's peak force per
    goal at most 30 N (before: 881 N on the wheel, in pregrasp, r_hand_link on the rim)."""
    from examples import scripted_reach

    args = scripted_reach._parse(["--target", "shifter_handle", "--target", "steering_wheel",
                                  "--resolution", "640x360", "--stereo-rate",
                                  str(OPERATOR_STEREO_RATE), "--no-progress"])
    report = scripted_reach.run(args)
    for pick in report["picks"]:
        print(pick["target"], pick["phase"], pick["peak_force"], pick["penetration_max"])
        assert pick["phase"] == "holding", pick["blocked_reason"]
        assert pick["peak_force"] <= PEAK_FORCE
        assert pick["penetration_max"] <= PENETRATION


def test_scripted_dashboard_then_shifter_clears_the_view_first_and_holds_both():
    """The issue's second reproduction, in-process at 640x360: after the dashboard the forearm
    hides the shifter from the cameras (a click at its pixel picks r_larm and is refused, as
    test_a_goal_on_the_robots_own_arm_is_refused_with_that_reason shows). The script then does
    what an operator does: undo (back to the start pose), and clicks the shifter once the
    cameras see it; it is held. Without clearing the view, the click is refused."""
    from examples import scripted_reach

    args = scripted_reach._parse(["--target", "dashboard", "--target", "shifter_handle",
                                  "--resolution", "640x360", "--stereo-rate",
                                  str(OPERATOR_STEREO_RATE), "--no-progress"])
    report = scripted_reach.run(args)
    dashboard, shifter = report["picks"]
    for pick in report["picks"]:
        print(pick["target"], pick["phase"], pick["peak_force"], pick["penetration_max"],
              pick["cleared_view"])
        assert pick["phase"] == "holding", pick["blocked_reason"]
        assert pick["peak_force"] <= PEAK_FORCE
        assert pick["penetration_max"] <= PENETRATION
    assert dashboard["cleared_view"] == ""
    assert shifter["cleared_view"].startswith("undo at ") and shifter["cleared_view"].endswith(
        ": there"), shifter["cleared_view"]
    assert not shifter["hidden"]


def test_a_handle_grasp_then_a_dashboard_point_opens_then_backs_straight_out_of_the_ball():
    """bench_sequences' seed 2, its first two clicks, as the operator makes them (the example
    built as hmi_reach builds it, Meshcat on, 640x360, deterministic): a handle grasp on the
    shifter, then a point on the dashboard. Before: 30.2 N in the depart, r_hand_link on the
    shifter (seed 18, a wheel grasp after the same grasp, the same depart: 30.2 N). The first
    depart step pulled at the target 8 cm out, pitching the wrist and sliding the palm over
    the ball, while the contact lead, counted from the measured angles, was less than the
    elbow's droop and kept the palm pressed; and the fingers, opened by a step to open_angle,
    swung at 140 rad/s and knocked the palm on the ball (23 N in the release). Now the hand
    opens at opening_speed, and only then does the palm back out along the approach axis."""
    from benchmarks.bench_sequences import random_sequence, run_sequence

    assert random_sequence(2, 2) == [("shifter_handle", "handle"), ("dashboard", "point")]
    run = run_sequence(2, 2, overrides={"stereo": {"rate_hz": OPERATOR_STEREO_RATE}})
    assert run["error"] is None, run["error"]
    grasp, point = run["clicks"]
    for click in run["clicks"]:
        print(click["target"], click["outcome"], f"{click['peak_force']:.1f} N",
              click["peak_force_phase"], click["peak_force_pair"],
              f"{click['penetration'] * 1000:.2f} mm")
        assert click["peak_force"] <= PEAK_FORCE, click
        assert click["penetration"] <= PENETRATION, click
    assert grasp["outcome"] == "grasped", grasp
    assert point["outcome"] == "holding", point
    lines = point["lines"]
    opened = next(i for i, line in enumerate(lines) if "hand: open " in line)
    departed = next(i for i, line in enumerate(lines) if "depart: backing" in line)
    assert opened < departed, lines


def test_the_check_holds_the_coupled_fingers_as_they_are_not_exactly():
    """InverseKinematics adds the hand's coupler constraint (r_finger_b = r_finger_a), which
    SAP keeps to a few µrad: held exactly as measured (3 µrad apart after the hub), the program
    was empty and every goal "out of the arm's joint limits" (the wheel's bottom and the
    shifter after dashboard, shifter, wheel, hub)."""
    from diagram.config import RIGHT_ARM_JOINTS, Config
    from diagram.scene import set_start_pose
    from diagram.systems.feasibility import PregraspFeasibility
    from diagram.systems.jacobian_transpose import HAND_PARTS

    config = Config()
    check = PregraspFeasibility(config=config, arm_joints=RIGHT_ARM_JOINTS,
                                hand_parts=HAND_PARTS)
    context = check.diagram.CreateDefaultContext()
    pc = check.plant.GetMyMutableContextFromRoot(context)
    set_start_pose(check.plant, pc, config)
    plant = check.plant
    cam = plant.GetFrameByName("left_camera_optical_frame").CalcPoseInWorld(pc).translation()
    X_PW = plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
    p = X_PW @ visible_surface_point("shifter_handle", cam)
    n = X_PW.rotation() @ visible_surface_normal("shifter_handle", cam)
    q = plant.GetPositions(pc)
    for name, angle in (("r_finger_a", -3.106631), ("r_finger_b", -3.10663405)):
        q[plant.GetJointByName(name).position_start()] = angle
    verdict = check.check(context, q, p + config.reach.standoff * n, n)
    print(verdict.reason, verdict.tries, verdict.seed)
    assert verdict.feasible and verdict.seed == "current"
