"""The main job: the seated robot in the cabin, Meshcat, and the pick page, in real time.

    python -m examples.hmi_reach            # until Ctrl-C
    python -m examples.hmi_reach --duration 20 --neck-scan

Open the pick page it prints, click a non-red pixel of the cloud image (or shift-click the
stereo cloud in the 3-D view): the right hand reaches for that point.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import time

import numpy as np
from pydrake.systems.analysis import Simulator

from diagram.build import BuiltDiagram, build_diagram
from diagram.config import Config
from diagram.pick_server import PickServer
from diagram.systems.frame_gate import WallClock
from diagram.systems.transform_store import TransformError
from examples.common import (
    EventLog,
    StopSignals,
    add_config_flags,
    base_config,
    config_from_flags,
)

CAMERA_FRAME = "left_camera_optical_frame"
BASE_FRAME = "pelvis"
RATE_WINDOW = 2.0   # wall seconds over which the page's achieved rates are measured


def _transforms(built: BuiltDiagram, context):
    store = built.systems.get("transforms")
    return None if store is None else store.transforms_output_port().Eval(
        store.GetMyContextFromRoot(context))


def page_status(built: BuiltDiagram, context, rates: dict | None = None) -> dict:
    """What the page's /api/status shows, read from the diagram's output ports."""
    out: dict = {"sim_time": context.get_time(), "cloud_path": built.config.meshcat.cloud_path}
    if rates is not None:
        out["rates"] = rates
    stereo = built.systems.get("stereo")
    if stereo is not None:
        out["stereo"] = stereo.stats(stereo.GetMyContextFromRoot(context)).to_dict()
        out["stereo"]["realtime"] = "stereo.frame_gate" in built.systems
        k = stereo.intrinsics
        out["camera"] = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
                         "height": k.height, "frame": CAMERA_FRAME}
    reach = built.systems.get("reach")
    if reach is not None:
        rs = reach.status_output_port().Eval(reach.GetMyContextFromRoot(context))
        out["arm"] = {k: getattr(rs, k) for k in (
            "mode", "phase", "approach", "reason", "control_mode", "anti_windup", "goal_seq",
            "rejected", "arrived", "blocked", "goal_time", "approach_angle_deg",
            "contact_angle_deg", "contact_force", "pregrasp_time", "contact_time",
            "palm_error", "normal_pelvis", "pregrasp_pelvis", "grasp", "palm_x_pelvis",
            "checking")}
        out["arm"]["arrive_tolerance"] = built.config.reach.arrive_tolerance
        # Collision awareness: the least arm-obstacle distance now and over the goal, what the
        # damper acts on, and the way planned around a local minimum (if one was needed).
        out["arm"]["min_clearance"] = rs.min_clearance
        out["arm"]["goal_min_clearance"] = rs.goal_min_clearance
        out["arm"]["safety_distance"] = built.config.reach.safety_distance
        out["arm"]["repelled"] = list(rs.repelled)
        out["arm"]["path"] = ({k: rs.path[k] for k in ("found", "waypoints", "seconds", "reason")}
                              if rs.path else None)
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


class PagePublisher:
    """Hands the page the newest stereo frame (with its cloud and the camera's pose in world
    and pelvis at its stamp, for the hover probe), every new pick result (in order) and the
    status after each chunk of simulated time, with the achieved stereo rate and realtime
    factor over the last RATE_WINDOW wall seconds."""

    def __init__(self, built: BuiltDiagram, server: PickServer) -> None:
        self._built = built
        self._server = server
        self._frame_index = None
        self._samples: collections.deque = collections.deque()  # (wall, sim, frames)
        self._frames = 0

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
        server.publish_status(page_status(built, context, self.rates(context.get_time())))


def stereo_summary(stats, sim_time: float, clock: WallClock | None) -> str:
    """The terminal's stereo line: frames per simulated second, renders, drops."""
    rate = stats.published / sim_time if sim_time > 0 else 0.0
    line = (f"stereo: {stats.published} frames in {sim_time:.2f} simulated s ({rate:.1f} Hz), "
            f"{stats.rendered} of {stats.captured} captures rendered (the others: nothing moved)")
    if clock is None:
        return line + "; deterministic: no frame dropped"
    lost = clock.stats
    return (line + f"; real time: dropped {stats.dropped} ({stats.dropped_busy} matcher busy, "
            f"{stats.dropped_late} simulation late), {lost['slips']} slips "
            f"({lost['lost_s']:.2f} s given up)")


