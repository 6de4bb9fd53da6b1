"""The reach as a diagram of its own (issue 24): the goal intake is a system publishing each
goal message's verdict on a port, the integrator takes each seq once, and the heavy solves
(the feasibility IK, the planner's RRT) run in their own declared events, never in the Jᵀ
step."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.bench_collision import TARGETS
from benchmarks.reach_rig import Rig
from diagram.reach.controller import ReachController
from diagram.types import OperatorCommand

pytestmark = pytest.mark.timeout(300)


def test_the_reach_is_a_diagram_of_the_intake_and_the_integrator_with_the_old_ports():
    rig = Rig()
    reach = rig.reach
    assert isinstance(reach, ReachController)
    assert {reach.get_input_port(i).get_name() for i in range(reach.num_input_ports())} == {
        "goal", "transforms", "robot_state", "contact_results", "query_object",
        "operator_command", "hand_status"}
    assert {reach.get_output_port(i).get_name() for i in range(reach.num_output_ports())} == {
        "desired_state", "status"}
    assert rig.built.systems["reach.intake"] is reach.intake
    assert rig.built.systems["reach.integrator"] is reach.integrator


def test_a_refused_goal_is_on_the_intake_port_with_its_reason_and_taken_once():
    """A goal in a frame the transform buffer does not know: the intake's verdict refuses it
    with the lookup's reason (seq-stamped), the integrator reports that refusal, once, and the
    arm's command does not move."""
    rig = Rig()
    rig.sim.AdvanceTo(0.1)
    command = rig.reach.command(rig.rc)
    rig.goal((0.4, 0.0, 0.0), frame="no_such_frame")
    rig.sim.AdvanceTo(0.1 + 4e-7)             # the intake at 0.1, not yet the step after it
    verdict = rig.reach.verdict(rig.rc)
    assert verdict.seq == 1 and not verdict.accepted and verdict.goal is None
    assert verdict.reason.startswith("goal seq 1 rejected: ") and "no_such_frame" in \
        verdict.reason, verdict.reason
    assert rig.status().goal_seq == 0         # the integrator takes it at its step
    rig.sim.AdvanceTo(0.3)
    status = rig.status()
    assert (status.goal_seq, status.refused_seq, status.rejected) == (1, 1, True)
    assert status.refused_reason == verdict.reason and status.num_rejected == 1
    np.testing.assert_array_equal(rig.reach.command(rig.rc), command)


def _event_instants(cfg, start: float, until: float) -> list[tuple[float, str]]:
    """The reach's event instants in [start, until] (those at start still pending) and their
    kinds: intake, planning, steps (the intake's at a step's instant with the step, which then
    defers to STEP_LAG later if a goal message came), goal checks."""
    from diagram.reach.goal_intake_system import EARLY
    from diagram.reach.integrator import STEP_LAG

    period, check = cfg.period, cfg.goal_check_period
    times = [(k * period + lag, kind) for k in range(1, int(until / period) + 1)
             for lag, kind in ((-STEP_LAG, "plan"), (0.0, "intake+step"), (STEP_LAG, "step"))]
    for k in range(int(until / check) + 1):
        times += [(k * check + check / 2 - EARLY, "intake"), (k * check + check / 2, "check")]
    return sorted((t, kind) for t, kind in times if start - 1e-9 <= t <= until)


def test_the_feasibility_ik_runs_in_the_intake_event_and_the_rrt_in_the_planning_event():
    """A goal checked before moving, then undo on the way to its pre-grasp (a planned way back
    to the start pose): every feasibility solve happens in an intake event, every planner call
    in the integrator's planning event, none in a Jᵀ step or a goal check."""
    rig = Rig(approach="normal", feasibility_check=True, repulsion=True)
    feasibility, planner = rig.reach.intake._feasibility, rig.reach.planner
    assert feasibility is not None and planner is not None
    p, n = TARGETS["rim right (rim)"]
    rig.sim.AdvanceTo(0.1)
    rig.goal(p, frame="world", normal=n)
    solves, plans = {}, {}
    for t, kind in _event_instants(rig.built.config.reach, rig.context.get_time(), 2.5):
        if t > 0.8 and not rig.reach.operator_command_input_port().HasValue(rig.rc):
            rig.reach.operator_command_input_port().FixValue(rig.rc, OperatorCommand("undo", 1))
        before = (feasibility.solves, planner.plans)
        rig.sim.AdvanceTo(t + 1e-7)           # the updates at t happen at the start of this
        solves[kind] = solves.get(kind, 0) + feasibility.solves - before[0]
        plans[kind] = plans.get(kind, 0) + planner.plans - before[1]
    status = rig.status()
    assert status.goal_seq == 1 and status.way is not None, status.reason
    assert solves == {"intake+step": 1, "check": 0, "plan": 0, "step": 0, "intake": 0}
    assert plans["plan"] >= 1
    assert plans["intake"] == plans["check"] == plans["step"] == plans["intake+step"] == 0


def test_a_repeated_intake_update_submits_a_worker_check_once():
    """Real-time mode's worker: the intake event run twice from the same Context (as a copied
    Context or a repeated event would) submits the goal's check once; its state names the seq
    being checked both times."""
    from diagram.config import RealtimeConfig
    from diagram.systems.frame_gate import WallClock

    rig = Rig(approach="normal", feasibility_check=True, check_in_worker=True,
              wall_clock=WallClock(RealtimeConfig()))
    try:
        intake, worker = rig.reach.intake, rig.reach._worker
        rig.sim.AdvanceTo(0.1)
        p, n = TARGETS["rim right (rim)"]
        rig.goal(p, frame="world", normal=n)
        context = intake.GetMyContextFromRoot(rig.context)
        for _ in range(2):
            out = rig.context.Clone()
            state = intake.GetMyMutableContextFromRoot(out).get_mutable_state()
            intake._update(context, state)
            assert intake.verdict(intake.GetMyContextFromRoot(out)).checking == 1
        assert worker.submitted == 1
        rig.sim.AdvanceTo(0.2)                # the simulator's own intake events: no more
        assert worker.submitted == 1 and rig.status().checking == 1
    finally:
        rig.built.close()
