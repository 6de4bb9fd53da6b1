"""Evaluation campaigns: many independent headless trials on Ray, locally or on a cluster,
with results that survive crashes.

    python -m benchmarks.campaign run benchmarks/campaigns/quick.yaml --out out/quick
    python -m benchmarks.campaign run CAMPAIGN.yaml --out DIR --address auto   # a cluster
    python -m benchmarks.campaign summarize out/quick

A campaign (YAML) names axes and their values; their cross product (or a seeded sample of it)
times ``repeats`` is the set of trials, each with a stable id (a hash of its settings) and a
seed. Each trial is a Ray task (``num_cpus=1``, ``max_retries`` for a worker that dies: pydrake
can segfault) that runs the headless scripted reach (examples/scripted_reach.py) or, for a
``sequence`` trial, a seeded random sequence of clicks through the running example
(benchmarks/bench_sequences.py), in-process, and returns its report. Every finished trial is
appended to ``DIR/trials.jsonl`` at once, so ``run`` again skips the ids already there; a trial
that fails after its retries is recorded as failed with its error. Scheduling, queueing and
retries are Ray's (README.md, "Campaigns").
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import itertools
import json
import os
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TRIAL_KEYS = ("kind", "target", "targets", "mode", "noise", "resolution", "seed", "approach",
              "neck_scan", "sequence", "clicks", "config", "repeat")
KINDS = ("scripted", "sequence", "crash_once")
CRASH_ENV = "PICKREACH_CAMPAIGN_CRASH_DIR"   # test only: where crash_once trials mark attempts
RAY_EXTRA = ("the campaign runner needs Ray: pip install -e '.[campaign]' (it is in the test "
             "extra too)")


# ---- the campaign file -----------------------------------------------------------------------

def load_campaign(path) -> dict:
    import yaml

    with open(path) as f:
        data = yaml.safe_load(f)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a campaign is a YAML mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - {"name", "base", "axes", "repeats", "sample", "seed",
                                  "max_retries"})
    if unknown:
        raise ValueError(f"{path}: unknown key {unknown[0]!r}; a campaign has name, base, axes, "
                         f"repeats, sample, seed, max_retries")
    data.setdefault("name", Path(path).stem)
    data.setdefault("base", {})
    data.setdefault("axes", {})
    data.setdefault("repeats", 1)
    for key, values in data["axes"].items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"{path}: axis {key!r} must be a non-empty list, got {values!r}")
        _check_key(path, key)
    for key in data["base"]:
        _check_key(path, key)
    if not (isinstance(data["repeats"], int) and data["repeats"] >= 1):
        raise ValueError(f"{path}: repeats={data['repeats']!r} must be an integer >= 1")
    return data


def _check_key(path, key: str) -> None:
    if key == "case":                  # an axis of mappings: each value sets several keys
        return
    if key not in TRIAL_KEYS and not key.startswith("config."):
        raise ValueError(f"{path}: {key!r} is not a trial setting; known: "
                         f"{', '.join(TRIAL_KEYS)}, or config.<section>.<field>")


def trial_id(trial: dict) -> str:
    """A stable id: a hash of the trial's settings (canonical JSON)."""
    text = json.dumps(trial, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def expand(campaign: dict) -> list[dict]:
    """The campaign's trials: base settings, then each point of the axes' product (or a seeded
    sample of ``sample`` of them), ``repeats`` times; each trial's seed is its own unless an
    axis or the base sets one."""
    axes = campaign["axes"]
    names = list(axes)
    points = [dict(zip(names, values, strict=True))
              for values in itertools.product(*(axes[n] for n in names))]
    # A case names a trial as a whole ({"target": ..., "mode": ...}): its settings in the row.
    sample = campaign.get("sample")
    if sample is not None and sample < len(points):
        rng = np.random.default_rng(campaign.get("seed", 0))
        points = [points[i] for i in sorted(rng.choice(len(points), size=sample,
                                                       replace=False))]
    trials = []
    for point in points:
        case = point.pop("case", None)
        if case is not None and not isinstance(case, dict):
            raise ValueError(f"each value of the axis 'case' must be a mapping of trial "
                             f"settings, got {case!r}")
        for key in case or {}:
            _check_key("case", key)
        for repeat in range(campaign["repeats"]):
            trial = {**campaign["base"], **(case or {}), **point}
            if campaign["repeats"] > 1:
                trial["repeat"] = repeat
            trial.setdefault("kind", "sequence" if "sequence" in trial else "scripted")
            if "seed" not in trial:
                trial["seed"] = int(trial_id(trial), 16) % 100_000
            trials.append(trial)
    return trials


# ---- one trial -------------------------------------------------------------------------------

def _config_overrides(trial: dict) -> dict:
    sections: dict = {}
    for key, value in trial.get("config", {}).items():
        sections.setdefault(key, {}).update(value)
    for key, value in trial.items():
        if key.startswith("config."):
            _, section, name = key.split(".", 2)
            sections.setdefault(section, {})[name] = value
    return sections


def _scripted_argv(trial: dict, config_file: str | None) -> list[str]:
    targets = trial.get("targets") or [trial.get("target", "shifter_handle")]
    argv = [a for t in targets for a in ("--target", t)] + ["--no-progress"]
    mode = trial.get("mode", "point")
    if mode != "point":
        argv += ["--grasp", mode]
    if "noise" in trial:
        argv += ["--noise", str(trial["noise"])]
    if "resolution" in trial:
        argv += ["--resolution", str(trial["resolution"])]
    if "approach" in trial:
        argv += ["--approach", trial["approach"]]
    if trial.get("neck_scan"):
        argv += ["--neck-scan"]
    argv += ["--renderer", "vtk"]
    if config_file is not None:
        argv += ["--config", config_file]
    return argv


def run_trial(trial: dict, attempts=None) -> dict:
    """One trial, in this process: {"report", "wall_seconds", "host"} (raises on failure).
    ``attempts``: the campaign's attempt counter (a Ray actor), told first."""
    if attempts is not None:
        import ray

        ray.get(attempts.start.remote(trial_id(trial)))
    kind = trial.get("kind", "scripted")
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r} must be one of {', '.join(KINDS)}")
    t0 = time.perf_counter()
    if kind == "crash_once":
        report = _crash_once(trial)
    elif kind == "sequence":
        from benchmarks.bench_sequences import run_sequence

        w, h = (int(x) for x in str(trial.get("resolution", "640x360")).split("x"))
        run = run_sequence(int(trial["sequence"]), int(trial.get("clicks", 4)), (w, h),
                           overrides={**_config_overrides(trial),
                                      "stereo": {**_config_overrides(trial).get("stereo", {}),
                                                 "seed": trial["seed"]}})
        report = {"run": {k: run[k] for k in ("seed", "error", "sim_seconds")},
                  "picks": run["clicks"]}
    else:
        report = _scripted(trial)
    return {"report": report, "wall_seconds": time.perf_counter() - t0,
            "host": socket.gethostname()}


