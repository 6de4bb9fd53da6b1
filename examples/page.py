"""The bridge from the diagram to the pick page: what /api/status shows, read from the output
ports, and the publisher that hands the server each new frame, pick and status."""

from __future__ import annotations

import collections
import time

import numpy as np

from diagram.build import BuiltDiagram
from diagram.pick_server import PickServer
from diagram.systems.transform_store import TransformError

CAMERA_FRAME = "left_camera_optical_frame"
BASE_FRAME = "pelvis"
RATE_WINDOW = 2.0     # wall seconds over which the page's achieved rates are measured
OUTCOMES_KEPT = 16    # the goal outcomes of the last picks, for the page's markers


def _transforms(built: BuiltDiagram, context):
    store = built.systems.get("transforms")
    return None if store is None else store.transforms_output_port().Eval(
        store.GetMyContextFromRoot(context))


def statuses(built: BuiltDiagram, context):
    """(SelectorStatus or None, ReachStatus or None) read from the systems' status ports."""
    sel, reach = built.systems.get("selector"), built.systems.get("reach")
    return (sel.status_output_port().Eval(sel.GetMyContextFromRoot(context)) if sel else None,
            reach.status_output_port().Eval(reach.GetMyContextFromRoot(context))
            if reach else None)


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


def page_status(built: BuiltDiagram, context, rates: dict | None = None) -> dict:
    """What the page's /api/status shows, read from the diagram's output ports."""
    out: dict = {"sim_time": context.get_time(), "cloud_path": built.config.meshcat.cloud_path,
                 "history": built.config.selector.history}
    if rates is not None:
        out["rates"] = rates
    stereo = built.systems.get("stereo")
    if stereo is not None:
        out["stereo"] = stereo.stats(stereo.GetMyContextFromRoot(context)).to_dict()
        out["stereo"]["realtime"] = "stereo.frame_gate" in built.systems
        k = stereo.intrinsics
        out["camera"] = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
                         "height": k.height, "frame": CAMERA_FRAME}
    selector = built.systems.get("selector")
    if selector is not None:
        sel = selector.status_output_port().Eval(selector.GetMyContextFromRoot(context))
        out["preview"] = (sel.preview_result.to_dict() | {"preview_seq": sel.num_previews}
                          if sel.preview_result is not None else None)
    check = built.systems.get("preview_check")
    if check is not None:
        out["preview_verdict"] = check.verdict(check.GetMyContextFromRoot(context)).to_dict()
    reach = built.systems.get("reach")
    if reach is not None:
        rs = reach.status_output_port().Eval(reach.GetMyContextFromRoot(context))
        out["arm"] = _arm(built, rs)
        out["goal"] = rs.goal_pelvis
        out["goal_frame"] = BASE_FRAME
        out["goal_stamp"] = rs.goal_stamp
        out["hand_error"] = rs.palm_error     # the controlled point to the picked point
        # The goal in the camera frame as the frames stood at the goal's stamp (the pick's).
        buffer = _transforms(built, context)
        if rs.goal_pelvis is not None and rs.goal_stamp is not None and buffer is not None:
            try:
                X = buffer.lookup(CAMERA_FRAME, BASE_FRAME, rs.goal_stamp)
                out["goal_camera"] = X.multiply(np.asarray(rs.goal_pelvis, float))
                out["goal_camera_frame"] = CAMERA_FRAME
            except TransformError:
                pass
    hand = built.systems.get("hand")
    if hand is not None:
        out["hand"] = hand.status_output_port().Eval(hand.GetMyContextFromRoot(context)).to_dict()
    return out


def _arm(built: BuiltDiagram, rs) -> dict:
    arm = {k: getattr(rs, k) for k in (
        "mode", "phase", "approach", "reason", "control_mode", "anti_windup", "goal_seq",
        "rejected", "arrived", "blocked", "goal_time", "approach_angle_deg",
        "contact_angle_deg", "contact_force", "pregrasp_time", "contact_time",
        "palm_error", "normal_pelvis", "pregrasp_pelvis", "grasp", "palm_x_pelvis",
        "checking")}
    # The reach's own outcome of the last goal message it refused, apart from the state.
    arm["refused_seq"] = getattr(rs, "refused_seq", rs.goal_seq if rs.rejected else 0)
    arm["refused_reason"] = getattr(rs, "refused_reason", rs.reason if rs.rejected else "")
    arm["arrive_tolerance"] = built.config.reach.arrive_tolerance
    # Collision awareness: the least arm-obstacle distance now and over the goal, what the
    # damper acts on, and the way planned around a local minimum (if one was needed).
    arm["min_clearance"] = rs.min_clearance
    arm["goal_min_clearance"] = rs.goal_min_clearance
    arm["safety_distance"] = built.config.reach.safety_distance
    arm["repelled"] = list(rs.repelled)
    arm["path"] = ({k: rs.path[k] for k in ("found", "waypoints", "seconds", "reason")}
                   if rs.path else None)
    return arm


class PagePublisher:
    """Hands the page the newest stereo frame (with its cloud and the camera's pose in world
    and pelvis at its stamp, for the hover probe), every new pick result (in order), what the
    reach made of each pick's goal, and the status after each chunk of simulated time, with
    the achieved stereo rate and realtime factor over the last RATE_WINDOW wall seconds."""

    def __init__(self, built: BuiltDiagram, server: PickServer) -> None:
        self._built = built
        self._server = server
        self._frame_index = None
        self._samples: collections.deque = collections.deque()  # (wall, sim, frames)
        self._frames = 0
        self._outcomes: collections.OrderedDict[int, dict] = collections.OrderedDict()

    def rates(self, sim_time: float, wall: float | None = None) -> dict:
        """``stereo_hz`` frames per wall second, ``stereo_hz_sim`` frames per simulated second
        (what the stereo system achieved, the issue's measure) and ``realtime_factor``."""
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

    def publish(self, context, new_picks: list[dict]) -> None:
        built, server = self._built, self._server
        stereo = built.systems.get("stereo")
        if stereo is not None:
            frame = stereo.frame(stereo.GetMyContextFromRoot(context))
            if frame.index >= 0 and frame.index != self._frame_index:
                self._frame_index = frame.index
                self._frames += 1
                stamp = frame.cloud.header.stamp
                X_pelvis_camera = None
                buffer = _transforms(built, context)
                if buffer is not None:
                    try:
                        X_pelvis_camera = buffer.lookup(BASE_FRAME, CAMERA_FRAME, stamp)
                    except TransformError:
                        pass
                server.publish_frame(frame.cloud_rgba, stamp, frame.left_rgba[:, :, :3],
                                     cloud=frame.cloud, X_WC=frame.X_WC,
                                     X_pelvis_camera=X_pelvis_camera)
        if new_picks:
            server.publish_picks(new_picks)
            for pick in new_picks:
                if pick.get("accepted"):
                    self._outcomes[pick["seq"]] = {"seq": pick["seq"], "outcome": None,
                                                   "reason": ""}
            while len(self._outcomes) > OUTCOMES_KEPT:
                self._outcomes.popitem(last=False)
        status = page_status(built, context, self.rates(context.get_time()))
        _, rs = statuses(built, context)
        for seq, known in self._outcomes.items():
            if known["outcome"] in (None, "checking"):
                now = goal_outcome(rs, seq)
                if now is not None:
                    self._outcomes[seq] = now
        status["goal_outcomes"] = list(self._outcomes.values())
        server.publish_status(status)
