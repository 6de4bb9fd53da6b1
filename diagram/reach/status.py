"""The reach's status message (ReachStatus) from its goal state."""

from __future__ import annotations

import numpy as np

from diagram.reach import sequencer as seq
from diagram.reach.goal import ReachGoal
from diagram.types import ReachStatus


def _vec(v):
    return tuple(float(c) for c in v) if v is not None else None


def mode_of(g: ReachGoal) -> str:
    """idle, stopped, blocked, arrived or reaching."""
    undoing = g.phase == "undo" or (g.phase == "depart" and g.after_depart == "undo")
    if g.p_goal is None and not undoing and not g.blocked_reason:
        return "idle"
    if g.phase == "stopped":
        return "stopped"
    if g.blocked_reason:
        return "blocked"
    if g.arrived and not undoing:
        return "arrived"
    return "reaching"


def reach_status(g: ReachGoal, cfg, command: np.ndarray) -> ReachStatus:
    """The status of goal state ``g`` under ReachConfig ``cfg``, the command ``command``."""
    has_goal = g.p_goal is not None
    mode = mode_of(g)
    approach = cfg.approach != "none"
    return ReachStatus(
        mode=mode, phase=g.phase if (has_goal or mode != "idle") else "idle",
        grasp=g.grasp, palm_x_pelvis=_vec(g.palm_x), approach=cfg.approach,
        control_mode=cfg.mode, anti_windup=cfg.anti_windup,
        goal_pelvis=_vec(g.p_goal), normal_pelvis=_vec(g.normal) if approach else None,
        pregrasp_pelvis=_vec(g.p_goal + cfg.standoff * g.normal)
        if (approach and has_goal) else None,
        target_pelvis=_vec(seq.target(g, cfg.approach)) if has_goal else None,
        goal_seq=g.goal_seq, goal_stamp=g.goal_stamp, goal_time=g.goal_time,
        hand_pelvis=_vec(g.p_hand), hand_error=_vec(g.error) if has_goal else None,
        hand_error_norm=float(np.linalg.norm(g.error)) if has_goal else None,
        palm_error=float(np.linalg.norm(g.p_hand - g.p_goal)) if has_goal else None,
        approach_angle_deg=g.angle, contact_angle_deg=g.contact_angle,
        contact_force=g.force, pregrasp_time=g.pregrasp_time, contact_time=g.contact_time,
        min_clearance=g.clearance, repelled=g.repelled, force_guard=g.guard,
        goal_min_clearance=g.goal_clearance, feasibility=g.feasibility,
        checking=g.checking, path=g.path_info, rejected=bool(g.rejected_reason),
        reason=g.rejected_reason or g.blocked_reason or g.note,
        active_seq=g.active_seq, refused_seq=g.refused_seq,
        refused_reason=g.refused_reason,
        blocked_seq=g.active_seq if g.blocked_reason else 0,
        blocked_reason=g.blocked_reason, undo=g.note, way=g.way_info,
        arrived=g.arrived, blocked=bool(g.blocked_reason), num_goals=g.num_goals,
        num_rejected=g.num_rejected, command=_vec(command))
