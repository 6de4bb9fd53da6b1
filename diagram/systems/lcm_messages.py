"""Our messages to and from LCM: pure functions between the diagram's types (PickResult,
ReachStatus, OrganizedCloud, Click, OperatorCommand) and the lcm-gen types of diagram/lcm.

Stamps go over the wire as Drake's ``lcmt_header.utime``: simulated microseconds,
round(stamp · 1e6), -1 for none. Doubles go as they are (a pick's point is the selector's, to
the bit); what has no value is NaN.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from drake import lcmt_header, lcmt_point_cloud, lcmt_point_cloud_field
from pydrake.math import RigidTransform

from diagram.lcm.pickreach_lcm import click_t, command_t, goal_in_t, goal_t, pick_t, status_t
from diagram.systems.cloud_visualizer import cloud_stride_for
from diagram.types import Click, OperatorCommand, OrganizedCloud

NAN3 = (math.nan,) * 3
GOAL_PIXEL = (-1.0, -1.0)       # the pixel of a pick made of a goal message (it has none)
PELVIS = "pelvis"
WORLD = "world"


def utime(stamp: float | None) -> int:
    """Simulated seconds as LCM's utime (microseconds); -1 for None."""
    return -1 if stamp is None else int(round(float(stamp) * 1e6))


def stamp_of(utime_value: int) -> float | None:
    """utime back to seconds; None for a negative one (none given)."""
    return None if utime_value < 0 else utime_value * 1e-6


def header(seq: int, stamp: float | None, frame_name: str) -> lcmt_header:
    h = lcmt_header()
    h.seq, h.utime, h.frame_name = int(seq), utime(stamp), frame_name
    return h


def _vec(v, n: int = 3) -> list:
    return [float(x) for x in v] if v is not None else [math.nan] * n


def pick_message(result, *, preview: bool = False, preview_seq: int = 0) -> pick_t:
    """A PickResult as PICKREACH_PICK: header.seq is the pick's number (a preview's: its own
    preview number), header.utime the stamp of the point (accepted) or of the image clicked,
    header.frame_name the point's frame."""
    msg = pick_t()
    point = result.point
    stamp = point.header.stamp if point is not None else result.image_stamp
    frame = point.header.frame_id if point is not None else "left_camera_optical_frame"
    msg.header = header(preview_seq if preview else result.seq, stamp, frame)
    msg.accepted = bool(result.accepted)
    msg.reason = result.reason or ""
    msg.preview = bool(preview)
    msg.mode = result.mode or "point"
    msg.source = result.source or ""
    msg.pixel = [float(result.pixel[0]), float(result.pixel[1])]
    msg.point = _vec(point.point if point is not None else None)
    msg.normal = _vec(result.normal)
    msg.normal_source = result.normal_source or ""
    msg.sigma_z = float(result.uncertainty) if result.uncertainty is not None else math.nan
    msg.support = int(result.support)
    return msg


def goal_message(status, now: float) -> goal_t:
    """ReachStatus's approach target as PICKREACH_GOAL (pelvis)."""
    msg = goal_t()
    msg.header = header(status.goal_seq, now, PELVIS)
    msg.goal_utime = utime(status.goal_time)
    msg.stamp_utime = utime(status.goal_stamp)
    msg.grasp = status.grasp or ""
    msg.point = _vec(status.goal_pelvis)
    msg.normal = _vec(status.normal_pelvis)
    msg.pregrasp = _vec(status.pregrasp_pelvis)
    msg.target = _vec(status.target_pelvis)
    msg.palm_x = _vec(status.palm_x_pelvis)
    return msg


def _num(x) -> float:
    return float(x) if x is not None else math.nan


