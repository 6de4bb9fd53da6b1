"""The robust pick: a clicked pixel of an organized cloud becomes a stamped 3-D point with its
surface normal, estimated from a coherent constellation of points around it (``robust_pick``),
or, as the 2013 notes did, the one point under the pixel (``single_pixel_pick``). Pure
functions of an OrganizedCloud; ``PickResult`` is what a click resolves to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from diagram.config import BLOCK_SIZE, SelectorConfig
from diagram.systems.stereo_triangulate import depth_sigma
from diagram.types import ApproachTarget, Click, OrganizedCloud, PointStamped

# Neighbouring disparities share SGBM's window and its smoothness term: errors stay correlated
# over about 1.5 block widths, so a window of N points holds N / (1.5·block)² independent ones
# (calibrated with benchmarks/bench_picking.py: median |error_z| / σz ≈ 0.67 at the default
# noise, as it should be for a Gaussian σ).
CORRELATION = 1.5
PLANE_FIT = "plane fit"         # PickResult.normal_source / ApproachTarget.normal_source
CAMERA_RAY = "camera ray"
MIN_PLANE_POINTS = 6
MIN_RESIDUAL_STD = 1e-4         # m, fit_plane's floor for σr (as the MAD scale's)
# The normal's window (robust_pick step 6) is this many times window_radius.
NORMAL_WINDOW = 2.5


@dataclass(frozen=True)
class PickResult:
    """The outcome of one click, as the page and the logs show it."""

    accepted: bool
    reason: str
    pixel: tuple
    image_stamp: float | None = None
    point: PointStamped | None = None
    support: int = 0
    uncertainty: float | None = None     # m, expected 1-σ depth error of the estimate
    source: str = "page"
    seq: int = 0                         # the selector's number for this click (1, 2, ...)
    click_index: int | None = None       # the ClickQueue's number, None for scheduled clicks
    # Unit surface normal at the point, in the point's frame, towards the camera (normal ·
    # point < 0); None when rejected. normal_source: PLANE_FIT (normal_sigma_deg is then its
    # 1-σ (RMS) angle error, degrees) or CAMERA_RAY (-point/|point|, no σ).
    normal: np.ndarray | None = None
    normal_source: str = ""
    normal_sigma_deg: float | None = None
    mode: str = "point"                  # the click's mode (Click.mode)
    fit: dict | None = None              # wheel/handle: ShapeFit.to_dict(), accepted or not
    grasp: ApproachTarget | None = None  # wheel/handle accepted: the grasp it gave

    def to_dict(self) -> dict:
        return {
            "seq": self.seq,
            "mode": self.mode,
            "fit": self.fit,
            "grasp": self.grasp.to_dict() if self.grasp is not None else None,
            "accepted": self.accepted,
            "reason": self.reason,
            "pixel": [float(p) for p in self.pixel],
            "image_stamp": self.image_stamp,
            "point": self.point.to_dict() if self.point is not None else None,
            "frame": self.point.header.frame_id if self.point is not None else None,
            "stamp": self.point.header.stamp if self.point is not None else None,
            "support": self.support,
            "uncertainty": self.uncertainty,
            "source": self.source,
            "normal": [float(x) for x in self.normal] if self.normal is not None else None,
            "normal_source": self.normal_source,
            "normal_sigma_deg": self.normal_sigma_deg,
        }



def rejected(reason: str, click: Click) -> PickResult:
    return PickResult(False, reason, (click.u, click.v), click.image_stamp, source=click.source)


def check_pixel(cloud: OrganizedCloud, u, v) -> tuple[int, int] | str:
    for name, value in (("u", u), ("v", v)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            return f"{name}={value!r} must be a number"
        if not math.isfinite(float(value)):
            return f"{name}={value!r} must be finite"
    # Pixel k spans [k - 0.5, k + 0.5): floor(x + 0.5), not round(), which rounds half to even.
    iu, iv = math.floor(float(u) + 0.5), math.floor(float(v) + 0.5)
    if not (0 <= iu < cloud.width and 0 <= iv < cloud.height):
        return (f"pixel ({float(u):.1f}, {float(v):.1f}) is outside the {cloud.width}x"
                f"{cloud.height} image (u in [0, {cloud.width - 1}], v in [0, {cloud.height - 1}])")
    return iu, iv



def single_pixel_pick(cloud: OrganizedCloud, click: Click) -> PickResult:
    """The 2013 notes' pick: the one cloud point under the pixel, or a rejection if it is NaN."""
    pixel = check_pixel(cloud, click.u, click.v)
    if isinstance(pixel, str):
        return rejected(pixel, click)
    iu, iv = pixel
    p = cloud.xyz[iv, iu]
    if not np.isfinite(p[2]):
        return rejected(f"pixel ({iu}, {iv}) has no stereo point (red)", click)
    point = p.astype(float)
    return PickResult(True, "", (click.u, click.v), cloud.header.stamp,
                      PointStamped(cloud.header, point), 1,
                      _sigma_z(cloud, float(p[2]), 1), click.source,
                      normal=camera_ray_normal(point), normal_source=CAMERA_RAY)


