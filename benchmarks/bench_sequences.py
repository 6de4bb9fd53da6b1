"""Seeded random sequences of clicks through the running example, as an operator makes them.

Each sequence: the example built as ``hmi_reach`` builds it (Meshcat on, the pick page and its
publisher), deterministic, and N clicks on named targets in point, wheel and handle modes
(wheel clicks on the rim, handle clicks on the shifter, point clicks anywhere), sent through
the page's HTTP API, each followed to its outcome (examples/operator.py). Printed: every
click's outcome, and the distribution of the goals' peak arm-cabin force (median, p95, max,
and the phase and bodies of the max) and penetration, against the bounds (30 N, 3 mm).

    python -m benchmarks.bench_sequences                  # 20 sequences of 4 clicks, 640x360
    python -m benchmarks.bench_sequences --sequences 3 --clicks 3 --resolution 1024x544
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import sys
import time

import numpy as np

POINT_TARGETS = ("dashboard", "shifter_handle", "steering_wheel", "steering_wheel_bottom",
                 "steering_wheel_hub", "steering_wheel_right_low", "right_knee")
GRASPS = {"wheel": ("steering_wheel", "steering_wheel_bottom", "steering_wheel_right_low"),
          "handle": ("shifter_handle",)}
MAX_FORCE, MAX_PENETRATION = 30.0, 0.003


def random_sequence(seed: int, clicks: int) -> list[tuple[str, str]]:
    """(target, mode) pairs: a third of the clicks in each mode, seeded."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(clicks):
        mode = ("point", "wheel", "handle")[int(rng.integers(3))]
        choices = POINT_TARGETS if mode == "point" else GRASPS[mode]
        out.append((choices[int(rng.integers(len(choices)))], mode))
    return out


def run_sequence(seed: int, clicks: int, resolution=(640, 360),
                 overrides: dict | None = None) -> dict:
    """One sequence through the running example (``overrides``: Config sections)."""
    from diagram.config import Config
    from examples.operator import Operator
    from examples.session import OperatorSession

    overrides = dict(overrides or {})
    stereo = {"width": resolution[0], "height": resolution[1], "renderer": "vtk",
              **overrides.pop("stereo", {})}
    cfg = Config().with_overrides(
        stereo=stereo, meshcat={"port": 0, **overrides.pop("meshcat", {})},
        # Deterministic: how long a click waits for the simulation's answer in wall time
        # says nothing here (on a loaded machine 2 s went by before the first frame's answer).
        server={"port": 0, "linger_after_error": 0.0, "click_timeout": 60.0,
                **overrides.pop("server", {})},
        **overrides)
    out, err = io.StringIO(), io.StringIO()
    wall0 = time.perf_counter()
    session = OperatorSession(cfg, deterministic=True, port=0, stream=out, err_stream=err)
    session.start()
    op = Operator(session)
    results = []
    try:
        session.run_until(0.4)
        for target, mode in random_sequence(seed, clicks):
            outcome = op.click_and_follow(target, mode)
            results.append(outcome.to_dict())
            if outcome.outcome == "crashed":
                break
    finally:
        op.close()
        session.close()
    return {"seed": seed, "clicks": results, "error": session.error,
            "sim_seconds": session.time, "wall_seconds": time.perf_counter() - wall0}


def _pct(values, q):
    return float(np.percentile(values, q)) if values else float("nan")


