"""The bridge from the diagram to the pick page: a LeafSystem whose periodic publish reads its
input ports and hands the page server what the page shows (``page_status`` says what that is),
and the hover probe that answers "what would a click here pick" from the selector's own kept
clouds (``HoverProbe``)."""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Mapping

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from diagram.config import STAMP_TOLERANCE
from diagram.systems.click_selector import robust_pick
from diagram.systems.transform_store import TransformError
from diagram.types import Click

CAMERA_FRAME = "left_camera_optical_frame"
BASE_FRAME = "pelvis"
RATE_WINDOW = 2.0     # wall seconds over which the page's achieved rates are measured
OUTCOMES_KEPT = 16    # the goal outcomes of the last picks, for the page's markers
PUBLISH_PERIOD = 0.05  # s of simulated time between publishes
POSES_KEPT = 200      # camera poses of recent frames, by stamp (for the probe)

# Input ports by name: the system and the output port they come from (BuiltDiagram.systems).
SOURCES = {
    "point_cloud": ("stereo", "point_cloud_output_port"),
    "cloud_image": ("stereo", "cloud_image_output_port"),
    "left_image": ("stereo", "left_image_output_port"),
    "X_WC": ("stereo", "camera_pose_output_port"),
    "stereo_stats": ("stereo", "stats_output_port"),
    "selector_status": ("selector", "status_output_port"),
    "kept_clouds": ("selector", "kept_clouds_output_port"),
    "preview_verdict": ("preview_check", "verdict_output_port"),
    "reach_status": ("reach", "status_output_port"),
    "transforms": ("transforms", "transforms_output_port"),
    "hand_status": ("hand", "status_output_port"),
}


def goal_outcome(rs, seq: int) -> dict | None:
    """What the reach made of the goal of pick ``seq`` (an accepted pick): "taken", "refused"
    (with the reach's own reason), "checking", or None if it has not looked at it yet. The
    selector's outcome (the pick accepted) and this one are two outcomes of one click."""
    if rs is None or seq <= 0:
        return None
    refused_seq = getattr(rs, "refused_seq", None)
    if refused_seq is not None:
        if refused_seq == seq:
            return {"seq": seq, "outcome": "refused", "reason": rs.refused_reason}
    elif rs.rejected and rs.goal_seq == seq:
        return {"seq": seq, "outcome": "refused", "reason": rs.reason}
    if rs.checking == seq:
        return {"seq": seq, "outcome": "checking", "reason": "checking it can be reached"}
    if rs.goal_seq == seq and rs.goal_pelvis is not None:
        return {"seq": seq, "outcome": "taken", "reason": ""}
    return None


def status_of(values: Mapping, *, sim_time: float, config, intrinsics=None,
              realtime: bool = False, rates: dict | None = None) -> dict:
    """What the page's /api/status shows, from the port values by name (SOURCES; absent ones
    are left out) and the Config."""
    out: dict = {"sim_time": sim_time, "cloud_path": config.meshcat.cloud_path,
                 "history": config.selector.history}
    if rates is not None:
        out["rates"] = rates
    if values.get("stereo_stats") is not None:
        out["stereo"] = values["stereo_stats"].to_dict() | {"realtime": realtime}
    if intrinsics is not None:
        k = intrinsics
        out["camera"] = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
                         "height": k.height, "frame": CAMERA_FRAME}
    sel = values.get("selector_status")
    if sel is not None:
        # With the click's queue number: a page whose preview POST was answered "queued"
        # (the simulation slower than the server's click_timeout) finds its resolution here.
        out["preview"] = (sel.preview_result.to_dict() | {
            "preview": True, "preview_seq": sel.num_previews,
            "click_index": sel.preview_result.click_index}
            if sel.preview_result is not None else None)
    if values.get("preview_verdict") is not None:
        out["preview_verdict"] = values["preview_verdict"].to_dict()
    rs = values.get("reach_status")
    if rs is not None:
        out["arm"] = arm_of(rs, config)
        out["goal"] = rs.goal_pelvis
        out["goal_frame"] = BASE_FRAME
        out["goal_stamp"] = rs.goal_stamp
        out["hand_error"] = rs.palm_error     # the controlled point to the picked point
        # The goal in the camera frame as the frames stood at the goal's stamp (the pick's).
        buffer = values.get("transforms")
        if rs.goal_pelvis is not None and rs.goal_stamp is not None and buffer is not None:
            try:
                X = buffer.lookup(CAMERA_FRAME, BASE_FRAME, rs.goal_stamp)
                out["goal_camera"] = X.multiply(np.asarray(rs.goal_pelvis, float))
                out["goal_camera_frame"] = CAMERA_FRAME
            except TransformError:
                pass
    if values.get("hand_status") is not None:
        out["hand"] = values["hand_status"].to_dict()
    return out


