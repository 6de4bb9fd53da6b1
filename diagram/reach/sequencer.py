"""The approach sequencer: the reach's phases as data, and each transition's rule in one place.

``advance(state, measurement, cfg) -> Step(state, target, lead, blocked, event)`` is pure: the
same state and measurement give the same step. Both controllers run it: the Jacobian-transpose
integrator (diagram/reach/integrator.py) and Drake's DiffIK in benchmarks/diffik_approach.py,
so they are compared on identical phases. ``touch`` is the contact rule, run between steps
(the goal check) as well as in a step.

The state is any frozen dataclass with the fields of ``SequencerState`` (the integrator's goal
state has them among its own); the sequencer reads and writes only those.

======== ============================== ======================================= ==========
phase    target of the controlled point leaves when (rule)                      lead
======== ============================== ======================================= ==========
idle     none (the command holds)       a goal is taken (intake)                max
reaching the goal point (approach none) within arrive_tolerance -> arrived      max
arrived  the goal point                 out of arrive_tolerance -> reaching     max
pregrasp p + standoff·n                 within pregrasp_tolerance and the cone  bump
                                        (not on a way home) -> approach
approach p + s·n, s falling at          hand force > contact_force -> contact   max
         approach_speed, ≤ lead ahead   (between steps: blocked if CONTACT_WINDOW
                                        before the surface); overtravel -> blocked
contact  hold: palm − press_depth·n     hold_settle later -> holding            contact
holding  hold                           a new goal (depart/release), open       contact
release  depart target (held still)     the hand open -> depart; not open in    max
                                        RELEASE_TIMEOUT -> blocked
depart   p_touch + standoff·n, at most  within pregrasp_tolerance -> retreated, bump
         DEPART_LEAD ahead of the palm  the undo's way, or pregrasp (via home)
         on the line out
retreated depart target                 a new goal                              max
undo     (joint-space way)              at the pose -> its held phase           max
stopped  none (held)                    a new goal or undo                      max
blocked  none (held)                    a new goal or undo                      max
======== ============================== ======================================= ==========

Lead: "max" is max_lead, "contact" contact_lead, "bump" contact_lead once an arm body is
pressed on something (arm force > contact_force), else max_lead. In the depart the lead is
counted from the arm's unpressed command (the measured angles plus the droop), not from the
measured angles (task_step.TaskStep.finish).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

CONTACT_WINDOW = 0.02       # m: a touch farther than this before the picked surface is an obstacle
RELEASE_TIMEOUT = 3.0       # s for the hand to open before a grasp's release ends blocked
DEPART_LEAD = 0.015         # m: the depart's target runs at most this far out ahead of the palm


@dataclass(frozen=True)
class Phase:
    """One phase: where its target lies ("goal", "pregrasp", "hold", "depart", "" none), its
    lead ("max", "contact", "bump"), whether the arm is there (arrived: no stall watch, the
    command held), and whether the task-space step moves the arm at all in it."""

    name: str
    target: str
    lead: str = "max"
    arrived: bool = False
    steps: bool = True


PHASES = {p.name: p for p in (
    Phase("idle", "", steps=False),
    Phase("reaching", "goal"),
    Phase("arrived", "goal"),
    Phase("pregrasp", "pregrasp", lead="bump"),
    Phase("approach", "pregrasp"),
    Phase("contact", "hold", lead="contact", arrived=True),
    Phase("holding", "hold", lead="contact", arrived=True),
    Phase("release", "depart", steps=False),
    Phase("depart", "depart", lead="bump"),
    Phase("retreated", "depart", arrived=True),
    Phase("undo", "pregrasp", steps=False),
    Phase("stopped", "", steps=False),
    Phase("blocked", "", steps=False),
)}


@dataclass(frozen=True)
class SequencerState:
    """The fields the sequencer reads and writes (the integrator's goal state has them too)."""

    p_goal: np.ndarray | None = None        # picked point (pelvis)
    normal: np.ndarray | None = None        # unit surface normal, towards the robot
    goal_time: float | None = None          # s, when the goal was taken
    phase: str = "idle"
    phase_time: float | None = None         # s, when the phase began
    standoff: float = 0.0                   # m out along n of the approach's sub-goal
    grasp: str = ""                         # a grasp goal keeps its whole orientation
    approach_axis: np.ndarray | None = None  # palm axis held in the approach (None: −n)
    hold_target: np.ndarray | None = None   # palm target in contact
    depart_target: np.ndarray | None = None  # where a depart (or release) leads
    after_depart: str = "pregrasp"          # "pregrasp", "retreated" or "undo"
    way_to: str = ""                        # a joint-space way home is wanted or followed
    path: tuple | None = None               # ... and being followed
    pregrasp_time: float | None = None      # s after the goal
    contact_time: float | None = None       # s after the goal
    contact_angle: float | None = None      # deg at contact
    window_start: float | None = None       # the stall watch's window (restarted on a phase)

    def __deepcopy__(self, memo):
        return self


@dataclass(frozen=True)
class Measurement:
    """What the controller measured for this step: time, the controlled point (the palm, or
    the r_hand point for approach "none"), the palm axis's angle to the phase's target axis
    (deg), the palm's +z, the force on the hand and on the other arm bodies (N), the hand's
    status (None without a hand), and the step's length (s)."""

    t: float
    p: np.ndarray
    angle: float = 0.0
    z_palm: np.ndarray | None = None
    force: float = 0.0
    arm_force: float = 0.0
    hand: object | None = None
    dt: float = 0.1


@dataclass(frozen=True)
class Step:
    """One sequencer step: the new state, the controlled point's target (None: none), the lead
    ("max" or "contact"), why the goal ends blocked ("" not), and an event for the controller
    ("home": a depart ended, go by the start pose; "undo": start the undo's way; "")."""

    state: object
    target: np.ndarray | None
    lead: str
    blocked: str = ""
    event: str = ""


def _replace(s, **changes):
    return dataclasses.replace(s, **changes)


def target(s, approach: str = "normal") -> np.ndarray | None:
    """Where the controlled point should be in state ``s``."""
    if s.p_goal is None:
        return None
    if approach == "none":
        return s.p_goal
    if s.phase in ("contact", "holding") and s.hold_target is not None:
        return s.hold_target
    if s.phase in ("depart", "release", "retreated") and s.depart_target is not None:
        return s.depart_target
    return s.p_goal + s.standoff * s.normal


def depart_target(s, p: np.ndarray) -> np.ndarray:
    """The depart's target with the palm at ``p``: on the line out along the depart axis
    through ``depart_target`` (the way the palm came in, reversed), at most DEPART_LEAD beyond
    the palm's own place along it. The palm backs straight out: pulled at once towards the far
    target, the Jᵀ step also pitched the wrist and slid the palm over the shifter's ball it
    was leaving (30 N, issue 22)."""
    if s.depart_axis is None:
        return s.depart_target
    out = -np.asarray(s.depart_axis, float)
    left = float((s.depart_target - p) @ out)
    return s.depart_target - max(left - DEPART_LEAD, 0.0) * out


def lead(s, m: Measurement, cfg) -> str:
    """The phase's lead; "bump" is contact_lead once an arm body presses on something."""
    kind = PHASES[s.phase].lead if s.phase in PHASES else "max"
    if kind == "bump":
        return "contact" if m.arm_force > cfg.contact_force else "max"
    return kind


def touch(s, m: Measurement, cfg, window: bool = True):
    """The contact rule: the hand feels more than contact_force in the approach. Between steps
    (``window``) a touch more than CONTACT_WINDOW before the picked surface is an obstacle:
    (state, "blocked reason"); else, and always at a step (a touch the goal check missed, the
    palm already pressing: as the reach has always taken it), contact, the hold target
    press_depth into the surface: (state, "")."""
    along = float((m.p - s.p_goal) @ s.normal)
    if window and along > CONTACT_WINDOW:
        return s, (f"touched an obstacle ({m.force:.1f} N on the hand) {along * 1000:.0f} mm "
                   f"before the picked surface")
    return _replace(s, phase="contact", phase_time=m.t, contact_time=m.t - s.goal_time,
                    contact_angle=m.angle, hold_target=m.p - cfg.press_depth * s.normal), ""


def _approach(s, m: Measurement, cfg) -> tuple:
    """The approach: contact on a touch; else the sub-goal moves along −n at approach_speed,
    never more than a lead ahead of the palm (a drooping arm lags; a sub-goal far ahead would
    hit hard), the lead shrinking to press_depth as the palm nears the picked surface (the
    touch is soft); overtravel past the point without a touch: blocked."""
    if m.force > cfg.contact_force:
        return touch(s, m, cfg, window=False)
    along = float((m.p - s.p_goal) @ s.normal)
    ahead = min(cfg.approach_lead, cfg.press_depth + 0.3 * max(along, 0.0))
    standoff = max(s.standoff - cfg.approach_speed * m.dt, along - ahead)
    if along < -cfg.overtravel:
        return s, (f"no contact: the palm went {cfg.overtravel * 1000:.0f} mm beyond the "
                   f"picked point along the approach without touching anything")
    return _replace(s, standoff=standoff), ""


def transition(s, m: Measurement, cfg) -> tuple:
    """(state, blocked reason, event) after this phase's rule."""
    phase = s.phase
    if phase in ("reaching", "arrived"):
        near = float(np.linalg.norm(s.p_goal - m.p)) <= cfg.arrive_tolerance
        return _replace(s, phase="arrived" if near else "reaching"), "", ""
    if phase == "release":
        hand = m.hand
        if hand is None or hand.state == "open":
            return _replace(s, phase="depart", phase_time=m.t, window_start=None), "", ""
        if m.t - s.phase_time > RELEASE_TIMEOUT:
            return s, (f"the hand did not open within {RELEASE_TIMEOUT:g} s (it is "
                       f"{hand.state}, at {hand.angle:.2f} rad)"), ""
        return s, "", ""
    if phase == "depart":
        if float(np.linalg.norm(s.depart_target - m.p)) > cfg.pregrasp_tolerance:
            return s, "", ""
        if s.after_depart == "retreated":
            return _replace(s, phase="retreated", phase_time=m.t), "", ""
        if s.after_depart == "undo":
            return s, "", "undo"
        # Off the surface: back to the start pose in joint space (from there every control
        # has a free way in), then the pre-grasp.
        return _replace(s, phase="pregrasp", phase_time=m.t, window_start=None), "", "home"
    if phase == "pregrasp":
        off = float(np.linalg.norm(s.p_goal + s.standoff * s.normal - m.p))
        on_way = bool(s.way_to) and s.path is not None      # still on the way home
        if off <= cfg.pregrasp_tolerance and m.angle <= cfg.approach_cone_deg and not on_way:
            # A grasp keeps its whole target orientation on the way in.
            return _replace(s, phase="approach", phase_time=m.t,
                            pregrasp_time=m.t - s.goal_time, window_start=None,
                            approach_axis=None if s.grasp else m.z_palm.copy()), "", ""
        return s, "", ""
    if phase == "approach":
        state, blocked = _approach(s, m, cfg)
        return state, blocked, ""
    if phase == "contact" and m.t - s.phase_time >= cfg.hold_settle - 1e-9:
        return _replace(s, phase="holding", phase_time=m.t), "", ""
    return s, "", ""


def advance(s, m: Measurement, cfg, approach: str = "normal") -> Step:
    """One step of the sequencer on state ``s`` with measurement ``m`` (``cfg`` a
    ReachConfig): the phase's rule applied, then the new phase's target and lead."""
    if s.p_goal is None or s.phase not in PHASES:
        return Step(s, None, "max")
    state, blocked, event = transition(s, m, cfg)
    return Step(state, target(state, approach), lead(state, m, cfg), blocked, event)
