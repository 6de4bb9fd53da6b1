"""The reach's goal intake: a new goal message taken (intake.take), checked before anything
moves (the PregraspFeasibility, here or in the FeasibilityWorker in real-time mode), and then
the goal state's new goal, or the old one with the refusal and its reason.

Worker checks are keyed by the goal's seq in a table the intake owns (``_checks``): an
update that runs twice for the same message (a Context copy, a repeated event) finds the
check already submitted and submits nothing again; the Context holds only the seq and the
check's arguments, plain data.
"""

from __future__ import annotations

import dataclasses

from diagram.reach import intake as take_in
from diagram.reach.goal import ReachGoal, held, refused, replace
from diagram.systems.arm_postures import UndoPose
from diagram.systems.scratch import scratch_context
from diagram.systems.transform_buffer import TransformError

RETREAT_STEPS = 30          # at most this many steps backing out after a blocked goal
KEPT_CHECKS = 16            # worker checks kept in the table (by seq), the newest


class GoalIntake:
    """The intake of ``reach`` (the owning JacobianTransposeIntegrator)."""

    def __init__(self, reach, plant, cfg, base_frame: str, robot_bodies, feasibility,
                 worker) -> None:
        self._r = reach
        self._cfg = cfg
        self._base_name = base_frame
        self.bodies = take_in.BodiesAt(plant, robot_bodies)
        # Plan before execute: a PregraspFeasibility (diagram/systems/feasibility.py) checks
        # each new goal; its diagram Context is scratch data in a cache entry of the reach's.
        self._feasibility = feasibility
        self._feasibility_scratch = (feasibility.declare_context(reach)
                                     if feasibility is not None else None)
        # Real-time mode: the same check in a process of its own (FeasibilityWorker), so that
        # a click never stops the simulation while InverseKinematics runs; the goal is taken
        # (or refused) at the first goal check after the verdict, the old goal going on.
        self.worker = worker if feasibility is not None else None
        self._checks: dict[int, object] = {}

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()

    # ------------------------------------------------------------------ the worker's table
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

    def _pending(self, context, g: ReachGoal) -> ReachGoal:
        """The goal state with the check in the worker looked at: unchanged while it runs."""
        prepared, args, kwargs = g.check_request
        try:
            future = self._submit(g.checking, args, kwargs)
            if not future.done():
                return g
            result = future.result()
        except Exception as e:     # noqa: BLE001 - a dead worker must not end the loop
            result = self._check_here(context, args, kwargs, e)
        return self._decided(context, replace(g, checking=0, check_request=None), prepared,
                             result)

    # ------------------------------------------------------------------ a new goal message
    def new_goal(self, context, g: ReachGoal) -> ReachGoal:
        """The goal state after looking at the goal port: unchanged (the same object) if there
        is no new goal message (or its check is still running in the worker)."""
        msg = self._r.goal_message(context)
        if msg is None:
            return g
        if g.checking and msg.seq == g.checking:
            return self._pending(context, g)
        if msg.seq <= 0 or msg.seq == g.goal_seq:
            return g
        cfg, r = self._cfg, self._r
        q_full, _ = r.measured(context)
        X_palm, _ = r.arm.palm_and_jacobian(context, q_full)
        pc = r.arm.scratch(context)             # at q_full (palm_and_jacobian set it)
        try:
            got = take_in.take(msg, r.transforms(context), self._base_name, cfg.approach,
                               X_base_world=r.arm.base.CalcPoseInWorld(pc),
                               x_palm=X_palm.rotation().matrix()[:, 0], bodies=self.bodies,
                               query=r.query(context))
        except TransformError as e:
            # The notes' try/catch: a point too old for the cache is skipped, not fatal.
            return refused(self._drop(g), msg.seq, f"goal seq {msg.seq} rejected: {e}")
        if got.on_robot and cfg.approach != "none":
            # A point on the robot's own arm or body (the arm between the camera and what was
            # clicked): there is nothing there to touch once the arm moves.
            return refused(self._drop(g), msg.seq, take_in.on_robot_reason(msg.seq,
                                                                           got.on_robot))
        if self._feasibility is None:
            return self._decided(context, g, got, None)
        approach = cfg.approach != "none"
        args = (q_full, got.p + cfg.standoff * got.n if approach else got.p,
                got.n if approach else None, got.palm_x)
        kwargs = {"contact_point": got.p if approach else None, "target_bodies": got.touch,
                  "postures": g.arrivals}
        if self.worker is not None:
            if g.checking:
                self.cancel(g.checking)              # superseded (if it has not started)
            return self._pending(context, replace(g, checking=msg.seq,
                                                  check_request=(got, args, kwargs)))
        result = self._feasibility.check(
            scratch_context(self._feasibility_scratch, context), *args, **kwargs)
        return self._decided(context, self._drop(g), got, result)

    @staticmethod
    def _drop(g: ReachGoal) -> ReachGoal:
        return replace(g, checking=0, check_request=None)

    def _decided(self, context, g: ReachGoal, got: take_in.Intake, result) -> ReachGoal:
        """The goal state once a goal message's check (``result``, None without one) is in:
        refused before moving (the old goal kept), or the new goal."""
        q_plan, verdict = None, None
        if result is not None:
            verdict = result.to_dict()
            if not result.feasible:
                # Plan before execute: rejected before any joint moves, the old goal kept.
                return refused(replace(g, feasibility=verdict), got.seq,
                               f"goal seq {got.seq} rejected before moving: {result.reason}")
            q_plan = result.q_arm
        fresh = self._fresh(context, g, got)
        # Found only from another seed than the measured pose: no collision-free pre-grasp
        # near where the arm is; go by the start pose (a checked joint-space way), then reach.
        via_start = result is not None and result.seed not in ("current", "") and \
            self._cfg.approach != "none"
        return replace(fresh, q_plan=q_plan if self._cfg.plan_posture else None,
                       q_pregrasp=q_plan, feasibility=verdict, target_body=got.target_body,
                       touch_bodies=got.touch, **(self.way_home(fresh) if via_start else {}))

    def _fresh(self, context, g: ReachGoal, got: take_in.Intake) -> ReachGoal:
        """The goal ``got``, its bookkeeping started afresh; the arm's pose now (and the goal
        it held) is kept for undo."""
        _, q_meas = self._r.measured(context)
        t, seq = context.get_time(), got.seq
        undo_pose = UndoPose(q_meas.copy(), self._r.command(context), held(g), g.phase,
                             f"the pose the arm held before goal seq {seq}")
        return replace(g, p_goal=got.p, normal=got.n, undo_pose=undo_pose, grasp=got.grasp,
                       palm_x=got.palm_x, after_depart="pregrasp", active_seq=seq, note="",
                       undo_to=None, undone=False, way_to="", way_q=None,
                       retreat_home=False, retreat_steps=0, goal_seq=seq,
                       goal_stamp=got.stamp, goal_time=t, rejected_reason="",
                       blocked_reason="",
                       phase="reaching" if self._cfg.approach == "none" else "pregrasp",
                       phase_time=t, standoff=self._cfg.standoff, approach_axis=None,
                       depart_target=None, depart_axis=None, hold_target=None,
                       touch_point=None, pregrasp_time=None, contact_time=None,
                       contact_angle=None, last_error=None, pinned_steps=0,
                       window_error=None, goal_clearance=None, q_plan=None, target_body=None,
                       q_pregrasp=None, touch_bodies=(), path=None, path_index=0,
                       path_info=None, path_ref=None, window_start=None, arrived=False,
                       num_goals=g.num_goals + 1)

    def accept(self, context, old: ReachGoal) -> ReachGoal:
        """Looks for a new goal; a new one describes the error to it at once. After a blocked
        goal the arm first backs out, in joint space, towards the pose of its last arrival:
        the way it came in is free, while a Jacobian-transpose step from the jam may well push
        on the obstacle again (under the dashboard's lip, say)."""
        new = self.new_goal(context, old)
        if new is old or new.goal_seq == old.goal_seq or new.rejected_reason:
            return new
        r, cfg = self._r, self._cfg
        q_full, _ = r.measured(context)
        p = r.controlled_point(context, q_full)
        blocked = bool(old.blocked_reason and old.q_free is not None)
        retreat = RETREAT_STEPS if blocked and not self.checked_ways() else 0
        new = replace(new, retreat_home=new.retreat_home and not blocked)
        if blocked and self.checked_ways():
            # Out of the jam by a collision-checked joint-space way to the start pose.
            new = replace(new, **self.way_home(new))
        if old.phase in ("contact", "holding", "release") and old.normal is not None and \
                not blocked:
            # Leave a touched surface the way the palm came: back out along its normal by the
            # standoff, keeping the orientation, then by the start pose to the new pre-grasp.
            # From a grasp, the hand opens first ("release").
            new = replace(new, phase="release" if old.grasp else "depart",
                          phase_time=context.get_time(), left_bodies=old.touch_bodies,
                          depart_target=p + cfg.standoff * old.normal, depart_axis=-old.normal)
        elif old.phase == "retreated" and not blocked and cfg.approach != "none":
            # Backed out of a touch already (an "open"'s depart): on by the start pose, as
            # every depart's end goes (straight from over the shifter to under the rim, a
            # finger ran along the rim's underside: 36 N).
            new = replace(new, **self.way_home(new))
        return replace(new, p_hand=p, error=r.target(new) - p,
                       retreat_steps=retreat or new.retreat_steps)

    def checked_ways(self) -> bool:
        """The reach's ways back to the start pose are collision-checked joint-space ways
        (a planner, and an approach; approach "none" keeps the 2013 retreat)."""
        return self._r.planner is not None and self._cfg.approach != "none"

    def way_home(self, g: ReachGoal) -> dict:
        """The changes that send the arm to the start pose first (then the pre-grasp): a
        checked joint-space way, planned at the next step; without a planner the old retreat
        (straight, unchecked, at most RETREAT_STEPS)."""
        if g.q_home is None:
            return {}
        if self.checked_ways():
            return {"way_to": "start", "way_q": g.q_home, "retreat_steps": 0,
                    "retreat_home": False}
        return {"retreat_home": True, "retreat_steps": RETREAT_STEPS}