def arm_of(rs, config) -> dict:
    """The arm as the page shows it: what an operator reads, then the internals."""
    arm = {k: getattr(rs, k) for k in (
        "mode", "phase", "approach", "reason", "control_mode", "anti_windup", "goal_seq",
        "active_seq", "rejected", "arrived", "blocked", "goal_time", "approach_angle_deg",
        "contact_angle_deg", "contact_force", "pregrasp_time", "contact_time",
        "palm_error", "normal_pelvis", "pregrasp_pelvis", "grasp", "palm_x_pelvis",
        "checking")}
    # The reach's own outcome of the last goal message it refused, apart from the state.
    arm["refused_seq"] = getattr(rs, "refused_seq", rs.goal_seq if rs.rejected else 0)
    arm["refused_reason"] = getattr(rs, "refused_reason", rs.reason if rs.rejected else "")
    arm["arrive_tolerance"] = config.reach.arrive_tolerance
    # Collision awareness: the least arm-obstacle distance now and over the goal, what the
    # damper acts on, and the way planned around a local minimum (if one was needed).
    arm["min_clearance"] = rs.min_clearance
    arm["goal_min_clearance"] = rs.goal_min_clearance
    arm["safety_distance"] = config.reach.safety_distance
    arm["repelled"] = list(rs.repelled)
    arm["path"] = ({k: rs.path[k] for k in ("found", "waypoints", "seconds", "reason")}
                   if rs.path else None)
    return arm


