"""The reach's goal intake as a system of its own (``reach.intake`` in the ReachController).

At every step's instant (a goal that came then: the integrator's step waits for it) and
every ``goal_check_period`` s (EARLY before the integrator's goal checks at half a period) it
looks at the goal message: a new one
(an ApproachTarget whose seq the reach has not handled) is taken into ``pelvis`` at the pick's
own stamp (intake.take: the normal, the grasp's palm x, the bodies at the point), and checked
before anything moves (the PregraspFeasibility, in this event, or the FeasibilityWorker in
real-time mode). The verdict goes out on ``verdict`` (GoalVerdict: the goal accepted, or
refused with its reason, stamped with the message's seq); the integrator takes each seq once.

Worker checks are keyed by the goal's seq in a table this system owns (``_checks``): an update
that runs twice for the same message (a Context copy, a repeated event) finds the check
submitted and submits nothing again; the Context holds only the seq and the check's
arguments, plain data. The reach's goal state (its ``goal_state`` port) tells this system which
seq the reach handled last (a check the reach dropped on stop or undo is cancelled) and the
arm postures of its last arrivals (the check's seeds).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.config import ReachConfig
from diagram.reach import intake as take_in
from diagram.reach.goal import ReachGoal
from diagram.systems.scratch import scratch_context
from diagram.systems.transform_buffer import TransformError

PELVIS = "pelvis"
PALM_FRAME = "r_palm"
KEPT_CHECKS = 16            # worker checks kept in the table (by seq), the newest
EARLY = 1e-6                # s: the intake's check events this long before the integrator's


@dataclass(frozen=True)
class GoalVerdict:
    """The intake's latest decision: goal message ``seq`` accepted (``goal``: the message
    taken in, intake.Intake) or refused with ``reason``; the check's verdict (``feasibility``,
    Feasibility.to_dict(); None without a check), its posture and whether it was found only
    from another seed than the measured pose (``via_start``: go by the start pose first).
    ``checking``: the seq of a message whose check is running in the worker now (0: none)."""

    seq: int = 0
    accepted: bool = False
    reason: str = ""
    goal: take_in.Intake | None = None
    feasibility: dict | None = None
    q_plan: np.ndarray | None = None
    via_start: bool = False
    checking: int = 0

    def __deepcopy__(self, memo):
        return self                          # immutable; arrays are never written


@dataclass(frozen=True)
class _State:
    """The intake's abstract state: the verdict it publishes, and a worker check under way
    (the message taken in, check()'s arguments after the Context; its future is in the table)."""

    verdict: GoalVerdict = GoalVerdict()
    request: tuple | None = None

    def __deepcopy__(self, memo):
        return self


class GoalIntakeSystem(LeafSystem):
    """Goal messages in, verdicts out (module docstring).

    .. pydrake_system::

        name: GoalIntakeSystem
        input_ports:
        - goal (optional)
        - transforms
        - robot_state
        - query_object (optional)
        - reach_goal (optional)
        output_ports:
        - verdict
    """

    def __init__(self, *, plant, config: ReachConfig, robot_bodies, feasibility=None,
                 worker=None, base_frame: str = PELVIS, palm_frame: str = PALM_FRAME) -> None:
        super().__init__()
        self._cfg = config
        self._in = take_in.IntakeInputs(self, plant, "goal", base_frame, palm_frame,
                                        take_in.BodiesAt(plant, robot_bodies))
        self.bodies = self._in.bodies
        # Plan before execute: a PregraspFeasibility (diagram/systems/feasibility.py); its
        # scene's Context is scratch data in a cache entry of this system's.
        self._feasibility = feasibility
        self._feasibility_scratch = (feasibility.declare_context(self)
                                     if feasibility is not None else None)
        # Real-time mode: the same check in a process of its own (FeasibilityWorker).
        self.worker = worker if feasibility is not None else None
        self._checks: dict[int, object] = {}
        self._reach_port = self.DeclareAbstractInputPort(
            "reach_goal", AbstractValue.Make(ReachGoal()))
        self._state = self.DeclareAbstractState(AbstractValue.Make(_State()))
        for period, offset in intake_timing(config):
            self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._update)
        self._verdict_port = self.DeclareAbstractOutputPort(
            "verdict", lambda: AbstractValue.Make(GoalVerdict()),
            lambda context, out: out.set_value(self.verdict(context)),
            {self.abstract_state_ticket(self._state)})

    # ------------------------------------------------------------------ accessors
    def goal_input_port(self):
        return self._in.goal

    def transforms_input_port(self):
        return self._in.transforms

    def robot_state_input_port(self):
        return self._in.state

    def query_object_input_port(self):
        return self._in.query

    def reach_goal_input_port(self):
        return self._reach_port

    def verdict_output_port(self):
        return self._verdict_port

    def verdict(self, context) -> GoalVerdict:
        return context.get_abstract_state(self._state).get_value().verdict

    def close(self) -> None:
        """Ends the feasibility worker's process (real-time mode), if there is one."""
        if self.worker is not None:
            self.worker.close()

    # ------------------------------------------------------------------ the event
    def _update(self, context, state):
        old = context.get_abstract_state(self._state).get_value()
        new = self._next(context, old)
        if new is old:
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._state).set_value(new)
        return EventStatus.Succeeded()

    def _next(self, context, s: _State) -> _State:
        """The intake's state after looking at its inputs (the same object if nothing new)."""
        reach = self._reach_port.Eval(context) if self._reach_port.HasValue(context) else None
        handled = reach.goal_seq if reach is not None else s.verdict.seq
        checking = s.verdict.checking
        if checking and handled == checking:
            # The reach dropped it (stop or undo while it was being checked).
            self.cancel(checking)
            s = _State(dataclasses.replace(s.verdict, checking=0), None)
        goal = self._in.goal
        msg = goal.Eval(context) if goal.HasValue(context) else None
        if msg is None or msg.seq <= 0:
            return s
        if checking and msg.seq == checking and s.request is not None:
            return self._pending(context, s)
        if msg.seq in (handled, s.verdict.seq):
            return s
        if s.verdict.checking:
            self.cancel(s.verdict.checking)           # superseded (if it has not started)
        return self._take(context, msg, reach.arrivals if reach is not None else ())

    def _take(self, context, msg, arrivals) -> _State:
        """A new goal message taken in, refused, or checked (here, or submitted)."""
        cfg = self._cfg
        q_full = self._in.q_full(context)
        try:
            got = self._in.take(context, msg, cfg.approach)
        except TransformError as e:
            # The notes' try/catch: a point too old for the cache is skipped, not fatal.
            return _State(GoalVerdict(msg.seq, reason=f"goal seq {msg.seq} rejected: {e}"))
        if got.on_robot and cfg.approach != "none":
            # A point on the robot's own arm or body (the arm between the camera and what was
            # clicked): there is nothing there to touch once the arm moves.
            return _State(GoalVerdict(msg.seq, reason=take_in.on_robot_reason(
                msg.seq, got.on_robot)))
        if self._feasibility is None:
            return _State(GoalVerdict(msg.seq, accepted=True, goal=got))
        approach = cfg.approach != "none"
        args = (q_full, got.p + cfg.standoff * got.n if approach else got.p,
                got.n if approach else None, got.palm_x)
        kwargs = {"contact_point": got.p if approach else None, "target_bodies": got.touch,
                  "postures": arrivals}
        if self.worker is not None:
            waiting = _State(GoalVerdict(checking=msg.seq), (got, args, kwargs))
            return self._pending(context, waiting)
        result = self._feasibility.check(
            scratch_context(self._feasibility_scratch, context), *args, **kwargs)
        return _State(self._decided(got, result))

    def _decided(self, got: take_in.Intake, result) -> GoalVerdict:
        """The verdict on ``got`` once its check's ``result`` is in."""
        verdict = result.to_dict()
        if not result.feasible:
            # Plan before execute: rejected before any joint moves, the old goal kept.
            return GoalVerdict(got.seq, reason=f"goal seq {got.seq} rejected before moving: "
                                               f"{result.reason}", feasibility=verdict)
        # Found only from another seed than the measured pose: no collision-free pre-grasp
        # near where the arm is; the reach goes by the start pose, then reaches.
        via_start = result.seed not in ("current", "") and self._cfg.approach != "none"
        return GoalVerdict(got.seq, accepted=True, goal=got, feasibility=verdict,
                           q_plan=result.q_arm, via_start=via_start)

    # ------------------------------------------------------------------ the worker's table
    def _pending(self, context, s: _State) -> _State:
        """The check in the worker looked at: ``s`` unchanged while it runs."""
        got, args, kwargs = s.request
        try:
            future = self._submit(s.verdict.checking, args, kwargs)
            if not future.done():
                return s
            result = future.result()
        except Exception as e:     # noqa: BLE001 - a dead worker must not end the loop
            result = self._check_here(context, args, kwargs, e)
        return _State(self._decided(got, result))

    def _submit(self, seq: int, args: tuple, kwargs: dict):
        """The check of goal ``seq`` in the worker: submitted once, the same future after."""
        future = self._checks.get(seq)
        if future is None:
            future = self.worker.submit(*args, **kwargs)
            self._checks[seq] = future
            for old in sorted(self._checks)[:-KEPT_CHECKS]:
                del self._checks[old]
        return future

    def cancel(self, seq: int) -> None:
        """Cancels goal ``seq``'s worker check if it has not started (idempotent)."""
        future = self._checks.get(seq)
        if future is not None:
            future.cancel()

    def _check_here(self, context, args: tuple, kwargs: dict, error: Exception):
        """The check on the simulation thread, its reason saying why the worker did not."""
        result = self._feasibility.check(
            scratch_context(self._feasibility_scratch, context), *args, **kwargs)
        return dataclasses.replace(result, reason=(
            result.reason + f" (checked on the simulation thread: the feasibility worker "
            f"failed: {type(error).__name__}: {error})").lstrip())


def intake_timing(cfg: ReachConfig) -> list[tuple[float, float]]:
    """(period, offset) of the intake's events: at every step's instant (a goal message that
    came then: the integrator's step waits STEP_LAG for the verdict, so that goal starts
    moving at that step), and every goal_check_period EARLY before the integrator's goal
    checks (at half a period), so a click is taken within milliseconds, the check made on the
    state the goal check sees."""
    events = [(cfg.period, 0.0)]
    if cfg.goal_check_period > 0:
        events.append((cfg.goal_check_period, cfg.goal_check_period / 2 - EARLY))
    return events
