"""Campaigns on a real local Ray (num_cpus=2): every trial recorded once, the same report as a
serial run to the bit, a worker that dies retried by Ray (or recorded as failed), a campaign
stopped part way resumed, and the summary's numbers checked by hand. About 40 s."""

from __future__ import annotations

import json

import pytest

from benchmarks.campaign import (
    CRASH_ENV,
    expand,
    load_campaign,
    read_trials,
    run_campaign,
    run_trial,
    trial_id,
)
from benchmarks.campaign_summary import rows, table, wilson

ray = pytest.importorskip("ray", reason="the campaign tests need Ray: pip install -e '.[test]'")
pytestmark = pytest.mark.timeout(600)

QUICK = "benchmarks/campaigns/quick.yaml"


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    from pathlib import Path

    crash_dir = tmp_path_factory.mktemp("crash")
    root = str(Path(__file__).parents[1])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": root, CRASH_ENV: str(crash_dir)}})
    yield crash_dir
    ray.shutdown()


WALL_CLOCK = ("wall_seconds", "realtime_factor", "seconds")   # the solves' times too


def _comparable(value):
    """A report without its wall-clock fields (everything else must agree to the bit)."""
    if isinstance(value, dict):
        return {k: _comparable(v) for k, v in value.items() if k not in WALL_CLOCK}
    if isinstance(value, list):
        return [_comparable(v) for v in value]
    return value


def test_a_campaign_runs_every_trial_once_and_resumes_after_a_stop(local_ray, tmp_path):
    """Half the quick campaign (its point and handle cases at both noise levels: 4 trials;
    the whole one, 8, is the README's and CI's run of the campaign, not this test's)."""
    import yaml

    assert len(expand(load_campaign(QUICK))) == 8
    half = yaml.safe_load(open(QUICK))
    half["name"], half["axes"]["case"] = "half", half["axes"]["case"][::3]
    campaign = tmp_path / "half.yaml"
    campaign.write_text(yaml.safe_dump(half))
    trials = expand(load_campaign(campaign))
    assert len(trials) == 4 and len({trial_id(t) for t in trials}) == 4
    assert {t["mode"] for t in trials} == {"point", "handle"}
    out = tmp_path / "out"
    first = run_campaign(campaign, out, limit=1, progress=False)        # stopped after 1
    assert first["ran"] == 1
    assert len(read_trials(out)) == 1
    second = run_campaign(campaign, out, progress=False)                # run again
    assert second["ran"] == 3 and second["skipped"] == 1
    records = read_trials(out)
    assert sorted(r["id"] for r in records) == sorted(trial_id(t) for t in trials)
    assert all(r["status"] == "ok" and r["report"]["picks"] for r in records), [
        r.get("error") for r in records]
    assert run_campaign(campaign, out, progress=False)["ran"] == 0      # nothing left
    # Determinism across processes: the same trial, here, serially, gives the same report.
    record = next(r for r in records if r["trial"]["mode"] == "point")
    serial = run_trial(record["trial"])
    assert json.dumps(_comparable(serial["report"]), sort_keys=True) == json.dumps(
        _comparable(record["report"]), sort_keys=True)


def test_a_worker_that_dies_is_retried_by_ray_or_recorded_failed(local_ray, tmp_path):
    campaign = tmp_path / "crash.yaml"
    campaign.write_text("name: crash\naxes:\n  kind: [crash_once]\n  seed: [1, 2]\n")
    result = run_campaign(campaign, tmp_path / "retried", max_retries=1, progress=False)
    records = read_trials(tmp_path / "retried")
    assert result["failed"] == 0 and len(records) == 2
    assert all(r["status"] == "ok" and r["attempts"] == 2 for r in records), records
    assert all(r["report"]["run"]["attempts"] == 2 for r in records)

    campaign.write_text("name: crash\naxes:\n  kind: [crash_once]\n  seed: [3]\n")
    mixed = tmp_path / "mixed.yaml"
    mixed.write_text("name: mixed\naxes:\n  case:\n    - {kind: crash_once, seed: 4}\n"
                     "    - {kind: scripted, target: steering_wheel_hub, resolution: 320x176}\n")
    result = run_campaign(mixed, tmp_path / "failed", max_retries=0, progress=False)
    records = {r["trial"]["kind"]: r for r in read_trials(tmp_path / "failed")}
    assert result["failed"] == 1
    assert records["crash_once"]["status"] == "failed"
    assert "died" in records["crash_once"]["error"] or "Worker" in records["crash_once"][
        "error"], records["crash_once"]["error"]
    assert records["scripted"]["status"] == "ok"


def test_summarize_gives_the_numbers_counted_by_hand(tmp_path):
    def pick(target, accepted=True, phase="holding", error=0.002, force=10.0, reason="",
             grasp=""):
        return {"target": target, "accepted": accepted, "phase": phase, "pick_error": error,
                "point": {"xyz": [0.0, 0.0, 0.5]}, "contact_time": 2.0, "peak_force": force,
                "time_to_arrive": 3.0 if phase == "holding" else None, "reason": reason,
                "blocked_reason": reason if phase in ("rejected", "blocked") else "",
                "grasp": grasp, "time_to_grasp": None}

    records = [
        {"id": "a", "status": "ok", "trial": {"target": "hub", "noise": 0.0},
         "report": {"picks": [pick("hub", error=0.001, force=10.0)]}},
        {"id": "b", "status": "ok", "trial": {"target": "hub", "noise": 3.0},
         "report": {"picks": [pick("hub", error=0.003, force=20.0)]}},
        {"id": "c", "status": "ok", "trial": {"target": "dash", "noise": 0.0},
         "report": {"picks": [pick("dash", phase="rejected", error=None, force=None,
                                   reason="goal seq 1 rejected before moving: no way")]}},
        {"id": "d", "status": "failed", "trial": {"target": "dash", "noise": 3.0},
         "error": "WorkerCrashedError: died"},
    ]
    picks = rows(records)
    assert [p["success"] for p in picks] == [True, True, False]
    text = table(picks, records)
    print(text)
    lo, hi = wilson(2, 2)
    assert (round(lo, 3), hi) == (0.342, 1.0)              # 2 of 2: [34 %, 100 %]
    hub = next(line for line in text.splitlines() if line.startswith("target       hub"))
    assert "100%" in hub and "[34%, 100%]" in hub
    assert " 2.00 " in hub                                  # median of 1 and 3 mm
    assert " 2.80 " in hub                                  # p90: 1 + 0.9 * 2 mm
    assert "15.0" in hub and "19.5" in hub and "20.0" in hub  # force median, p95, max
    dash = next(line for line in text.splitlines() if line.startswith("target       dash"))
    assert "0%" in dash and "rejected before moving: no way ×1" in dash
    assert "4 trials (1 failed), 3 picks" in text
