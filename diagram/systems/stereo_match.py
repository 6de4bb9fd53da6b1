"""The stereo matcher: OpenCV's semi-global matcher, searched coarse to fine, with the texture
test and the sub-pixel refinement. Pure functions (no Drake), usable on any rectified pair.
"""

from __future__ import annotations

import math
import threading

import cv2
import numpy as np

from diagram.config import StereoConfig
from diagram.types import freeze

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
    disparity, (iterations, window, basin, max_std) = _sgbm_stage(
        left, right, min_disparity, int(num_disparities), speckle_window, speckle_range,
        coarse_to_fine, refine_iterations, sgbm)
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


def _sgbm_stage(left: np.ndarray, right: np.ndarray, min_disparity: int, num_disparities: int,
                speckle_window: int, speckle_range: int, coarse_to_fine: bool,
                refine_iterations: int, sgbm: dict) -> tuple[np.ndarray, tuple]:
    """match_stereo's SGBM, at full resolution or coarse to fine: (disparity, the sub-pixel
    stage's (iterations, window, basin, max_std) that go with it)."""
    if coarse_to_fine:
        disparity = _coarse_disparity(left, right, min_disparity, num_disparities,
                                      speckle_window, speckle_range, **sgbm)
        iterations = COARSE_REFINE_ITERATIONS if refine_iterations > 0 else 0  # 0 = none
        return disparity, (iterations, COARSE_WINDOW, COARSE_BASIN, COARSE_MAX_STD)
    disparity = _sgbm(left, right, min_disparity, num_disparities, speckle_window,
                      speckle_range, **sgbm)
    return disparity, (refine_iterations, REFINE_WINDOW, REFINE_BASIN, REFINE_MAX_STD)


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
    r0, r1, c0, c1 = _valid_box(valid, window)
    box = (slice(r0, r1), slice(c0, c1))
    left = left_gray[box].astype(np.float32)
    right = right_gray.astype(np.float32)            # whole: the warp reads left of the box
    valid_box = valid[box]
    d = np.where(valid_box, disparity[box], np.float32(0)).astype(np.float32)
    start = d.copy()
    xs, ys = _pixel_grid(r0, r1, c0, c1)
    sums = _BlockSums(window, left)
    den, start_cost = _align(left, right, d, xs, ys, sums, iterations)
    # Noise σ moves the step by σ·√(2/Σg²) <= max_std  <=>  Σg² >= 2σ²/max_std².
    candidate = valid_box & (np.abs(d - start) <= max_step) & (
        den >= 2.0 * noise_sigma ** 2 / max_std ** 2)
    r = _residual(left, right, xs - d, ys)
    sr = sums.sum(r)
    better = candidate & (sums.zero_mean(sums.product(r, r), sr, sr) < start_cost)
    out = disparity.astype(np.float32, copy=True)
    np.copyto(out[box], d, where=better)
    return out


def _valid_box(valid: np.ndarray, window: int) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1): the box around the valid pixels, with a margin beyond the window's
    half-width so that every valid pixel's window sums hold image data, as on the whole image
    (SGBM leaves the left min+num disparity columns and uniform borders empty)."""
    h, w = valid.shape
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    margin = window // 2 + 1
    return (max(rows[0] - margin, 0), min(rows[-1] + margin + 1, h),
            max(cols[0] - margin, 0), min(cols[-1] + margin + 1, w))


class _BlockSums:
    """Window sums over one box (unnormalised box filters), sharing one scratch image."""

    def __init__(self, window: int, like: np.ndarray) -> None:
        self._k = (window, window)
        self._n = np.float32(window * window)
        self._scratch = np.empty_like(like)

    def sum(self, x: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(x, -1, self._k, normalize=False)

    def product(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Σab."""
        return self.sum(np.multiply(a, b, out=self._scratch))

    def zero_mean(self, total: np.ndarray, sa: np.ndarray, sb: np.ndarray) -> np.ndarray:
        """Σab - Σa·Σb/n, in place in ``total``."""
        np.multiply(sa, sb, out=self._scratch)
        np.divide(self._scratch, self._n, out=self._scratch)
        total -= self._scratch
        return total


def _residual(left: np.ndarray, right: np.ndarray, xm: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """L(u) − R(xm): the right image warped to the columns ``xm``, subtracted from the left."""
    r = cv2.remap(right, xm, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    return np.subtract(left, r, out=r)


def _align(left: np.ndarray, right: np.ndarray, d: np.ndarray, xs: np.ndarray, ys: np.ndarray,
           sums: _BlockSums, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """``iterations`` Gauss-Newton steps of refine_subpixel on ``d`` (in place): (the last
    step's zero-mean Σg², the zero-mean squared difference at the start)."""
    grad_right = cv2.Sobel(right, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    start_cost = den = None
    for _ in range(iterations):
        xm = xs - d
        r = _residual(left, right, xm, ys)
        g = cv2.remap(grad_right, xm, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        sr = sums.sum(r)
        if start_cost is None:                  # zero-mean sum of squared differences
            start_cost = sums.zero_mean(sums.product(r, r), sr, sr)
        sg = sums.sum(g)
        num = sums.zero_mean(sums.product(g, r), sg, sr)
        den = sums.zero_mean(sums.product(g, g), sg, sg)
        with np.errstate(divide="ignore", invalid="ignore"):
            # R(u - d - δ) ≈ R(u - d) - δ·g, so minimising Σ(r + δ·g)² gives δ = -Σg·r/Σg².
            step = np.negative(np.divide(num, den, out=num), out=num)
        step[~(den > 1e-3)] = 0.0
        d += np.clip(step, -1.0, 1.0, out=step)
    return den, start_cost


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
            freeze(xs, ys)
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


def matcher_options(cfg: StereoConfig) -> dict:
    """match_stereo's keyword arguments as ``cfg`` sets them."""
    return {"num_disparities": cfg.num_disparities, "block_size": cfg.block_size,
            "mode": cfg.mode, "uniqueness_ratio": cfg.uniqueness_ratio,
            "speckle_window": cfg.speckle_window, "speckle_range": cfg.speckle_range,
            "lr_max_diff": cfg.lr_max_diff, "texture_threshold": cfg.texture_threshold,
            "min_disparity": cfg.min_disparity, "refine_iterations": cfg.refine_iterations,
            "coarse_to_fine": cfg.coarse_to_fine}

