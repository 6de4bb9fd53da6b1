"""FoxgloveRecorder: the run as Foxglove channels, into an MCAP file (``--record-mcap``) and/or
live over the Foxglove SDK's WebSocket server (``--foxglove``), log time = simulated time.

The channels (RecordingConfig sets the rates and budgets; README, Recordings):

| topic | schema | when |
|---|---|---|
| /stereo/left, /stereo/cloud_image | foxglove.CompressedImage (JPEG or PNG) | each stereo frame |
| /stereo/calibration | foxglove.CameraCalibration | each stereo frame |
| /stereo/points | foxglove.PointCloud (xyz + rgba, the cloud's frame, a budget) | each frame |
| /stereo/disparity | foxglove.RawImage 32FC1 (the whole cloud, losslessly) | each frame |
| /tf | foxglove.FrameTransforms (every edge of the transform store) | tf_rate |
| /picks | JSON (PickResult.to_dict()) | every selector outcome, once, in order |
| /picks/point | foxglove.Point3InFrame | every accepted pick |
| /goal, /goal/pregrasp | foxglove.PoseInFrame (the palm's frame at them, in pelvis) | status |
| /reach/status, /hand/status, /contact | JSON (ReachStatus, HandStatus, ArmContactStats) | status |
| /scene | foxglove.SceneUpdate (the newest shape fit, the planned path) | status |
"""

from __future__ import annotations

import dataclasses
import json
import time
import weakref
from pathlib import Path

import foxglove
import numpy as np
from foxglove import channels as fc
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from diagram.config import Config, RecordingConfig
from diagram.scene import FRAME_TREE
from diagram.systems import foxglove_messages as msg
from diagram.systems.click_pick import PickResult
from diagram.systems.click_selector import SelectorStatus
from diagram.systems.contact_monitor import ArmContactStats
from diagram.systems.stereo_frame import LEFT_FRAME
from diagram.systems.transform_buffer import TransformBuffer
from diagram.types import CameraIntrinsics, HandStatus, Header, OrganizedCloud, ReachStatus

PELVIS = "pelvis"
COMPRESSIONS = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
METADATA_NAME = "pickreach"          # the MCAP metadata record with the run's config
LOOPBACK = ("127.0.0.1", "localhost", "::1")
# The JSON channels: their schema's name and the fields it lists (for Foxglove's plot paths).
JSON_TOPICS = {
    "/picks": ("pickreach.Pick", [f.name for f in dataclasses.fields(PickResult)]
               + ["frame", "stamp"]),
    "/reach/status": ("pickreach.ReachStatus", [f.name for f in dataclasses.fields(ReachStatus)]),
    "/hand/status": ("pickreach.HandStatus", [f.name for f in dataclasses.fields(HandStatus)]),
    "/contact": ("pickreach.ArmContactStats",
                 [f.name for f in dataclasses.fields(ArmContactStats)] + ["hand_force"]),
}
TOPICS = ("/stereo/left", "/stereo/cloud_image", "/stereo/calibration", "/stereo/points",
          "/stereo/disparity", "/tf", "/picks", "/picks/point", "/goal", "/goal/pregrasp",
          "/reach/status", "/hand/status", "/contact", "/scene")

_OPEN: weakref.WeakSet = weakref.WeakSet()      # recorders with a file or a server open


def check_recording_config(cfg: RecordingConfig) -> None:
    """ValueError naming the value and what is allowed."""
    if cfg.image_format not in msg.IMAGE_FORMATS:
        raise ValueError(f"recording.image_format={cfg.image_format!r} must be one of "
                         f"{', '.join(msg.IMAGE_FORMATS)}")
    if cfg.compression not in COMPRESSIONS:
        raise ValueError(f"recording.compression={cfg.compression!r} must be one of "
                         f"{', '.join(COMPRESSIONS)}")
    for name in ("tf_rate", "poll_period", "status_period"):
        if not getattr(cfg, name) > 0:
            raise ValueError(f"recording.{name}={getattr(cfg, name)!r} must be positive")
    if not cfg.cloud_max_points >= 1:
        raise ValueError(f"recording.cloud_max_points={cfg.cloud_max_points!r} must be >= 1")
    if not 1 <= cfg.jpeg_quality <= 100:
        raise ValueError(f"recording.jpeg_quality={cfg.jpeg_quality!r} must be in 1..100")


