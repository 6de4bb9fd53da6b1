"""What recording costs (issue 26): CPU per simulated second and MB per simulated second.

    python -m benchmarks.bench_recording [--resolution 1024x544] [--seconds 3] [--repeats 2]

The same deterministic run (the neck scanning, so every stereo frame is rendered and matched;
10 Hz; the robot idle) without a recording and with one at the defaults, alternated in this
process, then with the variants of RecordingConfig. Table 1: CPU seconds of this process per
simulated second (every thread: the simulation's, the stereo worker's, the SDK's), the
recorder's own share (thread time in its publish events), and the overhead against the runs
without. Table 2: the file's MB per simulated second and each channel's share (its messages'
bytes before the file's zstd chunks).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

from pydrake.systems.analysis import Simulator

from benchmarks.report import print_header, print_table, progress
from diagram.build import build_diagram
from diagram.config import Config
from diagram.systems.recording_reader import Recording

VARIANTS = {
    "defaults (JPEG, 20,000 points, disparity)": {},
    "no disparity (repick impossible)": {"disparity": False},
    "cloud budget 5,000": {"cloud_max_points": 5000},
    "cloud budget: every pixel": {"cloud_max_points": 10**7},
    "PNG images": {"image_format": "png"},
}


def _config(width: int, height: int, recording: dict | None) -> Config:
    cfg = Config().with_overrides(meshcat={"enabled": False},
                                  stereo={"width": width, "height": height},
                                  neck_scan={"enabled": True})
    return cfg.with_overrides(recording=recording) if recording is not None else cfg


def run(width: int, height: int, seconds: float, recording: dict | None) -> dict:
    """CPU per simulated s from 0.5 s on, and with a recording its file's numbers."""
    built = build_diagram(_config(width, height, recording), pipelined_stereo=True)
    sim = Simulator(built.diagram, built.create_context())
    sim.Initialize()
    sim.AdvanceTo(0.5)
    recorder = built.systems.get("recorder")
    own0 = sum(recorder.cpu_seconds.values()) if recorder is not None else 0.0
    cpu0 = time.process_time()
    sim.AdvanceTo(0.5 + seconds)
    cpu = (time.process_time() - cpu0) / seconds
    out = {"cpu": cpu}
    if recorder is not None:
        out["own"] = (sum(recorder.cpu_seconds.values()) - own0) / seconds
        recorder.close()
        path = recording["path"]
        total = 0.5 + seconds
        out["mb"] = os.path.getsize(path) / 1e6 / total
        sizes: dict[str, int] = {}
        with open(path, "rb") as f:
            from mcap.reader import make_reader

            for _, channel, message in make_reader(f).iter_messages():
                sizes[channel.topic] = sizes.get(channel.topic, 0) + len(message.data)
        out["topics"] = {k: v / 1e6 / total for k, v in sizes.items()}
        out["frames"] = len(Recording(path).stamps()) if recording.get("disparity", True) \
            else None
        os.remove(path)
    built.close()
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_recording")
    parser.add_argument("--resolution", default="1024x544")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.resolution.split("x"))
    print_header(f"Recording's cost ({width}x{height}, 10 Hz, neck scanning, deterministic, "
                 f"{args.seconds:g} simulated s per run)")
    tmp = tempfile.mkdtemp(prefix="bench_recording_")
    base, rec = [], []
    for k in range(args.repeats):
        progress(f"pair {k + 1}/{args.repeats}: without, then with a recording")
        base.append(run(width, height, args.seconds, None))
        rec.append(run(width, height, args.seconds, {"path": f"{tmp}/defaults.mcap"}))
    variants = {}
    for name, overrides in list(VARIANTS.items())[1:]:
        progress(name)
        variants[name] = run(width, height, args.seconds,
                             {"path": f"{tmp}/variant.mcap", **overrides})
    b = statistics.mean(r["cpu"] for r in base)
    rows = [("without a recording", f"{b:.2f}", "-", "-", " ".join(f"{r['cpu']:.2f}"
                                                                   for r in base))]
    defaults = list(VARIANTS)[0]
    for name, runs in [(defaults, rec)] + [(n, [r]) for n, r in variants.items()]:
        cpu = statistics.mean(r["cpu"] for r in runs)
        own = statistics.mean(r["own"] for r in runs)
        rows.append((name, f"{cpu:.2f}", f"{own * 1000:.0f}",
                     f"{100 * own / b:.1f} % (runs: {100 * (cpu - b) / b:+.1f} %)",
                     " ".join(f"{r['cpu']:.2f}" for r in runs)))
    print_table("Table 1: CPU s per simulated s (this process, every thread)",
                ["run", "CPU s/s", "recorder ms/s", "recorder / run without", "each run"],
                rows)
    topics = sorted(rec[0]["topics"])
    rows = []
    for name, r in [(defaults, rec[0])] + list(variants.items()):
        rows.append((name, f"{r['mb']:.2f}", *(f"{r['topics'].get(t, 0.0):.2f}"
                                              for t in topics)))
    print_table("Table 2: MB per simulated s (the file; each channel's messages before zstd)",
                ["run", "file MB/s", *topics], rows)
    print(f"frames recorded per run (defaults): {rec[0]['frames']} in "
          f"{0.5 + args.seconds:g} simulated s")


if __name__ == "__main__":
    main()
