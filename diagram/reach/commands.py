"""The operator's commands to the reach: stop (hold where the arm is), undo (back, in joint
space, to the pose before the last goal), open (let go of a grasp); and the undo's way.
"""

from __future__ import annotations

import numpy as np

from diagram.reach import paths
from diagram.reach.goal import ReachGoal, held, refused, replace
from diagram.reach.stall import Window, window_stall
from diagram.systems.arm_postures import UndoPose, arrived_phase, restored, way_left


def apply(r, context, state, g: ReachGoal) -> ReachGoal:
    """The operator's stop (hold where the arm is now, until a new goal or undo) or undo
    (back to the goal before the current one), or open (a grasp lets go): the goal state
    after the command on ``r``'s operator_command port, the same object if there is none."""
    cmd = r.operator_command(context)
    if cmd is None or cmd.seq <= g.command_seq:
        return g
    g = replace(g, command_seq=cmd.seq)
    t, standoff = context.get_time(), r.config.standoff
    if cmd.kind == "open" and g.grasp and g.phase in ("contact", "holding"):
        # Let go: wait for the fingers to open, then back off to the pre-grasp pose.
        return replace(g, phase="release", phase_time=t, after_depart="retreated",
                       depart_target=g.p_goal + standoff * g.normal, depart_axis=-g.normal)
    if cmd.kind in ("open", "close"):
        return g                    # the hand controller's
    if g.checking:
        # Stop and undo drop a goal still being checked (it would start the arm after them);
        # undo then has done its work: the goal before that one goes on. (The intake system
        # cancels the worker's check once it sees the reach has handled that seq.)
        g = refused(replace(g, checking=0), g.checking,
                    f"goal seq {g.checking} dropped: {cmd.kind} came while it was being "
                    f"checked")
        if cmd.kind == "undo":
            return g
    if cmd.kind == "stop":
        r.freeze(context, state)
        return replace(g, phase="stopped", phase_time=t, blocked_reason="", retreat_steps=0,
                       arrived=False, way_to="", way_q=None, path=None, path_ref=None,
                       undo_to=None, undone=False, plan_around="")
    if cmd.kind == "undo":
        return undo(r, context, g)
    return g


def undo(r, context, g: ReachGoal) -> ReachGoal:
    """Undo: back, in joint space, to the pose the arm held before the last goal (recorded
    when that goal was taken), along a collision-checked way (the straight line, or the
    planner's path where that is not free), not into the old goal's approach again; from a
    touch the palm first departs along the normal. Undo records the pose it leaves, so a
    second undo swaps back. While the hand is closed on a grasp it does nothing (open the hand
    first), and says so."""
    t = context.get_time()
    pose = g.undo_pose
    if pose is None:
        return replace(g, note="undo: nothing to return to: no goal has been taken yet")
    hand = r.hand_status(context)
    if (g.grasp and g.phase in ("contact", "holding", "release")) or (
            hand is not None and hand.closed_on_object):
        # Also after a stop: the phase is then "stopped", the hand still on the object.
        return replace(g, note=f"undo: nothing done: the hand holds the {g.grasp} grasp "
                               f"(open the hand first, then undo)")
    q_full, q_meas = r.measured(context)
    left = UndoPose(q_meas.copy(), r.command(context), held(g), g.phase,
                    f"the pose the arm held when undo came (goal seq {g.active_seq}, "
                    f"{g.phase})" if g.active_seq else
                    "the pose the arm held when undo came (no goal)")
    g = replace(g, undo_pose=left, undo_to=pose, blocked_reason="", retreat_steps=0,
                plan_around="",
                path=None, path_ref=None, path_index=0, q_plan=None, checking=0,
                note=f"undo: back to {pose.label}")
    if g.phase in ("contact", "holding") and g.normal is not None and \
            r.config.approach != "none":
        here = r.controlled_point(context, q_full)
        return replace(g, phase="depart", phase_time=t, after_depart="undo",
                       left_bodies=g.touch_bodies, window_start=None,
                       depart_target=here + r.config.standoff * g.normal,
                       depart_axis=-g.normal, arrived=False)
    return begin_undo(r, g, t)


def begin_undo(r, g: ReachGoal, t: float) -> ReachGoal:
    """The undo's joint-space move starts: the goal it returns to (None: the start, before
    any goal) is the arm's goal again, the way there planned at the next step."""
    return replace(g, **restored(g.undo_to, t, r.config.standoff))


def step_undo(r, context, state, g: ReachGoal, q_full, q_meas, q_to, force):
    """One step of an undo's joint-space way; at its end the arm holds the pose ("idle" at
    the start pose, else "arrived", or "holding" where it touched then). Blocked when the way
    left falls by less than stall_progress (rad) in stall_time."""
    cfg, t = r.config, context.get_time()
    p = r.controlled_point(context, q_full)
    _, clearance = r.terms.near_pairs(r.query(context), context, q_full, exempt_hand=False)
    least = clearance if g.goal_clearance is None or clearance is None else min(
        clearance, g.goal_clearance)
    g = replace(g, p_hand=p, force=force, clearance=clearance, repelled=(),
                goal_clearance=least if least is not None else g.goal_clearance,
                error=np.zeros(3))
    dq, g, done = paths.follow(r.arm, context, g, q_full, q_meas, q_to, cfg)
    q_new = q_to + dq
    if cfg.anti_windup:
        q_new = np.clip(q_new, q_meas - cfg.max_lead, q_meas + cfg.max_lead)
    q_new = np.clip(q_new, r.arm.lo, r.arm.hi)
    if done:
        # Held with the command of then (a touching palm presses as it did then).
        phase = arrived_phase(g.undo_to, g.p_goal is not None)
        q_held = np.clip(g.undo_to.q_command, q_meas - cfg.max_lead, q_meas + cfg.max_lead)
        return r.commit(context, state, np.clip(q_held, r.arm.lo, r.arm.hi), replace(
            g, phase=phase, phase_time=t, way_to="", way_q=None, path=None, path_ref=None,
            undo_to=None, undone=True, arrived=g.p_goal is not None, note=g.note + ": there"))
    left = way_left(q_meas, g.path, g.path_index)
    window, stalled = window_stall(Window(g.window_error, g.window_start), t, left,
                                   cfg.stall_time, cfg.stall_progress)
    if stalled is not None:
        return r.commit(context, state, q_to.copy(), replace(g, phase="blocked", blocked_reason=(
            f"undo: no progress on the way back: {left:.3f} rad of it left, "
            f"{stalled.error - left:.3f} rad gained in the last {t - stalled.start:.1f} s")))
    return r.commit(context, state, q_new, replace(g, window_start=window.start,
                                                   window_error=window.error))
