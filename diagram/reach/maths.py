"""The reach's pure maths: the Jacobian-transpose step, the max-step scaling, the straight
joint-space step, the smallest rotation between two axes (the palm alignment, and the markers'
pre-grasp orientation), the palm's pose error and the minimum-jerk move. No plant, no Context.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RotationMatrix


def scale_to_max_step(dq: np.ndarray, max_step: float) -> np.ndarray:
    """``dq`` scaled down as a whole (its direction kept) so that max|dq| ≤ max_step."""
    biggest = float(np.max(np.abs(dq))) if dq.size else 0.0
    return dq * (max_step / biggest) if biggest > max_step else dq


def jacobian_transpose_step(J: np.ndarray, error: np.ndarray, gain: float | None,
                            max_step: float) -> np.ndarray:
    """dq = α·Jᵀ·e, scaled down as a whole so that max|dq| ≤ max_step (the 2013 notes' clamp).

    ``gain=None`` picks α = ⟨e, JJᵀe⟩ / |JJᵀe|², the step that minimises the linearised error
    along Jᵀe (Buss, "Introduction to inverse kinematics with Jacobian transpose, pseudoinverse
    and damped least squares methods", 2004); a number is a fixed α (rad per m²).
    """
    g = J.T @ error
    if gain is None:
        jg = J @ g
        denom = float(jg @ jg)
        alpha = float(error @ jg) / denom if denom > 1e-18 else 0.0
    else:
        alpha = gain
    return scale_to_max_step(alpha * g, max_step)


def straight_step(q_from: np.ndarray, q_to: np.ndarray, max_step: float) -> np.ndarray:
    """The step from q_from towards q_to along the straight line in joint space, scaled as a
    whole so that no joint moves more than max_step (clipping each joint on its own would bend
    the way off the line, off a planned path's checked edge)."""
    return scale_to_max_step(np.asarray(q_to, float) - np.asarray(q_from, float), max_step)


def smallest_rotation(z_from: np.ndarray, z_to: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit axis, angle rad ∈ [0, π]) of the smallest rotation taking unit ``z_from`` onto
    unit ``z_to``; the axis is perpendicular to both (the roll about ``z_to`` left free).
    Opposite axes: a half turn about an axis perpendicular to ``z_from``; equal ones: angle 0
    about z_from itself."""
    cross = np.cross(z_from, z_to)
    sin, cos = float(np.linalg.norm(cross)), float(z_from @ z_to)
    if sin < 1e-12:
        if cos > 0:
            return np.asarray(z_from, float).copy(), 0.0
        axis = np.cross(z_from, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(z_from, [0.0, 1.0, 0.0])
        return axis / np.linalg.norm(axis), float(np.pi)
    return cross / sin, float(np.arctan2(sin, cos))


def rotation_between(z_from: np.ndarray, z_to: np.ndarray) -> RotationMatrix:
    """``smallest_rotation`` as a RotationMatrix."""
    axis, angle = smallest_rotation(z_from, z_to)
    if angle == 0.0:
        return RotationMatrix()
    return RotationMatrix(AngleAxis(angle, axis))


def palm_alignment(z_palm: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, float]:
    """The smallest rotation taking the palm axis ``z_palm`` onto ``direction`` (both unit,
    same frame), as a rotation vector (axis·angle, rad), and the angle in degrees. The roll
    about the axis is left free: the vector is perpendicular to both."""
    axis, angle = smallest_rotation(z_palm, direction)
    if angle == 0.0:
        return np.zeros(3), 0.0
    return axis * angle, float(np.degrees(angle))


def palm_pose_error(R_palm: np.ndarray, z_target: np.ndarray, x_target: np.ndarray | None
                    ) -> tuple[np.ndarray, float]:
    """The rotation (rotation vector, rad, in the frame of R_palm's columns) taking the palm's
    frame onto the target's, and its angle in degrees: with ``x_target`` None only the palm
    axis is aligned with ``z_target`` (``palm_alignment``, roll free); else the whole frame,
    x along ``x_target`` (made perpendicular to z), as a grasp needs."""
    if x_target is None:
        return palm_alignment(R_palm[:, 2], z_target)
    z = z_target / np.linalg.norm(z_target)
    x = x_target - (x_target @ z) * z
    x /= np.linalg.norm(x)
    R_target = np.column_stack([x, np.cross(z, x), z])
    aa = AngleAxis(RotationMatrix(R_target @ R_palm.T).matrix())
    angle = float(aa.angle())
    return np.asarray(aa.axis()) * angle, float(np.degrees(angle))


def smooth_move(q_from: np.ndarray, q_to: np.ndarray, t0: float, duration: float, t: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk interpolation from q_from (at t0) to q_to (at t0 + duration): (q, v)."""
    if duration <= 0:
        return q_to.copy(), np.zeros_like(q_to)
    s = min(max((t - t0) / duration, 0.0), 1.0)
    blend = s ** 3 * (10 - 15 * s + 6 * s * s)
    rate = 30 * s * s * (1 - s) ** 2 / duration
    delta = q_to - q_from
    return q_from + blend * delta, rate * delta