def recording_notices(cfg: RecordingConfig) -> list[str]:
    """What a run should say at start-up (a warning for a live view off this machine)."""
    lines = []
    if cfg.path:
        lines.append(f"recording the run to {cfg.path} (MCAP: open it in Foxglove with "
                     f"docs/foxglove_layout.json)")
    if cfg.live and cfg.host not in LOOPBACK:
        lines.append(f"WARNING: the live Foxglove view listens on {cfg.host}:{cfg.port}, not "
                     f"only on this machine: anyone on that network can see the cameras, the "
                     f"cloud and the picks")
    return lines


class _Sinks:
    """The Foxglove context, its MCAP writer and WebSocket server, and the channels: the one
    resource outside the Context, opened by the first publish and closed by ``close``."""

    def __init__(self, cfg: RecordingConfig, run_config: dict | None,
                 disparity_metadata: dict) -> None:
        self.context = foxglove.Context()
        self.writer = self.server = None
        ctx = self.context
        self.channels = {
            "/stereo/left": fc.CompressedImageChannel("/stereo/left", context=ctx),
            "/stereo/cloud_image": fc.CompressedImageChannel("/stereo/cloud_image", context=ctx),
            "/stereo/calibration": fc.CameraCalibrationChannel("/stereo/calibration",
                                                               context=ctx),
            "/stereo/points": fc.PointCloudChannel("/stereo/points", context=ctx),
            "/tf": fc.FrameTransformsChannel("/tf", context=ctx),
            "/picks/point": fc.Point3InFrameChannel("/picks/point", context=ctx),
            "/goal": fc.PoseInFrameChannel("/goal", context=ctx),
            "/goal/pregrasp": fc.PoseInFrameChannel("/goal/pregrasp", context=ctx),
            "/scene": fc.SceneUpdateChannel("/scene", context=ctx),
        }
        if cfg.disparity:
            self.channels["/stereo/disparity"] = fc.RawImageChannel(
                "/stereo/disparity", context=ctx, metadata=disparity_metadata)
        for topic, (name, fields) in JSON_TOPICS.items():
            self.channels[topic] = foxglove.Channel(
                topic, message_encoding="json", context=ctx, schema=foxglove.Schema(
                    name=name, encoding="jsonschema", data=json.dumps(
                        {"title": name, "type": "object",
                         "properties": {f: {} for f in fields}}).encode()))
        try:
            if cfg.path:
                Path(cfg.path).parent.mkdir(parents=True, exist_ok=True)
                self.writer = foxglove.open_mcap(
                    cfg.path, allow_overwrite=True, context=ctx,
                    writer_options=MCAPWriteOptions(compression=COMPRESSIONS[cfg.compression],
                                                    profile="pickreach",
                                                    compression_threads=0))
                if run_config is not None:
                    self.writer.write_metadata(METADATA_NAME,
                                               {"config": json.dumps(run_config)})
            if cfg.live:
                self.server = foxglove.start_server(name="pickreach", host=cfg.host,
                                                    port=cfg.port, context=ctx)
        except BaseException:
            self.close()
            raise

    def log(self, topic: str, message, t: float) -> None:
        self.channels[topic].log(message, log_time=msg.nanoseconds(t))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.server is not None:
            self.server.stop()
            self.server = None