def _scripted(trial: dict) -> dict:
    from examples import scripted_reach

    overrides = _config_overrides(trial)
    overrides.setdefault("stereo", {})["seed"] = trial["seed"]
    with tempfile.TemporaryDirectory() as tmp:
        config_file = os.path.join(tmp, "config.json")
        Path(config_file).write_text(json.dumps(overrides))
        args = scripted_reach._parse(_scripted_argv(trial, config_file))
        with contextlib.redirect_stdout(io.StringIO()):
            report = scripted_reach.run(args)
    report["run"].pop("config", None)       # the trial's settings say it, shorter
    return report


def _crash_once(trial: dict) -> dict:
    """Test only: kills its own process on the first attempt (as a pydrake segfault would),
    returns a small report on the next."""
    where = os.environ.get(CRASH_ENV)
    if not where:
        raise RuntimeError(f"crash_once trials are for tests: set {CRASH_ENV}")
    marks = Path(where) / trial_id({k: v for k, v in trial.items()})
    marks.mkdir(parents=True, exist_ok=True)
    attempts = len(list(marks.iterdir())) + 1
    (marks / f"attempt{attempts}").touch()
    if attempts == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    return {"run": {"attempts": attempts}, "picks": []}


# ---- the runner ------------------------------------------------------------------------------

