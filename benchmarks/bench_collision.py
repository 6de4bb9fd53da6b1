"""Collision-aware reach (issue 13): targets whose straight way from the start pose passes the
rim, the column or the dashboard's edge, for ours (the defaults: the plan-before-execute check
of the pre-grasp and the touch, the velocity damper, the planned way out of a local minimum),
ours at Drake's 5 mm safety distance, ours without the path planner, ours without the collision
terms, and Drake's DifferentialInverseKinematicsSystem with a CollisionConstraint (safety
0.005 m, influence 0.1 m) in the same scene. Beside each target: whether InverseKinematics
finds a touch (the palm on the point within the 15° cone) that keeps every arm body 5 mm and
13 mm from everything else (the hand's pair with the target's body left out): where it finds
none, no controller can succeed there and keep that clearance.

Run from the repository root as ``python -m benchmarks.bench_collision``; ``--quick`` runs the
first 6 targets.

Each run starts from the start pose with one goal (world point and surface normal, towards the
robot) at t = 0.1 s and lasts until "holding" (success), "blocked", a rejection before moving
(ours: no collision-free pre-grasp), or 8 s. Every 0.02 s the benchmark measures, the same way
for all, the least signed distance from an arm body (r_uarm, r_larm, r_wrist, the hand and
its fingers) to any body that is not the arm (cabin, wheel, shifter, the robot's torso and
thighs), the hand's distances to the touched surface (the goal's own body and those within
3 cm of the goal point, for every controller alike) left out; and the largest arm contact
force. Table 2: the cost of one of our steps with and without the collision terms at a pose
near the rim, against the 0.1 s period and one simulated 0.1 s.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks.bench_reach import quiet_c_stdout  # noqa: E402
from benchmarks.diffik_approach import DiffIkSetup, build_diffik_approach  # noqa: E402
from benchmarks.reach_rig import Rig, reach_config  # noqa: E402
from benchmarks.report import print_header, print_table, progress  # noqa: E402
from diagram.config import Config, ReachConfig  # noqa: E402
from diagram.reach.collision_terms import ARM_BODIES, HAND_PARTS  # noqa: E402
from diagram.reach.intake import TOUCH_RADIUS  # noqa: E402
from diagram.systems.feasibility import PregraspFeasibility  # noqa: E402
from models import geometry as g  # noqa: E402

DURATION = 12.0
GOAL_AT = 0.1
SAMPLE = 0.02


def _rim(angle: float):
    q = np.array(g.wheel_point(angle))
    a = -np.array(g.wheel_axis())                 # the wheel's axis towards the driver
    return q + g.WHEEL_TUBE_RADIUS * a, a


def _hub(dy: float):
    a = -np.array(g.wheel_axis())
    return np.array(g.WHEEL_CENTER) + g.WHEEL_HUB_LENGTH / 2 * a + np.array([0.0, dy, 0.0]), a


def _dash(y: float, z: float):
    return np.array([g.DASH_FACE_X, y, z]), np.array([-1.0, 0.0, 0.0])


# name -> (world point, normal towards the robot), with what is in the straight way.
TARGETS = {
    "rim bottom (column, knee)": _rim(0.0 if math.sin(g.WHEEL_PITCH) > 0 else math.pi),
    "rim right (rim)": _rim(-math.pi / 2),
    "rim right, low (rim)": _rim(-math.pi / 2 + 0.6),
    "hub, right of centre (rim)": _hub(-0.03),
    "hub centre (rim)": _hub(0.0),
    "shifter from above (knee)": (np.array(g.shifter_handle_center())
                                  + np.array([0.0, 0.0, g.SHIFTER_HANDLE_RADIUS]),
                                  np.array([0.0, 0.0, 1.0])),
    "dashboard right of the rim, high (rim)": _dash(-0.20, 0.82),
    "dashboard right of the rim, mid (rim)": _dash(-0.24, 0.78),
    "dashboard below the rim's right (rim)": _dash(-0.16, 0.68),
    "dashboard behind the rim, high (rim)": _dash(-0.14, 0.82),
    "dashboard behind the wheel (rim, hub)": _dash(-0.05, 0.80),
    "dashboard behind the rim, low (rim, column)": _dash(-0.08, 0.76),
    "lower dashboard, centre (column)": _dash(-0.06, 0.63),
    "console top (shifter)": (np.array([0.30, -0.34, 0.45]), np.array([0.0, 0.0, 1.0])),
}

VARIANTS = {       # the defaults: the check, the damper and the path planner on
    "ours (default)": {"feasibility_check": True, "repulsion": True},
    "ours, QP damper": {"feasibility_check": True, "repulsion": True, "damper": "qp"},
    "ours, safety 5 mm (Drake's)": {"feasibility_check": True, "repulsion": True,
                                    "safety_distance": 0.005, "path_clearance": 0.010},
    "ours, no path planner": {"feasibility_check": True, "repulsion": True,
                              "path_planning": False},
    "ours, no collision terms": {"feasibility_check": True, "repulsion": False},
}
DRAKE = "Drake DiffIK + CollisionConstraint"
DRAKE_SAFETY = 0.005
TOUCH_BOUNDS = (0.005, 0.013)      # m: Drake's safety; ours (safety 10 mm + damper margin 3 mm)


def _touched(plant, plant_context, p_W) -> tuple[str, ...]:
    """The touched surface's bodies, by name: the one nearest the goal point first, then the
    others within TOUCH_RADIUS of it (the integrator's rule); () if none within 5 cm."""
    query = plant.get_geometry_query_input_port().Eval(plant_context)
    inspector = query.inspector()
    robot_bodies = {plant.GetBodyByName(n).index() for n in ARM_BODIES}
    hits = []
    for h in query.ComputeSignedDistanceToPoint(p_W, max(TOUCH_RADIUS, 0.05)):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(h.id_G))
        if body.index() not in robot_bodies:
            hits.append((h.distance, body.name()))
    if not hits or min(hits)[0] > 0.05:
        return ()
    nearest = min(hits)[1]
    return (nearest, *sorted({n for d, n in hits if d <= TOUCH_RADIUS} - {nearest}))