def look_from_the_head_camera(built: BuiltDiagram, context) -> None:
    """Meshcat's view from just in front of the left camera, along its optical axis, so that a
    shift-click on what the cameras see lands where the operator looks."""
    plant = built.plant
    X_WC = plant.GetFrameByName(CAMERA_FRAME).CalcPoseInWorld(plant.GetMyContextFromRoot(context))
    p, z_axis = X_WC.translation(), X_WC.rotation().matrix()[:, 2]
    built.meshcat.SetCameraPose(camera_in_world=p + 0.05 * z_axis, target_in_world=p + z_axis)


def statuses(built: BuiltDiagram, context):
    """(SelectorStatus or None, ReachStatus or None) read from the systems' status ports."""
    sel, reach = built.systems.get("selector"), built.systems.get("reach")
    return (sel.status_output_port().Eval(sel.GetMyContextFromRoot(context)) if sel else None,
            reach.status_output_port().Eval(reach.GetMyContextFromRoot(context))
            if reach else None)


def make_parser(base: Config | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m examples.hmi_reach",
        description="Interactive pickreach: Meshcat plus the pick page, in real time. Click a "
                    "point of the stereo cloud image and the robot's right hand goes there. "
                    "Re-creates the two ROS nodes of Wyatt Newman's 2013 notes on point-cloud "
                    "HMIs (point_cloud_HMI and hand_follow_hmi).")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds to run (default: until Ctrl-C)")
    defaults = base or Config()
    parser.add_argument("--port", type=int, default=defaults.server.port,
                        help="pick page port (default %(default)s; 0 = any free)")
    parser.add_argument("--host", default=defaults.server.host,
                        help="address the pick page and Meshcat listen on (default "
                             "%(default)s: this machine only; another address lets anyone on "
                             "that network with the token move the arm, and see Meshcat)")
    parser.add_argument("--token", default=None,
                        help="the pick page's API token, for scripts (default: a new random "
                             "one each run, printed in the page's URL)")
    parser.add_argument("--meshcat-port", type=int, default=defaults.meshcat.port,
                        help="Meshcat port (default: Drake's choice, 7000 or the next free)")
    parser.add_argument("--realtime-rate", type=float, default=1.0, metavar="R",
                        help="target simulated seconds per wall second (default %(default)s; "
                             "0 = as fast as possible)")
    parser.add_argument("--deterministic", action="store_true",
                        help="never drop a stereo frame: every capture is matched, the "
                             "simulation waits for it, and a run repeats itself bit for bit "
                             "(default: real-time mode, where the stereo system drops captures "
                             "while the matcher is busy or the simulation is behind the wall "
                             "clock)")
    parser.add_argument("--synchronous-stereo", action="store_true",
                        help="match each stereo frame before the simulation goes on (default: "
                             "match in a worker thread while physics runs, publish one period "
                             "later with the capture stamp)")
    parser.add_argument("--record", metavar="FILE.html", default=None,
                        help="record the run with Meshcat and write a standalone HTML file")
    add_config_flags(parser, defaults)
    return parser


def main(argv: list[str] | None = None) -> int:
    base = base_config(argv)
    args = make_parser(base).parse_args(argv)
    args.base_config = base
    if args.duration is not None and args.duration <= 0:
        print(f"--duration {args.duration} must be positive", file=sys.stderr)
        return 2
    stop = StopSignals()
    try:
        return _run(args, stop)
    except KeyboardInterrupt:          # a signal while the diagram was being built
        return stop.exit_status or 130
    finally:
        stop.restore()


