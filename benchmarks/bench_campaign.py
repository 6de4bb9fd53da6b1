"""Campaign throughput: the same trials run by a serial loop and by Ray on this machine's
cores, in the same run, with Ray's start-up cost apart.

    python -m benchmarks.bench_campaign                      # the quick campaign
    python -m benchmarks.bench_campaign --campaign benchmarks/campaigns/full.yaml --trials 12
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.campaign import expand, load_campaign, read_trials, run_campaign, run_trial


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_campaign",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--campaign", default="benchmarks/campaigns/quick.yaml")
    parser.add_argument("--trials", type=int, default=None, help="the first N trials only")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args(argv)
    import yaml

    campaign = load_campaign(args.campaign)
    trials = expand(campaign)[:args.trials]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "campaign.yaml")
        # The same trials, as a campaign of their own cases (their seeds and settings kept).
        with open(path, "w") as f:
            yaml.safe_dump({"name": campaign["name"], "axes": {"case": trials}}, f)
        t0 = time.perf_counter()
        for trial in trials:
            run_trial(trial)
        serial = time.perf_counter() - t0
        out = os.path.join(tmp, "out")
        result = run_campaign(path, out, workers=args.workers, progress=False)
        assert result["ran"] == len(trials) and not result["failed"], result
        ray_wall = result["seconds"]
        startup = result["startup_seconds"]
        trial_wall = sum(r["wall_seconds"] for r in read_trials(Path(out)))
    n = len(trials)
    print(f"{n} trials of {campaign['name']} on {args.workers} cores")
    print(f"{'runner':26} {'wall s':>8} {'trials/hour':>12} {'speed-up':>9}")
    print(f"{'serial loop':26} {serial:8.1f} {3600 * n / serial:12.0f} {1.0:9.2f}")
    print(f"{'Ray, with its start-up':26} {ray_wall:8.1f} {3600 * n / ray_wall:12.0f} "
          f"{serial / ray_wall:9.2f}")
    print(f"{'Ray, after its start-up':26} {ray_wall - startup:8.1f} "
          f"{3600 * n / (ray_wall - startup):12.0f} {serial / (ray_wall - startup):9.2f}")
    print(f"Ray's start-up: {startup:.1f} s; the trials' own wall time on Ray: "
          f"{trial_wall:.1f} s in all ({trial_wall / n:.1f} s each; serially "
          f"{serial / n:.1f} s each)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