def summarize(runs: list[dict]) -> str:
    clicks = [c for r in runs for c in r["clicks"]]
    goals = [c for c in clicks if c["outcome"] not in ("rejected", "refused")]
    forces = [c["peak_force"] for c in goals]
    depths = [1000 * c["penetration"] for c in goals]
    crashes = sum(1 for r in runs if r["error"])
    outcomes = collections.Counter(c["outcome"] for c in clicks)
    by_mode = collections.defaultdict(collections.Counter)
    for c in clicks:
        by_mode[c["mode"]][c["outcome"]] += 1
    worst = max(goals, key=lambda c: c["peak_force"], default=None)
    lines = [f"{len(runs)} sequences, {len(clicks)} clicks, {len(goals)} goals that moved the "
             f"arm; crashes: {crashes}",
             "outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())),
             ""]
    lines.append(f"{'mode':8} " + " ".join(f"{k:>9}" for k in (
        "holding", "grasped", "missed", "blocked", "refused", "rejected", "timeout")))
    for mode, counter in sorted(by_mode.items()):
        lines.append(f"{mode:8} " + " ".join(f"{counter.get(k, 0):9d}" for k in (
            "holding", "grasped", "missed", "blocked", "refused", "rejected", "timeout")))
    lines += ["",
              f"{'per goal':24} {'median':>8} {'p95':>8} {'max':>8} {'bound':>8} {'over':>5}",
              f"{'peak arm force (N)':24} {_pct(forces, 50):8.1f} {_pct(forces, 95):8.1f} "
              f"{max(forces, default=float('nan')):8.1f} {MAX_FORCE:8.1f} "
              f"{sum(f > MAX_FORCE for f in forces):5d}",
              f"{'penetration (mm)':24} {_pct(depths, 50):8.2f} {_pct(depths, 95):8.2f} "
              f"{max(depths, default=float('nan')):8.2f} {1000 * MAX_PENETRATION:8.2f} "
              f"{sum(d > 1000 * MAX_PENETRATION for d in depths):5d}"]
    if worst is not None:
        lines.append(f"the max: {worst['target']} ({worst['mode']}), phase "
                     f"{worst['peak_force_phase'] or '?'}, between "
                     f"{' and '.join(worst['peak_force_pair']) or '?'}")
    by_phase = collections.defaultdict(list)
    for c in goals:
        by_phase[c["peak_force_phase"] or "-"].append(c["peak_force"])
    lines.append("goals' peaks by the phase of each peak: " + ", ".join(
        f"{phase} {len(v)} (max {max(v):.1f} N)" for phase, v in sorted(by_phase.items())))
    timeouts = [c for c in clicks if c["outcome"] == "timeout"]
    for c in timeouts:
        lines.append(f"no named outcome: {c['target']} ({c['mode']}), phase {c['phase']}")
    return "\n".join(lines)


def _field(item: str) -> tuple[str, object]:
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise SystemExit(f"--reach {item!r}: expected KEY=VALUE")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_sequences",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", type=int, default=20)
    parser.add_argument("--clicks", type=int, default=4)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--resolution", default="640x360", help="WxH (default %(default)s)")
    parser.add_argument("--json", metavar="FILE", help="also write every click's record")
    parser.add_argument("--reach", metavar="KEY=VALUE", action="append", default=[],
                        help="a ReachConfig field for every sequence, e.g. force_guard=0 or "
                             "damper=sweeps (repeatable; the value read as JSON, else a string)")
    parser.add_argument("--from", dest="from_dir", metavar="DIR",
                        help="summarize a campaign's sequence trials instead of running them "
                             "(python -m benchmarks.campaign run "
                             "benchmarks/campaigns/sequences.yaml --out DIR runs them on Ray)")
    args = parser.parse_args(argv)
    if args.from_dir:
        from pathlib import Path

        from benchmarks.campaign import read_trials

        runs = [{"seed": r["trial"]["sequence"], "clicks": r["report"]["picks"],
                 "error": r["report"]["run"]["error"]}
                for r in read_trials(Path(args.from_dir))
                if r.get("status") == "ok" and r["trial"].get("kind") == "sequence"]
        failed = [r for r in read_trials(Path(args.from_dir)) if r.get("status") != "ok"]
        print(summarize(runs))
        for r in failed:
            print(f"trial {r['id']} failed: {r.get('error', '')[:200]}")
        return 0
    w, h = (int(x) for x in args.resolution.lower().split("x"))
    reach = dict(_field(item) for item in args.reach)
    runs = []
    for k in range(args.sequences):
        seed = args.first_seed + k
        run = run_sequence(seed, args.clicks, (w, h), {"reach": reach} if reach else None)
        runs.append(run)
        print(f"sequence {k + 1}/{args.sequences} (seed {seed}, {run['wall_seconds']:.0f} s): "
              + "; ".join(f"{c['target']}/{c['mode']} {c['outcome']} {c['peak_force']:.1f} N"
                          for c in run["clicks"])
              + (f"; CRASH: {run['error'].splitlines()[-1]}" if run["error"] else ""),
              file=sys.stderr, flush=True)
    print(summarize(runs))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(runs, f, indent=1, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