def camera_ray_normal(point: np.ndarray) -> np.ndarray:
    """The normal of a pick without a plane: the reversed viewing ray, -point/|point| (the
    camera sits at the origin of the point's frame)."""
    p = np.asarray(point, dtype=float)
    return -p / float(np.linalg.norm(p))


def _sigma_z(cloud: OrganizedCloud, z: float, n_effective: float) -> float:
    limit = float(depth_sigma(z, cloud.intrinsics.fx, cloud.baseline, cloud.disparity_sigma))
    return limit / math.sqrt(max(n_effective, 1.0))


def robust_pick(cloud: OrganizedCloud, click: Click, cfg: SelectorConfig,
                block_size: int = BLOCK_SIZE, normal_radius: int | None = None) -> PickResult:
    """The improvement the 2013 notes propose: a coherent constellation of points around the click.

    1. Take the valid points in a (2r+1)² window around the pixel.
    2. Seed the clicked surface's depth from the valid points nearest the click (the pixel's
       own point if it has one), keep points within ``depth_gate`` of it (and within
       ``color_gate`` in RGB if set), so background and foreground edges drop out.
    3. Reject outliers per axis at ``mad_k`` robust sigmas (median/MAD).
    4. Fit a plane to the inliers (least squares, refit once without points beyond ``mad_k``
       robust sigmas of it) and intersect the clicked pixel's ray with it: the point lies on
       the pixel the operator clicked, with the noise of many points averaged out (a plain
       mean of the window would slide sideways where holes make the window lopsided).
    5. Support is the inlier count; σz = z²·σd/(f·B) shrunk by the square root of the number of
       independent matches (support / (1.5·block_size)², see CORRELATION).
    6. The normal, towards the camera, with its 1-σ angle (``fit_plane``), is that of the same
       surface over a wider window, ``normal_radius`` px (default NORMAL_WINDOW ×
       window_radius): the points there within ``mad_k`` predicted sigmas of the step-4 plane
       (and ``depth_gate``), refitted. A normal's error falls as 1/spread·1/√N ~ 1/radius², a
       point's only as 1/radius, and the point would blur over edges in a wide window: on the
       dashboard at the default noise the 10 px window's normal is off by a median 4°, the
       25 px window's by 1° (benchmarks/bench_picking.py, table 3).
       Where step 4 meets no plane (too few points, a line, a grazing ray) the normal is the
       reversed camera ray (CAMERA_RAY, no σ).
    A click on a red pixel is filled from its neighbours only if they surround it.
    """
    pixel = check_pixel(cloud, click.u, click.v)
    if isinstance(pixel, str):
        return rejected(pixel, click)
    iu, iv = pixel
    r = cfg.window_radius
    window = _window_points(cloud, iu, iv, r)
    if window is None:
        return rejected(f"pixel ({iu}, {iv}) is invalid (red) and has no stereo point within "
                        f"{r} px", click)
    pts, du, dv = _surface_inliers(*window, cfg)
    support = int(len(pts))
    if support < cfg.min_support:
        return rejected(f"only {support} stereo points support pixel ({iu}, {iv}) within {r} px "
                        f"and {cfg.depth_gate * 1000:.0f} mm of its surface; need "
                        f"min_support={cfg.min_support}", click)
    if not np.isfinite(cloud.xyz[iv, iu, 2]):
        quadrants = _not_surrounded(du, dv)
        if quadrants is not None:
            return rejected(f"pixel ({iu}, {iv}) is invalid (red) and at the edge of the stereo "
                            f"points around it (support in {quadrants} of 4 quadrants within "
                            f"{r} px); click on the surface itself", click)
    correlated = float(CORRELATION * block_size) ** 2
    centre, plane = _ray_plane_point(pts, cloud, float(click.u), float(click.v), cfg.mad_k,
                                     correlated)
    sigma = _sigma_z(cloud, float(centre[2]), support / correlated)
    if normal_radius is None:
        normal_radius = round(NORMAL_WINDOW * r)
    if plane is not None and normal_radius > r:
        plane = _wide_plane(cloud, iu, iv, normal_radius, plane, cfg, correlated) or plane
    if plane is None:
        normal, source, normal_sigma = camera_ray_normal(centre), CAMERA_RAY, None
    else:
        normal, source, normal_sigma = plane.normal, PLANE_FIT, plane.sigma_deg
    return PickResult(True, "", (click.u, click.v), cloud.header.stamp,
                      PointStamped(cloud.header, centre), support, sigma, click.source,
                      normal=normal, normal_source=source, normal_sigma_deg=normal_sigma)