class FoxgloveRecorder(LeafSystem):
    """Logs the diagram's data on Foxglove channels (the table in this module's docstring).

    .. pydrake_system::

        name: FoxgloveRecorder
        input_ports:
        - point_cloud (optional)
        - cloud_image (optional)
        - left_image (optional)
        - transforms (optional)
        - selector_status (optional)
        - reach_status (optional)
        - hand_status (optional)
        - contact_stats (optional)

    Every write is a publish event; the file and the server are opened by the first one (the
    initialization publish). The discrete state holds the stamp of the last stereo frame and
    the seq of the last pick logged: a periodic publish every ``poll_period`` logs a newer
    frame and ``SelectorStatus.since(seq)``, and a periodic unrestricted update at the same
    ticks, computed from the same Context, stores what that publish saw (as PickPublisher),
    so each frame and each pick is logged once. /tf and the status channels are periodic
    publishes at their rates. ``close()`` finalizes the file (its summary and index) and stops
    the server.
    """

    def __init__(self, *, config: RecordingConfig, intrinsics: CameraIntrinsics,
                 baseline: float, disparity_sigma: float, tf_edges: list[tuple[str, str]],
                 run_config: dict | None = None) -> None:
        super().__init__()
        check_recording_config(config)
        self._cfg = config
        self._k = intrinsics
        self._edges = list(tf_edges)
        self._run_config = run_config
        self._disparity_metadata = {"baseline": repr(float(baseline)),
                                    "disparity_sigma": repr(float(disparity_sigma)),
                                    "fx": repr(intrinsics.fx), "fy": repr(intrinsics.fy),
                                    "cx": repr(intrinsics.cx), "cy": repr(intrinsics.cy)}
        self._sinks: _Sinks | None = None
        self._closed = False
        # Diagnostics, not state: this thread's CPU seconds in the publish events, by job.
        self.cpu_seconds = {"frames": 0.0, "tf": 0.0, "status": 0.0}
        w, h = intrinsics.width, intrinsics.height
        empty = OrganizedCloud(Header(-1.0, LEFT_FRAME), np.full((1, 1, 3), np.nan, np.float32),
                               np.zeros((1, 1, 3), np.uint8), intrinsics)
        self._cloud_port = self.DeclareAbstractInputPort("point_cloud", AbstractValue.Make(empty))
        self._cloud_image_port = self.DeclareAbstractInputPort(
            "cloud_image", AbstractValue.Make(ImageRgba8U(w, h)))
        self._left_port = self.DeclareAbstractInputPort(
            "left_image", AbstractValue.Make(ImageRgba8U(w, h)))
        self._transforms_port = self.DeclareAbstractInputPort(
            "transforms", AbstractValue.Make(TransformBuffer()))
        self._selector_port = self.DeclareAbstractInputPort(
            "selector_status", AbstractValue.Make(SelectorStatus()))
        self._reach_port = self.DeclareAbstractInputPort(
            "reach_status", AbstractValue.Make(ReachStatus()))
        self._hand_port = self.DeclareAbstractInputPort(
            "hand_status", AbstractValue.Make(HandStatus()))
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_stats", AbstractValue.Make(ArmContactStats()))
        self._logged = self.DeclareDiscreteState(np.array([-1.0, 0.0]))   # [stamp, pick seq]
        self.DeclareInitializationPublishEvent(self._open_event)
        self.DeclarePeriodicPublishEvent(config.poll_period, 0.0, self._publish_new)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.poll_period, 0.0, self._update)
        self.DeclarePeriodicPublishEvent(1.0 / config.tf_rate, 0.0, self._publish_tf)
        self.DeclarePeriodicPublishEvent(config.status_period, 0.0, self._publish_status)

    # ------------------------------------------------------------------ ports
    def point_cloud_input_port(self):
        return self._cloud_port

    def cloud_image_input_port(self):
        return self._cloud_image_port

    def left_image_input_port(self):
        return self._left_port

    def transforms_input_port(self):
        return self._transforms_port

    def selector_status_input_port(self):
        return self._selector_port

    def reach_status_input_port(self):
        return self._reach_port

    def hand_status_input_port(self):
        return self._hand_port

    def contact_stats_input_port(self):
        return self._contact_port

    # ------------------------------------------------------------------ the sinks
    @property
    def live_port(self) -> int | None:
        """The live server's port once it listens (None without one)."""
        server = self._sinks.server if self._sinks is not None else None
        return server.port if server is not None else None

    @property
    def live_url(self) -> str | None:
        port = self.live_port
        return f"ws://{self._cfg.host}:{port}" if port is not None else None

    def logged(self, context) -> tuple[float, int]:
        stamp, seq = context.get_discrete_state(self._logged).get_value()
        return float(stamp), int(seq)

    def close(self) -> None:
        """Finalizes the MCAP file and stops the live server (idempotent); nothing is logged
        after."""
        self._closed = True
        if self._sinks is not None:
            self._sinks.close()
            self._sinks = None
        _OPEN.discard(self)

    def _open(self) -> _Sinks | None:
        if self._sinks is None and not self._closed:
            self._sinks = _Sinks(self._cfg, self._run_config, self._disparity_metadata)
            _OPEN.add(self)
        return self._sinks

    def _optional(self, port, context):
        return port.Eval(context) if port.HasValue(context) else None

    # ------------------------------------------------------------------ events
    def _open_event(self, context):
        return EventStatus.Succeeded() if self._open() is not None else \
            EventStatus.DidNothing()

    def _publish_new(self, context):
        sinks = self._open()
        if sinks is None:
            return EventStatus.DidNothing()
        stamp, seq = self.logged(context)
        did = False
        cloud = self._optional(self._cloud_port, context)
        if cloud is not None and cloud.header.stamp >= 0 and cloud.header.stamp > stamp:
            cpu0 = time.thread_time()
            self._log_frame(sinks, context, cloud)
            self.cpu_seconds["frames"] += time.thread_time() - cpu0
            did = True
        status = self._optional(self._selector_port, context)
        if status is not None:
            for result in status.since(seq):
                self._log_pick(sinks, result, context.get_time())
                did = True
        return EventStatus.Succeeded() if did else EventStatus.DidNothing()

    def _update(self, context, state):
        cloud = self._optional(self._cloud_port, context)
        status = self._optional(self._selector_port, context)
        old = self.logged(context)
        now = (max(old[0], cloud.header.stamp) if cloud is not None else old[0],
               status.seq if status is not None else old[1])
        if now == old:
            return EventStatus.DidNothing()
        state.get_mutable_discrete_state(self._logged).set_value(np.array(now, float))
        return EventStatus.Succeeded()

    def _log_frame(self, sinks: _Sinks, context, cloud: OrganizedCloud) -> None:
        t, frame = cloud.header.stamp, cloud.header.frame_id
        cfg = self._cfg
        for topic, port in (("/stereo/left", self._left_port),
                            ("/stereo/cloud_image", self._cloud_image_port)):
            image = self._optional(port, context)
            if image is not None:
                sinks.log(topic, msg.compressed_image(image.data, t, frame, cfg.image_format,
                                                      cfg.jpeg_quality), t)
        sinks.log("/stereo/calibration", msg.camera_calibration(cloud.intrinsics, t, frame), t)
        sinks.log("/stereo/points", msg.point_cloud(cloud, cfg.cloud_max_points), t)
        if "/stereo/disparity" in sinks.channels and cloud.disparity is not None:
            sinks.log("/stereo/disparity", msg.disparity_image(cloud), t)

    def _log_pick(self, sinks: _Sinks, result, t: float) -> None:
        sinks.log("/picks", msg.pick_json(result), t)
        if result.accepted and result.point is not None:
            p = result.point
            sinks.log("/picks/point", msg.point_in_frame(p.point, p.header.stamp,
                                                         p.header.frame_id), t)

    def _publish_tf(self, context):
        sinks = self._open()
        buffer = self._optional(self._transforms_port, context)
        if sinks is None or buffer is None:
            return EventStatus.DidNothing()
        edges = [e for e in self._edges if buffer.has_frame(e[1])]
        if not edges:
            return EventStatus.DidNothing()
        t = context.get_time()
        cpu0 = time.thread_time()
        sinks.log("/tf", msg.frame_transforms(buffer, t, edges), t)
        self.cpu_seconds["tf"] += time.thread_time() - cpu0
        return EventStatus.Succeeded()

    def _publish_status(self, context):
        sinks = self._open()
        if sinks is None:
            return EventStatus.DidNothing()
        t = context.get_time()
        cpu0 = time.thread_time()
        rs = self._optional(self._reach_port, context)
        if rs is not None:
            sinks.log("/reach/status", msg.reach_status_json(rs), t)
            if rs.goal_pelvis is not None:
                sinks.log("/goal", msg.pose_in_frame(rs.goal_pelvis, rs.normal_pelvis,
                                                     rs.palm_x_pelvis, t, PELVIS), t)
            if rs.pregrasp_pelvis is not None:
                sinks.log("/goal/pregrasp", msg.pose_in_frame(
                    rs.pregrasp_pelvis, rs.normal_pelvis, rs.palm_x_pelvis, t, PELVIS), t)
        hs = self._optional(self._hand_port, context)
        if hs is not None:
            sinks.log("/hand/status", msg.hand_status_json(hs), t)
        stats = self._optional(self._contact_port, context)
        if stats is not None:
            sinks.log("/contact", msg.contact_json(stats, rs), t)
        self._log_scene(sinks, context, rs, t)
        self.cpu_seconds["status"] += time.thread_time() - cpu0
        return EventStatus.Succeeded()

    def _log_scene(self, sinks: _Sinks, context, rs, t: float) -> None:
        status = self._optional(self._selector_port, context)
        fitted = next((r for r in reversed(status.recent) if r.fit), None) if status else None
        fit = (msg.fit_entity(fitted.fit, fitted.image_stamp, fitted.point.header.frame_id
                              if fitted.point is not None else LEFT_FRAME)
               if fitted is not None else None)
        path = msg.path_entity(rs.path if rs is not None else None, t)
        sinks.log("/scene", msg.scene_update(
            [fit, path], t, [i for i, e in (("fit", fit), ("planned_path", path))
                             if e is None]), t)


