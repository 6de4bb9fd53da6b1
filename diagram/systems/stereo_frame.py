"""Frame assembly: one stereo frame from a rendered pair (camera noise, match, triangulate, the
cloud's image), the part of a frame that needs no renderer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from pydrake.math import RigidTransform

from diagram.config import StereoConfig
from diagram.systems.stereo_match import match_stereo, matcher_options
from diagram.systems.stereo_triangulate import cloud_from_disparity
from diagram.types import CameraIntrinsics, Header, OrganizedCloud, freeze

LEFT_FRAME = "left_camera_optical_frame"
INVALID_RGB = (255, 0, 0)       # the 2013 notes paint pixels without a stereo match pure red


def cloud_image(xyz: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """RGBA image of a cloud: its colour where valid, pure red where stereo failed (the 2013
    notes' convention)."""
    out = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2RGBA)
    invalid = (~np.isfinite(xyz[..., 2])).view(np.uint8)
    cv2.copyTo(_red_image(out.shape), invalid, out)
    return out


_RED: dict = {}


def _red_image(shape: tuple) -> np.ndarray:
    """A read-only RGBA image of INVALID_RGB (one per shape; filling 2 MB per frame cost more
    than the copy)."""
    red = _RED.get(shape)
    if red is None:
        red = np.empty(shape, np.uint8)
        red[:] = (*INVALID_RGB, 255)
        freeze(red)
        _RED[shape] = red
    return red



class NoiseBank:
    """Pre-drawn Gaussian noise, a margin larger than the image, sampled at a seeded offset per
    frame: as Gaussian per pixel as fresh noise, at the cost of one addition (drawing 1.7 M
    normal numbers per camera per frame cost more than the triangulation). Frames get
    different noise (a different offset), deterministically."""

    MARGIN = 61

    def __init__(self, height: int, width: int, channels: int, std: float, seed: int) -> None:
        self.shape = (height, width, channels)
        self.std = float(std)
        self._bank = None
        if std > 0:
            cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
            noise = np.empty((height + self.MARGIN, width + self.MARGIN, channels), np.int16)
            cv2.randn(noise, (0.0,) * channels, (float(std),) * channels)
            self._bank = noise
            # Its positive and negative parts as uint8: two saturating uint8 operations give
            # exactly the saturated int16 sum, faster than the mixed-type addition.
            self._plus = np.clip(noise, 0, 255).astype(np.uint8)
            self._minus = np.clip(-noise, 0, 255).astype(np.uint8)
        self._seed = seed

    def apply(self, image: np.ndarray, index: int, camera: int) -> np.ndarray:
        if self._bank is None:
            return image
        if image.shape != self.shape:
            raise ValueError(f"image shape {image.shape} differs from the noise bank's "
                             f"{self.shape}")
        rng = np.random.default_rng([self._seed, index, camera])
        dy, dx = (int(v) for v in rng.integers(0, self.MARGIN + 1, 2))
        h, w = self.shape[:2]
        out = cv2.add(image, self._plus[dy:dy + h, dx:dx + w])
        return cv2.subtract(out, self._minus[dy:dy + h, dx:dx + w], dst=out)


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """One stereo capture, immutable once made (its arrays are read-only), so Context copies
    share it instead of duplicating megabytes per event."""

    index: int
    cloud: OrganizedCloud
    cloud_rgba: np.ndarray
    left_rgba: np.ndarray
    X_WC: RigidTransform          # left optical frame in world at capture time
    timing: dict                  # wall seconds: render, match, triangulate

    def __deepcopy__(self, memo):
        return self



def compute_frame(index: int, stamp: float, left_rgb: np.ndarray, right_rgb: np.ndarray,
                  X_WC: RigidTransform, intrinsics: CameraIntrinsics, cfg: StereoConfig,
                  render_s: float = 0.0, noise: NoiseBank | None = None, *,
                  render_cpu_s: float = 0.0) -> StereoFrame:
    """Noise, match, triangulate: the part of a stereo frame that needs no renderer.

    ``noise`` is the camera noise (the system passes the bank it drew from ``cfg``); None adds
    none. ``render_s`` and ``render_cpu_s`` (the simulation thread's CPU in the render calls)
    only go into ``timing``.
    """
    if noise is not None:
        left_rgb = noise.apply(left_rgb, index, 0)
        right_rgb = noise.apply(right_rgb, index, 1)
    t0 = time.perf_counter()
    disparity = match_stereo(left_rgb, right_rgb, **matcher_options(cfg))
    t1 = time.perf_counter()
    cloud = cloud_from_disparity(Header(stamp=float(stamp), frame_id=LEFT_FRAME), disparity,
                                 left_rgb, intrinsics, cfg.baseline, cfg.disparity_sigma)
    xyz = cloud.xyz
    rgba = cloud_image(xyz, left_rgb)
    left_rgba = cv2.cvtColor(left_rgb, cv2.COLOR_RGB2RGBA)
    t2 = time.perf_counter()
    freeze(disparity, left_rgb, rgba, left_rgba)
    return StereoFrame(index=index, cloud=cloud, cloud_rgba=rgba, left_rgba=left_rgba, X_WC=X_WC,
                       timing={"render": render_s, "render_cpu": render_cpu_s, "match": t1 - t0,
                               "triangulate": t2 - t1})


def empty_frame(intrinsics: CameraIntrinsics, cfg: StereoConfig) -> StereoFrame:
    h, w = intrinsics.height, intrinsics.width
    xyz = np.full((h, w, 3), np.nan, np.float32)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgba = cloud_image(xyz, rgb)
    left = np.zeros((h, w, 4), np.uint8)
    freeze(xyz, rgb, rgba, left)
    cloud = OrganizedCloud(header=Header(stamp=-1.0, frame_id=LEFT_FRAME), xyz=xyz, rgb=rgb,
                           intrinsics=intrinsics, baseline=cfg.baseline,
                           disparity_sigma=cfg.disparity_sigma)
    return StereoFrame(index=-1, cloud=cloud, cloud_rgba=rgba, left_rgba=left,
                       X_WC=RigidTransform(), timing={})