def read_trials(out: Path) -> list[dict]:
    """The records of trials.jsonl (a truncated last line, from a crash, is skipped)."""
    path = out / "trials.jsonl"
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def run_campaign(campaign_path, out, *, address: str | None = None,
                 workers: int | None = None, max_retries: int | None = None,
                 limit: int | None = None, progress: bool = True,
                 stream=None) -> dict:
    """Runs the trials of ``campaign_path`` not yet in ``out``/trials.jsonl on Ray, appending
    each record as it finishes. ``limit``: stop after that many (an interrupted run)."""
    try:
        import ray
    except ImportError:
        raise SystemExit(RAY_EXTRA) from None
    from tqdm import tqdm

    stream = stream or sys.stderr
    campaign = load_campaign(campaign_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trials = expand(campaign)
    done = {r["id"] for r in read_trials(out)}
    # Submitted in a seeded shuffled order: a campaign stopped part way has covered its axes
    # evenly, not its first cases only (the ids, and so the resume, do not depend on it).
    order = np.random.default_rng(campaign.get("seed", 0)).permutation(len(trials))
    todo = [trials[i] for i in order if trial_id(trials[i]) not in done]
    retries = campaign.get("max_retries", 2) if max_retries is None else max_retries
    print(f"campaign {campaign['name']}: {len(trials)} trials, {len(trials) - len(todo)} "
          f"already in {out / 'trials.jsonl'}, {len(todo)} to run", file=stream, flush=True)
    if not todo:
        return {"ran": 0, "failed": 0, "skipped": len(trials)}
    t0 = time.perf_counter()
    owns_ray = not ray.is_initialized()      # a caller's Ray session is used as it is
    if owns_ray and address is None:
        cpus = workers or os.cpu_count() or 1
        print(f"starting Ray locally with num_cpus={cpus}. Note: Ray's local services listen "
              f"on all network interfaces, not only 127.0.0.1", file=stream, flush=True)
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": str(Path(__file__).parents[1])}})
    elif owns_ray:
        # The cluster gets this checkout as the tasks' working directory (pickreach and its
        # dependencies must be installed there: pip install -e '.[campaign]').
        print(f"connecting to Ray at {address}", file=stream, flush=True)
        ray.init(address=address, log_to_driver=False, runtime_env={
            "working_dir": str(Path(__file__).parents[1]),
            "excludes": [".venv", ".git", "out", "*.mcap"]})
    startup = time.perf_counter() - t0
    remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(run_trial)
    attempts = ray.remote(num_cpus=0)(_Attempts).remote()
    pending = {}
    for trial in todo if limit is None else todo[:limit]:
        pending[remote.remote(trial, attempts)] = trial
    ran = failed = 0
    bar = tqdm(total=len(pending), file=stream, disable=not progress, unit="trial")
    with open(out / "trials.jsonl", "a") as f:
        try:
            while pending:
                # With a timeout, so that Ctrl-C reaches the driver between waits (a wait
                # without one holds the signal until a trial finishes).
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    trial = pending.pop(ref)
                    record = {"id": trial_id(trial), "trial": trial}
                    try:
                        record.update(ray.get(ref), status="ok")
                    except Exception as e:  # noqa: BLE001 - recorded; the campaign goes on
                        failed += 1
                        record.update(status="failed", error=f"{type(e).__name__}: "
                                                             f"{str(e)[-2000:]}")
                    counts = ray.get(attempts.counts.remote())
                    record["attempts"] = counts.get(record["id"], 0)
                    f.write(json.dumps(record, default=_jsonable) + "\n")
                    f.flush()
                    ran += 1
                    retried = sum(max(0, c - 1) for c in counts.values())
                    bar.update(1)
                    bar.set_postfix_str(f"failed {failed}, retried {retried}", refresh=False)
        finally:
            bar.close()
            for ref in pending:
                ray.cancel(ref, force=True)
            if owns_ray:
                ray.shutdown()
    wall = time.perf_counter() - t0
    print(f"ran {ran} trials ({failed} failed) in {wall:.1f} s, of which Ray's start-up "
          f"{startup:.1f} s", file=stream, flush=True)
    return {"ran": ran, "failed": failed, "skipped": len(trials) - len(todo),
            "seconds": wall, "startup_seconds": startup}


class _Attempts:
    """A Ray actor counting each trial's attempts (a retried trial starts more than once)."""

    def __init__(self) -> None:
        self._counts: dict[str, int] = {}

    def start(self, trial: str) -> int:
        self._counts[trial] = self._counts.get(trial, 0) + 1
        return self._counts[trial]

    def counts(self) -> dict[str, int]:
        return dict(self._counts)


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.campaign",
                                     description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a campaign's missing trials on Ray")
    run.add_argument("campaign", help="the campaign's YAML file")
    run.add_argument("--out", required=True, help="directory of trials.jsonl and the summary")
    run.add_argument("--address", default=None,
                     help="a running Ray cluster (auto, or ray://host:10001); default: start "
                          "Ray here with num_cpus = this machine's cores")
    run.add_argument("--workers", type=int, default=None,
                     help="num_cpus for a local Ray (default: the machine's cores)")
    run.add_argument("--max-retries", type=int, default=None,
                     help="retries for a trial whose worker dies (default: the campaign's "
                          "max_retries, else 2)")
    run.add_argument("--no-progress", action="store_true")
    summ = sub.add_parser("summarize", help="tables and plots of a campaign's trials")
    summ.add_argument("out", help="the campaign's --out directory")
    args = parser.parse_args(argv)
    if args.command == "run":
        try:
            result = run_campaign(args.campaign, args.out, address=args.address,
                                  workers=args.workers, max_retries=args.max_retries,
                                  progress=not args.no_progress)
        except (OSError, ValueError) as e:
            print(f"campaign: {e}", file=sys.stderr)
            return 2
        return 1 if result["failed"] else 0
    from benchmarks.campaign_summary import summarize_dir

    print(summarize_dir(Path(args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
