"""Collision-aware reach (issue 13): the arm goes around what is in its way instead of into it,
and a target with no collision-free pre-grasp is refused before anything moves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.bench_collision import TARGETS, Watch, _touched
from benchmarks.reach_rig import Rig
from diagram.config import RIGHT_ARM_JOINTS
from diagram.types import OperatorCommand

pytestmark = pytest.mark.timeout(300)


def _run(name: str, seconds: float = 7.0, **reach):
    p, n = TARGETS[name]
    rig = Rig(approach="normal", **reach)
    rig.sim.AdvanceTo(0.1)
    watch = Watch(rig.built.plant, rig.pc, _touched(rig.built.plant, rig.pc, p))
    rig.goal(p, frame="world", normal=n)
    t = 0.1
    while t < seconds:
        t += 0.02
        rig.sim.AdvanceTo(t)
        watch.sample()
        if rig.status().phase in ("holding", "blocked"):
            break
    return rig, watch


def test_a_target_behind_the_rim_fails_without_the_collision_terms_and_succeeds_with_them():
    """The rim's lowest point, from the start pose: on the plain Jᵀ reach's way the forearm
    presses into the robot's own torso (-2.5 mm, 370 N) and the goal ends blocked; with the
    damper the forearm slides along the torso 12 mm off it, the palm reaches the rim and
    holds, every arm body at least safety_distance from every other body on the way."""
    name = "rim bottom (column, knee)"
    without, watch_off = _run(name, feasibility_check=False, repulsion=False)
    with_terms, watch_on = _run(name, feasibility_check=False, repulsion=True)
    off, on = without.status(), with_terms.status()
    safety = with_terms.built.config.reach.safety_distance
    print(f"without: {off.phase} ({off.reason[:80]}), least clearance "
          f"{watch_off.clearance * 1000:.1f} mm {watch_off.pair}, peak {watch_off.peak:.0f} N; "
          f"with: {on.phase} contact {on.contact_time} s, least clearance "
          f"{watch_on.clearance * 1000:.1f} mm {watch_on.pair}, peak {watch_on.peak:.0f} N")
    assert off.phase == "blocked"
    assert on.phase == "holding", on.reason
    assert watch_on.clearance >= safety
    assert on.goal_min_clearance is not None and on.goal_min_clearance >= safety


def test_an_infeasible_target_is_refused_before_any_joint_moves_and_the_page_says_why():
    from examples.hmi_reach import page_status

    rig = Rig(approach="normal", feasibility_check=True)
    rig.sim.AdvanceTo(0.1)
    before = rig.angles(RIGHT_ARM_JOINTS)
    command = rig.reach.command(rig.rc)
    p, n = TARGETS["dashboard behind the wheel (rim, hub)"]
    rig.goal(p, frame="world", normal=n)
    rig.sim.AdvanceTo(1.5)
    status = rig.status()
    print(status.reason, status.feasibility["seconds"])
    assert status.rejected and status.mode == "idle"
    assert "rejected before moving: no collision-free pre-grasp" in status.reason
    assert status.feasibility["feasible"] is False
    np.testing.assert_array_equal(rig.reach.command(rig.rc), command)
    # The arm only settles under gravity (a few mrad), as it does with no goal at all.
    assert np.max(np.abs(rig.angles(RIGHT_ARM_JOINTS) - before)) < math.radians(1.0)
    shown = page_status(rig.built, rig.context)          # what /api/status serves
    assert "no collision-free pre-grasp" in shown["arm"]["reason"]
    assert shown["arm"]["rejected"] is True


def test_a_target_the_palm_can_reach_but_not_touch_clear_of_the_rim_is_refused_before_moving():
    """Behind the rim, low: a pre-grasp 8 cm out is clear, but touching the dashboard there
    within the approach cone brings the forearm closer than safety + damper margin to the rim;
    the check says so before anything moves (before, the arm went there and stalled)."""
    rig = Rig(approach="normal", feasibility_check=True, repulsion=True)
    rig.sim.AdvanceTo(0.1)
    command = rig.reach.command(rig.rc)
    p, n = TARGETS["dashboard behind the rim, low (rim, column)"]
    rig.goal(p, frame="world", normal=n)
    rig.sim.AdvanceTo(1.0)
    status = rig.status()
    print(status.reason)
    assert status.rejected and status.mode == "idle"
    assert "no collision-free touch: a pre-grasp exists" in status.reason
    assert "13 mm" in status.reason            # safety_distance 10 mm + damper_margin 3 mm
    np.testing.assert_array_equal(rig.reach.command(rig.rc), command)


def test_the_worker_process_gives_the_verdicts_the_simulation_thread_gives():
    from diagram.config import Config
    from diagram.scene import set_start_pose
    from diagram.systems.feasibility import FeasibilityWorker, PregraspFeasibility
    from diagram.systems.jacobian_transpose import HAND_PARTS

    config = Config()
    kwargs = {"config": config, "arm_joints": RIGHT_ARM_JOINTS, "hand_parts": HAND_PARTS}
    worker = FeasibilityWorker(**kwargs)
    try:
        check = PregraspFeasibility(**kwargs)
        context = check.diagram.CreateDefaultContext()
        pc = check.plant.GetMyMutableContextFromRoot(context)
        set_start_pose(check.plant, pc, config)
        q0 = check.plant.GetPositions(pc)
        X_PW = check.plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
        verdicts = []
        for name in ("rim bottom (column, knee)", "dashboard behind the rim, low (rim, column)"):
            p_W, n_W = TARGETS[name]
            p, n = X_PW @ p_W, X_PW.rotation() @ n_W
            args = (q0, p + config.reach.standoff * n, n, None)
            touched = {"contact_point": p, "target_bodies": [
                check.plant.GetBodyByName(b).index() for b in _touched(check.plant, pc, p_W)]}
            here = check.check(context, *args, **touched)
            there = worker.submit(*args, **touched).result(timeout=120)
            print(name, here.feasible, here.reason[:60])
            assert (there.feasible, there.reason, there.tries) == \
                (here.feasible, here.reason, here.tries)
            if here.q_arm is None:
                assert there.q_arm is None
            else:
                np.testing.assert_array_equal(there.q_arm, here.q_arm)
            verdicts.append(here.feasible)
        assert verdicts == [True, False]         # a goal taken and a goal refused, both alike
    finally:
        worker.close()


def test_in_real_time_mode_a_goal_is_checked_in_a_worker_while_the_simulation_goes_on():
    """Real-time mode (a wall clock given) with check_in_worker: the check runs in the
    FeasibilityWorker's process;
    the goal check that sees the message only submits it, the simulation goes on (the status
    says which goal is being checked) and a later goal check takes the verdict. Stop drops a
    goal still being checked; a dead worker's check is made on the simulation thread."""
    from diagram.config import RealtimeConfig
    from diagram.systems.frame_gate import WallClock

    rig = Rig(approach="normal", feasibility_check=True, check_in_worker=True,
              wall_clock=WallClock(RealtimeConfig()))
    try:
        assert rig.reach._worker is not None
        rig.sim.AdvanceTo(0.1)
        command = rig.reach.command(rig.rc)
        p, n = TARGETS["dashboard behind the wheel (rim, hub)"]
        rig.goal(p, frame="world", normal=n)
        rig.sim.AdvanceTo(0.12)                 # one goal check (at 0.11) since the message
        status = rig.status()
        assert status.checking == 1 and status.goal_seq == 0 and not status.rejected
        while rig.status().checking and rig.context.get_time() < 5.0:
            rig.sim.AdvanceTo(rig.context.get_time() + 0.02)
        status = rig.status()
        assert status.checking == 0 and status.goal_seq == 1 and status.rejected
        assert "rejected before moving: no collision-free pre-grasp" in status.reason
        np.testing.assert_array_equal(rig.reach.command(rig.rc), command)

        # Stop while a goal is being checked: it is dropped, and never starts the arm.
        p, n = TARGETS["rim bottom (column, knee)"]
        rig.goal(p, frame="world", normal=n)
        t = rig.context.get_time()
        rig.sim.AdvanceTo(t + 0.021)
        assert rig.status().checking == 2
        rig.reach.operator_command_input_port().FixValue(rig.rc, OperatorCommand("stop", 1))
        rig.sim.AdvanceTo(rig.context.get_time() + 0.5)
        status = rig.status()
        assert status.checking == 0 and status.goal_seq == 2 and status.mode != "reaching"
        assert "goal seq 2 dropped: stop came while it was being checked" in status.reason

        # The same target again: checked in the worker, taken.
        rig.goal(p, frame="world", normal=n)
        while rig.status().goal_seq != 3 and rig.context.get_time() < 10.0:
            rig.sim.AdvanceTo(rig.context.get_time() + 0.02)
        status = rig.status()
        assert status.feasibility["feasible"] and not status.rejected
        assert status.phase in ("pregrasp", "approach", "contact", "holding")

        # The worker dies: the next goal is checked on the simulation thread, and says so.
        for process in list(rig.reach._worker._pool._processes.values()):
            process.kill()
            process.join(timeout=30)
        rig.goal(p, frame="world", normal=n)
        while rig.status().goal_seq != 4 and rig.context.get_time() < 15.0:
            rig.sim.AdvanceTo(rig.context.get_time() + 0.02)
        status = rig.status()
        assert status.goal_seq == 4 and status.feasibility["feasible"]
        assert "checked on the simulation thread: the feasibility worker failed" in \
            status.feasibility["reason"]
    finally:
        rig.built.close()


