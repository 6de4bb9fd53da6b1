"""What every benchmark prints: its tables (stdout), the machine it ran on, progress (stderr)."""

from __future__ import annotations

import os
import platform
import sys
import time
from collections.abc import Sequence

_T0 = time.perf_counter()


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]], *,
                 left: int = 1) -> str:
    """Plain-text table, cells as ``str(cell)``: the first ``left`` columns left-aligned, the
    others right-aligned, a dashed rule under the headers."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]

    def line(row: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i < left else c.rjust(w)
                         for i, (c, w) in enumerate(zip(row, widths, strict=True))).rstrip()

    return "\n".join([line(cells[0]), "  ".join("-" * w for w in widths),
                      *(line(r) for r in cells[1:])])


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence[object]], *,
                left: int = 1, notes: Sequence[str] = ()) -> None:
    """Prints the title, each note indented two spaces, the table and a blank line."""
    print(title)
    for note in notes:
        print(f"  {note}")
    print(format_table(headers, rows, left=left))
    print(flush=True)


def progress(message: str) -> None:
    """A progress line on stderr, with the seconds since the start (stdout has the tables)."""
    print(f"[{time.perf_counter() - _T0:6.1f} s] {message}", file=sys.stderr, flush=True)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def machine_lines() -> list[str]:
    """The machine and the versions that matter for the timings."""
    import cv2
    import numpy as np

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 0
    try:
        load = f"load average {os.getloadavg()[0]:.2f}"
    except OSError:
        load = "load average unknown"
    return [
        f"machine: nproc {usable} (os.cpu_count {os.cpu_count()}), CPU {_cpu_model()}, "
        f"{platform.system()} {platform.release()}",
        f"         python {platform.python_version()}, drake {_version('drake')}, "
        f"cv2 {cv2.__version__} ({cv2.getNumThreads()} threads), numpy {np.__version__}",
        f"         {load} at start",
    ]


def print_header(title: str) -> None:
    """The benchmark's title line and the machine, then a blank line."""
    print(title)
    for line in machine_lines():
        print(line)
    print(flush=True)
