"""The planning scene (issue 24): the feasibility check, the path planner and the worker on one
RobotDiagram + SceneGraphCollisionChecker per process, against the tree before it (the check
on its own SAP plant with a VTK renderer, the planner on a second scene), in the same run.

Each side runs in a fresh process of its own (``--measure``, the tree's root first on
sys.path), so that build times and memory are each one's alone:

- build: PregraspFeasibility and ArmPathPlanner as build.py makes them (wall time, and the
  process's resident memory grown by it, VmRSS from /proc);
- the worker: a FeasibilityWorker's process, from its start to its first verdict, and its
  resident memory then;
- every bench_collision target, from the start pose, with the touch (approach "normal", the
  target's touched bodies exempt), at the defaults and at Drake's 5 mm: the verdict, its
  reason, tries, the check's time;
- the path planner from the start pose to every accepted verdict's posture, and from each
  such posture to the next (found, waypoints, collision checks, time, least clearance along it
  sampled every 5 mrad); where the straight line is clear, the plan is one edge check;
- (this tree only) seeded edges checked the planner's old way and by the checker's edge
  checks on the same scene.

Run from the repository root as ``python -m benchmarks.bench_planning`` (``--before REV``: the
tree to compare, by default the commit before diagram/reach/planning_scene.py was added).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARK = "BENCH_PLANNING_JSON "


def _rss_mb(pid: str = "self") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def measure() -> dict:
    """This process's figures (module docstring), with the tree on sys.path as it is."""
    import numpy as np

    from benchmarks.bench_collision import TARGETS, _touched
    from diagram.config import Config
    from diagram.scene import set_start_pose
    from diagram.systems.feasibility import FeasibilityWorker, PregraspFeasibility
    from diagram.systems.jacobian_transpose import ARM_BODIES, HAND_PARTS
    from diagram.systems.path_planner import ArmPathPlanner

    out: dict = {}
    base = _rss_mb()
    t0 = time.perf_counter()
    config = Config()
    check = PregraspFeasibility(config=config, arm_joints=config.reach.joints,
                                hand_parts=HAND_PARTS)
    planner = ArmPathPlanner(arm_joints=config.reach.joints, arm_bodies=ARM_BODIES,
                             hand_parts=HAND_PARTS, clearance=config.reach.path_clearance,
                             max_checks=config.reach.path_max_checks)
    out["build_s"] = time.perf_counter() - t0
    out["build_mb"] = _rss_mb() - base
    safety5 = Config().with_overrides(reach={"safety_distance": 0.005, "path_clearance": 0.010})
    check5 = PregraspFeasibility(config=safety5, arm_joints=config.reach.joints,
                                 hand_parts=HAND_PARTS)
    context = check.diagram.CreateDefaultContext()
    pc = check.plant.GetMyMutableContextFromRoot(context)
    set_start_pose(check.plant, pc, config)
    q0 = check.plant.GetPositions(pc)
    X_PW = check.plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
    goals = {}
    for name, (p_W, n_W) in TARGETS.items():
        p, n = X_PW @ p_W, X_PW.rotation() @ n_W
        bodies = [int(check.plant.GetBodyByName(b).index())
                  for b in _touched(check.plant, pc, p_W)]
        goals[name] = (p + config.reach.standoff * n, n, p, bodies)
    verdicts = []
    for label, checker in (("defaults", check), ("safety 5 mm", check5)):
        scratch = checker.diagram.CreateDefaultContext()
        for name, (pre, n, p, bodies) in goals.items():
            v = checker.check(scratch, q0, pre, n, contact_point=p, target_bodies=bodies)
            verdicts.append({"config": label, "target": name, "feasible": v.feasible,
                             "reason": v.reason, "tries": v.tries, "seconds": v.seconds,
                             "seed": v.seed,
                             "q_arm": None if v.q_arm is None else [float(x) for x in v.q_arm]})
    out["verdicts"] = verdicts
    plans = []
    postures = [(f"{v['target']} [{v['config']}]", np.array(v["q_arm"])) for v in verdicts
                if v["feasible"]]
    ways = [(f"start -> {name}", q0, q) for name, q in postures]
    for (name_a, a), (name_b, b) in zip(postures, postures[1:], strict=False):
        q_a = q0.copy()
        q_a[planner._q_idx] = a                   # the arm at one posture, to the next
        ways.append((f"{name_a} -> {name_b}", q_a, b))
    for name, q_from, q_to in ways:
        path = planner.plan(q_from, q_to)
        plans.append({"target": name, "found": path.found,
                      "waypoints": len(path.waypoints), "checks": path.checks,
                      "seconds": path.seconds, "nodes": path.nodes,
                      "along": planner.clearance_along(q_from, path.waypoints, step=0.005)
                      if path.found else None})
    out["plans"] = plans
    out["worker"] = _worker(FeasibilityWorker, config, HAND_PARTS, q0, goals)
    out["rss_mb"] = _rss_mb()
    try:
        import diagram.reach.planning_scene  # noqa: F401 - the tree has the planning scene
    except ImportError:
        return out
    out["edge_checks"] = edges()
    return out


