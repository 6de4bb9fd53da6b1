"""Click-to-point: a pixel clicked on the displayed cloud image becomes a stamped 3-D point,
robustly estimated in the very cloud that image was made from.

``robust_pick`` and ``single_pixel_pick`` are pure functions of an OrganizedCloud;
``ClickToPointSelector`` is the Drake system that keeps recent clouds by stamp and resolves
clicks from a ClickQueue (the page) or from a schedule (tests, scripts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from diagram.click_queue import ClickQueue
from diagram.config import SelectorConfig
from diagram.systems.stereo_depth import LEFT_FRAME, depth_sigma
from diagram.types import CameraIntrinsics, Click, Header, OrganizedCloud, PointStamped

STAMP_TOLERANCE = 1e-6   # s: stamps are simulation times, compared exactly up to rounding
# Neighbouring disparities share SGBM's window and its smoothness term: errors stay correlated
# over about 1.5 block widths, so a window of N points holds N / (1.5·block)² independent ones
# (calibrated with benchmarks/bench_picking.py: median |error_z| / σz ≈ 0.67 at the default
# noise, as it should be for a Gaussian σ).
CORRELATION = 1.5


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

    def to_dict(self) -> dict:
        return {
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
        }


def _reject(reason: str, click: Click) -> PickResult:
    return PickResult(False, reason, (click.u, click.v), click.image_stamp, source=click.source)


def _check_pixel(cloud: OrganizedCloud, u, v) -> tuple[int, int] | str:
    for name, value in (("u", u), ("v", v)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            return f"{name}={value!r} must be a number"
        if not math.isfinite(float(value)):
            return f"{name}={value!r} must be finite"
    iu, iv = int(round(float(u))), int(round(float(v)))
    if not (0 <= iu < cloud.width and 0 <= iv < cloud.height):
        return (f"pixel ({float(u):.1f}, {float(v):.1f}) is outside the {cloud.width}x"
                f"{cloud.height} image (u in [0, {cloud.width - 1}], v in [0, {cloud.height - 1}])")
    return iu, iv


def single_pixel_pick(cloud: OrganizedCloud, click: Click) -> PickResult:
    """The seed's pick: the one cloud point under the pixel, or a rejection if it is NaN."""
    pixel = _check_pixel(cloud, click.u, click.v)
    if isinstance(pixel, str):
        return _reject(pixel, click)
    iu, iv = pixel
    p = cloud.xyz[iv, iu]
    if not np.isfinite(p[2]):
        return _reject(f"pixel ({iu}, {iv}) has no stereo point (red)", click)
    return PickResult(True, "", (click.u, click.v), cloud.header.stamp,
                      PointStamped(cloud.header, p.astype(float)), 1,
                      _sigma_z(cloud, float(p[2]), 1), click.source)


def _sigma_z(cloud: OrganizedCloud, z: float, n_effective: float) -> float:
    limit = float(depth_sigma(z, cloud.intrinsics.fx, cloud.baseline, cloud.disparity_sigma))
    return limit / math.sqrt(max(n_effective, 1.0))


