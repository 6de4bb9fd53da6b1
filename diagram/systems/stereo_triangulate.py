"""Triangulation: a disparity map to points in the left optical frame, and the depth limit.
Pure functions (no Drake); the selector triangulates a kept disparity again with them.
"""

from __future__ import annotations

import cv2
import numpy as np

from diagram.types import CameraIntrinsics, Header, OrganizedCloud, freeze


def disparity_to_xyz(disparity: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                     baseline: float) -> np.ndarray:
    """(H, W, 3) float32 points in the left optical frame (+z forward, +x right, +y down),
    NaN where the disparity is NaN or not positive. z = fx·B/d; x = (u−cx)·z/fx; y = (v−cy)·z/fy.
    """
    d = np.asarray(disparity, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D (H, W), got shape {d.shape}")
    if not (fx > 0 and fy > 0 and baseline > 0):
        raise ValueError(f"fx={fx!r}, fy={fy!r} and baseline={baseline!r} must be positive")
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(d > 0, np.float32(fx * baseline) / d, np.float32(np.nan))
    height, width = d.shape
    x = np.arange(width, dtype=np.float32)[None, :] - np.float32(cx)
    y = np.arange(height, dtype=np.float32)[:, None] - np.float32(cy)
    x = x * z
    x /= np.float32(fx)
    y = y * z
    y /= np.float32(fy)
    return cv2.merge([x, y, z])           # interleaved in one pass


def cloud_from_disparity(header: Header, disparity: np.ndarray, rgb: np.ndarray,
                         intrinsics: CameraIntrinsics, baseline: float,
                         disparity_sigma: float) -> OrganizedCloud:
    """The OrganizedCloud triangulated from a disparity map, as the renderer makes it."""
    k = intrinsics
    xyz = disparity_to_xyz(disparity, k.fx, k.fy, k.cx, k.cy, baseline)
    freeze(xyz)
    return OrganizedCloud(header=header, xyz=xyz, rgb=rgb, intrinsics=k, baseline=baseline,
                          disparity_sigma=disparity_sigma, disparity=disparity)



def depth_sigma(z, focal: float, baseline: float, disparity_sigma: float):
    """The stereo depth limit σz = z²·σd/(f·B)."""
    return np.asarray(z) ** 2 * disparity_sigma / (focal * baseline)