def edges(count: int = 40) -> dict:
    """This tree only (it needs the planning scene): ``count`` seeded edges from near the start
    pose to random arm postures, each checked three ways on the same scene at the planner's
    paddings: the loop the planner ran before (CalcRobotClearance at every edge_step, in
    Python, stopping at the first invalid configuration), CheckEdgeCollisionFree and
    MeasureEdgeCollisionFree. Times per edge and how many agree."""
    import numpy as np

    from diagram.config import Config
    from diagram.scene import set_start_pose
    from diagram.systems.jacobian_transpose import ARM_BODIES, HAND_PARTS
    from diagram.systems.path_planner import START_SLACK, ArmPathPlanner

    config = Config()
    planner = ArmPathPlanner(arm_joints=config.reach.joints, arm_bodies=ARM_BODIES,
                             hand_parts=HAND_PARTS, clearance=config.reach.path_clearance)
    scene, checker = planner.scene, planner.checker
    pc = scene.plant_context()
    set_start_pose(scene.plant, pc, config)
    q0 = scene.plant.GetPositions(pc)
    joints = [scene.plant.GetJointByName(n) for n in config.reach.joints]
    idx = np.array([j.position_start() for j in joints])
    lo = np.array([j.position_lower_limits()[0] for j in joints])
    hi = np.array([j.position_upper_limits()[0] for j in joints])
    limits = {key: d - START_SLACK for key, d in planner._pairs(q0, None).items()
              if d < planner.clearance}
    rng = np.random.default_rng(7)
    pairs = []
    for _ in range(count):
        b = q0.copy()
        b[idx] = rng.uniform(lo, hi)
        pairs.append((q0, b))

    def looped(a, b) -> bool:
        steps = int(np.ceil(np.max(np.abs(b - a)) / planner.edge_step))
        for i in range(1, steps + 1):
            q = a + (b - a) * (i / steps)
            if any(d < limits.get(k, planner.clearance)
                   for k, d in planner._pairs(q, None).items()):
                return False
        return True

    out = {"edges": count, "free": 0, "agree_check": 0, "agree_measure": 0}
    times = {"loop": 0.0, "check": 0.0, "measure": 0.0}
    before = []
    for a, b in pairs:             # at rest (no paddings): the distances are the geometry's
        t = time.perf_counter()
        before.append(looped(a, b))
        times["loop"] += time.perf_counter() - t
    with scene.padded(planner._padding(limits, None), planner.edge_step):
        for (a, b), old in zip(pairs, before, strict=True):
            t = time.perf_counter()
            new = checker.CheckEdgeCollisionFree(a, b)
            times["check"] += time.perf_counter() - t
            t = time.perf_counter()
            measured = checker.MeasureEdgeCollisionFree(a, b).completely_free()
            times["measure"] += time.perf_counter() - t
            out["free"] += old
            out["agree_check"] += old == new
            out["agree_measure"] += old == measured
    out.update({f"{k}_ms": 1000 * v / count for k, v in times.items()})
    return out


def _worker(cls, config, hand_parts, q0, goals) -> dict:
    """The worker's start to its first verdict, and its process's memory then."""
    name, (pre, n, p, bodies) = next(iter(goals.items()))
    t0 = time.perf_counter()
    worker = cls(config=config, arm_joints=config.reach.joints, hand_parts=hand_parts)
    try:
        verdict = worker.submit(q0, pre, n, contact_point=p,
                                target_bodies=bodies).result(timeout=300)
        seconds = time.perf_counter() - t0
        pids = list(worker._pool._processes)          # the pool's one process
        return {"first_verdict_s": seconds, "rss_mb": _rss_mb(str(pids[0])),
                "feasible": verdict.feasible}
    finally:
        worker.close()


def _run(root: Path) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--measure", "--root", str(root)]
    done = subprocess.run(command, cwd=root, capture_output=True, text=True, check=False)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith(MARK)]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"{root}: exit {done.returncode}\n{done.stderr[-3000:]}")
    return json.loads(lines[-1][len(MARK):])


