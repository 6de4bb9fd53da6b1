"""The integrator's side of the goal intake: the verdicts of the intake system
(goal_intake_system.GoalIntakeSystem, on the integrator's ``verdict`` port) taken into the goal
state, each seq once: a refusal (the old goal kept, the reason recorded) or the new goal, its
bookkeeping started afresh, and how the arm leaves the old one (release, depart, a way home).
"""

from __future__ import annotations

from diagram.reach.goal import ReachGoal, held, refused, replace
from diagram.systems.arm_postures import UndoPose

RETREAT_STEPS = 30          # at most this many steps backing out after a blocked goal


class GoalIntake:
    """The goal taking of ``reach`` (the owning JacobianTransposeIntegrator)."""

    def __init__(self, reach, cfg) -> None:
        self._r = reach
        self._cfg = cfg

    def new_goal(self, context, g: ReachGoal) -> ReachGoal:
        """The goal state after looking at the verdict port: unchanged (the same object) if
        there is no verdict the reach has not taken (a seq is taken once), except that a check
        running in the worker is named (``checking``) while it runs."""
        v = self._r.verdict(context)
        if v is None:
            return g
        checking = v.checking if v.checking != g.goal_seq else 0
        if checking != g.checking:
            g = replace(g, checking=checking)
        if v.seq <= 0 or v.seq == g.goal_seq:
            return g
        g = replace(g, checking=checking if checking != v.seq else 0)
        if not v.accepted:
            return refused(replace(g, feasibility=v.feasibility if v.feasibility is not None
                                   else g.feasibility), v.seq, v.reason)
        got = v.goal
        fresh = self._fresh(context, g, got)
        return replace(fresh, q_plan=v.q_plan if self._cfg.plan_posture else None,
                       q_pregrasp=v.q_plan, feasibility=v.feasibility,
                       target_body=got.target_body, touch_bodies=got.touch,
                       **(self.way_home(fresh) if v.via_start else {}))

    def _fresh(self, context, g: ReachGoal, got) -> ReachGoal:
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
                       plan_around="",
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