class HoverProbe:
    """What a click at (u, v) on the image stamped ``stamp`` would pick: ``robust_pick`` (the
    selector's function and settings) in the selector's kept cloud of that stamp, the point and
    normal also in pelvis. Fed from the simulation thread (``add``, ``set_clouds``), asked from
    the server's (``probe``): it reads and swaps immutable snapshots only."""

    def __init__(self, selector_config, block_size: int, standoff: float) -> None:
        self._config, self._block_size, self._standoff = selector_config, block_size, standoff
        self._clouds = None                  # the selector's kept clouds (immutable)
        self._poses: tuple = ()              # ((stamp, X_WC, X_pelvis_camera), ...)
        self._restored: tuple | None = None  # (stamp, OrganizedCloud): the last probed

    def set_clouds(self, clouds) -> None:
        if not (hasattr(clouds, "find") and hasattr(clouds, "clouds")):
            raise TypeError(f"clouds must be the selector's kept clouds (find, clouds), got "
                            f"{type(clouds).__name__}")
        self._clouds = clouds

    def add(self, stamp: float, clouds, X_WC, X_pelvis_camera) -> list | None:
        """Files the camera's poses (RigidTransform or 4x4) of the frame stamped ``stamp`` and
        the kept clouds (None: unchanged); returns X_WC row-major 3x4 (the page's) or None."""
        X_W, X_P = _pose_matrix("X_WC", X_WC), _pose_matrix("X_pelvis_camera", X_pelvis_camera)
        if clouds is not None:
            self.set_clouds(clouds)
        horizon = stamp - self._config.history - STAMP_TOLERANCE
        self._poses = tuple(p for p in self._poses[-POSES_KEPT:] if p[0] >= horizon
                            and abs(p[0] - stamp) > STAMP_TOLERANCE) + ((stamp, X_W, X_P),)
        return None if X_W is None else [float(f"{x:.6g}") for x in X_W[:3].ravel()]

    def probe(self, u: float, v: float, stamp: float) -> dict:
        """The answer of GET /api/probe; ``available`` False (with a reason) for a stamp not
        kept; ValueError for a pixel outside the image."""
        kept, restored = self._clouds, self._restored
        stamps = [c.stamp for c in kept.clouds] if kept is not None else []
        if restored is not None and abs(restored[0] - stamp) <= STAMP_TOLERANCE:
            cloud = restored[1]
        else:
            cloud = kept.find(stamp) if kept is not None else None
            if cloud is not None:
                self._restored = (cloud.header.stamp, cloud)
        if cloud is None:  # an answer, not an error: the page may ask about any frame it shows
            reason = ("no stereo cloud is kept for probing yet" if not stamps else
                      f"no cloud stamped {stamp!r} is kept by the selector: the {len(stamps)} "
                      f"kept cover [{stamps[0]!r}, {stamps[-1]!r}] s")
            return {"u": u, "v": v, "stamp": stamp, "available": False, "accepted": False,
                    "reason": reason}
        w, h = cloud.width, cloud.height
        if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            raise ValueError(f"pixel (u={u!r}, v={v!r}) is outside the {w}x{h} image: u must "
                             f"be in [-0.5, {w - 0.5}), v in [-0.5, {h - 0.5})")
        result = robust_pick(cloud, Click(u, v, image_stamp=stamp, source="probe"),
                             self._config, self._block_size)
        at, X_WC, X_PC = min(self._poses, key=lambda p: abs(p[0] - cloud.header.stamp),
                             default=(math.inf, None, None))
        if abs(at - cloud.header.stamp) > STAMP_TOLERANCE:
            X_WC = X_PC = None
        iu, iv = math.floor(u + 0.5), math.floor(v + 0.5)
        out: dict = {"u": u, "v": v, "stamp": cloud.header.stamp, "available": True,
                     "pixel": [iu, iv], "stereo_here": bool(np.isfinite(cloud.xyz[iv, iu, 2])),
                     "accepted": result.accepted, "reason": result.reason,
                     "frame": cloud.header.frame_id, "point": None, "depth": None,
                     "uncertainty": result.uncertainty, "support": result.support,
                     "normal": None, "normal_source": result.normal_source,
                     "normal_sigma_deg": result.normal_sigma_deg, "standoff": self._standoff,
                     "pelvis_frame": BASE_FRAME, "point_pelvis": None, "normal_pelvis": None,
                     "X_WC": X_WC, "X_pelvis_camera": X_PC}
        if result.accepted:
            p = np.asarray(result.point.point, dtype=float)
            n = np.asarray(result.normal, dtype=float)
            out.update(point=p, depth=float(p[2]), normal=n / np.linalg.norm(n))
            if X_PC is not None:
                out["point_pelvis"] = X_PC[:3, :3] @ p + X_PC[:3, 3]
                out["normal_pelvis"] = X_PC[:3, :3] @ out["normal"]
        return out


def _pose_matrix(name: str, X) -> np.ndarray | None:
    """A 4x4 float copy of a RigidTransform (or 4x4 array), or None."""
    if X is None:
        return None
    as_matrix = getattr(X, "GetAsMatrix4", None)
    matrix = np.array(as_matrix() if callable(as_matrix) else X, dtype=float)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name} must be a RigidTransform or a finite 4x4 array, got shape "
                         f"{matrix.shape}")
    return matrix


def jsonable(value: object, _depth: int = 0) -> object:
    """A JSON-safe deep copy: numpy scalars and arrays become numbers and lists, non-finite
    floats become null, objects with ``to_dict`` are expanded, anything else becomes its str."""
    if _depth > 32 or value is None or isinstance(value, (bool, str, int)):
        return value if _depth <= 32 else str(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (np.generic, np.ndarray)):
        return jsonable(value.tolist(), _depth + 1)
    if isinstance(value, Mapping):
        return {str(k): jsonable(v, _depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, _depth + 1) for v in value]
    to_dict = getattr(value, "to_dict", None)
    return jsonable(to_dict(), _depth + 1) if callable(to_dict) else str(value)