def test_a_local_minimum_of_the_damper_is_left_along_a_planned_path_and_the_goal_is_held():
    """Behind the rim, high, at Drake's 5 mm safety distance: the Jᵀ step with the damper stalls
    with the upper arm held off the torso and the palm 25 mm short of its pre-grasp; the
    integrator plans a joint-space path (RRT-Connect on Drake's SceneGraphCollisionChecker) to
    the checked pre-grasp posture, follows it, approaches and holds, every arm body at least
    safety_distance from everything on the way. Without the planner it ends blocked."""
    name = "dashboard behind the rim, high (rim)"
    reach = {"feasibility_check": True, "repulsion": True, "safety_distance": 0.005,
             "path_clearance": 0.010}
    planned, watch = _run(name, seconds=11.0, **reach)
    unplanned, _ = _run(name, seconds=11.0, path_planning=False, **reach)
    on, off = planned.status(), unplanned.status()
    print(f"with the planner: {on.phase}, path {on.path}, least clearance "
          f"{watch.clearance * 1000:.1f} mm {watch.pair}; without: {off.phase} ({off.reason})")
    assert off.phase == "blocked" and "local minimum" in off.reason
    assert on.path is not None and on.path["found"] and on.path["waypoints"] >= 1
    assert "no progress" in on.path["why"]
    assert on.phase == "holding", on.reason
    assert watch.clearance >= 0.005


