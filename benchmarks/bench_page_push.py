"""The page's push under load: N WebSocket viewers (default 50) of the running example at
640x360 in real-time mode, each acknowledging every frame as the page does; the frame age each
viewer sees (publish on the simulation thread to arrival) and whether the simulation keeps its
rate, against the same run with no viewer.

    python -m benchmarks.bench_page_push [--viewers 50] [--seconds 10]

It measures wall-clock time, so it is a benchmark, not a test (tests/web/test_transport.py
checks the same push deterministically: one encoding per frame for 50 viewers, a slow viewer
gets only the newest).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import struct
import threading
import time

import numpy as np


def run(viewers: int, seconds: float) -> dict:
    from tornado.httpclient import HTTPRequest
    from tornado.websocket import websocket_connect

    from diagram.config import Config
    from examples.session import OperatorSession

    cfg = Config().with_overrides(stereo={"width": 640, "height": 360},
                                  meshcat={"enabled": False})
    session = OperatorSession(cfg, realtime_rate=1.0, port=0).start()
    server = session.server
    ages: list[list[float]] = [[] for _ in range(viewers)]
    ready = threading.Event()
    stop = threading.Event()

    async def viewer(i: int) -> None:
        ws = await websocket_connect(HTTPRequest(
            f"ws://127.0.0.1:{server.port}/api/stream?token={server.token}",
            headers={"Origin": f"http://127.0.0.1:{server.port}"}))
        while not stop.is_set():
            message = await ws.read_message()
            if message is None:
                return
            if isinstance(message, bytes):
                n = struct.unpack(">I", message[:4])[0]
                header = json.loads(message[4:4 + n])
                ages[i].append(time.monotonic() - header["published"])
                ws.write_message(json.dumps({"ack": header["kind"]}))
        ws.close()

    def clients() -> None:
        async def main() -> None:
            tasks = [asyncio.ensure_future(viewer(i)) for i in range(viewers)]
            ready.set()
            while not stop.is_set():
                await asyncio.sleep(0.1)
            for task in tasks:
                task.cancel()
        asyncio.run(main())

    thread = threading.Thread(target=clients, daemon=True)
    if viewers:
        thread.start()
        ready.wait(30)
    session.run_until(1.0)                       # warm-up
    for a in ages:
        a.clear()
    t0, wall0 = session.time, time.perf_counter()
    stats0 = session.built.systems["stereo"].stats(
        session.built.subcontext("stereo", session.context))
    session.run_until(t0 + seconds)
    wall = time.perf_counter() - wall0
    stats1 = session.built.systems["stereo"].stats(
        session.built.subcontext("stereo", session.context))
    stop.set()
    if viewers:
        thread.join(10)
    session.close()
    flat = np.array([x for a in ages for x in a])
    return {"viewers": viewers, "realtime_factor": seconds / wall,
            "stereo_hz_sim": (stats1.published - stats0.published) / seconds,
            "frames_per_viewer": float(np.mean([len(a) for a in ages])) if viewers else 0.0,
            "age_p50_ms": float(np.percentile(flat, 50) * 1000) if flat.size else None,
            "age_p95_ms": float(np.percentile(flat, 95) * 1000) if flat.size else None,
            "age_max_ms": float(flat.max() * 1000) if flat.size else None,
            "encodings": server.cloud.encodings}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_page_push",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--viewers", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args(argv)
    for n in (0, args.viewers):
        r = run(n, args.seconds)
        ages = ("" if r["age_p95_ms"] is None else
                f", frame age p50 {r['age_p50_ms']:.0f} ms, p95 {r['age_p95_ms']:.0f} ms, max "
                f"{r['age_max_ms']:.0f} ms, {r['frames_per_viewer']:.1f} frames per viewer")
        print(f"{n:3d} viewers: realtime factor {r['realtime_factor']:.2f}, stereo "
              f"{r['stereo_hz_sim']:.1f} Hz (simulated), {r['encodings']} JPEG encodings{ages}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