def _window_points(cloud: OrganizedCloud, iu: int, iv: int, r: int):
    """The valid points of the (2r+1)² window around pixel (iu, iv): (xyz, rgb, squared pixel
    distance to the click, du, dv), float64; None when the window has none."""
    v0, v1 = max(iv - r, 0), min(iv + r + 1, cloud.height)
    u0, u1 = max(iu - r, 0), min(iu + r + 1, cloud.width)
    xyz = cloud.xyz[v0:v1, u0:u1].reshape(-1, 3).astype(np.float64)
    rgb = cloud.rgb[v0:v1, u0:u1].reshape(-1, 3).astype(np.float64)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    dist2 = ((uu - iu) ** 2 + (vv - iv) ** 2).reshape(-1)
    valid = np.isfinite(xyz[:, 2])
    if not valid.any():
        return None
    du = (uu.reshape(-1) - iu)[valid]
    dv = (vv.reshape(-1) - iv)[valid]
    return xyz[valid], rgb[valid], dist2[valid], du, dv


def _surface_inliers(xyz, rgb, dist2, du, dv, cfg: SelectorConfig):
    """The clicked surface's points (and their du, dv): within ``depth_gate`` (and
    ``color_gate``) of the points nearest the click, then per-axis median/MAD outliers out at
    ``mad_k`` robust sigmas (twice at most)."""
    nearest = np.argsort(dist2, kind="stable")[: min(5, len(dist2))]
    z_seed = float(np.median(xyz[nearest, 2]))
    keep = np.abs(xyz[:, 2] - z_seed) <= cfg.depth_gate
    if cfg.color_gate is not None:
        rgb_seed = np.median(rgb[nearest], axis=0)
        keep &= np.linalg.norm(rgb - rgb_seed, axis=1) <= cfg.color_gate
    pts, du, dv = xyz[keep], du[keep], dv[keep]
    for _ in range(2):
        if len(pts) < 3:
            break
        med = np.median(pts, axis=0)
        mad = np.median(np.abs(pts - med), axis=0) * 1.4826
        mad = np.maximum(mad, 1e-4)
        inl = np.all(np.abs(pts - med) <= cfg.mad_k * mad, axis=1)
        if inl.all():
            break
        pts, du, dv = pts[inl], du[inl], dv[inl]
    return pts, du, dv