def status_message(reach, now: float, selector=None, inputs=None, command=None) -> status_t:
    """ReachStatus (with the selector's counts, the LCM input's counters and the operator
    command in force, when given) as PICKREACH_STATUS. Refusals: ReachStatus's refused_seq
    and refused_reason where it has them, else its rejected flag and reason."""
    msg = status_t()
    msg.header = header(0, now, PELVIS)
    if reach is not None:
        msg.mode, msg.phase, msg.goal_seq = reach.mode, reach.phase, int(reach.goal_seq)
        msg.hand = _vec(reach.hand_pelvis)
        msg.hand_error = _num(reach.hand_error_norm)
        msg.palm_error = _num(reach.palm_error)
        msg.contact_force = float(reach.contact_force)
        msg.arrived, msg.blocked = bool(reach.arrived), bool(reach.blocked)
        msg.reason = reach.reason or ""
        msg.num_goals = int(reach.num_goals)
        msg.num_refused = int(reach.num_rejected)
        refused_seq = getattr(reach, "refused_seq", None)     # newer ReachStatus fields
        if refused_seq is not None:
            msg.refused_seq = int(refused_seq)
            msg.refused_reason = getattr(reach, "refused_reason", "") or ""
        elif reach.rejected:
            msg.refused_seq = int(reach.goal_seq)
            msg.refused_reason = reach.reason or ""
    else:
        msg.mode = msg.phase = "idle"
        msg.hand_error = msg.palm_error = math.nan
    if selector is not None:
        msg.pick_seq = int(selector.seq)
        msg.num_accepted, msg.num_rejected = int(selector.num_accepted), int(
            selector.num_rejected)
    if command is not None and command.seq > 0:
        msg.last_command, msg.command_seq = command.kind, int(command.seq)
        msg.command_source = command.source
    if inputs is not None:
        msg.commands_enabled = True
        msg.lcm_received, msg.lcm_forwarded = inputs.received, inputs.forwarded
        msg.lcm_malformed, msg.lcm_dropped = inputs.malformed, inputs.dropped
        msg.lcm_last_error = inputs.last_error
    return msg


# Drake's XYZRGB layout, as meldis reads it: x, y, z float32 and rgb packed in a uint32.
_CLOUD_FIELDS = (("x", 0, lcmt_point_cloud_field.FLOAT32), ("y", 4, lcmt_point_cloud_field.FLOAT32),
                 ("z", 8, lcmt_point_cloud_field.FLOAT32),
                 ("rgb", 12, lcmt_point_cloud_field.UINT32))


