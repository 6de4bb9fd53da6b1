"""The main job: the seated robot in the cabin, Meshcat, and the pick page, in real time.

    python -m examples.hmi_reach            # until Ctrl-C
    python -m examples.hmi_reach --duration 20 --neck-scan

Open the pick page it prints, click a non-red pixel of the cloud image (or shift-click the
stereo cloud in the 3-D view): the right hand reaches for that point.
"""

from __future__ import annotations

import argparse
import sys
import time

from diagram.config import Config
from diagram.systems.frame_gate import WallClock
from diagram.systems.recorder import close_all as close_recordings
from examples.common import (
    StopSignals,
    add_config_flags,
    base_config,
    config_from_flags,
)
from examples.page import (
    BASE_FRAME,
    CAMERA_FRAME,
    RATE_WINDOW,
    PagePublisher,
    page_status,
    statuses,
)
from examples.session import OperatorSession, look_from_the_head_camera

# The page's bridge and the running example live in examples/page.py and examples/session.py;
# their names are importable from here too.
__all__ = ["CAMERA_FRAME", "BASE_FRAME", "RATE_WINDOW", "PagePublisher", "page_status",
           "statuses", "look_from_the_head_camera", "OperatorSession", "main", "make_parser"]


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
    try:
        session = OperatorSession(cfg, deterministic=args.deterministic,
                                  realtime_rate=args.realtime_rate,
                                  synchronous_stereo=args.synchronous_stereo, host=args.host,
                                  port=args.port, token=args.token)
    except ValueError as e:
        print(f"--token: {e}", file=sys.stderr)
        return 2
    built, meshcat, server = session.built, session.meshcat, session.server
    visualizer = built.systems.get("meshcat_visualizer")
    if args.record and visualizer is not None:
        visualizer.StartRecording()
    try:
        session.start()
    except OSError as e:
        built.close()
        print(f"cannot serve the pick page on {args.host}:{args.port}: {e}; "
              f"try --port 0", file=sys.stderr)
        return 2
    stop.running()                     # from here a signal stops the loop between chunks
    wall0 = time.perf_counter()
    try:
        print(f"Meshcat:   {meshcat.web_url()}", flush=True)
        print(f"Pick page: {server.url}", flush=True)
        recorder = built.systems.get("recorder")
        if recorder is not None and recorder.live_url:
            print(f"Foxglove:  {recorder.live_url} (Open connection, Foxglove WebSocket)",
                  flush=True)
        if not server.loopback_only:
            print(f"WARNING: the pick page listens on {args.host}:{server.port}, not only on "
                  f"this machine: anyone on that network with the token can move the arm; "
                  f"Meshcat listens there too ({meshcat.web_url()}), without a token: anyone "
                  f"there can see the scene and the cloud", file=sys.stderr, flush=True)
        print("running" + (f" for {args.duration} s" if args.duration else "; Ctrl-C stops"),
              flush=True)
        while not stop.requested and session.running and (
                args.duration is None or session.time < args.duration - 1e-9):
            session.advance(args.duration)
        if session.error is not None and cfg.server.linger_after_error > 0:
            # Keep serving a little, so that an open page can read why, then exit.
            print(f"the pick page says so for {cfg.server.linger_after_error:g} s more; "
                  f"exiting with status 1", file=sys.stderr, flush=True)
            deadline = time.monotonic() + cfg.server.linger_after_error
            while not stop.requested and time.monotonic() < deadline:
                time.sleep(0.1)
    finally:
        session.close()
        close_recordings()             # the MCAP file finalized, also after Ctrl-C
        stereo = built.systems.get("stereo")
        wall = time.perf_counter() - wall0
        t = session.time
        print(f"simulated {t:.2f} s in {wall:.2f} s wall (realtime factor "
              f"{t / wall if wall > 0 else 0:.2f})", flush=True)
        if stereo is not None and session.context is not None:
            print(stereo_summary(stereo.stats(stereo.GetMyContextFromRoot(session.context)), t,
                                 session.clock), flush=True)
        if args.record and visualizer is not None:
            visualizer.StopRecording()
            visualizer.PublishRecording()
            with open(args.record, "w") as f:
                f.write(meshcat.StaticHtml())
            print(f"recording written to {args.record}", flush=True)
    if session.error is not None:
        return 1
    return stop.exit_status


if __name__ == "__main__":
    sys.exit(main())
