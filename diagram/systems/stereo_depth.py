"""Simulated stereo: two rendered cameras on the head, matched with OpenCV's semi-global
matcher into an organized, stamped XYZRGB cloud with holes where matching fails.

``match_stereo`` and ``disparity_to_xyz`` are pure functions (no Drake), usable on any rectified
pair; ``StereoDepthRenderer`` is the Drake system that renders, matches and publishes.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.tree import BodyIndex
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import EventStatus, LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from diagram.config import StereoConfig
from diagram.types import CameraIntrinsics, Header, OrganizedCloud

LEFT_FRAME = "left_camera_optical_frame"
INVALID_RGB = (255, 0, 0)       # the 2013 notes paint pixels without a stereo match pure red

_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "sgbm3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


def _check_image(name: str, image) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must be an (H, W, 3) RGB image, got shape {image.shape}")
    return image


_DEFAULTS = StereoConfig()   # the keyword defaults below are the config's, read from it


def match_stereo(left_rgb: np.ndarray, right_rgb: np.ndarray,
                 num_disparities: int = _DEFAULTS.num_disparities, *,
                 block_size: int = _DEFAULTS.block_size, mode: str = _DEFAULTS.mode,
                 uniqueness_ratio: int = _DEFAULTS.uniqueness_ratio,
                 speckle_window: int = _DEFAULTS.speckle_window,
                 speckle_range: int = _DEFAULTS.speckle_range,
                 lr_max_diff: float = _DEFAULTS.lr_max_diff,
                 texture_threshold: float = _DEFAULTS.texture_threshold,
                 min_disparity: int = _DEFAULTS.min_disparity,
                 refine_iterations: int = _DEFAULTS.refine_iterations,
                 coarse_to_fine: bool = _DEFAULTS.coarse_to_fine,
                 noise_sigma: float | None = None) -> np.ndarray:
    """Disparity (pixels, float32, sub-pixel) of a rectified RGB pair, NaN where untrustworthy.

    Usable on any rectified pair; every keyword's default is the one of ``StereoConfig``
    (diagram/config.py), so a call with the pair alone matches as the system does. The search
    range (``min_disparity``, ``num_disparities``) belongs to the pair: set it for other rigs.

    Matching is OpenCV's StereoSGBM on the grey images. A pixel is NaN when SGBM finds no
    match, when the left-right consistency check fails (more than ``lr_max_diff`` px),
    when the best cost does not beat the second by ``uniqueness_ratio`` %, or when it lies in a
    speckle smaller than ``speckle_window`` px.

    Two stages follow SGBM, each gated so that it acts only where it helps:

    - Texture: a pixel is NaN where the intensity variance in the TEXTURE_WINDOW² window around
      it is below ``texture_threshold`` times the image's noise variance σ² (at 2.0: where the
      scene's own contrast is weaker than the noise), flat, uniform surfaces where SGBM's
      smoothness term would otherwise invent depth. σ is ``noise_sigma`` (grey levels) or, when
      None, estimated from the left grey image (``estimate_noise_sigma``), so the threshold
      follows the camera's noise instead of being a fixed grey level. 0 disables the stage.
    - Sub-pixel: SGBM's parabola-fit disparity is biased towards whole pixels ("pixel
      locking"); ``refine_iterations`` Gauss-Newton steps of windowed intensity alignment
      (``refine_subpixel``) remove that bias and SGBM 3-way's depth bias on surfaces whose
      disparity changes with the row (its vertical path runs from above only). A pixel keeps
      the refined value only where the step stays in SGBM's basin (≤ REFINE_BASIN px), lowers
      the window's cost, and the window's gradients are strong enough that noise σ moves the
      step by at most REFINE_MAX_STD px; elsewhere SGBM's own value stays. On the Middlebury
      motorcycle this does no harm against stock SGBM (benchmarks/bench_stereo.py, table 3).

    ``coarse_to_fine`` (off by default): SGBM matches the half-resolution pair over half the
    range (its checks as above, speckles a quarter the area), the disparity is doubled and
    upsampled (bilinear; the nearest coarse value at depth edges) and refined at full
    resolution by COARSE_REFINE_ITERATIONS Gauss-Newton steps with a COARSE_BASIN px basin;
    holes stay where the coarse match failed. About half the matcher's time at 1024x544, with
    the cabin's accuracy targets kept but coarser on real images (benchmarks/bench_stereo.py,
    table 4: Middlebury bad-1 worse than stock SGBM's), hence not the default.
    """
    left_rgb = _check_image("left_rgb", left_rgb)
    right_rgb = _check_image("right_rgb", right_rgb)
    if left_rgb.shape != right_rgb.shape:
        raise ValueError(f"left and right images differ in size: {left_rgb.shape} vs "
                         f"{right_rgb.shape}")
    check_matcher_options(left_rgb.shape[1], num_disparities=num_disparities,
                          block_size=block_size, mode=mode, min_disparity=min_disparity,
                          refine_iterations=refine_iterations, coarse_to_fine=coarse_to_fine,
                          noise_sigma=noise_sigma)

    left = cv2.cvtColor(left_rgb, cv2.COLOR_RGB2GRAY)
    right = cv2.cvtColor(right_rgb, cv2.COLOR_RGB2GRAY)
    sgbm = {"block_size": block_size, "mode": mode, "uniqueness_ratio": uniqueness_ratio,
            "lr_max_diff": lr_max_diff}
    if coarse_to_fine:
        disparity = _coarse_disparity(left, right, min_disparity, int(num_disparities),
                                      speckle_window, speckle_range, **sgbm)
        iterations, window, basin, max_std = (COARSE_REFINE_ITERATIONS, COARSE_WINDOW,
                                              COARSE_BASIN, COARSE_MAX_STD)
        iterations = iterations if refine_iterations > 0 else 0      # 0 = no refinement
    else:
        disparity = _sgbm(left, right, min_disparity, int(num_disparities), speckle_window,
                          speckle_range, **sgbm)
        iterations, window, basin, max_std = (refine_iterations, REFINE_WINDOW, REFINE_BASIN,
                                              REFINE_MAX_STD)
    invalid = np.isnan(disparity)
    sigma = None
    if texture_threshold > 0 or iterations > 0:
        sigma = estimate_noise_sigma(left) if noise_sigma is None else float(noise_sigma)
        sigma = max(sigma, QUANTIZATION_SIGMA)
    if texture_threshold > 0:
        std = local_std(left, TEXTURE_WINDOW)
        invalid |= std * std < texture_threshold * sigma * sigma
    disparity[invalid] = np.nan
    if iterations > 0:
        disparity = refine_subpixel(left, right, disparity, window, iterations,
                                    noise_sigma=sigma, max_step=basin, max_std=max_std)
    return disparity


def check_matcher_options(width: int, *, num_disparities: int, block_size: int, mode: str,
                          min_disparity: int, refine_iterations: int, coarse_to_fine: bool,
                          noise_sigma: float | None = None, **_) -> None:
    """ValueError, naming the value and its limit, for match_stereo options that cannot work on
    images ``width`` px wide (StereoDepthRenderer checks its config with it when built)."""
    if (not isinstance(num_disparities, (int, np.integer)) or isinstance(num_disparities, bool)
            or num_disparities <= 0 or num_disparities % 16):
        raise ValueError(f"num_disparities={num_disparities!r} must be a positive multiple of 16")
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size={block_size!r} must be a positive odd number")
    if mode not in _MODES:
        raise ValueError(f"mode={mode!r} must be one of {sorted(_MODES)}")
    if not isinstance(coarse_to_fine, (bool, np.bool_)):
        raise ValueError(f"coarse_to_fine={coarse_to_fine!r} must be True or False")
    if (not isinstance(refine_iterations, (int, np.integer)) or isinstance(refine_iterations, bool)
            or refine_iterations < 0):
        raise ValueError(f"refine_iterations={refine_iterations!r} must be an integer >= 0")
    if noise_sigma is not None and not noise_sigma >= 0:
        raise ValueError(f"noise_sigma={noise_sigma!r} must be >= 0 (grey levels) or None")
    if width <= num_disparities:
        raise ValueError(f"image width {width} must exceed num_disparities={num_disparities}")
    if coarse_to_fine:
        lo, num = _coarse_range(min_disparity, int(num_disparities))
        if width // 2 <= num:
            raise ValueError(
                f"coarse_to_fine: the half-resolution width {width // 2} must exceed its search "
                f"range, {num} disparities (from min_disparity={min_disparity}, "
                f"num_disparities={num_disparities} at full resolution)")


def _coarse_range(min_disparity: int, num_disparities: int) -> tuple[int, int]:
    """The half-resolution search (min, num, a multiple of 16) that covers the full one."""
    lo = min_disparity // 2
    hi = -(-(min_disparity + num_disparities) // 2)
    return lo, -(-(hi - lo) // 16) * 16


def _sgbm(left: np.ndarray, right: np.ndarray, min_disparity: int, num_disparities: int,
          speckle_window: int, speckle_range: int, *, block_size: int, mode: str,
          uniqueness_ratio: int, lr_max_diff: float) -> np.ndarray:
    """OpenCV's StereoSGBM on a grey pair: float32 disparity, NaN where it has none."""
    matcher = cv2.StereoSGBM_create(
        minDisparity=min_disparity, numDisparities=num_disparities, blockSize=block_size,
        P1=8 * block_size * block_size, P2=32 * block_size * block_size,
        disp12MaxDiff=int(max(lr_max_diff, 0)), preFilterCap=31,
        uniquenessRatio=uniqueness_ratio, speckleWindowSize=speckle_window,
        speckleRange=speckle_range, mode=_MODES[mode])
    raw = matcher.compute(left, right)
    disparity = raw.astype(np.float32) / 16.0
    invalid = raw < (min_disparity * 16)
    # SGBM marks the left border it cannot search as min_disparity - 1; also drop zero disparity.
    invalid |= disparity <= max(min_disparity, 0)
    disparity[invalid] = np.nan
    return disparity