def _run(args, stop: StopSignals) -> int:
    cfg = config_from_flags(args, args.base_config, server={"port": args.port},
                            meshcat={"port": args.meshcat_port, "host": args.host})
    print(f"building the diagram ({cfg.stereo.width}x{cfg.stereo.height} stereo at "
          f"{cfg.stereo.rate_hz:g} Hz)", flush=True)
    realtime = not args.deterministic and args.realtime_rate > 0
    clock = WallClock(dataclasses.replace(cfg.realtime, rate=args.realtime_rate)) \
        if realtime else None
    built = build_diagram(cfg, pipelined_stereo=not args.synchronous_stereo, wall_clock=clock)
    meshcat = built.meshcat
    try:
        server = PickServer(click_queue=built.click_queue, host=args.host, port=args.port,
                            meshcat_url=meshcat.web_url(), click_timeout=cfg.server.click_timeout,
                            max_handlers=cfg.server.max_handlers,
                            request_deadline=cfg.server.request_deadline,
                            cloud_path=cfg.meshcat.cloud_path, token=args.token,
                            selector_config=cfg.selector, block_size=cfg.stereo.block_size,
                            standoff=cfg.reach.standoff)
    except ValueError as e:
        print(f"--token: {e}", file=sys.stderr)
        return 2
    try:
        server.start()
    except OSError as e:
        print(f"cannot serve the pick page on {args.host}:{args.port}: {e}; "
              f"try --port 0", file=sys.stderr)
        return 2
    stop.running()                     # from here a signal stops the loop between chunks
    print(f"Meshcat:   {meshcat.web_url()}", flush=True)
    print(f"Pick page: {server.url}", flush=True)
    if not server.loopback_only:
        print(f"WARNING: the pick page listens on {args.host}:{server.port}, not only on this "
              f"machine: anyone on that network with the token can move the arm; Meshcat "
              f"listens there too ({meshcat.web_url()}), without a token: anyone there can see "
              f"the scene and the cloud", file=sys.stderr, flush=True)
    visualizer = built.systems.get("meshcat_visualizer")
    wall0 = time.perf_counter()
    context = None
    try:
        context = built.create_context()
        simulator = Simulator(built.diagram, context)
        simulator.set_target_realtime_rate(args.realtime_rate)
        if args.record and visualizer is not None:
            visualizer.StartRecording()
        simulator.Initialize()
        if clock is not None:
            clock.attach(simulator)
        look_from_the_head_camera(built, context)
        publisher = PagePublisher(built, server)
        log = EventLog()
        chunk = 0.05
        print("running" + (f" for {args.duration} s" if args.duration else "; Ctrl-C stops"),
              flush=True)
        while not stop.requested and (args.duration is None
                                      or context.get_time() < args.duration - 1e-9):
            t_next = context.get_time() + chunk
            if args.duration is not None:
                t_next = min(t_next, args.duration)
            simulator.AdvanceTo(t_next)
            if clock is not None:
                clock.pace(simulator)
            new_picks = log.update(context.get_time(), *statuses(built, context))
            publisher.publish(context, new_picks)
    finally:
        server.stop()
        built.close()
        stereo = built.systems.get("stereo")
        wall = time.perf_counter() - wall0
        t = context.get_time() if context is not None else 0.0
        print(f"simulated {t:.2f} s in {wall:.2f} s wall (realtime factor "
              f"{t / wall if wall > 0 else 0:.2f})", flush=True)
        if stereo is not None and context is not None:
            print(stereo_summary(stereo.stats(stereo.GetMyContextFromRoot(context)), t, clock),
                  flush=True)
        if args.record and visualizer is not None:
            visualizer.StopRecording()
            visualizer.PublishRecording()
            with open(args.record, "w") as f:
                f.write(meshcat.StaticHtml())
            print(f"recording written to {args.record}", flush=True)
    return stop.exit_status


if __name__ == "__main__":
    sys.exit(main())