def port_values(built, context) -> dict:
    """The SOURCES' values in a built diagram's root ``context`` (tests, the terminal)."""
    out = {}
    for name, (system_name, port_name) in SOURCES.items():
        system = built.systems.get(system_name)
        port = getattr(system, port_name, None) if system is not None else None
        if port is not None and name not in ("cloud_image", "left_image", "kept_clouds"):
            out[name] = port().Eval(system.GetMyContextFromRoot(context))
    return out


def page_status(built, context, rates: dict | None = None) -> dict:
    """What the page's /api/status shows for a built diagram's root ``context``."""
    stereo = built.systems.get("stereo")
    return status_of(port_values(built, context), sim_time=context.get_time(),
                     config=built.config, intrinsics=stereo.intrinsics if stereo else None,
                     realtime="stereo.frame_gate" in built.systems, rates=rates)


class PagePublisher(LeafSystem):
    """Hands the page server what the page shows, in a periodic publish.

    .. pydrake_system::

        name: PagePublisher
        input_ports:
        - point_cloud (optional)
        - cloud_image (optional)
        - left_image (optional)
        - X_WC (optional)
        - stereo_stats (optional)
        - selector_status (optional)
        - kept_clouds (optional)
        - preview_verdict (optional)
        - reach_status (optional)
        - transforms (optional)
        - hand_status (optional)

    Every ``period`` s: a new stereo frame (the cloud image, the left image, the camera's pose
    in world and in pelvis at its stamp, and the selector's kept clouds, shared: the hover
    probe picks in the selector's own history), the pick results not yet handed over (in
    order), and the status (``status_of``) with what the reach made of each accepted pick's
    goal and the achieved stereo rate and realtime factor over the last RATE_WINDOW wall
    seconds. The sink is a PickServer (``publish_frame``, ``publish_picks``,
    ``publish_status``); what was handed over is the sink's, so the publisher only remembers
    what it has handed (members, not state: nothing in the diagram depends on it).
    """

    def __init__(self, *, sink, config, port_models: Mapping[str, AbstractValue],
                 intrinsics=None, realtime: bool = False,
                 period: float = PUBLISH_PERIOD) -> None:
        super().__init__()
        unknown = sorted(set(port_models) - set(SOURCES))
        if unknown:
            raise ValueError(f"unknown input port {unknown[0]!r}; the ports are "
                             f"{', '.join(SOURCES)}")
        if not period > 0:
            raise ValueError(f"period={period!r} must be positive")
        self._sink, self._config = sink, config
        self._intrinsics, self._realtime = intrinsics, realtime
        self._ports = {name: self.DeclareAbstractInputPort(name, model)
                       for name, model in port_models.items()}
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)
        self._frame_stamp: float | None = None
        self._pick_seq = 0
        self._frames = 0
        self._samples: collections.deque = collections.deque()  # (wall, sim, frames)
        self._outcomes: collections.OrderedDict[int, dict] = collections.OrderedDict()
        self.cpu_seconds = 0.0   # thread CPU time spent in the publishes (benchmarks)

    @staticmethod
    def AddToBuilder(builder, *, sink, systems: Mapping, config,
                     period: float = PUBLISH_PERIOD) -> PagePublisher:
        """Adds the publisher as "page", connected to every source in ``systems`` it finds."""
        sources = {}
        for name, (system_name, port_name) in SOURCES.items():
            system = systems.get(system_name)
            if system is None:
                continue
            sources[name] = getattr(system, port_name)()
        stereo = systems.get("stereo")
        publisher = builder.AddNamedSystem("page", PagePublisher(
            sink=sink, config=config, period=period,
            port_models={name: port.Allocate() for name, port in sources.items()},
            intrinsics=stereo.intrinsics if stereo is not None else None,
            realtime="stereo.frame_gate" in systems))
        for name, port in sources.items():
            builder.Connect(port, publisher.GetInputPort(name))
        return publisher

    def _value(self, context, name: str):
        port = self._ports.get(name)
        return port.Eval(context) if port is not None and port.HasValue(context) else None

    def rates(self, sim_time: float, wall: float | None = None) -> dict:
        """``stereo_hz`` frames per wall second, ``stereo_hz_sim`` frames per simulated second
        and ``realtime_factor``, over the last RATE_WINDOW wall seconds."""
        wall = time.perf_counter() if wall is None else wall
        samples = self._samples
        samples.append((wall, sim_time, self._frames))
        while len(samples) > 2 and wall - samples[1][0] >= RATE_WINDOW:
            samples.popleft()
        w0, t0, f0 = samples[0]
        span = wall - w0
        if span <= 0:
            return {"stereo_hz": None, "stereo_hz_sim": None, "realtime_factor": None,
                    "window_s": 0.0}
        sim_span = sim_time - t0
        return {"stereo_hz": (self._frames - f0) / span,
                "stereo_hz_sim": (self._frames - f0) / sim_span if sim_span > 0 else None,
                "realtime_factor": sim_span / span, "window_s": span}

    def _publish(self, context):
        t0 = time.thread_time()
        try:
            self._publish_now(context)
        finally:
            self.cpu_seconds += time.thread_time() - t0

    def _publish_now(self, context) -> None:
        values = {name: self._value(context, name) for name in self._ports
                  if name not in ("cloud_image", "left_image", "kept_clouds")}
        cloud = values.get("point_cloud")
        kept = self._value(context, "kept_clouds")
        # A new frame goes to the page once the selector keeps its cloud (at its next period):
        # a click or a probe on the frame shown then finds that cloud, never "no cloud
        # stamped" for a frame newer than the selector's newest.
        if cloud is not None and cloud.header.stamp >= 0 and cloud.header.stamp != (
                self._frame_stamp) and (kept is None or any(
                    abs(c.stamp - cloud.header.stamp) <= STAMP_TOLERANCE for c in kept.clouds)):
            self._publish_frame(context, cloud, values, kept)
        if kept is not None:
            self._sink.publish_kept_clouds(kept)
        sel = values.get("selector_status")
        if sel is not None:
            picks = [r.to_dict() for r in sel.since(self._pick_seq)]
            if picks:
                self._pick_seq = picks[-1]["seq"]
                self._sink.publish_picks(picks)
                for pick in picks:
                    if pick.get("accepted"):
                        self._outcomes[pick["seq"]] = {"seq": pick["seq"], "outcome": None,
                                                       "reason": ""}
                while len(self._outcomes) > OUTCOMES_KEPT:
                    self._outcomes.popitem(last=False)
        t = context.get_time()
        status = status_of(values, sim_time=t, config=self._config,
                           intrinsics=self._intrinsics, realtime=self._realtime,
                           rates=self.rates(t))
        rs = values.get("reach_status")
        for seq, known in self._outcomes.items():
            if known["outcome"] in (None, "checking"):
                now = goal_outcome(rs, seq)
                if now is not None:
                    self._outcomes[seq] = now
        status["goal_outcomes"] = list(self._outcomes.values())
        self._sink.publish_status(status)

    def _publish_frame(self, context, cloud, values, kept) -> None:
        self._frame_stamp = stamp = cloud.header.stamp
        self._frames += 1
        X_pelvis_camera = None
        buffer = values.get("transforms")
        if buffer is not None:
            try:
                X_pelvis_camera = buffer.lookup(BASE_FRAME, CAMERA_FRAME, stamp)
            except TransformError:
                pass
        image = self._value(context, "cloud_image")
        left = self._value(context, "left_image")
        self._sink.publish_frame(
            image.data, stamp, left.data[:, :, :3] if left is not None else None,
            clouds=kept, X_WC=values.get("X_WC"),
            X_pelvis_camera=X_pelvis_camera)