class Watch:
    """Least arm-obstacle distance and largest arm contact force, sampled."""

    def __init__(self, plant, plant_context, target: str | None) -> None:
        self.plant, self.pc, self.target = plant, plant_context, target
        self.arm = {plant.GetBodyByName(n).index() for n in ARM_BODIES}
        self.hand = {plant.GetBodyByName(n).index() for n in HAND_PARTS}
        self.clearance = math.inf
        self.pair = ""
        self.peak = 0.0

    def sample(self) -> None:
        plant = self.plant
        query = plant.get_geometry_query_input_port().Eval(self.pc)
        inspector = query.inspector()
        for p in query.ComputeSignedDistancePairwiseClosestPoints(0.1):
            a = plant.GetBodyFromFrameId(inspector.GetFrameId(p.id_A))
            b = plant.GetBodyFromFrameId(inspector.GetFrameId(p.id_B))
            if (a.index() in self.arm) == (b.index() in self.arm):
                continue
            arm, other = (a, b) if a.index() in self.arm else (b, a)
            if arm.index() in self.hand and other.name() in self.target:
                continue
            if p.distance < self.clearance:
                self.clearance, self.pair = float(p.distance), f"{arm.name()}-{other.name()}"
        results = plant.get_contact_results_output_port().Eval(self.pc)
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            if {info.bodyA_index(), info.bodyB_index()} & self.arm:
                self.peak = max(self.peak, float(np.linalg.norm(info.contact_force())))


def run_ours(p_W, n_W, **reach) -> dict:
    rig = Rig(approach="normal", **reach)
    rig.sim.AdvanceTo(GOAL_AT)
    watch = Watch(rig.built.plant, rig.pc, _touched(rig.built.plant, rig.pc, p_W))
    rig.goal(p_W, frame="world", normal=n_W)
    t = GOAL_AT
    while t < DURATION:
        t += SAMPLE
        rig.sim.AdvanceTo(t)
        watch.sample()
        s = rig.status()
        if s.phase in ("holding", "blocked") or (s.rejected and s.mode == "idle"):
            break
    s = rig.status()
    rejected = s.rejected and s.mode == "idle"
    return {"ok": s.phase == "holding", "phase": "rejected" if rejected else s.phase,
            "contact": s.contact_time, "clearance": watch.clearance, "pair": watch.pair,
            "peak": watch.peak, "reason": s.reason,
            "check_ms": 1000 * s.feasibility["seconds"] if s.feasibility else None,
            "path": s.path,
            "safety": reach.get("safety_distance", ReachConfig().safety_distance)}