def _not_surrounded(du, dv) -> int | None:
    """None when the supporting points surround a red clicked pixel (on all four sides and in
    all four quadrants), else the number of quadrants they are in.

    A red pixel is filled from its surroundings only when it sits inside the supporting
    surface, not beside it: next to an edge the neighbours may belong to another surface
    than the one under the click."""
    sides = int(np.any(du > 0)) + int(np.any(du < 0)) + int(np.any(dv > 0)) + int(
        np.any(dv < 0))
    quadrants = len({(int(np.sign(a)), int(np.sign(b))) for a, b in zip(du, dv, strict=True)
                     if a != 0 and b != 0})
    return quadrants if sides < 4 or quadrants < 4 else None


@dataclass(frozen=True, eq=False)
class PlaneFit:
    """A least-squares plane through points (see ``fit_plane``)."""

    centroid: np.ndarray          # of the points the plane was fitted to
    normal: np.ndarray            # unit, towards the camera at the origin: normal · centroid < 0
    sigma_deg: float              # 1-σ (RMS) angle between this normal and the true one, degrees
    residual_std: float           # σr (m), the points' scatter along the normal
    spread: tuple                 # (m) RMS extent of the points along the plane's two axes
    n_effective: float            # independent points among the fitted ones
    inliers: np.ndarray           # (N,) bool: the points the plane was fitted to
    singular_values: np.ndarray   # of the centred inliers, largest first


def fit_plane(pts: np.ndarray, mad_k: float = 3.0, points_per_independent: float = 1.0
              ) -> PlaneFit | None:
    """The plane through ``pts`` (N×3, in a frame whose origin is the camera) by SVD, refitted
    once without the points beyond ``mad_k`` robust sigmas of it; None for fewer than
    MIN_PLANE_POINTS points or points on a line.

    The angular uncertainty. Let c be the centroid, e1, e2 the plane's axes and n its normal
    (the SVD's right singular vectors), s1 ≥ s2 ≥ s3 the singular values of the centred
    points, and let each point be off the true plane by rᵢ (its error's component along n; to
    first order the in-plane components of the errors do not tilt the plane). Perturbing the
    scatter matrix Σ (pᵢ − c)(pᵢ − c)ᵀ gives the tilt of the normal towards eₖ

        δθₖ = Σᵢ aᵢₖ rᵢ / sₖ²,   aᵢₖ = (pᵢ − c)·eₖ,   sₖ² = Σᵢ aᵢₖ²,

    so for independent rᵢ of std σr its variance is σr² / sₖ² = σr² / (N·spreadₖ²), spreadₖ =
    sₖ/√N being the points' RMS extent along eₖ. With errors correlated in patches of
    ``points_per_independent`` points (SGBM: (CORRELATION·block)², see CORRELATION) each patch
    acts as one point: N becomes N_eff = N / points_per_independent and

        σθ² = σr²/N_eff · (1/spread₁² + 1/spread₂²)

    is the mean square of the whole angle |δθ| (both tilts: ``sigma_deg`` is its root, the RMS
    angle error; each tilt alone is σr/(spreadₖ·√N_eff)). For a square patch the two terms are
    equal and |δθ| is Rayleigh-distributed: median |δθ| = 0.83·σθ; for a long strip it is
    half-normal, 0.67·σθ. σr comes from the residuals with the degrees of freedom the fit used:
    σr² = Σ rᵢ² · N_eff / (N·(N_eff − 3)) (for independent points Σ rᵢ²/(N − 3)); with fewer
    than 4 independent points that denominator is held at N/N_eff (one degree of freedom),
    and σr at MIN_RESIDUAL_STD at least (a clean cloud's patch can sit on a few quantized
    disparities with residuals of exactly 0: its normal is not exact). Stereo's errors lie
    along the viewing rays rather than isotropically, which biases this (total least squares)
    fit by about σ²·sin·cos(incidence)/spread² rad: 0.4° for 2 mm over robust_pick's normal
    window (spread ≈ 17 mm), left out of σθ.
    tests/test_click_selector.py checks σθ against a Monte-Carlo on synthetic planes.
    """
    pts = np.asarray(pts, dtype=float)
    if len(pts) < MIN_PLANE_POINTS:
        return None
    keep = np.ones(len(pts), bool)
    for _ in range(2):
        fitted = keep
        c = pts[fitted].mean(axis=0)
        _, sv, vt = np.linalg.svd(pts[fitted] - c, full_matrices=False)
        normal = vt[-1]
        residual = (pts - c) @ normal
        scale = max(np.median(np.abs(residual[fitted])) * 1.4826, 1e-4)
        new_keep = np.abs(residual) <= mad_k * scale
        if new_keep.sum() < MIN_PLANE_POINTS or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if sv[1] < 1e-6:               # the points lie on a line: no plane
        return None
    if float(normal @ c) > 0:      # towards the camera at the origin
        normal = -normal
    n = int(fitted.sum())
    n_eff = n / max(float(points_per_independent), 1.0)
    dof = max(n_eff - 3.0, 1.0) * n / n_eff
    r_std = max(math.sqrt(float(np.sum(residual[fitted] ** 2)) / dof), MIN_RESIDUAL_STD)
    spread = (float(sv[0]) / math.sqrt(n), float(sv[1]) / math.sqrt(n))
    sigma = r_std / math.sqrt(n_eff) * math.sqrt(1.0 / spread[0] ** 2 + 1.0 / spread[1] ** 2)
    return PlaneFit(c, normal, math.degrees(sigma), r_std, spread, n_eff, fitted, sv)


