"""Whole-diagram speed: realtime factor and where the time goes, at three resolutions; and the
click-to-goal latency of the live page.

    python -m benchmarks.bench_realtime [--quick] [--seconds S]

Profile split: physics is the bare plant's cost per simulated second (measured alone, same
step); render and match come from each stereo frame's own timings (render on the simulation
thread; match in the worker thread when pipelined, where it overlaps physics); the rest is what
remains of the wall time (store, selector, integrator, Meshcat publishing, Python overhead).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import threading
import time
import urllib.request

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator

from benchmarks.report import print_header, print_table, progress
from diagram.build import build_diagram, start_meshcat
from diagram.cameras import camera_intrinsics, project_to_pixel
from diagram.config import Config, MeshcatConfig
from diagram.ground_truth import visible_surface_point

RESOLUTIONS = ((640, 360), (1024, 544), (2048, 1088))


def _run(cfg: Config, seconds: float, *, pipelined: bool, meshcat: Meshcat | None) -> dict:
    built = build_diagram(cfg, meshcat=meshcat, pipelined_stereo=pipelined)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    sim.AdvanceTo(0.3)                              # warm-up: first renders, caches
    stereo = built.systems.get("stereo")
    seen, render, match = set(), 0.0, 0.0
    t0 = context.get_time()
    wall0 = time.perf_counter()
    while context.get_time() < t0 + seconds - 1e-9:
        sim.AdvanceTo(min(context.get_time() + 0.1, t0 + seconds))
        if stereo is not None:
            frame = stereo.frame(stereo.GetMyContextFromRoot(context))
            if frame.index not in seen and frame.timing:
                seen.add(frame.index)
                render += frame.timing["render"]
                match += frame.timing["match"] + frame.timing["triangulate"]
    wall = time.perf_counter() - wall0
    if stereo is not None:
        stereo.close()              # a match still in the worker would run into the next row
    return {"wall": wall, "rtf": seconds / wall, "render": render / seconds,
            "match": match / seconds, "frames": len(seen)}


def realtime_table(seconds: float, resolutions, with_meshcat: bool) -> None:
    base = Config().with_overrides(meshcat={"enabled": False})
    meshcat = start_meshcat(MeshcatConfig()) if with_meshcat else None
    bare = dataclasses.replace(base, with_stereo=False, with_selector=False, with_reach=False)
    progress(f"bare plant alone, {seconds:g} simulated s")
    physics = _run(bare, seconds, pipelined=False, meshcat=None)
    phys_per_s = physics["wall"] / seconds
    rows = []
    for w, h in resolutions:
        cfg = base.with_overrides(stereo={"width": w, "height": h})
        for pipelined in (False, True):
            mode = "pipelined" if pipelined else "synchronous"
            progress(f"{w}x{h} {mode}, {seconds:g} simulated s")
            r = _run(cfg, seconds, pipelined=pipelined, meshcat=meshcat)
            per_s = r["wall"] / seconds
            on_main = phys_per_s + r["render"] + (0.0 if pipelined else r["match"])
            rows.append([f"{w}x{h}", mode, f"{r['rtf']:.2f}", f"{per_s * 1000:.0f}",
                         f"{phys_per_s * 1000:.0f}", f"{r['render'] * 1000:.0f}",
                         f"{r['match'] * 1000:.0f}" + ("*" if pipelined else ""),
                         f"{(per_s - on_main) * 1000:.0f}", f"{r['frames']}"])
    print_table(
        f"Realtime factor (RTF) and ms of wall time per simulated second, {seconds:g} simulated "
        "s per row" + ("" if with_meshcat else ", without Meshcat"),
        ["resolution", "stereo", "RTF", "wall", "physics", "render", "match", "rest", "frames"],
        rows, left=2, notes=[
            f"physics = the bare plant alone ({base.plant.time_step * 1000:.0f} ms SAP step, "
            f"realtime factor {physics['rtf']:.2f} by itself); * = in the worker thread, "
            "overlapping the simulation;",
            "target: RTF >= 1.0 at 1024x544, 10 Hz.",
        ])


def latency_row(clicks: int, resolution) -> list[str]:
    """Wall time from POST /api/click to the integrator's goal changing, running in real time."""
    from diagram.pick_server import PickServer
    from examples.common import EventLog
    from examples.hmi_reach import PagePublisher, statuses

    w, h = resolution
    cfg = Config().with_overrides(meshcat={"enabled": False}, stereo={"width": w, "height": h})
    built = build_diagram(cfg, pipelined_stereo=True)
    server = PickServer(click_queue=built.click_queue, port=0).start()
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.set_target_realtime_rate(1.0)
    sim.Initialize()
    publisher = PagePublisher(built, server)
    log = EventLog()                                # only for its new_picks: prints nothing
    reach = built.systems["reach"]
    rc = reach.GetMyContextFromRoot(context)
    plant = built.plant
    X_WC = plant.GetFrameByName("left_camera_optical_frame").CalcPoseInWorld(
        plant.GetMyContextFromRoot(context))
    k = camera_intrinsics(cfg.stereo)
    pixels = []
    for name in ("shifter_handle", "steering_wheel", "dashboard"):
        u, v, _ = project_to_pixel(X_WC, visible_surface_point(name, X_WC.translation()), k)
        pixels.append((u, v))
    posted: list[float] = []
    rejected: list[str] = []
    answered: list[float] = []
    goal_seen: dict[int, float] = {}
    done = threading.Event()

    def client() -> None:
        for i in range(clicks):
            stamp = None
            while stamp is None:
                with urllib.request.urlopen(server.url + "api/status", timeout=5) as r:
                    stamp = json.loads(r.read()).get("frame_stamp")
            u, v = pixels[i % len(pixels)]
            body = json.dumps({"u": u, "v": v, "stamp": stamp}).encode()
            req = urllib.request.Request(server.url + "api/click", data=body, method="POST",
                                         headers={"Content-Type": "application/json"})
            posted.append(time.perf_counter())
            with urllib.request.urlopen(req, timeout=10) as r:
                result = json.loads(r.read())
            answered.append(time.perf_counter())
            if not result.get("accepted"):
                rejected.append(result.get("reason"))
                posted.pop()
                answered.pop()
                continue
            target = len(posted)
            while target not in goal_seen:          # wait for the goal before the next click
                time.sleep(0.01)
            time.sleep(0.3)
        done.set()

    thread = threading.Thread(target=client, daemon=True)
    sim.AdvanceTo(0.5)
    thread.start()
    wall0 = time.perf_counter()
    last_seq = 0
    while not done.is_set() and time.perf_counter() - wall0 < 60:
        sim.AdvanceTo(context.get_time() + 0.01)
        publisher.publish(context, log.new_picks(statuses(built, context)[0]))
        seq = reach.status_output_port().Eval(rc).goal_seq
        if seq != last_seq:
            goal_seen[seq] = time.perf_counter()
            last_seq = seq
    server.stop()
    built.systems["stereo"].close()
    lat = [goal_seen[i + 1] - posted[i] for i in range(len(posted)) if i + 1 in goal_seen]
    ans = [answered[i] - posted[i] for i in range(len(answered))]
    period = 1.0 / cfg.stereo.rate_hz

    def ms(values: list[float], stat) -> str:
        return f"{stat(values) * 1000:.0f}" if values else "-"

    return [f"{w}x{h}", f"{len(lat)}", ms(ans, np.median), ms(lat, np.median), ms(lat, np.max),
            f"{period * 1000:.0f}", f"{len(rejected)}" + (f" {rejected}" if rejected else "")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_realtime",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1024x544 only, shorter runs")
    parser.add_argument("--seconds", type=float, default=None,
                        help="simulated s per run (default 4, --quick 2)")
    parser.add_argument("--no-meshcat", action="store_true",
                        help="leave Meshcat out of the timed diagram (default: included)")
    parser.add_argument("--clicks", type=int, default=None,
                        help="clicks per resolution for the latency table (default 6, --quick 3)")
    parser.add_argument("--latency-only", action="store_true", help="only the latency table")
    args = parser.parse_args(argv)
    seconds = args.seconds if args.seconds is not None else (2.0 if args.quick else 4.0)
    clicks = args.clicks if args.clicks is not None else (3 if args.quick else 6)
    if seconds <= 0 or clicks < 1:
        parser.error("--seconds must be positive and --clicks at least 1")
    print_header("pickreach whole-diagram speed" + (" (--quick)" if args.quick else ""))
    resolutions = ((1024, 544),) if args.quick else RESOLUTIONS
    if not args.latency_only:
        realtime_table(seconds, resolutions, not args.no_meshcat)
    rows = []
    for w, h in ((640, 360), (1024, 544)):
        progress(f"latency: {w}x{h}, {clicks} clicks in real time")
        rows.append(latency_row(clicks, (w, h)))
    print_table(
        "Click-to-goal latency (wall time, ms; real time, pipelined stereo)",
        ["resolution", "clicks", "POST answered", "to goal median", "to goal worst",
         "target", "rejected"], rows, notes=[
            "POST answered = POST /api/click to its answer; to goal = POST to the integrator's "
            "goal changing; target = one stereo period.",
        ])
    return 0


if __name__ == "__main__":
    sys.exit(main())
