"""Path following for the reach: joint-space ways (to the start pose, to an undo's pose, around
a local minimum) planned once and followed waypoint by waypoint.

- ``plan_way``: the way a goal state's ``way_to`` asks for (arm_postures.joint_way);
- ``plan_around``: the planner's path to the check's pre-grasp posture after a stall;
- ``follow``: one step along the path being followed (the command max_step per step, slower
  near obstacles, the droop added).
"""

from __future__ import annotations

import numpy as np

from diagram.reach.goal import ReachGoal, replace
from diagram.reach.maths import straight_step
from diagram.systems.arm_postures import joint_way

PLAN_TOLERANCE = 0.05       # rad: a joint-space move ends once every arm joint is this close
PATH_SLOWEST = 0.4          # of max_step: a planned path's speed at safety_distance ...
PATH_FULL_SPEED = 0.03      # m beyond safety_distance: ... rising to full speed here


def follow(arm, context, g: ReachGoal, q_full, q_meas, q_to, cfg):
    """(dq, goal, done) of one step along the path being followed: waypoint by waypoint in
    joint space, the command max_step per step; the last one is done when the measured arm is
    there. Slower near obstacles (the arm lags its command): PATH_SLOWEST of max_step at
    safety_distance, full speed PATH_FULL_SPEED beyond it. The command is the reference plus
    the droop the PD-held arm has (``arm``: a kinematics.ArmModel)."""
    waypoint = g.path[g.path_index]
    near = g.clearance if g.clearance is not None else cfg.influence_distance
    share = (near - cfg.safety_distance) / PATH_FULL_SPEED
    step = cfg.max_step * float(np.clip(share, PATH_SLOWEST, 1.0))
    ref = g.path_ref + straight_step(g.path_ref, waypoint, step)
    dq = ref + arm.droop(context, q_full, ref) - q_to
    last = g.path_index == len(g.path) - 1
    at = float(np.max(np.abs(waypoint - ref))) <= 1e-9
    g = replace(g, path_ref=ref)
    if at and not last:
        g = replace(g, path_index=g.path_index + 1)
    done = at and last and float(np.max(np.abs(q_meas - waypoint))) < PLAN_TOLERANCE
    return dq, g, done


def plan_way(planner, g: ReachGoal, q_full, q_meas) -> ReachGoal:
    """The joint-space way ``way_to`` asks for (arm_postures.joint_way), from the measured
    pose: then followed. None for an undo: blocked, with the reason; none to the start pose:
    the reach goes on from here (the damper, and a planned path if it stalls)."""
    undo = g.way_to == "undo"
    to = g.undo_to.label if undo else "the start pose"
    waypoints, info = joint_way(planner, q_full, g.way_q, to=to, seed=g.goal_seq)
    if waypoints:
        return replace(g, path=waypoints, path_index=0, path_ref=q_meas.copy(),
                       way_info=info, window_start=None, last_error=None,
                       note=f"{g.note}, by {info['reason']}" if undo else g.note)
    if undo:
        return replace(g, way_to="", way_q=None, way_info=info, phase="blocked",
                       blocked_reason=f"undo: no collision-free way back to {to}: "
                                      f"{info['reason']}")
    return replace(g, way_to="", way_q=None, way_info=info)


def can_plan(planner, g: ReachGoal, phase: str) -> bool:
    """A stall on the way to the pre-grasp that a planned path may get round: a planner, the
    check's posture, and no plan made for this goal yet."""
    return (planner is not None and phase in ("pregrasp", "approach")
            and g.path is None and g.path_info is None and g.q_pregrasp is not None)


def plan_around(planner, arm, context, g: ReachGoal, q_full, q_meas, t: float, why: str,
                standoff: float) -> tuple[ReachGoal, str]:
    """After a stall (``why``): the planner's path to the check's pre-grasp posture, once per
    goal (the hand not exempt against the target's body: the way to the pre-grasp must not
    pass through it). (goal, "" when a path was found: followed from the measured pose, where
    the plan starts, in phase pregrasp; else the blocked reason, why there is none added)."""
    path = planner.plan(q_full, g.q_pregrasp, seed=g.goal_seq)
    info = {"why": why, "found": path.found, "waypoints": len(path.waypoints),
            "checks": path.checks, "seconds": path.seconds,
            "length": path.length(q_meas), "reason": path.reason,
            "palm_pelvis": arm.palm_points(context, q_full, path.waypoints)}
    g = replace(g, path_info=info)
    if not path.found:
        return g, why + "; no way around either: " + path.reason
    # Stuck on the way in: back out to the planned pre-grasp posture and in again from there.
    return replace(g, path=path.waypoints, path_index=0, path_ref=q_meas.copy(),
                   phase="pregrasp", phase_time=t, standoff=standoff, approach_axis=None), ""


def plan_asked(planner, arm, context, g: ReachGoal, q_full, q_meas, way: bool,
               standoff: float) -> ReachGoal:
    """The goal state after the integrator's planning event: the way ``way_to`` asks for
    (``way``: plan_way), else the way round the stall ``plan_around`` names (none found:
    blocked, with the reason)."""
    if way:
        return plan_way(planner, g, q_full, q_meas)
    g, blocked = plan_around(planner, arm, context, replace(g, plan_around=""), q_full, q_meas,
                             context.get_time(), g.plan_around, standoff)
    return replace(g, phase="blocked", blocked_reason=blocked) if blocked else g
