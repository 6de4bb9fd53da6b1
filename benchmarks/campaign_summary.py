"""A campaign's trials.jsonl as tables by axis and pictures (``campaign summarize DIR``).

Each pick of each trial is a row: its trial's settings, whether it succeeded (a point held or
arrived at, a grasp grasped), its pick error, time to contact, peak arm-cabin force, and why
it was refused or blocked. The table gives, for every axis that varies, each value's success
rate with its 95 % (Wilson) interval, pick error median and p90, time to contact, peak force
median, p95 and max, and the refusals by reason; the PNGs (beside trials.jsonl) plot pick
error against range and noise, success by target and mode, and the force distribution.
"""

from __future__ import annotations

import collections
import json
import math
from pathlib import Path

import numpy as np

SUCCESS = ("holding", "arrived", "grasped")
Z95 = 1.959963984540054


def wilson(k: int, n: int) -> tuple[float, float]:
    """The 95 % Wilson score interval of k successes in n."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    centre = (p + Z95 ** 2 / (2 * n)) / (1 + Z95 ** 2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95 ** 2 / (4 * n * n)) / (1 + Z95 ** 2 / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def rows(records: list[dict]) -> list[dict]:
    """One row per pick of every successful trial (failed trials are counted apart)."""
    out = []
    for record in records:
        if record.get("status") != "ok":
            continue
        trial = record["trial"]
        for pick in record["report"].get("picks", []):
            out.append(_row(trial, pick))
    return out


def _row(trial: dict, pick: dict) -> dict:
    if "outcome" in pick:                          # a sequence's click (examples/operator.py)
        outcome = pick["outcome"]
        point = None
        reason = pick.get("reason", "") if outcome not in SUCCESS else ""
        return {**_settings(trial), "target": pick["target"], "mode": pick["mode"],
                "success": outcome in SUCCESS, "outcome": outcome, "pick_error": None,
                "range": None, "contact_time": None, "peak_force": pick.get("peak_force"),
                "reason": _short(reason), "point": point}
    grasp = pick.get("grasp") or ""
    phase = pick.get("phase")
    if not pick.get("accepted"):
        outcome, reason = "rejected", pick.get("reason", "")
    elif phase == "rejected":
        outcome, reason = "refused", pick.get("blocked_reason", "")
    elif grasp:
        outcome = "grasped" if pick.get("time_to_grasp") is not None else (
            pick.get("hand_state") or "not grasped")
        reason = pick.get("blocked_reason", "")
    elif phase in ("holding",) or pick.get("time_to_arrive") is not None:
        outcome, reason = ("holding" if phase == "holding" else "arrived"), ""
    else:
        outcome, reason = (phase or "timeout"), pick.get("blocked_reason", "")
    xyz = (pick.get("point") or {}).get("xyz")
    return {**_settings(trial), "target": pick.get("target") or trial.get("target"),
            "mode": grasp or "point", "success": outcome in SUCCESS, "outcome": outcome,
            "pick_error": pick.get("pick_error"),
            "range": float(np.linalg.norm(xyz)) if xyz else None,
            "contact_time": pick.get("contact_time"), "peak_force": pick.get("peak_force"),
            "reason": _short(reason) if outcome not in SUCCESS else "", "point": xyz}


def _settings(trial: dict) -> dict:
    return {k: (json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v)
            for k, v in trial.items() if k not in ("repeat",)}


def _short(reason: str) -> str:
    """A reason without its numbers and details: what kind of refusal or block it was."""
    import re

    reason = re.sub(r"^goal seq \d+ ", "", reason or "")
    reason = re.sub(r"\([^)]*\)", "", reason)
    reason = re.sub(r"[-+]?\d+(\.\d+)?", "N", reason)
    parts = [p.strip() for p in reason.split(":")]
    keep = 2 if parts and parts[0] in ("rejected before moving", "wheel fit rejected",
                                        "handle fit rejected") else 1
    return ": ".join(parts[:keep])[:60].strip()


def _pct(values, q) -> float:
    values = [v for v in values if v is not None]
    return float(np.percentile(values, q)) if values else math.nan


def _fmt(x: float, scale: float = 1.0, digits: int = 1) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else \
        f"{x * scale:.{digits}f}"


def table(picks: list[dict], records: list[dict]) -> str:
    failed = [r for r in records if r.get("status") != "ok"]
    lines = [f"{len(records)} trials ({len(failed)} failed), {len(picks)} picks"]
    for r in failed:
        lines.append(f"  failed {r['id']}: {r.get('error', '')[:120]}")
    axes = [k for k in sorted({k for p in picks for k in p})
            if k not in ("success", "outcome", "pick_error", "range", "contact_time",
                         "peak_force", "reason", "point", "seed", "kind")
            and len({str(p.get(k)) for p in picks}) > 1]
    header = (f"{'axis':12} {'value':26} {'n':>4} {'success':>8} {'95% CI':>13} "
              f"{'err med':>8} {'err p90':>8} {'contact':>8} {'F med':>6} {'F p95':>6} "
              f"{'F max':>6}  refusals/blocks by reason")
    lines += ["", "pick error in mm, time to contact in s, peak arm-cabin force F in N", header,
              "-" * len(header)]
    for axis in axes or ["all"]:
        groups: dict = collections.defaultdict(list)
        for p in picks:
            groups[str(p.get(axis, "–")) if axis != "all" else "all"].append(p)
        for value, group in sorted(groups.items()):
            k, n = sum(p["success"] for p in group), len(group)
            lo, hi = wilson(k, n)
            # Forces over the goals that moved the arm (not the refused or rejected clicks).
            forces = [p["peak_force"] for p in group
                      if p["outcome"] not in ("rejected", "refused")]
            reasons = collections.Counter(p["reason"] for p in group if p["reason"])
            lines.append(
                f"{axis:12} {value[:26]:26} {n:4d} {k / n:8.0%} "
                f"{f'[{lo:.0%}, {hi:.0%}]':>13} "
                f"{_fmt(_pct([p['pick_error'] for p in group], 50), 1000, 2):>8} "
                f"{_fmt(_pct([p['pick_error'] for p in group], 90), 1000, 2):>8} "
                f"{_fmt(_pct([p['contact_time'] for p in group], 50), 1, 2):>8} "
                f"{_fmt(_pct(forces, 50)):>6} {_fmt(_pct(forces, 95)):>6} "
                f"{_fmt(max([f for f in forces if f is not None], default=math.nan)):>6}  "
                + "; ".join(f"{r} ×{c}" for r, c in reasons.most_common(3)))
    return "\n".join(lines)


def plots(picks: list[dict], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    err = [p for p in picks if p["pick_error"] is not None and p["range"] is not None]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.scatter([p["range"] for p in err], [1000 * p["pick_error"] for p in err], s=12)
    a.set_xlabel("range (m)")
    a.set_ylabel("pick error (mm)")
    a.set_title("pick error by range")
    noise = [p for p in err if p.get("noise") is not None]
    b.scatter([p["noise"] for p in noise], [1000 * p["pick_error"] for p in noise], s=12)
    b.set_xlabel("camera noise (grey levels)")
    b.set_title("pick error by noise")
    fig.tight_layout()
    written.append(out / "pick_error.png")
    fig.savefig(written[-1], dpi=100)
    plt.close(fig)

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key in ((a, "target"), (b, "mode")):
        groups: dict = collections.defaultdict(list)
        for p in picks:
            groups[str(p.get(key))].append(p["success"])
        names = sorted(groups)
        rates = [np.mean(groups[n]) for n in names]
        ci = [wilson(int(sum(groups[n])), len(groups[n])) for n in names]
        below = [r - lo for r, (lo, _) in zip(rates, ci, strict=True)]
        above = [hi - r for r, (_, hi) in zip(rates, ci, strict=True)]
        # (a rate of 1 or 0 sits on its interval's end: rounding may put it a hair outside)
        ax.bar(names, rates, yerr=np.maximum(np.array([below, above]), 0.0), capsize=4)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"success by {key} (95% CI)")
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    written.append(out / "success.png")
    fig.savefig(written[-1], dpi=100)
    plt.close(fig)

    forces = [p["peak_force"] for p in picks if p["peak_force"] is not None]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(forces, bins=30)
    ax.axvline(30.0, color="k", linestyle="--", label="30 N bound")
    ax.set_xlabel("peak arm-cabin force per goal (N)")
    ax.set_ylabel("picks")
    ax.legend()
    fig.tight_layout()
    written.append(out / "force.png")
    fig.savefig(written[-1], dpi=100)
    plt.close(fig)
    return written


def summarize_dir(out: Path) -> str:
    from benchmarks.campaign import read_trials

    records = read_trials(out)
    if not records:
        raise SystemExit(f"no trials in {out / 'trials.jsonl'}")
    picks = rows(records)
    text = table(picks, records)
    written = plots(picks, out)
    (out / "summary.txt").write_text(text + "\n")
    return text + "\n\n" + "pictures: " + ", ".join(str(p) for p in written)
