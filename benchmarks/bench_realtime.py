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
import os
import platform
import sys
import threading
import time
import urllib.request

import cv2
import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram
from diagram.config import Config
from diagram.scene import camera_intrinsics, project_to_pixel, visible_surface_point

RESOLUTIONS = ((640, 360), (1024, 544), (2048, 1088))


def machine() -> str:
    cpu = "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from importlib.metadata import version

    return (f"{os.cpu_count()} cores, {cpu}; Python {platform.python_version()}, drake "
            f"{version('drake')}, OpenCV {cv2.__version__}")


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
    return {"wall": wall, "rtf": seconds / wall, "render": render / seconds,
            "match": match / seconds, "frames": len(seen)}


def realtime_table(seconds: float, resolutions, with_meshcat: bool) -> None:
    base = Config().with_overrides(meshcat={"enabled": False}, server={"enabled": False})
    meshcat = Meshcat() if with_meshcat else None
    bare = dataclasses.replace(base, with_stereo=False, with_selector=False, with_reach=False)
    physics = _run(bare, seconds, pipelined=False, meshcat=None)
    phys_per_s = physics["wall"] / seconds
    print(f"bare plant alone (physics, {base.plant.time_step * 1000:.0f} ms SAP step): "
          f"realtime factor {physics['rtf']:.2f} ({phys_per_s * 1000:.0f} ms per simulated s)")
    print()
    header = (f"{'resolution':>11} {'stereo':>11} {'RTF':>6} {'wall/s':>8} {'physics':>8} "
              f"{'render':>8} {'match':>8} {'rest':>8}  frames")
    print(header)
    print("-" * len(header))
    for w, h in resolutions:
        cfg = base.with_overrides(stereo={"width": w, "height": h})
        for pipelined in (False, True):
            r = _run(cfg, seconds, pipelined=pipelined, meshcat=meshcat)
            per_s = r["wall"] / seconds
            on_main = phys_per_s + r["render"] + (0.0 if pipelined else r["match"])
            rest = per_s - on_main
            mode = "pipelined" if pipelined else "synchronous"
            print(f"{w}x{h:<6} {mode:>11} {r['rtf']:6.2f} {per_s * 1000:7.0f}ms "
                  f"{phys_per_s * 1000:7.0f}ms {r['render'] * 1000:7.0f}ms "
                  f"{r['match'] * 1000:7.0f}ms{'*' if pipelined else ' '}"
                  f"{rest * 1000:7.0f}ms  {r['frames']}", flush=True)
    print("(ms per simulated second; * = in the worker thread, overlapping the simulation; "
          "target: RTF >= 1.0 at 1024x544, 10 Hz)")


def latency_table(clicks: int, resolution) -> None:
    """Wall time from POST /api/click to the integrator's goal changing, running in real time."""
    from diagram.pick_server import PickServer
    from examples.hmi_reach import PagePublisher

    w, h = resolution
    cfg = Config().with_overrides(meshcat={"enabled": False}, stereo={"width": w, "height": h})
    built = build_diagram(cfg, pipelined_stereo=True)
    server = PickServer(click_queue=built.click_queue, port=0).start()
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.set_target_realtime_rate(1.0)
    sim.Initialize()
    publisher = PagePublisher(built, server)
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
        publisher.publish(context)
        seq = reach.status_output_port().Eval(rc)["goal_seq"]
        if seq != last_seq:
            goal_seen[seq] = time.perf_counter()
            last_seq = seq
    server.stop()
    lat = [goal_seen[i + 1] - posted[i] for i in range(len(posted)) if i + 1 in goal_seen]
    ans = [answered[i] - posted[i] for i in range(len(answered))]
    period = 1.0 / cfg.stereo.rate_hz
    print(f"{w}x{h}, real time, {len(lat)} clicks: POST answered in median "
          f"{np.median(ans) * 1000:.0f} ms; click to goal median {np.median(lat) * 1000:.0f} ms, "
          f"worst {np.max(lat) * 1000:.0f} ms (target <= one stereo period, "
          f"{period * 1000:.0f} ms)" + (f"; {len(rejected)} clicks rejected: {rejected}"
                                        if rejected else ""))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_realtime",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1024x544 only, shorter runs")
    parser.add_argument("--seconds", type=float, default=None, help="simulated s per run")
    parser.add_argument("--no-meshcat", action="store_true",
                        help="leave Meshcat out of the timed diagram (default: included)")
    parser.add_argument("--clicks", type=int, default=6, help="clicks for the latency table")
    parser.add_argument("--latency-only", action="store_true", help="only the latency table")
    args = parser.parse_args(argv)
    seconds = args.seconds or (2.0 if args.quick else 4.0)
    print("pickreach whole-diagram speed")
    print(machine())
    print()
    resolutions = ((1024, 544),) if args.quick else RESOLUTIONS
    if not args.latency_only:
        realtime_table(seconds, resolutions, not args.no_meshcat)
        print()
    print("click-to-goal latency (wall time, POST /api/click -> integrator goal changes)")
    for res in ((640, 360), (1024, 544)):
        latency_table(args.clicks if not args.quick else 3, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