def touchable(names) -> dict:
    """{target: {bound: True/False}}: does InverseKinematics find a pre-grasp and a touch at
    the target keeping every pair ``bound`` apart (PregraspFeasibility at that bound)?"""
    out = {name: {} for name in names}
    for bound in TOUCH_BOUNDS:
        rig = Rig(approach="normal", feasibility_check=False, repulsion=False)
        config = Config().with_overrides(reach={"safety_distance": bound, "repulsion": False,
                                                "path_planning": False})
        check = PregraspFeasibility(config=config, arm_joints=config.reach.joints,
                                    hand_parts=HAND_PARTS)
        context = check.diagram.CreateDefaultContext()
        plant, pc = rig.built.plant, rig.pc
        q = plant.GetPositions(pc)
        X_PW = plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
        for name in names:
            p_W, n_W = TARGETS[name]
            p, n = X_PW @ p_W, X_PW.rotation() @ n_W
            bodies = [int(plant.GetBodyByName(b).index()) for b in _touched(plant, pc, p_W)]
            verdict = check.check(context, q, p + config.reach.standoff * n, n,
                                  contact_point=p, target_bodies=bodies)
            out[name][bound] = verdict.feasible
    return out


def run_drake(p_W, n_W) -> dict:
    config = reach_config(approach="normal")
    with quiet_c_stdout():
        probe = build_diffik_approach(config, DiffIkSetup())
        target = _touched(probe.plant, probe.plant_context, p_W)
        rig = build_diffik_approach(config, DiffIkSetup(
            collision_safety=DRAKE_SAFETY, collision_influence=0.1,
            collision_exempt=target[:1]))   # its own body only: DiffIK has no phases,
        # and the rest of the touched surface exempt all the way lets its hand through the rim
        plant, pc = rig.plant, rig.plant_context
        X_PW = plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
        rig.simulator.AdvanceTo(GOAL_AT)
        watch = Watch(plant, pc, target)
        rig.goal(X_PW @ p_W, X_PW.rotation() @ n_W)
        t = GOAL_AT
        while t < DURATION:
            t += SAMPLE
            rig.simulator.AdvanceTo(t)
            watch.sample()
            if rig.state().phase in ("holding", "blocked"):
                break
    s = rig.state()
    reason = s.reason or (f"no {'pre-grasp' if s.pregrasp_time is None else 'contact'} in "
                          f"{DURATION:g} s" if s.phase != "holding" else "")
    if s.zero_steps:
        reason += f" ({s.zero_steps} QP steps returned zero velocity)"
    return {"ok": s.phase == "holding", "phase": s.phase, "contact": s.contact_time,
            "clearance": watch.clearance, "pair": watch.pair, "peak": watch.peak,
            "reason": reason, "check_ms": None, "path": None, "safety": DRAKE_SAFETY}


def fmt(x, scale=1.0, digits=1) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}f}"


