"""Click-to-point: a pixel clicked on the displayed cloud image becomes a stamped 3-D point,
robustly estimated in the very cloud that image was made from.

``robust_pick`` and ``single_pixel_pick`` are pure functions of an OrganizedCloud (a pick
carries the surface normal too: ``fit_plane``'s, or the reversed camera ray);
``ClickToPointSelector`` is the Drake system that keeps recent clouds by stamp and resolves
clicks from a ClickQueue (the page) or from a schedule (tests, scripts).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.click_queue import ClickQueue
from diagram.config import GraspConfig, SelectorConfig
from diagram.systems import shape_fit
from diagram.systems.stereo_frame import LEFT_FRAME
from diagram.systems.stereo_triangulate import cloud_from_disparity, depth_sigma
from diagram.systems.transform_store import TransformBuffer, TransformError
from diagram.types import (
    CLICK_MODES,
    ApproachTarget,
    CameraIntrinsics,
    Click,
    Header,
    OperatorCommand,
    OrganizedCloud,
    PointStamped,
)
from models import geometry as model

# A click's image stamp matches a kept cloud's capture stamp within this (s): far below any
# stereo period, far above the rounding of a stamp that went through JSON or a text field.
STAMP_TOLERANCE = 1e-3
RECENT_RESULTS = 256      # results kept in the status: more than a full ClickQueue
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
PELVIS = "pelvis"
# The shifter ball's approach directions (GraspConfig.handle_from), in pelvis: the palm comes
# down onto its top, or from the driver's side (behind it).
HANDLE_DIRECTIONS = {"above": np.array([0.0, 0.0, 1.0]), "driver": np.array([-1.0, 0.0, 0.0])}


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


def _reject(reason: str, click: Click) -> PickResult:
    return PickResult(False, reason, (click.u, click.v), click.image_stamp, source=click.source)


def _check_pixel(cloud: OrganizedCloud, u, v) -> tuple[int, int] | str:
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


def goal_result(click: Click, buffer: TransformBuffer | None, now: float) -> PickResult:
    """A goal given as a point and a normal in a named frame at a stamp (``click.extra["goal"]``:
    frame, stamp or None for the latest transforms, point, normal), checked as a pick's point
    is: finite, a non-zero normal, the frame known to the transforms at that stamp (what the
    reach looks up; None: their latest common time, ``now`` for a static chain). Accepted, it
    becomes the goal as a pick does; mode "goal"."""
    goal = click.extra["goal"]

    def reject(reason: str) -> PickResult:
        return dataclasses.replace(_reject(f"goal rejected: {reason}", click), mode="goal")

    p = np.asarray(goal.get("point", ()), dtype=float).reshape(-1)
    n = np.asarray(goal.get("normal", ()), dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return reject(f"point={p.tolist()} must be 3 finite coordinates (m)")
    if n.shape != (3,) or not np.all(np.isfinite(n)) or not float(np.linalg.norm(n)) > 1e-9:
        return reject(f"normal={n.tolist()} must be a finite non-zero 3-vector")
    frame, stamp = goal.get("frame"), goal.get("stamp")
    if buffer is None:
        return reject("no transforms to resolve it with")
    try:
        if stamp is None:
            stamp = buffer.latest_common_time(PELVIS, str(frame))
            stamp = now if stamp is None else stamp
        buffer.lookup(PELVIS, str(frame), stamp)
    except TransformError as e:
        return reject(str(e))
    return PickResult(True, "", (click.u, click.v), stamp, PointStamped(
        Header(float(stamp), str(frame)), p), 0, None, click.source,
        normal=n / float(np.linalg.norm(n)), normal_source="given", mode="goal")


def single_pixel_pick(cloud: OrganizedCloud, click: Click) -> PickResult:
    """The 2013 notes' pick: the one cloud point under the pixel, or a rejection if it is NaN."""
    pixel = _check_pixel(cloud, click.u, click.v)
    if isinstance(pixel, str):
        return _reject(pixel, click)
    iu, iv = pixel
    p = cloud.xyz[iv, iu]
    if not np.isfinite(p[2]):
        return _reject(f"pixel ({iu}, {iv}) has no stereo point (red)", click)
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
                block_size: int = 5, normal_radius: int | None = None) -> PickResult:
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
    pixel = _check_pixel(cloud, click.u, click.v)
    if isinstance(pixel, str):
        return _reject(pixel, click)
    iu, iv = pixel
    r = cfg.window_radius
    v0, v1 = max(iv - r, 0), min(iv + r + 1, cloud.height)
    u0, u1 = max(iu - r, 0), min(iu + r + 1, cloud.width)
    xyz = cloud.xyz[v0:v1, u0:u1].reshape(-1, 3).astype(np.float64)
    rgb = cloud.rgb[v0:v1, u0:u1].reshape(-1, 3).astype(np.float64)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    dist2 = ((uu - iu) ** 2 + (vv - iv) ** 2).reshape(-1)
    valid = np.isfinite(xyz[:, 2])
    if not valid.any():
        return _reject(f"pixel ({iu}, {iv}) is invalid (red) and has no stereo point within "
                       f"{r} px", click)
    xyz, rgb, dist2 = xyz[valid], rgb[valid], dist2[valid]
    du = (uu.reshape(-1) - iu)[valid]
    dv = (vv.reshape(-1) - iv)[valid]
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
    support = int(len(pts))
    if support < cfg.min_support:
        return _reject(f"only {support} stereo points support pixel ({iu}, {iv}) within {r} px "
                       f"and {cfg.depth_gate * 1000:.0f} mm of its surface; need "
                       f"min_support={cfg.min_support}", click)
    if not np.isfinite(cloud.xyz[iv, iu, 2]):
        # A red pixel is filled from its surroundings only when it sits inside the supporting
        # surface (points on all four sides), not beside it: next to an edge the neighbours
        # may belong to another surface than the one under the click.
        sides = int(np.any(du > 0)) + int(np.any(du < 0)) + int(np.any(dv > 0)) + int(
            np.any(dv < 0))
        quadrants = len({(int(np.sign(a)), int(np.sign(b))) for a, b in zip(du, dv, strict=True)
                         if a != 0 and b != 0})
        if sides < 4 or quadrants < 4:
            return _reject(f"pixel ({iu}, {iv}) is invalid (red) and at the edge of the stereo "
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


@dataclass(frozen=True, eq=False)
class _Kept:
    """A cloud as the history keeps it: its disparity instead of its xyz when it has one
    (3 of the 12 bytes a pixel's xyz takes), triangulated again, exactly, when looked up."""

    cloud: OrganizedCloud

    @staticmethod
    def of(cloud: OrganizedCloud) -> _Kept:
        if cloud.disparity is None:
            return _Kept(cloud)
        return _Kept(dataclasses.replace(cloud, xyz=_NO_XYZ))

    @property
    def stamp(self) -> float:
        return self.cloud.header.stamp

    def restore(self) -> OrganizedCloud:
        c = self.cloud
        if c.disparity is None:
            return c
        return cloud_from_disparity(c.header, c.disparity, c.rgb, c.intrinsics, c.baseline,
                                    c.disparity_sigma)

    def nbytes(self) -> int:
        c = self.cloud
        return c.xyz.nbytes + c.rgb.nbytes + (c.disparity.nbytes if c.disparity is not None
                                              else 0)


_NO_XYZ = np.empty((0, 0, 3), np.float32)


@dataclass(frozen=True, eq=False)
class _History:
    """Recent clouds by stamp (oldest first). Immutable: an update makes a new one, and a Context
    copy shares the clouds (they are read-only) instead of duplicating them."""

    clouds: tuple = ()          # of _Kept

    def __deepcopy__(self, memo):
        return self

    def newest_stamp(self) -> float | None:
        return self.clouds[-1].stamp if self.clouds else None

    def find(self, stamp: float | None, restored: dict | None = None) -> OrganizedCloud | None:
        """The cloud captured at ``stamp`` (within STAMP_TOLERANCE), the newest for None.
        ``restored`` memoises the triangulation over several lookups (one update's clicks)."""
        if not self.clouds:
            return None
        best = self.clouds[-1] if stamp is None else min(
            self.clouds, key=lambda c: abs(c.stamp - stamp))
        if stamp is not None and abs(best.stamp - stamp) > STAMP_TOLERANCE:
            return None
        if restored is None:
            return best.restore()
        if id(best) not in restored:
            restored[id(best)] = best.restore()
        return restored[id(best)]

    def nbytes(self) -> int:
        return sum(c.nbytes() for c in self.clouds)


@dataclass(frozen=True, eq=False)
class SelectorStatus:
    """What the selector's ``status`` port carries: the counts, the latest accepted point (and
    its ApproachTarget) and the most recent results (every resolved click, oldest first,
    numbered by ``seq``) so that a log or a page that looks less often than clicks arrive
    still sees every one."""

    seq: int = 0                          # clicks resolved so far (accepted or not)
    num_accepted: int = 0
    num_rejected: int = 0
    picked: PointStamped = field(default_factory=lambda: PointStamped(
        Header(-1.0, LEFT_FRAME), np.zeros(3), 0))
    recent: tuple = ()                    # the last RECENT_RESULTS PickResults
    clicks_taken: int = 0                 # ClickQueue number of the last click taken
    next_scheduled: int = 0               # index of the next scheduled click
    # The latest accepted pick with its normal (same seq, header and point as ``picked``).
    approach: ApproachTarget = field(default_factory=lambda: _no_approach(0.08))
    command: OperatorCommand = field(default_factory=lambda: OperatorCommand("stop", 0))
    command_answers: tuple = ()           # (queue number, answer dict) of recent commands
    seeds: tuple = ()                     # wheel-mode seeds pooled: (time, stamp, frame, xyz)
    # The newest preview (Click.preview): what executing it would make the goal (seq = the
    # preview's own number, 1, 2, ...; 0 = none yet), and its result as the page shows it.
    preview: ApproachTarget = field(default_factory=lambda: _no_approach(0.08))
    preview_result: PickResult | None = None
    num_previews: int = 0

    def __deepcopy__(self, memo):
        return self

    @property
    def last(self) -> PickResult | None:
        return self.recent[-1] if self.recent else None

    def since(self, seq: int) -> tuple[PickResult, ...]:
        """The results numbered above ``seq`` that are still kept, oldest first."""
        return tuple(r for r in self.recent if r.seq > seq)

    def to_dict(self) -> dict:
        return {"seq": self.seq, "accepted": self.num_accepted, "rejected": self.num_rejected,
                "last_pick": self.last.to_dict() if self.last else None}


class ClickToPointSelector(LeafSystem):
    """Resolves clicks on the cloud image into stamped 3-D points.

    .. pydrake_system::

        name: ClickToPointSelector
        input_ports:
        - point_cloud
        output_ports:
        - picked_point
        - approach_target
        - operator_command
        - preview_target
        - status

    Every ``config.period`` seconds an unrestricted update (1) files the input cloud by its
    stamp, keeping ``config.history`` seconds, (2) resolves the scheduled clicks that are due,
    and (3) resolves the clicks that arrived in the ClickQueue since the last update. A click
    carries the stamp of the image the operator saw; it is resolved in that cloud (not the
    newest one), so the point has that cloud's stamp and frame and nobody has to click twice.

    The update only reads the queue (clicks are numbered; the number of the last one taken is
    in the Context), so computing it twice, or on a cloned Context, loses no click. A per-step
    publish event answers the tickets of the clicks that the committed state has taken and
    lets them leave the queue. Both are also forced events (``CalcForcedUnrestrictedUpdate``,
    ``ForcedPublish``), so a test can fire them directly.

    ``picked_point`` is the latest accepted PointStamped (``seq`` is the pick's number, the
    same as its result's and its goal's; 0 = none yet). ``approach_target`` is the same pick
    as an ApproachTarget: the same header
    (the cloud's frame and stamp), point and seq, with the surface normal towards the camera
    (``normal_source`` "plane fit" with ``normal_sigma_deg``, or "camera ray") and
    ``standoff`` (the constructor's). ``status`` is a SelectorStatus: counts and the recent
    results, each numbered. ``preview_target``: the newest preview click (``Click.preview``)
    as the ApproachTarget executing it would give, numbered by previews (the reach never takes
    it; the PreviewCheck system checks it). See docs/architecture.md.
    """

    def __init__(self, *, config: SelectorConfig, click_queue: ClickQueue | None = None,
                 scheduled_clicks=(), block_size: int = 5, standoff: float = 0.08,
                 normal_radius: int | None = None, grasp: GraspConfig | None = None) -> None:
        super().__init__()
        self._grasp_cfg = grasp or GraspConfig()
        if self._grasp_cfg.handle_from not in HANDLE_DIRECTIONS:
            raise ValueError(f"handle_from={self._grasp_cfg.handle_from!r} must be one of "
                             f"{sorted(HANDLE_DIRECTIONS)}")
        if config.window_radius < 0 or config.min_support < 1 or config.depth_gate <= 0:
            raise ValueError(
                f"window_radius={config.window_radius!r} must be >= 0, min_support="
                f"{config.min_support!r} >= 1, depth_gate={config.depth_gate!r} > 0")
        if not config.period > 0:
            raise ValueError(f"period={config.period!r} must be positive")
        if isinstance(standoff, bool) or not isinstance(standoff, (int, float)) or not (
                math.isfinite(standoff) and standoff >= 0):
            raise ValueError(f"standoff={standoff!r} must be a finite distance >= 0 (m)")
        self._standoff = float(standoff)
        self._normal_radius = normal_radius
        initial = SelectorStatus(approach=_no_approach(self._standoff),
                                 preview=_no_approach(self._standoff))
        self._cfg = config
        self._queue = click_queue
        self._schedule = tuple(sorted(((float(t), c) for t, c in scheduled_clicks),
                                      key=lambda tc: tc[0]))
        self._block = block_size
        self._cloud_port = self.DeclareAbstractInputPort(
            "point_cloud", AbstractValue.Make(_placeholder_cloud()))
        # Optional: pooled wheel seeds from older clouds are moved into the newest cloud's frame
        # through it, and the handle's approach direction ("above") is a pelvis direction.
        self._transforms_port = self.DeclareAbstractInputPort(
            "transforms", AbstractValue.Make(TransformBuffer()))
        self._history = self.DeclareAbstractState(AbstractValue.Make(_History()))
        self._status = self.DeclareAbstractState(AbstractValue.Make(initial))
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)
        if click_queue is not None:
            # After every step, so a ticket is answered in the step its click was taken in.
            self.DeclarePerStepPublishEvent(self._answer_tickets)
            self.DeclareForcedPublishEvent(self._answer_tickets)
        self._picked_port = self.DeclareAbstractOutputPort(
            "picked_point", lambda: AbstractValue.Make(initial.picked),
            lambda ctx, out: out.set_value(self._get_status(ctx).picked),
            {self.abstract_state_ticket(self._status)})
        self._approach_port = self.DeclareAbstractOutputPort(
            "approach_target", lambda: AbstractValue.Make(initial.approach),
            lambda ctx, out: out.set_value(self._get_status(ctx).approach),
            {self.abstract_state_ticket(self._status)})
        self._command_port = self.DeclareAbstractOutputPort(
            "operator_command", lambda: AbstractValue.Make(initial.command),
            lambda ctx, out: out.set_value(self._get_status(ctx).command),
            {self.abstract_state_ticket(self._status)})
        self._preview_port = self.DeclareAbstractOutputPort(
            "preview_target", lambda: AbstractValue.Make(initial.preview),
            lambda ctx, out: out.set_value(self._get_status(ctx).preview),
            {self.abstract_state_ticket(self._status)})
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(initial),
            lambda ctx, out: out.set_value(self._get_status(ctx)),
            {self.abstract_state_ticket(self._status)})

    def point_cloud_input_port(self):
        return self._cloud_port

    def transforms_input_port(self):
        return self._transforms_port

    def operator_command_output_port(self):
        return self._command_port

    def picked_point_output_port(self):
        return self._picked_port

    def approach_target_output_port(self):
        return self._approach_port

    def preview_target_output_port(self):
        return self._preview_port

    def status_output_port(self):
        return self._status_port

    @property
    def standoff(self) -> float:
        return self._standoff

    def history_nbytes(self, context) -> int:
        """Bytes of the clouds the selector keeps (for the memory benchmark)."""
        return context.get_abstract_state(self._history).get_value().nbytes()

    def _get_status(self, context) -> SelectorStatus:
        return context.get_abstract_state(self._status).get_value()

    def resolve(self, history: _History, click: Click, restored: dict | None = None
                ) -> PickResult:
        """Looks the click's image up by stamp and picks in that cloud."""
        if click.image_stamp is not None:
            stamp = click.image_stamp
            if isinstance(stamp, bool) or not isinstance(stamp, (int, float)) or not math.isfinite(
                    float(stamp)):
                return _reject(f"stamp={stamp!r} must be a finite number of seconds", click)
        cloud = history.find(click.image_stamp, restored)
        if cloud is None:
            if not history.clouds:
                return _reject("no stereo cloud has arrived yet", click)
            oldest, newest = history.clouds[0].stamp, history.clouds[-1].stamp
            return _reject(f"no cloud stamped {click.image_stamp:.4f} s (within "
                           f"{STAMP_TOLERANCE * 1000:g} ms): clouds kept cover [{oldest:.4f}, "
                           f"{newest:.4f}] s (history={self._cfg.history} s)", click)
        return robust_pick(cloud, click, self._cfg, self._block, self._normal_radius)

    def _cloud_of(self, history: _History, result: PickResult, restored: dict) -> OrganizedCloud:
        return history.find(result.image_stamp, restored)

    def resolve_grasp(self, cloud: OrganizedCloud, click: Click, result: PickResult,
                      seeds: tuple, buffer: TransformBuffer | None, now: float
                      ) -> tuple[PickResult, tuple]:
        """A wheel or handle click: the shape fitted around its robust pick (and, for the
        wheel, the seeds pooled from earlier wheel clicks within pool_window), and the grasp it
        gives, or the pick rejected with the fit's reason. Returns (result, seeds to keep)."""
        gc = self._grasp_cfg
        header = cloud.header
        seed = result.point.point
        if click.mode == "wheel":
            pooled = [sd for sd in seeds if now - sd[0] <= gc.pool_window + 1e-9]
            pooled = pooled[-(gc.max_seeds - 1):] if gc.max_seeds > 1 else []
            moved = []
            for _, stamp, frame, xyz in pooled:
                if frame == header.frame_id and abs(stamp - header.stamp) <= STAMP_TOLERANCE:
                    moved.append(xyz)
                    continue
                if buffer is None:
                    continue
                try:
                    X = buffer.lookup(header.frame_id, PELVIS, header.stamp) @ buffer.lookup(
                        PELVIS, frame, stamp)
                except TransformError:
                    continue
                moved.append(X @ xyz)
            all_seeds = np.array([seed, *moved])
            R, r = model.WHEEL_RIM_RADIUS, model.WHEEL_TUBE_RADIUS
            radius = 2 * (R + r) + gc.roi_margin
        else:
            all_seeds = seed[None]
            R = r = model.SHIFTER_HANDLE_RADIUS
            radius = 2 * R + gc.roi_margin
        pts, normals = shape_fit.region_of_interest(cloud, all_seeds, radius, gc.pixel_stride,
                                                    gc.normal_radius)
        common = dict(iterations=gc.ransac_iterations, inlier_distance=gc.inlier_distance,
                      seed_distance=gc.seed_distance, min_inliers=gc.min_inliers,
                      max_residual=gc.max_residual, radius_tolerance=gc.radius_tolerance,
                      max_clutter=gc.max_clutter, rng_seed=gc.seed)
        if click.mode == "wheel":
            fit = shape_fit.fit_torus(pts, normals, all_seeds, R, r, **common)
        else:
            fit = shape_fit.fit_sphere(pts, normals, seed, R, **common)
        if not fit.accepted:
            return dataclasses.replace(result, accepted=False, mode=click.mode,
                                       fit=fit.to_dict(),
                                       reason=f"{click.mode} fit rejected: {fit.reason}"), seeds
        if click.mode == "wheel":
            point, normal, palm_x = shape_fit.torus_grasp(fit, seed)
            seeds = tuple(sd for sd in seeds if now - sd[0] <= gc.pool_window + 1e-9)[
                -(gc.max_seeds - 1):] + ((now, header.stamp, header.frame_id, seed),)
            if gc.max_seeds <= 1:
                seeds = ()
        else:
            direction = -fit.center / np.linalg.norm(fit.center)     # towards the camera
            if buffer is not None:
                try:
                    R_CP = buffer.lookup(header.frame_id, PELVIS, header.stamp).rotation()
                    direction = R_CP @ HANDLE_DIRECTIONS[gc.handle_from]
                except TransformError:
                    pass
            point, normal = shape_fit.sphere_grasp(fit, direction)
            palm_x, seeds = None, ()
        grasp = ApproachTarget(header, point, normal, f"{fit.shape} fit", None, self._standoff,
                               0, grasp=click.mode, palm_x=palm_x, fit=fit.to_dict())
        return dataclasses.replace(result, mode=click.mode, fit=fit.to_dict(), grasp=grasp,
                                   point=PointStamped(header, point), normal=grasp.normal,
                                   normal_source=grasp.normal_source,
                                   normal_sigma_deg=None), seeds

    def _update(self, context, state):
        history = context.get_abstract_state(self._history).get_value()
        status = self._get_status(context)
        cloud = self._cloud_port.Eval(context)
        newest = history.newest_stamp()
        changed = False
        if cloud.header.stamp >= 0 and (newest is None
                                        or cloud.header.stamp > newest + STAMP_TOLERANCE):
            horizon = cloud.header.stamp - self._cfg.history - STAMP_TOLERANCE
            history = _History(tuple(c for c in history.clouds if c.stamp >= horizon)
                               + (_Kept.of(cloud),))
            state.get_mutable_abstract_state(self._history).set_value(history)
            changed = True

        now = context.get_time()
        due: list[tuple[Click, int | None]] = []
        n = status.next_scheduled
        while n < len(self._schedule) and self._schedule[n][0] <= now + STAMP_TOLERANCE:
            due.append((self._schedule[n][1], None))
            n += 1
        taken = status.clicks_taken
        if self._queue is not None:
            for index, click in self._queue.pending(taken):
                due.append((click, index))
                taken = index
        if not due:
            return EventStatus.Succeeded() if changed else EventStatus.DidNothing()
        seq, picked, approach = status.seq, status.picked, status.approach
        acc, rej = status.num_accepted, status.num_rejected
        command, answers = status.command, list(status.command_answers)
        seeds = status.seeds
        preview, preview_result = status.preview, status.preview_result
        num_previews = status.num_previews
        buffer = (self._transforms_port.Eval(context)
                  if self._transforms_port.HasValue(context) else None)
        results, restored = [], {}
        for click, index in due:
            if isinstance(click, OperatorCommand):
                # Stop and undo take the clicks' door, in order; the integrator acts on them.
                if click.kind in OperatorCommand.KINDS:
                    command = OperatorCommand(click.kind, command.seq + 1, click.source)
                    answer = {"accepted": True, "command": click.kind, "seq": command.seq,
                              "reason": ""}
                else:
                    answer = {"accepted": False, "command": click.kind, "seq": None,
                              "reason": f"unknown command {click.kind!r}; known: "
                                        f"{', '.join(OperatorCommand.KINDS)}"}
                if index is not None:
                    answers.append((index, answer))
                continue
            result, kept_seeds = self._resolve_click(history, click, restored, seeds, buffer,
                                                     now)
            if getattr(click, "preview", False):
                # The same resolution as executing it, but no goal, no pick number, no seed.
                num_previews += 1
                target = (self._target_of(result, num_previews) if result.accepted
                          else dataclasses.replace(preview, seq=num_previews))
                preview = target
                preview_result = dataclasses.replace(
                    result, seq=0, click_index=index,
                    normal=target.normal if result.accepted else result.normal)
                if index is not None:
                    answers.append((index, {**preview_result.to_dict(), "preview": True,
                                            "preview_seq": num_previews}))
                continue
            seeds = kept_seeds
            seq += 1
            if result.accepted:
                acc += 1
                # One click, one number: the goal made of pick #seq is goal seq #seq.
                approach = self._target_of(result, seq)
                picked = PointStamped(approach.header, approach.point, seq)
                # The normal as the port carries it (ApproachTarget normalizes it again).
                result = dataclasses.replace(result, point=picked, normal=approach.normal)
            else:
                rej += 1
            results.append(dataclasses.replace(result, seq=seq, click_index=index))
        recent = (status.recent + tuple(results))[-RECENT_RESULTS:]
        state.get_mutable_abstract_state(self._status).set_value(SelectorStatus(
            seq=seq, num_accepted=acc, num_rejected=rej, picked=picked, recent=recent,
            clicks_taken=taken, next_scheduled=n, approach=approach, command=command,
            command_answers=tuple(answers[-16:]), seeds=seeds, preview=preview,
            preview_result=preview_result, num_previews=num_previews))
        return EventStatus.Succeeded()

    def _resolve_click(self, history: _History, click: Click, restored: dict, seeds: tuple,
                       buffer, now: float) -> tuple[PickResult, tuple]:
        """One click's result (the robust pick, then for a grasp mode the fit) and the wheel
        seeds to keep if it is executed."""
        if "goal" in click.extra:           # a goal given as a point (PICKREACH_GOAL_IN)
            return goal_result(click, buffer, now), seeds
        mode = getattr(click, "mode", "point")
        if mode not in CLICK_MODES:
            return _reject(f"mode={mode!r} must be one of {', '.join(CLICK_MODES)}",
                           click), seeds
        result = self.resolve(history, click, restored)
        if result.accepted and mode != "point":
            return self.resolve_grasp(self._cloud_of(history, result, restored), click, result,
                                      seeds, buffer, now)
        return dataclasses.replace(result, mode=mode), seeds

    def _target_of(self, result: PickResult, seq: int) -> ApproachTarget:
        """The ApproachTarget an accepted result makes, numbered ``seq``."""
        if result.grasp is not None:
            return dataclasses.replace(result.grasp, seq=seq)
        return ApproachTarget(result.point.header, result.point.point, result.normal,
                              result.normal_source, result.normal_sigma_deg, self._standoff, seq)

    def _answer_tickets(self, context):
        status = self._get_status(context)
        first = self._queue.first_index()
        if first is None or first > status.clicks_taken:
            return EventStatus.DidNothing()
        results = {r.click_index: r.to_dict() for r in status.recent
                   if r.click_index is not None}
        results.update(status.command_answers)
        self._queue.commit(status.clicks_taken, results)
        return EventStatus.Succeeded()


def _no_approach(standoff: float) -> ApproachTarget:
    """The approach_target before the first accepted pick (seq 0, stamp -1, the camera's -z)."""
    return ApproachTarget(Header(-1.0, LEFT_FRAME), np.zeros(3), np.array([0.0, 0.0, -1.0]),
                          CAMERA_RAY, None, standoff, 0)


def _placeholder_cloud() -> OrganizedCloud:
    k = CameraIntrinsics(1, 1, 1.0, 1.0, 0.0, 0.0)
    return OrganizedCloud(Header(-1.0, LEFT_FRAME), np.full((1, 1, 3), np.nan, np.float32),
                          np.zeros((1, 1, 3), np.uint8), k)
