"""Runs every benchmark in turn (``make bench``). The arguments go to each of them, so only the
flag they all take is useful here: ``--quick`` for the short runs. Progress goes to stderr."""

from __future__ import annotations

import importlib
import sys
import time

BENCHMARKS = ("bench_stereo", "bench_picking", "bench_grasp", "bench_transform_store",
              "bench_reach", "bench_realtime")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "-h" in argv or "--help" in argv:
        print(__doc__)
        print("benchmarks:", ", ".join(BENCHMARKS))
        return 0
    for name in BENCHMARKS:
        print(f"\n===== benchmarks.{name} =====", flush=True)
        t0 = time.perf_counter()
        module = importlib.import_module(f"benchmarks.{name}")
        module.main(argv)
        print(f"({name}: {time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