def cloud_points(cloud: OrganizedCloud, X_WC: RigidTransform, max_points: int
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """The valid points of every n-th pixel in both directions (n the smallest stride whose
    grid holds at most ``max_points`` pixels), row by row, moved into world by ``X_WC``:
    (N×3 float32 xyz, N×3 uint8 rgb, n)."""
    stride = cloud_stride_for(cloud.width, cloud.height, 1, max_points)
    xyz = cloud.xyz[::stride, ::stride].reshape(-1, 3)
    keep = np.isfinite(xyz[:, 2])
    p_C = xyz[keep].astype(np.float64)
    p_W = (X_WC.rotation().matrix() @ p_C.T).T + X_WC.translation()
    rgb = cloud.rgb[::stride, ::stride].reshape(-1, 3)[keep]
    return p_W.astype(np.float32), np.ascontiguousarray(rgb), stride


def cloud_message(cloud: OrganizedCloud, X_WC: RigidTransform, max_points: int
                  ) -> lcmt_point_cloud:
    """The stereo cloud as Drake's lcmt_point_cloud in world (XYZRGB, strictly finite, what
    meldis draws), decimated by ``cloud_points``; utime is the capture stamp."""
    xyz, rgb, _ = cloud_points(cloud, X_WC, max_points)
    n = len(xyz)
    packed = np.zeros((n, 4), np.float32)
    packed[:, :3] = xyz
    rgba = np.zeros((n, 4), np.uint8)
    rgba[:, :3] = rgb
    packed[:, 3] = rgba.view(np.float32).reshape(-1)
    msg = lcmt_point_cloud()
    msg.utime = utime(cloud.header.stamp) if cloud.header.stamp >= 0 else 0
    msg.frame_name = WORLD
    msg.width, msg.height = n, 1
    msg.flags = lcmt_point_cloud.IS_STRICTLY_FINITE
    msg.point_step = 16
    msg.row_step = 16 * n
    fields = []
    for name, offset, datatype in _CLOUD_FIELDS:
        f = lcmt_point_cloud_field()
        f.name, f.byte_offset, f.datatype, f.count = name, offset, datatype, 1
        fields.append(f)
    msg.num_fields, msg.fields = len(fields), fields
    data = packed.astype("<f4").tobytes()
    msg.data_size, msg.data = len(data), data
    return msg


def cloud_message_xyz(msg: lcmt_point_cloud) -> tuple[np.ndarray, np.ndarray]:
    """(N×3 float32 xyz, N×3 uint8 rgb) of an lcmt_point_cloud made by ``cloud_message``."""
    raw = np.frombuffer(msg.data, dtype="<f4").reshape(-1, 4)
    rgb = raw[:, 3].copy().view(np.uint8).reshape(-1, 4)[:, :3]
    return raw[:, :3].copy(), rgb


class MessageError(ValueError):
    """A message that cannot be taken: what it was and why."""


def _decode(cls, data: bytes):
    try:
        return cls.decode(data)
    except ValueError as e:
        # lcm-gen's decode raises "Decode error" for a fingerprint that is not this type's.
        got = data[:8].hex() if len(data) >= 8 else data.hex()
        raise MessageError(f"not a {cls.__name__} ({len(data)} bytes, fingerprint {got}, "
                           f"expected {cls._get_packed_fingerprint().hex()}): {e}") from None
    except (struct.error, UnicodeDecodeError, IndexError, EOFError) as e:
        raise MessageError(f"{cls.__name__} truncated or corrupt ({len(data)} bytes): "
                           f"{e}") from None


def click_from_bytes(data: bytes) -> Click:
    """PICKREACH_CLICK bytes as the Click a page click would be (source "lcm"). Values are
    not judged here: the selector validates them as it does the page's."""
    msg = _decode(click_t, data)
    return Click(float(msg.u), float(msg.v), stamp_of(msg.header.utime), "lcm",
                 mode=msg.mode, preview=bool(msg.preview))


def command_from_bytes(data: bytes) -> OperatorCommand:
    msg = _decode(command_t, data)
    if msg.command not in OperatorCommand.KINDS:
        raise MessageError(f"unknown command {msg.command!r}; known: "
                           f"{', '.join(OperatorCommand.KINDS)}")
    return OperatorCommand(msg.command, source="lcm")


def goal_from_bytes(data: bytes) -> Click:
    """PICKREACH_GOAL_IN bytes as a Click carrying the goal (``extra["goal"]``: frame, stamp
    or None for the latest transforms, point, normal), which the selector resolves
    (click_grasp.goal_result)."""
    msg = _decode(goal_in_t, data)
    goal = {"frame": msg.header.frame_name, "stamp": stamp_of(msg.header.utime),
            "point": tuple(float(x) for x in msg.point),
            "normal": tuple(float(x) for x in msg.normal)}
    return Click(*GOAL_PIXEL, goal["stamp"], "lcm", extra={"goal": goal})


def click_bytes(u: float, v: float, stamp: float | None, *, mode: str = "point",
                preview: bool = False, seq: int = 0) -> bytes:
    msg = click_t()
    msg.header = header(seq, stamp, "")
    msg.u, msg.v, msg.mode, msg.preview = float(u), float(v), mode, bool(preview)
    return msg.encode()


def command_bytes(command: str, seq: int = 0) -> bytes:
    msg = command_t()
    msg.header = header(seq, None, "")
    msg.command = command
    return msg.encode()


def goal_in_bytes(frame: str, stamp: float | None, point, normal, seq: int = 0) -> bytes:
    msg = goal_in_t()
    msg.header = header(seq, stamp, frame)
    msg.point = [float(x) for x in point]
    msg.normal = [float(x) for x in normal]
    return msg.encode()