def close_all() -> None:
    """Finalizes every recording still open in this process (the examples' ``finally``)."""
    for recorder in list(_OPEN):
        recorder.close()


def add_recording(builder, config: Config, systems: dict) -> FoxgloveRecorder | None:
    """Adds the recorder ("recorder") when config.recording asks for a file or the live view,
    wired to what ``systems`` holds; None otherwise."""
    cfg = config.recording
    if not (cfg.path or cfg.live):
        return None
    stereo, transforms = systems.get("stereo"), systems.get("transforms")
    k = stereo.intrinsics if stereo is not None else CameraIntrinsics(1, 1, 1.0, 1.0, 0.0, 0.0)
    edges = [(parent, child) for child, (parent, _) in FRAME_TREE.items()]
    recorder = builder.AddNamedSystem("recorder", FoxgloveRecorder(
        config=cfg, intrinsics=k, baseline=config.stereo.baseline,
        disparity_sigma=config.stereo.disparity_sigma, tf_edges=edges,
        run_config=config.to_dict()))
    if stereo is not None:
        builder.Connect(stereo.point_cloud_output_port(), recorder.point_cloud_input_port())
        builder.Connect(stereo.cloud_image_output_port(), recorder.cloud_image_input_port())
        builder.Connect(stereo.left_image_output_port(), recorder.left_image_input_port())
    if transforms is not None:
        builder.Connect(transforms.transforms_output_port(), recorder.transforms_input_port())
    for name, out, port in (
            ("selector", "status_output_port", recorder.selector_status_input_port()),
            ("reach", "status_output_port", recorder.reach_status_input_port()),
            ("hand", "status_output_port", recorder.hand_status_input_port()),
            ("contact_monitor", "stats_output_port", recorder.contact_stats_input_port())):
        if name in systems:
            builder.Connect(getattr(systems[name], out)(), port)
    systems["recorder"] = recorder
    return recorder