def test_the_path_planner_keeps_its_clearance_along_the_whole_path_and_is_deterministic():
    """From the start pose to the checked pre-grasp posture of a target below the rim's right,
    where the straight joint-space line passes through the shifter: the plan's every point
    (sampled 5 mrad apart, finer than the planner's own checks) keeps path_clearance less
    1 mm, and the same call gives the same path."""
    from diagram.config import Config
    from diagram.scene import set_start_pose
    from diagram.systems.feasibility import PregraspFeasibility
    from diagram.systems.jacobian_transpose import ARM_BODIES, HAND_PARTS
    from diagram.systems.path_planner import ArmPathPlanner

    config = Config()
    planner = ArmPathPlanner(arm_joints=RIGHT_ARM_JOINTS, arm_bodies=ARM_BODIES,
                             hand_parts=HAND_PARTS, clearance=0.015)
    check = PregraspFeasibility(config=config, arm_joints=RIGHT_ARM_JOINTS)
    context = check.diagram.CreateDefaultContext()
    pc = check.plant.GetMyMutableContextFromRoot(context)
    set_start_pose(check.plant, pc, config)
    q0 = check.plant.GetPositions(pc)
    X_PW = check.plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
    p_W, n_W = TARGETS["dashboard right of the rim, high (rim)"]
    p, n = X_PW @ p_W, X_PW.rotation() @ n_W
    verdict = check.check(context, q0, p + config.reach.standoff * n, n)
    assert verdict.feasible, verdict.reason
    straight = planner.clearance_along(q0, [verdict.q_arm], step=0.005)
    path = planner.plan(q0, verdict.q_arm)
    again = planner.plan(q0, verdict.q_arm)
    along = planner.clearance_along(q0, path.waypoints, step=0.005)
    print(f"straight line {straight * 1000:.1f} mm; path {len(path.waypoints)} waypoints, "
          f"{path.checks} checks, {path.seconds * 1000:.0f} ms, {along * 1000:.1f} mm")
    assert straight < 0.015                  # the straight way is not clear: a plan is needed
    assert path.found and len(path.waypoints) >= 2
    np.testing.assert_allclose(path.waypoints[-1], verdict.q_arm, atol=1e-9)
    assert along >= 0.015 - 0.001
    assert len(again.waypoints) == len(path.waypoints)
    for a, b in zip(again.waypoints, path.waypoints, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("bad", [{"clearance": 0.0}, {"clearance": float("nan")},
                                 {"edge_step": -0.01}, {"max_checks": 3}])
def test_the_path_planner_names_a_bad_setting(bad):
    from diagram.systems.jacobian_transpose import ARM_BODIES, HAND_PARTS
    from diagram.systems.path_planner import ArmPathPlanner

    settings = {"arm_joints": RIGHT_ARM_JOINTS, "arm_bodies": ARM_BODIES,
                "hand_parts": HAND_PARTS, "clearance": 0.015, **bad}
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        ArmPathPlanner(**settings)
