"""Postures the reach remembers, and the joint-space ways between them (issue 22).

- ``UndoPose``: the arm's measured joints when a goal was taken, with the goal it then held
  (None: the start, before any goal). Undo goes back to that pose in joint space, not into the
  old goal's approach again; undo records the pose it leaves, so a second undo swaps back.
- ``remember``: the arm's postures at its last arrivals, newest first, a few of them: seeds of
  the plan-before-execute check beside the measured and the start pose (feasibility.py).
- ``joint_way``: a collision-checked way in the six arm joints (the straight line if it keeps
  the planner's clearance, else the planner's path, path_planner.py), as the reach takes back
  to the start pose after a touch or a block and to an undo pose. Without a planner, the
  straight line, unchecked, and the way's info says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARRIVALS = 3              # arrival postures kept as seeds of the feasibility check
SAME_POSTURE = 0.05       # rad: an arrival this close (every joint) to a kept one replaces it


@dataclass(frozen=True)
class UndoPose:
    """Where undo leads: ``q_arm`` (measured arm joints, rad: where the way leads) and
    ``q_command`` (the integrated command then: the arm is held with it at the end, so that a
    palm that touched presses as it did, not with the free arm's droop added), the goal the
    arm held there (``goal``: (p_goal, normal, stamp, seq, grasp, palm_x) in pelvis, None
    before any goal), its phase then, and ``label``, the pose in words for the status ("the
    pose the arm held before goal seq 3")."""

    q_arm: np.ndarray
    q_command: np.ndarray
    goal: tuple | None
    phase: str
    label: str

    def __deepcopy__(self, memo):
        return self                          # immutable; the array is never written


def remember(arrivals: tuple, q_arm: np.ndarray) -> tuple:
    """``arrivals`` with ``q_arm`` first, a kept posture within SAME_POSTURE of it dropped, at
    most ARRIVALS of them."""
    q = np.asarray(q_arm, float).copy()
    kept = tuple(a for a in arrivals if float(np.max(np.abs(a - q))) > SAME_POSTURE)
    return ((q,) + kept)[:ARRIVALS]


def joint_way(planner, q_full: np.ndarray, q_to: np.ndarray, *, to: str, seed: int
              ) -> tuple[tuple, dict]:
    """(waypoints, info) of a way from the arm's joints in ``q_full`` (the measured robot) to
    ``q_to``: the straight line when it keeps the planner's clearance, else the planner's
    path; () when there is none. ``to`` names the pose in the info ("the start
    pose", "the pose before goal 3"); ``seed`` the planner's (deterministic)."""
    q_to = np.asarray(q_to, float)
    if planner is None:
        return (q_to.copy(),), {"to": to, "found": True, "straight": True, "checked": False,
                                "waypoints": 1, "checks": 0, "seconds": 0.0,
                                "reason": "the straight line, not collision-checked (no "
                                          "path planner: reach.path_planning or "
                                          "feasibility_check is off)"}
    path = planner.plan(np.asarray(q_full, float), q_to, seed=seed)
    straight = path.found and len(path.waypoints) == 1
    info = {"to": to, "found": path.found, "straight": straight, "checked": True,
            "waypoints": len(path.waypoints), "checks": path.checks, "seconds": path.seconds,
            "reason": ("the straight line in joint space" if straight else
                       f"a planned path of {len(path.waypoints)} waypoints (the straight line "
                       f"comes nearer than {planner.clearance * 1000:g} mm to something)"
                       if path.found else path.reason.replace("the pre-grasp posture", to))}
    return path.waypoints, info


def restored(pose: UndoPose, t: float, standoff: float) -> dict:
    """The integrator's goal-state changes (jacobian_transpose._Goal fields) when an undo's
    joint-space move to ``pose`` starts at ``t``: the goal held there is the arm's goal again
    (none at the start pose), every other goal's bookkeeping cleared, the way planned at the
    next step."""
    p, n, stamp, seq, grasp, palm_x = pose.goal if pose.goal is not None else (
        None, None, None, 0, "", None)
    return {"p_goal": p, "normal": n, "goal_stamp": stamp, "active_seq": seq, "grasp": grasp,
            "palm_x": palm_x, "phase": "undo", "phase_time": t, "goal_time": t,
            "way_to": "undo", "way_q": pose.q_arm, "way_info": None, "path": None,
            "path_ref": None, "path_index": 0, "path_info": None, "q_pregrasp": None,
            "q_plan": None, "hold_target": None, "touch_point": None, "approach_axis": None,
            "depart_target": None, "depart_axis": None, "standoff": standoff,
            "after_depart": "pregrasp", "target_body": None, "touch_bodies": (),
            "pregrasp_time": None, "contact_time": None, "contact_angle": None,
            "last_error": None, "pinned_steps": 0, "window_error": None, "window_start": None,
            "goal_clearance": None, "arrived": False, "undone": False, "blocked_reason": ""}


def arrived_phase(pose: UndoPose, has_goal: bool) -> str:
    """The phase at an undo's pose once there: "holding" where the palm touched then,
    "retreated" where a grasp had let go, else "arrived" (or "idle" at the start pose)."""
    if pose.phase in ("contact", "holding"):
        return "holding"
    if pose.phase == "retreated":
        return "retreated"
    return "arrived" if has_goal else "idle"


def way_left(q_arm: np.ndarray, path: tuple, index: int) -> float:
    """The joint-space length (rad) from ``q_arm`` through ``path[index:]``."""
    points = [np.asarray(q_arm, float)] + list(path[index:])
    return float(sum(np.linalg.norm(b - a) for a, b in zip(points, points[1:], strict=False)))
