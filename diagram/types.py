"""Message types shared by the systems: stamped headers, points, clouds and clicks.

All are frozen dataclasses; arrays inside them are treated as read-only by every user.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from diagram.config import STANDOFF


def freeze(*arrays: np.ndarray) -> None:
    """Make ``arrays`` read-only (a message's arrays are shared, never copied)."""
    for a in arrays:
        a.flags.writeable = False


@dataclass(frozen=True)
class Header:
    """When (simulation seconds) and in which frame a piece of data was captured."""

    stamp: float
    frame_id: str


@dataclass(frozen=True)
class PointStamped:
    """A 3-D point (metres) in ``header.frame_id`` at ``header.stamp``.

    ``seq`` counts accepted picks so that a consumer can tell a new pick from the old one;
    0 means "no point yet".
    """

    header: Header
    point: np.ndarray
    seq: int = 0

    def __post_init__(self) -> None:
        p = np.asarray(self.point, dtype=float).reshape(-1)
        if p.shape != (3,):
            raise ValueError(f"point must have 3 coordinates, got shape {np.shape(self.point)}")
        object.__setattr__(self, "point", p)

    def to_dict(self) -> dict:
        return {
            "frame": self.header.frame_id,
            "stamp": self.header.stamp,
            "xyz": [float(x) for x in self.point],
            "seq": self.seq,
        }


@dataclass(frozen=True)
class ApproachTarget:
    """Where the palm should meet a surface: a point and the surface's unit normal (pointing
    towards the camera that saw it) in ``header.frame_id`` at ``header.stamp``.

    The normal is rotated, never translated, into other frames. ``normal_source`` says where
    it came from: "plane fit" (the robust pick's plane through the points around the click,
    with ``normal_sigma_deg`` its 1-σ angular uncertainty from the fit's residuals and
    support) or "camera ray" (a pick without a plane: the reversed viewing ray, no σ).
    ``standoff`` (m) is how far out along the normal the pre-grasp pose lies; ``seq`` counts
    accepted picks as PointStamped.seq does (0 = none yet).
    """

    header: Header
    point: np.ndarray
    normal: np.ndarray
    normal_source: str = "camera ray"
    normal_sigma_deg: float | None = None
    standoff: float = STANDOFF
    seq: int = 0
    # A grasp (issue 12): "wheel" or "handle" ("" for a point pick), the palm's x axis (along
    # the finger hinges) that the grasp needs, unit and perpendicular to the normal (None:
    # roll free), and the shape fit it came from (ShapeFit.to_dict(), in this frame).
    grasp: str = ""
    palm_x: np.ndarray | None = None
    fit: dict | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.point, dtype=float).reshape(-1)
        n = np.asarray(self.normal, dtype=float).reshape(-1)
        if p.shape != (3,) or n.shape != (3,):
            raise ValueError(f"point and normal must have 3 coordinates, got shapes "
                             f"{np.shape(self.point)} and {np.shape(self.normal)}")
        length = float(np.linalg.norm(n))
        if not (np.all(np.isfinite(n)) and length > 1e-9):
            raise ValueError(f"normal={n.tolist()} must be a finite non-zero vector")
        object.__setattr__(self, "point", p)
        object.__setattr__(self, "normal", n / length)
        if self.palm_x is not None:
            x = np.asarray(self.palm_x, dtype=float).reshape(-1)
            x = x - (x @ self.normal) * self.normal
            if x.shape != (3,) or not float(np.linalg.norm(x)) > 1e-6:
                raise ValueError(f"palm_x={np.asarray(self.palm_x).tolist()} must be a 3-vector "
                                 f"not parallel to the normal")
            object.__setattr__(self, "palm_x", x / np.linalg.norm(x))

    def as_point(self) -> PointStamped:
        return PointStamped(self.header, self.point, self.seq)

    def to_dict(self) -> dict:
        return {"frame": self.header.frame_id, "stamp": self.header.stamp,
                "xyz": [float(x) for x in self.point],
                "normal": [float(x) for x in self.normal], "normal_source": self.normal_source,
                "normal_sigma_deg": self.normal_sigma_deg, "standoff": self.standoff,
                "seq": self.seq, "grasp": self.grasp,
                "palm_x": [float(x) for x in self.palm_x] if self.palm_x is not None else None,
                "fit": self.fit}


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a rectified camera (pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class OrganizedCloud:
    """An organized XYZRGB cloud: pixel (u, v) is column u, row v (index ``v * width + u``, as in
    the 2013 notes).

    xyz is (H, W, 3) float32 in ``header.frame_id`` with NaN where stereo found no match;
    rgb is (H, W, 3) uint8. ``baseline`` (m) and ``disparity_sigma`` (px) let consumers
    compute the expected depth uncertainty σz = z²·σd/(f·B). A stereo cloud also carries the
    ``disparity`` it was triangulated from (a third of the bytes of xyz), so that a store of
    many clouds can keep that and triangulate again, exactly, when one is needed.
    """

    header: Header
    xyz: np.ndarray
    rgb: np.ndarray
    intrinsics: CameraIntrinsics
    baseline: float = 0.07
    disparity_sigma: float = 0.25
    disparity: np.ndarray | None = None   # (H, W) float32 px the xyz came from, if known

    @property
    def height(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def width(self) -> int:
        return int(self.xyz.shape[1])

    def valid_mask(self) -> np.ndarray:
        return np.isfinite(self.xyz[..., 2])


@dataclass(frozen=True)
class OperatorCommand:
    """An operator's command: "stop" (hold the arm where it is now), "undo" (go back to the
    goal before the current one), "open" or "close" (the hand; "open" after a grasp also backs
    the palm off to the pre-grasp pose). ``seq`` counts the commands the selector has passed
    on (0 = none yet)."""

    kind: str
    seq: int = 0
    source: str = "page"

    KINDS = ("stop", "undo", "open", "close")


@dataclass(frozen=True)
class Click:
    """A pixel (u = column, v = row) clicked on the cloud image stamped ``image_stamp``.

    ``mode``: "point" (pick the surface there), "wheel" or "handle" (seed a fit of that
    shape and grasp it; see CLICK_MODES)."""

    u: float
    v: float
    image_stamp: float | None = None
    source: str = "page"
    extra: dict = field(default_factory=dict)
    mode: str = "point"
    # A preview: resolved exactly as the click would be (the fit included) and checked by the
    # reach's feasibility check, but no goal is made of it and it takes no pick number.
    preview: bool = False


CLICK_MODES = ("point", "wheel", "handle")


@dataclass(frozen=True)
class HandStatus:
    """What the hand controller's ``status`` port carries.

    ``state``: "open", "closing", "grasped" (both fingers on the object for the settle time),
    "missed" (closed without both sides touching, or lost the contact), "opening".
    ``goal_seq``: the reach goal the hand closed for (0: a manual close or none)."""

    state: str = "open"
    command: str = "open"
    angle: float = 0.0                      # rad, the actuated finger, measured
    target: float = 0.0                     # rad, commanded
    touching: tuple = (False, False)        # finger a, finger b on something not the robot
    finger_forces: tuple = (0.0, 0.0)       # N
    closed_on_object: bool = False
    goal_seq: int = 0
    since: float | None = None              # s, when the state began
    reason: str = ""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ReachStatus:
    """What the integrator's ``status`` port carries (metres, seconds, pelvis frame).

    ``mode`` is "idle" (no goal yet: holding the start pose), "reaching", "arrived" (the error
    is within arrive_tolerance, or the palm touches) or "blocked" (no progress: ``reason``
    says why; the command holds, pressing with at most max_lead, until a new goal); ``phase``
    says where an approach is.

    Which goal what belongs to: ``goal_seq`` is the newest goal message handled (taken or
    refused), ``active_seq`` the goal the arm pursues or holds (``goal_pelvis`` and the
    phase are its; 0: none, or an undo back to the start pose). ``rejected`` and ``reason``
    describe the newest goal message's own outcome: ``rejected`` is True when it was refused
    (``reason`` then its refusal, never a block's); else ``reason`` is the arm's block (of
    ``blocked_seq``), else the last undo's outcome, else "". ``refused_seq`` and
    ``refused_reason`` are those of the last goal message refused, set when one is refused
    and by nothing else. ``blocked``, ``blocked_seq`` and ``blocked_reason``: the arm's goal
    (seq ``blocked_seq``) ended blocked, and why.
    """

    mode: str = "idle"
    phase: str = "idle"                     # idle, pregrasp, approach, contact, holding,
                                            # blocked, stopped, depart; a grasp also
                                            # release and retreated; approach "none":
                                            # reaching, arrived
    grasp: str = ""                         # the goal is a grasp of this ("wheel", "handle")
    palm_x_pelvis: tuple | None = None      # a grasp's palm x axis (along the finger hinges)
    approach: str = "normal"                # "normal", "ray" or "none"
    control_mode: str = "commanded"
    anti_windup: bool = True
    goal_pelvis: tuple | None = None        # the picked point
    normal_pelvis: tuple | None = None      # the approach normal (towards the robot)
    pregrasp_pelvis: tuple | None = None    # the pre-grasp point, standoff out along it
    target_pelvis: tuple | None = None      # where the controlled point is driven now
    goal_seq: int = 0
    goal_stamp: float | None = None
    goal_time: float | None = None
    hand_pelvis: tuple = (0.0, 0.0, 0.0)    # the controlled point: r_palm, or r_hand ("none")
    hand_error: tuple | None = None         # to target_pelvis
    hand_error_norm: float | None = None    # (with approach, of the weighted pose error)
    palm_error: float | None = None         # |controlled point - picked point|
    approach_angle_deg: float | None = None   # palm axis vs -normal now
    contact_angle_deg: float | None = None    # ... at contact
    contact_force: float = 0.0              # N on the hand now
    pregrasp_time: float | None = None      # s from the goal to the pre-grasp pose
    contact_time: float | None = None       # s from the goal to contact
    min_clearance: float | None = None      # m, least arm-obstacle distance seen by the
                                            # repulsion at the last step (None: none near)
    repelled: tuple = ()                    # "arm body/obstacle" the repulsion pushed then
    force_guard: str = ""                   # the force guard's last back-off (when, which
                                            # contact, how hard), "" if it never acted
    goal_min_clearance: float | None = None  # m, the least of those over the current goal
    checking: int = 0                       # seq of a goal message whose check is still
                                            # running (real-time mode's worker), 0: none
    feasibility: dict | None = None         # the plan-before-execute check of the last goal
    path: dict | None = None                # the planned way around a local minimum, if one
                                            # was needed: why, waypoints, checks, seconds
                                            # message (Feasibility.to_dict()), None: no check
    rejected: bool = False                  # the last goal message was rejected (goal kept)
    reason: str = ""
    active_seq: int = 0                     # the goal the arm pursues or holds (0: none)
    refused_seq: int = 0                    # the pick seq of the last goal message refused
    refused_reason: str = ""                # ... its own reason (the check's verdict, the
                                            # stale stamp, on the robot, dropped by stop/undo)
    blocked_seq: int = 0                    # the goal that ended blocked (0: not blocked)
    blocked_reason: str = ""                # ... why
    undo: str = ""                          # the last undo's outcome, until a goal is taken
    way: dict | None = None                 # the last joint-space way back (to the start pose
                                            # or an undo's pose): to, found, straight,
                                            # checked, waypoints, checks, seconds, reason
    arrived: bool = False
    blocked: bool = False
    num_goals: int = 0
    num_rejected: int = 0
    command: tuple = ()

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
