"""The reach's goal state (an immutable value in the integrator's abstract state) and the
small pure changes of it: a refusal, the goal held (as an undo pose keeps it)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from diagram.systems.arm_postures import UndoPose


@dataclass(frozen=True)
class ReachGoal:
    """The integrator's non-vector state: the current goal and what happened to it (the
    sequencer's fields, sequencer.SequencerState, among them)."""

    p_goal: np.ndarray | None = None        # picked point in pelvis (m), None: hold
    normal: np.ndarray | None = None        # unit approach normal in pelvis (towards the robot)
    goal_seq: int = 0                        # seq of the last goal message handled
    active_seq: int = 0                      # seq of the goal the arm pursues or holds (p_goal's)
    refused_seq: int = 0                     # seq of the last goal message refused, and ...
    refused_reason: str = ""                 # ... why: set when one is refused, and only then
    note: str = ""                           # the last undo's outcome (until a goal is taken)
    goal_stamp: float | None = None
    goal_time: float | None = None           # simulation time the goal was accepted
    rejected_reason: str = ""                # why the last goal message was rejected, or ""
    blocked_reason: str = ""                 # why the current goal ended blocked, or ""
    phase: str = "idle"                      # see ReachStatus
    phase_time: float | None = None          # when the phase began
    standoff: float = 0.0                    # m along the normal of the approach sub-goal
    approach_axis: np.ndarray | None = None  # palm axis held during the approach (pelvis)
    depart_target: np.ndarray | None = None  # "depart": back out of the last contact to here
    depart_axis: np.ndarray | None = None    # ... keeping this palm axis
    undo_pose: UndoPose | None = None        # where undo leads: the pose before the last goal
    undo_to: UndoPose | None = None          # an undo under way leads there (after a depart)
    undone: bool = False                     # at an undo's pose: the command holds there
    arrivals: tuple = ()                     # arm postures of the last arrivals (check seeds)
    way_to: str = ""                         # a joint-space way wanted or followed: "start"
                                             # (the start pose, then the pre-grasp) or "undo"
    way_q: np.ndarray | None = None          # ... to these arm joints
    way_info: dict | None = None             # the last such way (arm_postures.joint_way)
    grasp: str = ""                          # a grasp goal ("wheel", "handle"), "" a point
    palm_x: np.ndarray | None = None         # a grasp's palm x axis (pelvis), None: roll free
    after_depart: str = "pregrasp"           # where "depart" leads: the goal's pre-grasp, or
                                             # "retreated" (held at the pre-grasp pose)
    command_seq: int = 0                     # seq of the last operator command handled
    clearance: float | None = None           # m, least arm-to-obstacle distance (within ρ)
    goal_clearance: float | None = None      # ... over the current goal so far
    target_body: int | None = None           # BodyIndex of the body the goal lies on
    touch_bodies: tuple = ()                 # ... and every body within TOUCH_RADIUS of it
    left_bodies: tuple = ()                  # the last goal's touched bodies, which the hand
                                             # is leaving ("release", "depart")
    q_plan: np.ndarray | None = None         # the feasibility check's pre-grasp posture
    q_pregrasp: np.ndarray | None = None     # ... kept for the path planner (plan_posture or
                                             # not)
    path: tuple | None = None                # planned arm waypoints being followed, or None
    path_index: int = 0                      # the waypoint followed now
    path_ref: np.ndarray | None = None       # where on the path the arm should be now
    path_info: dict | None = None            # the plan: why, waypoints, checks, seconds
    deferred: bool = False                   # the step at this period's instant waits STEP_LAG
                                             # for the intake's verdict on a goal that came then
    plan_around: str = ""                    # a stall's reason, its way round to be planned
                                             # (in the integrator's planning event)
    feasibility: dict | None = None          # the check's verdict on the last goal message
    checking: int = 0                        # seq of a goal message being checked in the worker
                                             # (the intake system's, on its verdict port)
    repelled: tuple = ()                     # arm bodies the repulsion pushed at the last step
    guard: str = ""                          # the force guard's last back-off (force_guard.py)
    guard_time: float | None = None          # ... when it acted between steps, and the
    guard_from: np.ndarray | None = None     # command it started from then (the step bound)
    hold_target: np.ndarray | None = None    # palm target while in contact
    touch_point: np.ndarray | None = None    # the hold target before a grasp's centring
    pregrasp_time: float | None = None       # s after the goal
    contact_time: float | None = None        # s after the goal
    contact_angle: float | None = None       # deg, palm axis vs -normal at contact
    angle: float | None = None               # deg, palm axis vs -normal now
    force: float = 0.0                       # N on the hand now
    last_error: float | None = None          # |e| at the previous step
    pinned_steps: int = 0                    # steps in a row pinned at the lead limit
    window_error: float | None = None        # |e| at the start of the progress window
    window_start: float | None = None        # s, start of the progress window
    arrived: bool = False
    q_free: np.ndarray | None = None         # the command of the last arrival (or the start)
    retreat_steps: int = 0                   # > 0: backing out towards q_free, steps left
    retreat_home: bool = False               # ... towards q_home instead (after a depart)
    q_home: np.ndarray | None = None         # the arm's start pose (the first command)
    p_hand: np.ndarray = field(default_factory=lambda: np.zeros(3))   # controlled point
    error: np.ndarray = field(default_factory=lambda: np.zeros(3))    # to its target now
    num_goals: int = 0
    num_rejected: int = 0

    def __deepcopy__(self, memo):
        return self                          # immutable; arrays are never written


def replace(goal: ReachGoal, **changes) -> ReachGoal:
    return dataclasses.replace(goal, **changes)


def refused(goal: ReachGoal, seq: int, reason: str) -> ReachGoal:
    """The goal message ``seq`` refused (the arm's goal kept): the newest message's outcome
    (goal_seq, rejected_reason) and the refusal's own record (refused_seq, refused_reason)."""
    return replace(goal, goal_seq=seq, rejected_reason=reason, refused_seq=seq,
                   refused_reason=reason, num_rejected=goal.num_rejected + 1)


def held(g: ReachGoal) -> tuple | None:
    """The goal the arm holds, as an UndoPose keeps it; None when there is none."""
    if g.p_goal is None:
        return None
    return (g.p_goal, g.normal, g.goal_stamp, g.active_seq, g.grasp, g.palm_x)