def _wide_plane(cloud: OrganizedCloud, iu: int, iv: int, radius: int, near: PlaneFit,
                cfg: SelectorConfig, points_per_independent: float) -> PlaneFit | None:
    """The clicked surface's plane over the (2·radius+1)² window around pixel (iu, iv): the
    valid points within ``mad_k`` predicted sigmas of the ``near`` plane (its scatter σr and
    its tilt σθ times the in-plane distance from its centroid), at most ``depth_gate``, fitted
    again (``fit_plane``)."""
    v0, v1 = max(iv - radius, 0), min(iv + radius + 1, cloud.height)
    u0, u1 = max(iu - radius, 0), min(iu + radius + 1, cloud.width)
    pts = cloud.xyz[v0:v1, u0:u1].reshape(-1, 3).astype(np.float64)
    pts = pts[np.isfinite(pts[:, 2])]
    offset = pts - near.centroid
    height = offset @ near.normal
    rho = np.linalg.norm(offset - np.outer(height, near.normal), axis=1)
    predicted = np.sqrt(near.residual_std ** 2 + (math.radians(near.sigma_deg) * rho) ** 2)
    keep = np.abs(height) <= np.minimum(cfg.mad_k * predicted, cfg.depth_gate)
    return fit_plane(pts[keep], cfg.mad_k, points_per_independent)


def _ray_plane_point(pts: np.ndarray, cloud: OrganizedCloud, u: float, v: float,
                     mad_k: float, points_per_independent: float = 1.0
                     ) -> tuple[np.ndarray, PlaneFit | None]:
    """The clicked pixel's ray met with a robust plane through ``pts``, and that plane; the
    centroid (of all points, or of the plane's) and None if the points do not span a plane or
    the ray grazes it."""
    plane = fit_plane(pts, mad_k, points_per_independent)
    if plane is None:
        return pts.mean(axis=0), None
    k = cloud.intrinsics
    ray = np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
    c, normal = plane.centroid, plane.normal
    denom = float(normal @ ray)
    if abs(denom) < 0.2 * np.linalg.norm(ray):   # grazing (> ~78 deg): unstable intersection
        return c, None
    point = ray * float(normal @ c) / denom
    if np.linalg.norm(point - c) > 3 * max(np.ptp(pts, axis=0)):
        return c, None
    return point, plane

