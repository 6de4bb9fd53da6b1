"""Simulated stereo: two rendered cameras on the head, matched with OpenCV's semi-global
matcher into an organized, stamped XYZRGB cloud with holes where matching fails.

``StereoDepthRenderer`` is the Drake system that renders, matches and publishes; the pure parts
are beside it: the matcher (``stereo_match``), triangulation (``stereo_triangulate``) and frame
assembly (``stereo_frame``).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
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
from diagram.systems.stereo_frame import NoiseBank, StereoFrame, compute_frame, empty_frame
from diagram.systems.stereo_match import check_matcher_options, matcher_options
from diagram.types import CameraIntrinsics, freeze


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
                 pipelined: bool = False, frame_id=None) -> None:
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
        # frame_id(body index): the body's frame in the scene graph ``query_object`` comes from
        # (the render scene's, diagram/render_scene.py; by default the plant's own).
        frame_id = frame_id or plant.GetBodyFrameIdIfExists
        self._head_frame_id = frame_id(plant.GetBodyByName(head_body_name).index())
        self._X_HL = X_HeadLeft
        self._X_HR = X_HeadRight
        self._stride = cloud_stride
        self._pipelined = pipelined
        # The geometry frames that can move (every body not welded to the world): a capture
        # with none of them moved since the last render reuses that render.
        self._moving_frames = tuple(
            frame_id(BodyIndex(i)) for i in range(1, plant.num_bodies())
            if not plant.IsAnchored(plant.get_body(BodyIndex(i)))
            and plant.GetBodyFrameIdIfExists(BodyIndex(i)) is not None)
        # Constant for the system's life (drawn from config.seed), not state.
        self._noise = NoiseBank(intrinsics.height, intrinsics.width, 3, config.noise_std,
                                config.seed)
        self._executor = (concurrent.futures.ThreadPoolExecutor(max_workers=1,
                                                                thread_name_prefix="stereo")
                          if pipelined else None)

        self._query_port = self.DeclareAbstractInputPort(
            "query_object", AbstractValue.Make(_query_object_model()))
        self._gate_port = self.DeclareVectorInputPort("frame_gate", 2)
        empty = empty_frame(intrinsics, config)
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
        freeze(left, right)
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

