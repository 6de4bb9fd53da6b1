"""Click-to-point: a pixel clicked on the displayed cloud image becomes a stamped 3-D point,
robustly estimated in the very cloud that image was made from.

``robust_pick`` and ``single_pixel_pick`` are pure functions of an OrganizedCloud;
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
from diagram.config import SelectorConfig
from diagram.systems.stereo_depth import LEFT_FRAME, cloud_from_disparity, depth_sigma
from diagram.types import CameraIntrinsics, Click, Header, OrganizedCloud, PointStamped

# A click's image stamp matches a kept cloud's capture stamp within this (s): far below any
# stereo period, far above the rounding of a stamp that went through JSON or a text field.
STAMP_TOLERANCE = 1e-3
RECENT_RESULTS = 256      # results kept in the status: more than a full ClickQueue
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
    seq: int = 0                         # the selector's number for this click (1, 2, ...)
    click_index: int | None = None       # the ClickQueue's number, None for scheduled clicks

    def to_dict(self) -> dict:
        return {
            "seq": self.seq,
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
    # Pixel k spans [k - 0.5, k + 0.5): floor(x + 0.5), not round(), which rounds half to even.
    iu, iv = math.floor(float(u) + 0.5), math.floor(float(v) + 0.5)
    if not (0 <= iu < cloud.width and 0 <= iv < cloud.height):
        return (f"pixel ({float(u):.1f}, {float(v):.1f}) is outside the {cloud.width}x"
                f"{cloud.height} image (u in [0, {cloud.width - 1}], v in [0, {cloud.height - 1}])")
    return iu, iv


def single_pixel_pick(cloud: OrganizedCloud, click: Click) -> PickResult:
    """The 2013 notes' pick: the one cloud point under the pixel, or a rejection if it is NaN."""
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
    """What the selector's ``status`` port carries: the counts, the latest accepted point and
    the most recent results (every resolved click, oldest first, numbered by ``seq``) so that
    a log or a page that looks less often than clicks arrive still sees every one."""

    seq: int = 0                          # clicks resolved so far (accepted or not)
    num_accepted: int = 0
    num_rejected: int = 0
    picked: PointStamped = field(default_factory=lambda: PointStamped(
        Header(-1.0, LEFT_FRAME), np.zeros(3), 0))
    recent: tuple = ()                    # the last RECENT_RESULTS PickResults
    clicks_taken: int = 0                 # ClickQueue number of the last click taken
    next_scheduled: int = 0               # index of the next scheduled click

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

    ``picked_point`` is the latest accepted PointStamped (``seq`` counts accepted picks; 0 =
    none yet). ``status`` is a SelectorStatus: counts and the recent results, each numbered.
    See docs/architecture.md.
    """

    def __init__(self, *, config: SelectorConfig, click_queue: ClickQueue | None = None,
                 scheduled_clicks=(), block_size: int = 5) -> None:
        super().__init__()
        if config.window_radius < 0 or config.min_support < 1 or config.depth_gate <= 0:
            raise ValueError(
                f"window_radius={config.window_radius!r} must be >= 0, min_support="
                f"{config.min_support!r} >= 1, depth_gate={config.depth_gate!r} > 0")
        if not config.period > 0:
            raise ValueError(f"period={config.period!r} must be positive")
        self._cfg = config
        self._queue = click_queue
        self._schedule = tuple(sorted(((float(t), c) for t, c in scheduled_clicks),
                                      key=lambda tc: tc[0]))
        self._block = block_size
        self._cloud_port = self.DeclareAbstractInputPort(
            "point_cloud", AbstractValue.Make(_placeholder_cloud()))
        self._history = self.DeclareAbstractState(AbstractValue.Make(_History()))
        self._status = self.DeclareAbstractState(AbstractValue.Make(SelectorStatus()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)
        if click_queue is not None:
            # After every step, so a ticket is answered in the step its click was taken in.
            self.DeclarePerStepPublishEvent(self._answer_tickets)
            self.DeclareForcedPublishEvent(self._answer_tickets)
        self._picked_port = self.DeclareAbstractOutputPort(
            "picked_point", lambda: AbstractValue.Make(SelectorStatus().picked),
            lambda ctx, out: out.set_value(self._get_status(ctx).picked),
            {self.abstract_state_ticket(self._status)})
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(SelectorStatus()),
            lambda ctx, out: out.set_value(self._get_status(ctx)),
            {self.abstract_state_ticket(self._status)})

    def point_cloud_input_port(self):
        return self._cloud_port

    def picked_point_output_port(self):
        return self._picked_port

    def status_output_port(self):
        return self._status_port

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
        return robust_pick(cloud, click, self._cfg, self._block)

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
        seq, picked = status.seq, status.picked
        acc, rej = status.num_accepted, status.num_rejected
        results, restored = [], {}
        for click, index in due:
            result = self.resolve(history, click, restored)
            seq += 1
            if result.accepted:
                acc += 1
                picked = PointStamped(result.point.header, result.point.point, acc)
                result = dataclasses.replace(result, point=picked)
            else:
                rej += 1
            results.append(dataclasses.replace(result, seq=seq, click_index=index))
        recent = (status.recent + tuple(results))[-RECENT_RESULTS:]
        state.get_mutable_abstract_state(self._status).set_value(SelectorStatus(
            seq=seq, num_accepted=acc, num_rejected=rej, picked=picked, recent=recent,
            clicks_taken=taken, next_scheduled=n))
        return EventStatus.Succeeded()

    def _answer_tickets(self, context):
        status = self._get_status(context)
        first = self._queue.first_index()
        if first is None or first > status.clicks_taken:
            return EventStatus.DidNothing()
        results = {r.click_index: r.to_dict() for r in status.recent
                   if r.click_index is not None}
        self._queue.commit(status.clicks_taken, results)
        return EventStatus.Succeeded()


def _placeholder_cloud() -> OrganizedCloud:
    k = CameraIntrinsics(1, 1, 1.0, 1.0, 0.0, 0.0)
    return OrganizedCloud(Header(-1.0, LEFT_FRAME), np.full((1, 1, 3), np.nan, np.float32),
                          np.zeros((1, 1, 3), np.uint8), k)