def _before_rev() -> str:
    added = subprocess.run(
        ["git", "log", "--format=%H", "--diff-filter=A", "--", "diagram/reach/planning_scene.py"],
        cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return f"{added[-1]}^" if added else "HEAD"


def _tree(rev: str, into: Path) -> Path:
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, capture_output=True,
                             check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def _ms(seconds: float) -> str:
    return f"{seconds * 1000:.0f}"


def report(before: dict, after: dict, rev: str) -> None:
    from benchmarks.report import print_header, print_table

    print_header("bench_planning: one planning scene (issue 24)")
    rows = [("build check + planner (s)", f"{before['build_s']:.2f}", f"{after['build_s']:.2f}"),
            ("build check + planner (MB resident)", f"{before['build_mb']:.0f}",
             f"{after['build_mb']:.0f}"),
            ("process resident at the end (MB)", f"{before['rss_mb']:.0f}",
             f"{after['rss_mb']:.0f}"),
            ("worker: start to first verdict (s)", f"{before['worker']['first_verdict_s']:.2f}",
             f"{after['worker']['first_verdict_s']:.2f}"),
            ("worker process resident (MB)", f"{before['worker']['rss_mb']:.0f}",
             f"{after['worker']['rss_mb']:.0f}")]
    for label in ("defaults", "safety 5 mm"):
        for side in (before, after):
            times = [v["seconds"] for v in side["verdicts"] if v["config"] == label]
            side.setdefault("_t", {})[label] = (sum(times) / len(times), max(times))
        rows.append((f"check per goal, {label}: mean / max (ms)",
                     "{} / {}".format(*map(_ms, before["_t"][label])),
                     "{} / {}".format(*map(_ms, after["_t"][label]))))
    print_table(f"Build, memory, check time (before: {rev})", ("", "before", "after"), rows)

    rows, same = [], 0
    for b, a in zip(before["verdicts"], after["verdicts"], strict=True):
        agree = (b["feasible"], b["reason"], b["tries"]) == (a["feasible"], a["reason"],
                                                                a["tries"])
        same += agree
        rows.append((f"{b['target']} [{b['config']}]", "yes" if b["feasible"] else "no",
                     "yes" if a["feasible"] else "no", b["tries"], a["tries"],
                     _ms(b["seconds"]), _ms(a["seconds"]), "same" if agree else "DIFFERS"))
    print_table(f"Verdicts: {same}/{len(rows)} the same (feasible, reason text, tries)",
                ("target", "before", "after", "tries b", "tries a", "ms b", "ms a", ""), rows)
    for b, a in zip(before["verdicts"], after["verdicts"], strict=True):
        if b["reason"] != a["reason"]:
            print(f"  {b['target']} [{b['config']}]\n    before: {b['reason']}\n"
                  f"    after:  {a['reason']}")

    def cell(p, k):
        return "-" if p is None else p[k]

    def along(p):
        return "-" if p is None or p["along"] is None else f"{p['along'] * 1000:.1f}"

    rows = []
    plans_b = {p["target"]: p for p in before["plans"]}
    for a in after["plans"]:
        b = plans_b.get(a["target"])
        rows.append((a["target"], cell(b, "found"), a["found"], cell(b, "waypoints"),
                     a["waypoints"], cell(b, "checks"), a["checks"],
                     "-" if b is None else _ms(b["seconds"]), _ms(a["seconds"]),
                     along(b), along(a)))
    rows.append(("total", "", "", "", "", sum(p["checks"] for p in before["plans"]),
                 sum(p["checks"] for p in after["plans"]),
                 _ms(sum(p["seconds"] for p in before["plans"])),
                 _ms(sum(p["seconds"] for p in after["plans"])), "", ""))
    found = [sum(p["found"] for p in side["plans"]) for side in (before, after)]
    alike = sum((b["found"], b["waypoints"]) == (a["found"], a["waypoints"])
                for b, a in zip(before["plans"], after["plans"], strict=True))
    print_table(f"RRT: found {found[0]} before, {found[1]} after of {len(after['plans'])}; "
                f"{alike} alike (found, waypoints); one edge check where waypoints = 1",
                ("target", "found b", "found a", "wp b", "wp a", "checks b", "checks a",
                 "ms b", "ms a", "clear b mm", "clear a mm"), rows)
    e = after["edge_checks"]
    print_table(
        f"Edge checks: {e['edges']} seeded edges from the start pose to random arm postures "
        f"({e['free']} free), the planner's paddings, one scene",
        ("", "ms per edge", "agree with the loop"),
        [("the planner's loop before (CalcRobotClearance per step, Python)",
          f"{e['loop_ms']:.2f}", "-"),
         ("CheckEdgeCollisionFree", f"{e['check_ms']:.2f}", f"{e['agree_check']}/{e['edges']}"),
         ("MeasureEdgeCollisionFree", f"{e['measure_ms']:.2f}",
          f"{e['agree_measure']}/{e['edges']}")])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", default=None, help="git revision of the tree before")
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--root", default=str(ROOT), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.measure:
        sys.path.insert(0, args.root)
        print(MARK + json.dumps(measure()), flush=True)
        return
    sys.path.insert(0, str(ROOT))
    from benchmarks.report import progress

    rev = args.before or _before_rev()
    with tempfile.TemporaryDirectory(prefix="bench-planning-") as tmp:
        progress(f"before: {rev}")
        before = _run(_tree(rev, Path(tmp)))
        progress("after: this tree")
        after = _run(ROOT)
    report(before, after, rev)


if __name__ == "__main__":
    main()