def step_costs() -> list[list]:
    """Our step at a pose near the rim (on the way to the rim's right), with and without the
    collision terms, against the period and one simulated period of the whole rig."""
    rows = []
    for label, reach in (("with the collision terms (sweep damper)", {"repulsion": True}),
                         ("with the collision terms (QP damper)",
                          {"repulsion": True, "damper": "qp"}),
                         ("without", {"repulsion": False})):
        rig = Rig(approach="normal", **reach)
        p, n = TARGETS["rim right (rim)"]
        rig.goal(p, frame="world", normal=n)
        rig.sim.AdvanceTo(1.0)
        reach_sys = rig.built.systems["reach.integrator"]
        costs = []
        for _ in range(20):
            clone, out = rig.context.Clone(), rig.context.Clone()
            rc = reach_sys.GetMyContextFromRoot(clone)
            for port in (reach_sys.verdict_input_port(), reach_sys.transforms_input_port(),
                         reach_sys.robot_state_input_port(),
                         reach_sys.contact_results_input_port(),
                         reach_sys.query_object_input_port()):
                port.EvalAbstract(rc)
            state = reach_sys.GetMyMutableContextFromRoot(out).get_mutable_state()
            start = time.perf_counter()
            reach_sys._update(rc, state)
            costs.append(time.perf_counter() - start)
        start = time.perf_counter()
        rig.sim.AdvanceTo(rig.context.get_time() + 0.5)
        sim_period = (time.perf_counter() - start) / 5
        step = float(np.median(costs))
        rows.append([label, f"{step * 1000:.2f}", f"{step / 0.1 * 100:.1f}%",
                     f"{sim_period * 1000:.0f}", f"{step / sim_period * 100:.1f}%"])
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the first 6 targets")
    parser.add_argument("--only", metavar="WORD", action="append",
                        help="only the variants whose name contains WORD (repeatable; "
                             "'Drake' for DiffIK)")
    args = parser.parse_args(argv)
    names = list(TARGETS)[:6] if args.quick else list(TARGETS)
    chosen = [v for v in (*VARIANTS, DRAKE) if not args.only or any(w in v for w in args.only)]
    print_header("bench_collision: the collision-aware reach against Drake's DiffIK with a "
                 "CollisionConstraint (targets past the rim, column and dashboard edge)")
    results = {v: [] for v in chosen}
    for i, name in enumerate(names):
        p, n = TARGETS[name]
        for variant, reach in VARIANTS.items():
            if variant in results:
                progress(f"target {i + 1}/{len(names)} {name}: {variant}")
                results[variant].append(run_ours(p, n, **reach))
        if DRAKE in results:
            progress(f"target {i + 1}/{len(names)} {name}: Drake DiffIK")
            results[DRAKE].append(run_drake(p, n))
    progress("InverseKinematics: which targets can be touched keeping 5 mm and 13 mm")
    touch = touchable(names)
    rows = []
    for i, name in enumerate(names):
        ik = " / ".join("yes" if touch[name][b] else "no" for b in TOUCH_BOUNDS)
        for j, (variant, runs) in enumerate(results.items()):
            r = runs[i]
            path = r["path"]
            planned = "—" if not path else (
                f"{path['waypoints']} wp, {path['seconds'] * 1000:.0f} ms" if path["found"]
                else "none found")
            rows.append([name if j == 0 else "", ik if j == 0 else "", variant,
                         r["phase"], fmt(r["contact"], digits=2), fmt(r["clearance"], 1000),
                         r["pair"] or "—", fmt(r["peak"], digits=0), fmt(r["check_ms"], digits=0),
                         planned, (r["reason"] or "")[:90]])
    print_table("Table 1: per target (holding = success; touchable = IK finds a pre-grasp and "
                "a touch keeping 5 mm / 13 mm; clearance: least arm-obstacle distance over the "
                "run, mm; safety_distance 10 mm for ours unless named, 5 mm for Drake's; "
                "path: the planned way out of a local minimum)",
                ["target", "touchable 5/13 mm", "controller", "end", "contact s",
                 "min clearance mm", "closest pair", "peak N", "check ms", "path", "why not"],
                rows, left=3)
    summary = []
    for variant, runs in results.items():
        ok = [r for r in runs if r["ok"]]
        kept = [r for r in ok if r["clearance"] >= r["safety"]]
        summary.append([
            variant, f"{runs[0]['safety'] * 1000:g}", f"{len(ok)}/{len(runs)}",
            f"{len(kept)}/{len(runs)}",
            fmt(float(np.median([r["contact"] for r in ok])) if ok else None, digits=2),
            fmt(min((r["clearance"] for r in ok), default=None), 1000),
            str(sum(1 for r in runs if r["clearance"] < r["safety"])),
            str(sum(1 for r in runs if r["phase"] == "rejected")),
            str(sum(1 for r in runs if r["path"])),
            fmt(max((r["peak"] for r in runs), default=None), digits=0)])
    able = [sum(1 for name in names if touch[name][b]) for b in TOUCH_BOUNDS]
    print_table(f"Table 2: summary (IK finds a touch keeping 5 mm at {able[0]} of "
                f"{len(names)} targets, 13 mm at {able[1]})",
                ["controller", "safety mm", "success", "success keeping its safety distance",
                 "median contact s", "least clearance on a success mm",
                 "targets with an arm body inside its safety distance", "rejected before moving",
                 "paths planned", "largest arm force N"], summary)
    print_table("Table 3: cost of one of our steps at a pose near the rim (median of 20)",
                ["step", "ms", "of the 0.1 s period", "one simulated 0.1 s (ms)",
                 "of that"], step_costs())
    return 0


if __name__ == "__main__":
    sys.exit(main())