# Coarse-to-fine (``coarse_to_fine``): SGBM on the pair at half resolution (2x2 means, half the
# search range: a sixth of the full SGBM's time), its disparity doubled and upsampled, then
# COARSE_REFINE_ITERATIONS Gauss-Newton steps at full resolution in a COARSE_WINDOW² window
# whose basin (COARSE_BASIN px) spans the coarse match's error (median 0.26 px, p95 0.8 px on
# the cabin, against SGBM's 0.13 / 0.42 at full resolution), gated at COARSE_MAX_STD (the
# coarse value it replaces is twice as rough as SGBM's, so a noisier step still helps); the
# coarse value stays where the refinement is not kept, NaN where the coarse match failed.
COARSE_REFINE_ITERATIONS = 2
COARSE_WINDOW = 9
COARSE_BASIN = 1.5
COARSE_MAX_STD = 0.1
COARSE_EDGE_PX = 2.0        # full px: a coarse 3x3 neighbourhood wider than this is a depth edge


def _coarse_disparity(left: np.ndarray, right: np.ndarray, min_disparity: int,
                      num_disparities: int, speckle_window: int, speckle_range: int,
                      **sgbm) -> np.ndarray:
    """Full-resolution disparity from SGBM on the half-resolution pair (2x2 means), NaN where
    the coarse match failed (and one pixel around it) or falls outside the full search range."""
    h, w = left.shape
    h2, w2 = h // 2, w // 2
    small = [cv2.resize(im[:2 * h2, :2 * w2], (w2, h2), interpolation=cv2.INTER_AREA)
             for im in (left, right)]
    lo, num = _coarse_range(min_disparity, num_disparities)
    coarse = _sgbm(*small, lo, num, max(speckle_window // 4, 0), speckle_range, **sgbm)
    coarse *= 2.0
    # Bilinear, where NaN spreads to every full pixel that reads a failed coarse one; at depth
    # edges the nearest coarse value instead (a blend of the two sides lies on neither).
    size = (2 * w2, 2 * h2)
    up = cv2.resize(coarse, size, interpolation=cv2.INTER_LINEAR)
    matched = np.isfinite(coarse)
    kernel = np.ones((3, 3), np.uint8)
    spread = (cv2.dilate(np.where(matched, coarse, np.float32(0)), kernel)
              - cv2.erode(np.where(matched, coarse, np.float32(np.inf)), kernel))
    edge = cv2.resize((spread > COARSE_EDGE_PX).view(np.uint8), size,
                      interpolation=cv2.INTER_NEAREST).view(bool)
    up[edge] = cv2.resize(coarse, size, interpolation=cv2.INTER_NEAREST)[edge]
    out = np.full((h, w), np.nan, np.float32)
    out[:2 * h2, :2 * w2] = up
    with np.errstate(invalid="ignore"):
        out[(out <= max(min_disparity, 0)) | (out >= min_disparity + num_disparities)] = np.nan
    return out


# Texture stage: the window of the variance test (px; wider than SGBM's block, so that a dark,
# weakly textured real surface still shows its contrast, narrower than a uniform panel) and the
# least noise assumed (the 8-bit quantization's, 1/√12 grey levels), so a noise-free render's
# flat surfaces still fail the test.
TEXTURE_WINDOW = 13
QUANTIZATION_SIGMA = 1.0 / math.sqrt(12.0)

# Sub-pixel stage: its window (px; its own, not SGBM's block: 3x3 is too few pixels for a
# sub-pixel fit on a real pair), and its gates: the refined value may move at most REFINE_BASIN
# px from SGBM's (the parabola's half-width: beyond it SGBM's cost curve had another minimum),
# and noise of σ may move the step by at most REFINE_MAX_STD px (σ·√(2/Σg'²), g' the window's
# zero-mean gradients), well below SGBM's own sub-pixel error.
REFINE_WINDOW = 7
REFINE_BASIN = 0.5
REFINE_MAX_STD = 0.05


_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def estimate_noise_sigma(gray: np.ndarray) -> float:
    """Robust estimate of the image noise σ (grey levels) of a grey image.

    Immerkær's operator (the difference of two Laplacians, blind to intensity planes) on the
    flattest fifth of the image (lowest Sobel gradient magnitude), where its response is mostly
    noise and not texture: σ = √(π/2)·mean|N∗I|/6. Continuous in the data (a median of the
    integer responses would be quantized).

    A uint8 image is filtered in int16 (exact: the responses are integers) and the fifth found
    by ``percentile``'s bracketed selection, the same value as np.percentile's, to the bit.
    """
    g = np.asarray(gray)
    if g.ndim != 2 or min(g.shape) < 5:
        raise ValueError(f"gray must be a 2-D image of at least 5x5, got shape {g.shape}")
    if g.dtype == np.uint8:
        depth = cv2.CV_16S
    else:
        g, depth = g.astype(np.float32), cv2.CV_32F
    inner = (slice(2, -2), slice(2, -2))
    response = np.abs(cv2.filter2D(g, depth, _IMMERKAER)[inner], dtype=np.float32)
    gx = cv2.Sobel(g, depth, 1, 0)[inner].astype(np.float32)
    gy = cv2.Sobel(g, depth, 0, 1)[inner].astype(np.float32)
    magnitude = np.multiply(gx, gx, out=gx)
    magnitude += np.multiply(gy, gy, out=gy)
    flat = magnitude <= percentile(magnitude, 20.0)
    return float(np.mean(response[flat]) * math.sqrt(math.pi / 2) / 6.0)


def percentile(values: np.ndarray, q: float) -> float:
    """np.percentile(values, q) (its default, linear interpolation), found by selecting only
    the values in a bracket read off a strided sample (q ± 2 %): a sixth of the full
    partition's time on a 1024x544 image; the full partition when the bracket misses.
    Equal to np.percentile's value, to the bit."""
    flat = np.ascontiguousarray(values).ravel()
    n = flat.size
    if n == 0 or not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile of {n} values at q={q!r} (0..100)")
    pos = q / 100.0 * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    pool, offset = flat, 0
    if n > 20000:
        sample = np.sort(flat[::16])
        a = sample[max(int(sample.size * (q - 2.0) / 100.0), 0)]
        b = sample[min(int(sample.size * (q + 2.0) / 100.0), sample.size - 1)]
        below = int(np.count_nonzero(flat < a))
        inside = flat[(flat >= a) & (flat <= b)]
        if below <= lo and below + inside.size > hi:
            pool, offset = inside, below
    part = np.partition(pool, [lo - offset, hi - offset])
    va, vb = float(part[lo - offset]), float(part[hi - offset])
    value = va + (pos - lo) * (vb - va)
    # np.percentile interpolates in float64 and returns the values' float precision.
    return float(flat.dtype.type(value)) if flat.dtype.kind == "f" else value


def refine_subpixel(left_gray: np.ndarray, right_gray: np.ndarray, disparity: np.ndarray,
                    window: int = REFINE_WINDOW, iterations: int = 1, *,
                    noise_sigma: float | None = None, max_step: float = REFINE_BASIN,
                    max_std: float = REFINE_MAX_STD) -> np.ndarray:
    """Gauss-Newton refinement of a disparity map by 1-D intensity alignment in a window.

    Per pixel, over the window² block, with r = L(u) − R(u − d) and g the horizontal gradient
    of the warped right image, both less their block means (so a brightness offset between the
    cameras does not bias the step): δ = −Σ g·r / Σ g², d += δ (|δ| ≤ 1 px per step).

    The refined value is kept only where it helps, otherwise the input value stays (NaN stays
    NaN): it is at most ``max_step`` px from the input, the block's zero-mean squared
    difference is lower than at the input, and image noise of ``noise_sigma`` grey levels
    (estimated from the left image when None) moves δ by at most ``max_std`` px
    (σ·√(2/Σg²)): weak gradients give a noisy step, worse than SGBM's parabola.
    """
    valid = np.isfinite(disparity)
    if iterations <= 0 or not valid.any():
        return disparity
    if noise_sigma is None:
        noise_sigma = max(estimate_noise_sigma(left_gray), QUANTIZATION_SIGMA)
    # Work on the box around the valid pixels only (a margin beyond the window's half-width,
    # so every valid pixel's window sums hold image data, as on the whole image): SGBM leaves
    # the left min+num disparity columns and uniform borders empty.
    h, w = valid.shape
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    margin = window // 2 + 1
    r0, r1 = max(rows[0] - margin, 0), min(rows[-1] + margin + 1, h)
    c0, c1 = max(cols[0] - margin, 0), min(cols[-1] + margin + 1, w)
    box = (slice(r0, r1), slice(c0, c1))
    left = left_gray[box].astype(np.float32)
    right = right_gray.astype(np.float32)            # whole: the warp reads left of the box
    valid_box = valid[box]
    d = np.where(valid_box, disparity[box], np.float32(0)).astype(np.float32)
    start = d.copy()
    xs, ys = _pixel_grid(r0, r1, c0, c1)
    k = (window, window)
    n = np.float32(window * window)
    grad_right = cv2.Sobel(right, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    scratch = np.empty_like(left)

    def block_sum(x: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(x, -1, k, normalize=False)

    def product_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return block_sum(np.multiply(a, b, out=scratch))

    def zero_mean(total: np.ndarray, sa: np.ndarray, sb: np.ndarray) -> np.ndarray:
        """Σab - Σa·Σb/n, in place in ``total``."""
        np.multiply(sa, sb, out=scratch)
        np.divide(scratch, n, out=scratch)
        total -= scratch
        return total

    def residual(xm: np.ndarray) -> np.ndarray:
        r = cv2.remap(right, xm, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        return np.subtract(left, r, out=r)

    start_cost = None
    for _ in range(iterations):
        xm = xs - d
        r = residual(xm)
        g = cv2.remap(grad_right, xm, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        sr = block_sum(r)
        if start_cost is None:                  # zero-mean sum of squared differences
            start_cost = zero_mean(product_sum(r, r), sr, sr)
        sg = block_sum(g)
        num = zero_mean(product_sum(g, r), sg, sr)
        den = zero_mean(product_sum(g, g), sg, sg)
        with np.errstate(divide="ignore", invalid="ignore"):
            # R(u - d - δ) ≈ R(u - d) - δ·g, so minimising Σ(r + δ·g)² gives δ = -Σg·r/Σg².
            step = np.negative(np.divide(num, den, out=num), out=num)
        step[~(den > 1e-3)] = 0.0
        d += np.clip(step, -1.0, 1.0, out=step)
    # Noise σ moves the step by σ·√(2/Σg²) <= max_std  <=>  Σg² >= 2σ²/max_std².
    candidate = valid_box & (np.abs(d - start) <= max_step) & (
        den >= 2.0 * noise_sigma ** 2 / max_std ** 2)
    r = residual(xs - d)
    sr = block_sum(r)
    better = candidate & (zero_mean(product_sum(r, r), sr, sr) < start_cost)
    out = disparity.astype(np.float32, copy=True)
    np.copyto(out[box], d, where=better)
    return out


_GRIDS: dict = {}
_GRIDS_LOCK = threading.Lock()


def _pixel_grid(r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
    """Read-only column and row coordinates (float32) of the box rows r0:r1, cols c0:c1, as
    cv2.remap's maps want them (a rectified pair: rows map to themselves); the last few kept."""
    key = (r0, r1, c0, c1)
    with _GRIDS_LOCK:
        grid = _GRIDS.get(key)
        if grid is None:
            xs = np.arange(c0, c1, dtype=np.float32)[None, :].repeat(r1 - r0, 0)
            ys = np.arange(r0, r1, dtype=np.float32)[:, None].repeat(c1 - c0, 1)
            _freeze(xs, ys)
            if len(_GRIDS) >= 8:
                _GRIDS.pop(next(iter(_GRIDS)))
            grid = _GRIDS[key] = (xs, ys)
    return grid


def local_std(gray: np.ndarray, block_size: int) -> np.ndarray:
    """Standard deviation of intensity in a block_size² window around each pixel."""
    g = gray.astype(np.float32)
    k = (block_size, block_size)
    mean = cv2.boxFilter(g, -1, k, borderType=cv2.BORDER_REFLECT)
    mean_sq = cv2.boxFilter(g * g, -1, k, borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))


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
    _freeze(xyz)
    return OrganizedCloud(header=header, xyz=xyz, rgb=rgb, intrinsics=k, baseline=baseline,
                          disparity_sigma=disparity_sigma, disparity=disparity)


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
        _freeze(red)
        _RED[shape] = red
    return red


def depth_sigma(z, focal: float, baseline: float, disparity_sigma: float):
    """The stereo depth limit σz = z²·σd/(f·B)."""
    return np.asarray(z) ** 2 * disparity_sigma / (focal * baseline)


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


def matcher_options(cfg: StereoConfig) -> dict:
    """match_stereo's keyword arguments as ``cfg`` sets them."""
    return {"num_disparities": cfg.num_disparities, "block_size": cfg.block_size,
            "mode": cfg.mode, "uniqueness_ratio": cfg.uniqueness_ratio,
            "speckle_window": cfg.speckle_window, "speckle_range": cfg.speckle_range,
            "lr_max_diff": cfg.lr_max_diff, "texture_threshold": cfg.texture_threshold,
            "min_disparity": cfg.min_disparity, "refine_iterations": cfg.refine_iterations,
            "coarse_to_fine": cfg.coarse_to_fine}


def _freeze(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.flags.writeable = False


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
    _freeze(disparity, left_rgb, rgba, left_rgba)
    return StereoFrame(index=index, cloud=cloud, cloud_rgba=rgba, left_rgba=left_rgba, X_WC=X_WC,
                       timing={"render": render_s, "render_cpu": render_cpu_s, "match": t1 - t0,
                               "triangulate": t2 - t1})


def _empty_frame(intrinsics: CameraIntrinsics, cfg: StereoConfig) -> StereoFrame:
    h, w = intrinsics.height, intrinsics.width
    xyz = np.full((h, w, 3), np.nan, np.float32)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgba = cloud_image(xyz, rgb)
    left = np.zeros((h, w, 4), np.uint8)
    _freeze(xyz, rgb, rgba, left)
    cloud = OrganizedCloud(header=Header(stamp=-1.0, frame_id=LEFT_FRAME), xyz=xyz, rgb=rgb,
                           intrinsics=intrinsics, baseline=cfg.baseline,
                           disparity_sigma=cfg.disparity_sigma)
    return StereoFrame(index=-1, cloud=cloud, cloud_rgba=rgba, left_rgba=left,
                       X_WC=RigidTransform(), timing={})


class _Pending:
    """A stereo frame being matched in the worker thread. The result depends only on the
    rendered images, never on thread timing, so a pipelined run is as deterministic as a
    synchronous one. Copies of a Context share the one in-flight computation."""

    def __init__(self, future: concurrent.futures.Future, index: int) -> None:
        self.future = future
        self.index = index

    def __deepcopy__(self, memo):
        return self


@dataclass(frozen=True)
class StereoStats:
    """What the stereo system has done since the start: captures, renders, published frames
    and (real-time mode only) the captures it dropped, with their reason."""

    captured: int = 0           # captures made (rendered, or the last pair reused)
    rendered: int = 0           # ... of them rendered (the others: nothing in view had moved)
    published: int = 0          # frames published on the output ports
    dropped_busy: int = 0       # captures skipped: the previous frame was still being matched
    dropped_late: int = 0       # captures skipped: the simulation was behind the wall clock
    last_stamp: float = -1.0    # capture stamp of the newest published frame
    last_capture: float = -1.0  # simulated time of the newest capture

    @property
    def dropped(self) -> int:
        return self.dropped_busy + self.dropped_late

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "dropped": self.dropped}

    def __deepcopy__(self, memo):
        return self


@dataclass(frozen=True, eq=False)
class _Rendered:
    """The last rendered pair (noise-free) and the poses of every moving body at its render,
    so that a capture with nothing moved reuses it."""

    poses: np.ndarray             # (bodies, 12): each moving body's X_WB, 3x4, row-major
    left: np.ndarray
    right: np.ndarray
    X_WC: RigidTransform

    def __deepcopy__(self, memo):
        return self


class StereoDepthRenderer(LeafSystem):
    """Renders the head's stereo pair, matches it, publishes an organized stamped cloud.

    .. pydrake_system::

        name: StereoDepthRenderer
        input_ports:
        - query_object
        - frame_gate (optional)
        output_ports:
        - point_cloud
        - cloud_image
        - left_image
        - drake_point_cloud
        - X_WC
        - stats

    At initialization and every 1/rate_hz seconds after it an unrestricted update captures the
    left and right colour images at the head body's current pose (the cameras move with the
    neck), adds image noise, matches with ``match_stereo``, triangulates and stores the frame in
    the Context. ``point_cloud`` is an OrganizedCloud stamped with the capture time in
    ``left_camera_optical_frame``; ``cloud_image`` (RGBA) is its colour where valid and pure red
    where not; ``left_image`` is the (noisy) left camera image; ``drake_point_cloud`` holds the
    valid points (every cloud_stride-th pixel) for MeshcatPointCloudVisualizer, to be drawn at
    ``X_WC``, the left optical frame's world pose at capture time; ``stats`` is a StereoStats.

    A capture renders only when something may look different: when no moving body (the
    robot's, the camera's head among them) moved by more than ``still_tolerance`` since the
    last render, it reuses that pair with the frame's own fresh noise.

    With ``pipelined=True`` the matching of frame k runs in a worker thread while the
    simulation advances, and frame k is published one period later (its stamp stays the
    capture time): the cloud is one period older, the simulation is faster on two cores.

    Real-time mode: with ``frame_gate`` connected (FrameGate, diagram/systems/frame_gate.py:
    ``[late, lag]``, the simulation's lag behind the wall clock) a capture is dropped, and
    counted, when the previous frame is still being matched (the worker's futures, read at
    the capture: the one other datum from outside the Context; with ``queue`` = 1, when one
    capture already waits behind it) or when the gate says late (unless the last capture is
    1/``min_rate_hz`` old); a finished match is published at the next ``poll_period`` tick
    instead of a period later. With ``capture_when_free`` a tick dropped because the matcher
    was busy is made up at the first poll tick the matcher is free (as a camera triggered by
    its pipeline: stamped with that tick, never nearer than 1/rate_hz to the last capture),
    so the matcher does not idle until the next period tick.
    Unconnected, nothing is dropped and the results depend only on the Context.
    """

    def __init__(self, *, plant, config: StereoConfig, intrinsics: CameraIntrinsics,
                 color_camera, head_body_name: str = "head", X_HeadLeft: RigidTransform,
                 X_HeadRight: RigidTransform, cloud_stride: int = 2,
                 pipelined: bool = False) -> None:
        super().__init__()
        if config.rate_hz <= 0:
            raise ValueError(f"rate_hz={config.rate_hz!r} must be positive")
        if cloud_stride < 1:
            raise ValueError(f"cloud_stride={cloud_stride!r} must be >= 1")
        if not config.poll_period > 0:
            raise ValueError(f"poll_period={config.poll_period!r} must be positive")
        check_matcher_options(intrinsics.width, **matcher_options(config))
        self._cfg = config
        self._k = intrinsics
        self._camera = color_camera
        self._head_frame_id = plant.GetBodyFrameIdOrThrow(
            plant.GetBodyByName(head_body_name).index())
        self._X_HL = X_HeadLeft
        self._X_HR = X_HeadRight
        self._stride = cloud_stride
        self._pipelined = pipelined
        # The geometry frames that can move (every body not welded to the world): a capture
        # with none of them moved since the last render reuses that render.
        self._moving_frames = tuple(
            fid for fid in (plant.GetBodyFrameIdIfExists(BodyIndex(i))
                            for i in range(1, plant.num_bodies())
                            if not plant.IsAnchored(plant.get_body(BodyIndex(i))))
            if fid is not None)
        # Constant for the system's life (drawn from config.seed), not state.
        self._noise = NoiseBank(intrinsics.height, intrinsics.width, 3, config.noise_std,
                                config.seed)
        self._executor = (concurrent.futures.ThreadPoolExecutor(max_workers=1,
                                                                thread_name_prefix="stereo")
                          if pipelined else None)

        self._query_port = self.DeclareAbstractInputPort(
            "query_object", AbstractValue.Make(_query_object_model()))
        self._gate_port = self.DeclareVectorInputPort("frame_gate", 2)
        empty = _empty_frame(intrinsics, config)
        self._frame_index = self.DeclareAbstractState(AbstractValue.Make(empty))
        # The frames in the matching worker, oldest first (pipelined only).
        self._pending_index = self.DeclareAbstractState(AbstractValue.Make(()))
        self._stats_index = self.DeclareAbstractState(AbstractValue.Make(StereoStats()))
        self._rendered_index = self.DeclareAbstractState(AbstractValue.Make(None))
        period = 1.0 / config.rate_hz
        # One capture at t = 0, by the initialization event (so a frame exists right after
        # Simulator.Initialize()); the periodic captures start one period later.
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, period, self._update)
        if pipelined:
            self.DeclarePeriodicUnrestrictedUpdateEvent(config.poll_period, config.poll_period,
                                                        self._poll)

        state_ticket = {self.abstract_state_ticket(self._frame_index)}
        self._cloud_port = self.DeclareAbstractOutputPort(
            "point_cloud", lambda: AbstractValue.Make(empty.cloud),
            lambda ctx, out: out.set_value(self._frame(ctx).cloud), state_ticket)
        h, w = intrinsics.height, intrinsics.width
        self._image_port = self.DeclareAbstractOutputPort(
            "cloud_image", lambda: AbstractValue.Make(ImageRgba8U(w, h)),
            lambda ctx, out: self._copy_image(self._frame(ctx).cloud_rgba, out), state_ticket)
        self._left_port = self.DeclareAbstractOutputPort(
            "left_image", lambda: AbstractValue.Make(ImageRgba8U(w, h)),
            lambda ctx, out: self._copy_image(self._frame(ctx).left_rgba, out), state_ticket)
        fields = Fields(BaseField.kXYZs | BaseField.kRGBs)
        self._drake_cloud_port = self.DeclareAbstractOutputPort(
            "drake_point_cloud", lambda: AbstractValue.Make(PointCloud(0, fields)),
            self._calc_drake_cloud, state_ticket)
        self._pose_port = self.DeclareAbstractOutputPort(
            "X_WC", lambda: AbstractValue.Make(RigidTransform()),
            lambda ctx, out: out.set_value(self._frame(ctx).X_WC), state_ticket)
        self._stats_port = self.DeclareAbstractOutputPort(
            "stats", lambda: AbstractValue.Make(StereoStats()),
            lambda ctx, out: out.set_value(self.stats(ctx)),
            {self.abstract_state_ticket(self._stats_index)})

    # ------------------------------------------------------------------ accessors
    def query_object_input_port(self):
        return self._query_port

    def frame_gate_input_port(self):
        return self._gate_port

    def point_cloud_output_port(self):
        return self._cloud_port

    def cloud_image_output_port(self):
        return self._image_port

    def left_image_output_port(self):
        return self._left_port

    def drake_point_cloud_output_port(self):
        return self._drake_cloud_port

    def camera_pose_output_port(self):
        return self._pose_port

    def stats_output_port(self):
        return self._stats_port

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._k

    def close(self) -> None:
        """Ends the matching worker thread (pipelined mode); the system cannot step after."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)

    def frame(self, context) -> StereoFrame:
        """The latest published frame (for tests, benchmarks and the page)."""
        return self._frame(context)

    def stats(self, context) -> StereoStats:
        return context.get_abstract_state(self._stats_index).get_value()

    # ------------------------------------------------------------------ events
    def _frame(self, context) -> StereoFrame:
        return context.get_abstract_state(self._frame_index).get_value()

    def render_pair(self, query_object) -> tuple[np.ndarray, np.ndarray, RigidTransform, float]:
        t0 = time.perf_counter()
        left = query_object.RenderColorImage(self._camera, self._head_frame_id, self._X_HL)
        right = query_object.RenderColorImage(self._camera, self._head_frame_id, self._X_HR)
        render_s = time.perf_counter() - t0
        X_WH = query_object.GetPoseInWorld(self._head_frame_id)
        # RGBA -> RGB copies: cvtColor takes 0.1 ms where numpy's strided copy takes 2 ms.
        return (_rgb(left.data), _rgb(right.data), X_WH @ self._X_HL, render_s)

    def _capture(self, context, state
                 ) -> tuple[np.ndarray, np.ndarray, RigidTransform, float, float]:
        """The pair to match now: rendered, or the last render's when nothing moved since;
        with the render's wall and CPU seconds (0 when reused)."""
        query_object = self._query_port.Eval(context)
        poses = np.array([query_object.GetPoseInWorld(f).GetAsMatrix34().ravel()
                          for f in self._moving_frames]).reshape(len(self._moving_frames), 12)
        last: _Rendered | None = context.get_abstract_state(self._rendered_index).get_value()
        tol = self._cfg.still_tolerance
        if last is not None and tol >= 0 and (
                not len(poses) or float(np.max(np.abs(poses - last.poses))) <= tol):
            return last.left, last.right, last.X_WC, 0.0, 0.0
        cpu0 = time.thread_time()
        left, right, X_WC, render_s = self.render_pair(query_object)
        render_cpu = time.thread_time() - cpu0
        _freeze(left, right)
        state.get_mutable_abstract_state(self._rendered_index).set_value(
            _Rendered(poses, left, right, X_WC))
        return left, right, X_WC, render_s, render_cpu

    def _count(self, state, stats: StereoStats, **changes) -> StereoStats:
        stats = dataclasses.replace(stats, **{k: getattr(stats, k) + v
                                              for k, v in changes.items()})
        state.get_mutable_abstract_state(self._stats_index).set_value(stats)
        return stats

    def _publish(self, state, stats: StereoStats, frame: StereoFrame) -> StereoStats:
        state.get_mutable_abstract_state(self._frame_index).set_value(frame)
        stats = dataclasses.replace(stats, published=stats.published + 1,
                                    last_stamp=frame.cloud.header.stamp)
        state.get_mutable_abstract_state(self._stats_index).set_value(stats)
        return stats

    def _initialize(self, context, state):
        """The first frame, matched at once even when pipelined."""
        left, right, X_WC, render_s, render_cpu = self._capture(context, state)
        frame = compute_frame(0, context.get_time(), left, right, X_WC, self._k, self._cfg,
                              render_s, self._noise, render_cpu_s=render_cpu)
        stats = StereoStats(captured=1, rendered=int(render_s > 0),
                            last_capture=context.get_time())
        self._publish(state, stats, frame)
        state.get_mutable_abstract_state(self._pending_index).set_value(())
        return EventStatus.Succeeded()

    @staticmethod
    def _current(state, index):
        """A state value as the events at this time left it so far (the capture and the poll
        may fire at the same time, on the same State)."""
        return state.get_mutable_abstract_state(index).get_value()

    def _publish_finished(self, state, stats: StereoStats) -> tuple[tuple, StereoStats]:
        """Real-time mode: publishes the matches finished so far, oldest first (the worker
        runs them in order); returns the ones still in the worker and the stats."""
        pending: tuple = self._current(state, self._pending_index)
        while pending and pending[0].future.done():
            stats = self._publish(state, stats, pending[0].future.result())
            pending = pending[1:]
        state.get_mutable_abstract_state(self._pending_index).set_value(pending)
        return pending, stats

    def _update(self, context, state):
        pending: tuple = self._current(state, self._pending_index)     # pipelined only
        stats: StereoStats = self._current(state, self._stats_index)
        if self._gate_port.HasValue(context):        # real-time mode: drop, never wait
            pending, stats = self._publish_finished(state, stats)
            if self._pipelined and self._cfg.capture_when_free and (
                    context.get_time() - stats.last_capture < 1.0 / self._cfg.rate_hz - 1e-9):
                return EventStatus.DidNothing()      # made up off the grid: the poll captures
            if len(pending) > self._cfg.queue:
                self._count(state, stats, dropped_busy=1)
                return EventStatus.Succeeded()
            if self._late(context, stats):
                self._count(state, stats, dropped_late=1)
                return EventStatus.Succeeded()
        self._capture_frame(context, state, stats, pending)
        return EventStatus.Succeeded()

    def _late(self, context, stats: StereoStats) -> bool:
        """Real-time mode: the gate says the simulation is behind the wall clock, and the last
        capture is not yet 1/min_rate_hz old."""
        min_rate = self._cfg.min_rate_hz
        overdue = min_rate > 0 and (
            context.get_time() - stats.last_capture >= 1.0 / min_rate - 1e-9)
        return self._gate_port.Eval(context)[0] > 0.5 and not overdue

    def _capture_frame(self, context, state, stats: StereoStats, pending: tuple) -> None:
        """Captures now: matched at once, or submitted to the worker (pipelined)."""
        index = stats.captured
        left, right, X_WC, render_s, render_cpu = self._capture(context, state)
        stamp = context.get_time()
        stats = dataclasses.replace(self._count(state, stats, captured=1,
                                                rendered=int(render_s > 0)), last_capture=stamp)
        state.get_mutable_abstract_state(self._stats_index).set_value(stats)
        if not self._pipelined:
            frame = compute_frame(index, stamp, left, right, X_WC, self._k, self._cfg, render_s,
                                  self._noise, render_cpu_s=render_cpu)
            self._publish(state, stats, frame)
            return
        future = self._executor.submit(compute_frame, index, stamp, left, right, X_WC, self._k,
                                       self._cfg, render_s, self._noise,
                                       render_cpu_s=render_cpu)
        if not self._gate_port.HasValue(context):    # deterministic: frame k-1 now, waiting
            for earlier in pending:
                stats = self._publish(state, stats, earlier.future.result())
            pending = ()
        state.get_mutable_abstract_state(self._pending_index).set_value(
            (*pending, _Pending(future, index)))

    def _poll(self, context, state):
        """Real-time mode: a finished match is published at once (pipelined only); with
        capture_when_free, a capture owed since a dropped period tick is made as soon as the
        matcher is free."""
        if not self._gate_port.HasValue(context):
            return EventStatus.DidNothing()
        pending: tuple = self._current(state, self._pending_index)
        stats: StereoStats = self._current(state, self._stats_index)
        done = bool(pending and pending[0].future.done())
        if done:
            pending, stats = self._publish_finished(state, stats)
        owed = (self._cfg.capture_when_free and not pending
                and context.get_time() - stats.last_capture >= 1.0 / self._cfg.rate_hz - 1e-9
                and not self._late(context, stats))
        if owed:
            self._capture_frame(context, state, stats, pending)
        return EventStatus.Succeeded() if done or owed else EventStatus.DidNothing()

    # ------------------------------------------------------------------ outputs
    @staticmethod
    def _copy_image(rgba: np.ndarray, out) -> None:
        out.get_mutable_value().mutable_data[:] = rgba

    def _calc_drake_cloud(self, context, out) -> None:
        frame = self._frame(context)
        s = self._stride
        xyz = frame.cloud.xyz[::s, ::s].reshape(-1, 3)
        rgb = frame.cloud.rgb[::s, ::s].reshape(-1, 3)
        keep = np.isfinite(xyz[:, 2])
        cloud = PointCloud(int(keep.sum()), Fields(BaseField.kXYZs | BaseField.kRGBs))
        cloud.mutable_xyzs()[:] = xyz[keep].T
        cloud.mutable_rgbs()[:] = rgb[keep].T
        out.set_value(cloud)


def _rgb(rgba: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgba), cv2.COLOR_RGBA2RGB)


def _query_object_model():
    from pydrake.geometry import QueryObject

    return QueryObject()