def robust_pick(cloud: OrganizedCloud, click: Click, cfg: SelectorConfig,
                block_size: int = 5) -> PickResult:
    """The seed's proposed improvement: a coherent constellation of points around the click.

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
    centre = _ray_plane_point(pts, cloud, float(click.u), float(click.v), cfg.mad_k)
    sigma = _sigma_z(cloud, float(centre[2]), support / float(CORRELATION * block_size) ** 2)
    return PickResult(True, "", (click.u, click.v), cloud.header.stamp,
                      PointStamped(cloud.header, centre), support, sigma, click.source)


def _ray_plane_point(pts: np.ndarray, cloud: OrganizedCloud, u: float, v: float,
                     mad_k: float) -> np.ndarray:
    """The clicked pixel's ray met with a robust plane through ``pts``; the centroid if the
    ray grazes the plane or the points do not span one."""
    centroid = pts.mean(axis=0)
    if len(pts) < 6:
        return centroid
    k = cloud.intrinsics
    ray = np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
    keep = np.ones(len(pts), bool)
    for _ in range(2):
        c = pts[keep].mean(axis=0)
        _, sv, vt = np.linalg.svd(pts[keep] - c, full_matrices=False)
        normal = vt[-1]
        residual = (pts - c) @ normal
        scale = max(np.median(np.abs(residual[keep])) * 1.4826, 1e-4)
        new_keep = np.abs(residual) <= mad_k * scale
        if new_keep.sum() < 6 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if sv[1] < 1e-6:               # the points lie on a line: no plane to meet
        return centroid
    denom = float(normal @ ray)
    if abs(denom) < 0.2 * np.linalg.norm(ray):   # grazing (> ~78 deg): unstable intersection
        return c
    point = ray * float(normal @ c) / denom
    if np.linalg.norm(point - c) > 3 * max(np.ptp(pts, axis=0)):
        return c
    return point


@dataclass(frozen=True, eq=False)
class _History:
    """Recent clouds by stamp (oldest first). Immutable: an update makes a new one, and a Context
    copy shares the clouds (they are read-only) instead of duplicating them."""

    clouds: tuple = ()

    def __deepcopy__(self, memo):
        return self

    def newest_stamp(self) -> float | None:
        return self.clouds[-1].header.stamp if self.clouds else None

    def find(self, stamp: float | None) -> OrganizedCloud | None:
        if not self.clouds:
            return None
        if stamp is None:
            return self.clouds[-1]
        for cloud in reversed(self.clouds):
            if abs(cloud.header.stamp - stamp) <= STAMP_TOLERANCE:
                return cloud
        return None


@dataclass(frozen=True)
class _Status:
    seq: int = 0
    picked: PointStamped = field(default_factory=lambda: PointStamped(
        Header(-1.0, LEFT_FRAME), np.zeros(3), 0))
    last: PickResult | None = None
    num_accepted: int = 0
    num_rejected: int = 0
    next_scheduled: int = 0


class ClickToPointSelector(LeafSystem):
    """Resolves clicks on the cloud image into stamped 3-D points.

    .. pydrake_system::

        name: ClickToPointSelector
        input_ports:
        - point_cloud
        output_ports:
        - picked_point
        - status

    Every ``config.period`` seconds an unrestricted update (1) files the input cloud by its
    stamp, keeping ``config.history`` seconds, (2) resolves the scheduled clicks that are due,
    and (3) drains the ClickQueue. A click carries the stamp of the image the operator saw; it
    is resolved in that cloud (not the newest one), so the point has that cloud's stamp and frame
    and nobody has to click twice. ``picked_point`` is the latest accepted PointStamped (``seq``
    counts accepted picks; 0 = none yet). ``status`` is a dict: the last PickResult and counts.
    """

    def __init__(self, *, config: SelectorConfig, click_queue: ClickQueue | None = None,
                 scheduled_clicks=(), block_size: int = 5) -> None:
        super().__init__()
        if config.window_radius < 0 or config.min_support < 1 or config.depth_gate <= 0:
            raise ValueError(
                f"window_radius={config.window_radius!r} must be >= 0, min_support="
                f"{config.min_support!r} >= 1, depth_gate={config.depth_gate!r} > 0")
        self._cfg = config
        self._queue = click_queue
        self._schedule = tuple(sorted(((float(t), c) for t, c in scheduled_clicks),
                                      key=lambda tc: tc[0]))
        self._block = block_size
        self._cloud_port = self.DeclareAbstractInputPort(
            "point_cloud", AbstractValue.Make(_placeholder_cloud()))
        self._history = self.DeclareAbstractState(AbstractValue.Make(_History()))
        self._status = self.DeclareAbstractState(AbstractValue.Make(_Status()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0, self._update)
        self._picked_port = self.DeclareAbstractOutputPort(
            "picked_point", lambda: AbstractValue.Make(_Status().picked),
            lambda ctx, out: out.set_value(self._get_status(ctx).picked),
            {self.abstract_state_ticket(self._status)})
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(dict()), self._calc_status,
            {self.abstract_state_ticket(self._status)})

    def point_cloud_input_port(self):
        return self._cloud_port

    def picked_point_output_port(self):
        return self._picked_port

    def status_output_port(self):
        return self._status_port

    def _get_status(self, context) -> _Status:
        return context.get_abstract_state(self._status).get_value()

    def _calc_status(self, context, out) -> None:
        st = self._get_status(context)
        out.set_value({"last_pick": st.last.to_dict() if st.last else None,
                       "seq": st.seq, "accepted": st.num_accepted, "rejected": st.num_rejected})

    def resolve(self, history: _History, click: Click) -> PickResult:
        """Looks the click's image up by stamp and picks in that cloud."""
        if click.image_stamp is not None:
            stamp = click.image_stamp
            if isinstance(stamp, bool) or not isinstance(stamp, (int, float)) or not math.isfinite(
                    float(stamp)):
                return _reject(f"stamp={stamp!r} must be a finite number of seconds", click)
        cloud = history.find(click.image_stamp)
        if cloud is None:
            if not history.clouds:
                return _reject("no stereo cloud has arrived yet", click)
            oldest, newest = history.clouds[0].header.stamp, history.clouds[-1].header.stamp
            return _reject(f"no cloud stamped {click.image_stamp:.3f} s: clouds kept cover "
                           f"[{oldest:.3f}, {newest:.3f}] s (history={self._cfg.history} s)",
                           click)
        return robust_pick(cloud, click, self._cfg, self._block)

    def _update(self, context, state) -> None:
        history = context.get_abstract_state(self._history).get_value()
        status = self._get_status(context)
        cloud = self._cloud_port.Eval(context)
        newest = history.newest_stamp()
        if cloud.header.stamp >= 0 and (newest is None or cloud.header.stamp > newest + 1e-9):
            horizon = cloud.header.stamp - self._cfg.history
            kept = tuple(c for c in history.clouds if c.header.stamp >= horizon - 1e-9)
            history = _History(kept + (cloud,))
            state.get_mutable_abstract_state(self._history).set_value(history)

        now = context.get_time()
        results = []
        n = status.next_scheduled
        while n < len(self._schedule) and self._schedule[n][0] <= now + 1e-9:
            results.append((self.resolve(history, self._schedule[n][1]), None))
            n += 1
        if self._queue is not None:
            for ticket in self._queue.drain():
                results.append((self.resolve(history, ticket.click), ticket))
        if not results and n == status.next_scheduled:
            return
        seq, picked, acc, rej, last = (status.seq, status.picked, status.num_accepted,
                                       status.num_rejected, status.last)
        for result, ticket in results:
            if result.accepted:
                seq += 1
                acc += 1
                picked = PointStamped(result.point.header, result.point.point, seq)
                result = PickResult(True, "", result.pixel, result.image_stamp, picked,
                                    result.support, result.uncertainty, result.source)
            else:
                rej += 1
            last = result
            if ticket is not None:
                ticket.resolve(result.to_dict())
        state.get_mutable_abstract_state(self._status).set_value(
            _Status(seq=seq, picked=picked, last=last, num_accepted=acc, num_rejected=rej,
                    next_scheduled=n))


def _placeholder_cloud() -> OrganizedCloud:
    k = CameraIntrinsics(1, 1, 1.0, 1.0, 0.0, 0.0)
    return OrganizedCloud(Header(-1.0, LEFT_FRAME), np.full((1, 1, 3), np.nan, np.float32),
                          np.zeros((1, 1, 3), np.uint8), k)
