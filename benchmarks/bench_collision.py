"""Collision-aware reach (issue 13): targets whose straight way from the start pose passes the
rim, the column or the dashboard's edge, for ours with the collision-aware step (the velocity
damper, the default), ours with it and the planned pre-grasp posture, ours without it, and
Drake's DifferentialInverseKinematicsSystem with a CollisionConstraint (safety 0.005 m,
influence 0.1 m) in the same scene.

Run from the repository root as ``python -m benchmarks.bench_collision``; ``--quick`` runs the
first 6 targets.

Each run starts from the start pose with one goal (world point and surface normal, towards the
robot) at t = 0.1 s and lasts until "holding" (success), "blocked", a rejection before moving
(ours: no collision-free pre-grasp), or 8 s. Every 0.02 s the benchmark measures, the same way
for all, the least signed distance from an arm body (r_uarm, r_larm, r_wrist, the hand and
its fingers) to any body that is not the arm (cabin, wheel, shifter, the robot's torso and
thighs), the hand's distance to the goal's own body left out; and the largest arm contact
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
from diagram.systems.jacobian_transpose import ARM_BODIES  # noqa: E402
from models import geometry as g  # noqa: E402

DURATION = 8.0
GOAL_AT = 0.1
SAMPLE = 0.02
HAND_PARTS = ("r_wrist", "r_hand_link", "r_finger_a_link", "r_finger_b_link")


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

VARIANTS = {       # the defaults: the plan-before-execute check and the damper on
    "ours, damper (default)": {"feasibility_check": True, "repulsion": True},
    "ours, damper + planned posture": {"feasibility_check": True, "repulsion": True,
                                       "plan_posture": True},
    "ours, no collision terms": {"feasibility_check": True, "repulsion": False},
}


def _body_near(plant, plant_context, p_W) -> str | None:
    query = plant.get_geometry_query_input_port().Eval(plant_context)
    inspector = query.inspector()
    robot_bodies = {plant.GetBodyByName(n).index() for n in ARM_BODIES}
    hits = []
    for h in query.ComputeSignedDistanceToPoint(p_W, 0.05):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(h.id_G))
        if body.index() not in robot_bodies:
            hits.append((h.distance, body.name()))
    return min(hits)[1] if hits else None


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
            if arm.index() in self.hand and other.name() == self.target:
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
    watch = Watch(rig.built.plant, rig.pc, _body_near(rig.built.plant, rig.pc, p_W))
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
            "check_ms": 1000 * s.feasibility["seconds"] if s.feasibility else None}


def run_drake(p_W, n_W) -> dict:
    config = reach_config(approach="normal")
    with quiet_c_stdout():
        probe = build_diffik_approach(config, DiffIkSetup())
        target = _body_near(probe.plant, probe.plant_context, p_W)
        rig = build_diffik_approach(config, DiffIkSetup(
            collision_safety=0.005, collision_influence=0.1,
            collision_exempt=(target,) if target else ()))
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
            "reason": reason, "check_ms": None}


def fmt(x, scale=1.0, digits=1) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}f}"


def step_costs() -> list[list]:
    """Our step at a pose near the rim (on the way to the rim's right), with and without the
    collision terms, against the period and one simulated period of the whole rig."""
    rows = []
    for label, reach in (("with the collision terms", {"repulsion": True}),
                         ("without", {"repulsion": False})):
        rig = Rig(approach="normal", **reach)
        p, n = TARGETS["rim right (rim)"]
        rig.goal(p, frame="world", normal=n)
        rig.sim.AdvanceTo(1.0)
        reach_sys = rig.reach
        costs = []
        for _ in range(20):
            clone, out = rig.context.Clone(), rig.context.Clone()
            rc = reach_sys.GetMyContextFromRoot(clone)
            for port in (reach_sys.goal_input_port(), reach_sys.transforms_input_port(),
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
    args = parser.parse_args(argv)
    names = list(TARGETS)[:6] if args.quick else list(TARGETS)
    print_header("bench_collision: the collision-aware reach against Drake's DiffIK with a "
                 "CollisionConstraint (targets past the rim, column and dashboard edge)")
    results = {v: [] for v in (*VARIANTS, "Drake DiffIK + CollisionConstraint")}
    for i, name in enumerate(names):
        p, n = TARGETS[name]
        for variant, reach in VARIANTS.items():
            progress(f"target {i + 1}/{len(names)} {name}: {variant}")
            results[variant].append(run_ours(p, n, **reach))
        progress(f"target {i + 1}/{len(names)} {name}: Drake DiffIK")
        results["Drake DiffIK + CollisionConstraint"].append(run_drake(p, n))
    rows = []
    for i, name in enumerate(names):
        for variant, runs in results.items():
            r = runs[i]
            rows.append([name if variant.startswith("ours, damper (") else "", variant,
                         r["phase"], fmt(r["contact"], digits=2), fmt(r["clearance"], 1000),
                         r["pair"] or "—", fmt(r["peak"], digits=0), fmt(r["check_ms"], digits=0),
                         (r["reason"] or "")[:90]])
    print_table("Table 1: per target (holding = success; clearance: least arm-obstacle "
                "distance over the run, mm; safety_distance 10 mm for ours, 5 mm for Drake's)",
                ["target", "controller", "end", "contact s", "min clearance mm", "closest pair",
                 "peak N", "check ms", "why not"], rows, left=2)
    summary = []
    for variant, runs in results.items():
        ok = [r for r in runs if r["ok"]]
        summary.append([
            variant, f"{len(ok)}/{len(runs)}",
            fmt(float(np.median([r["contact"] for r in ok])) if ok else None, digits=2),
            fmt(min((r["clearance"] for r in ok), default=None), 1000),
            str(sum(1 for r in runs if r["phase"] == "rejected")),
            fmt(max((r["peak"] for r in runs), default=None), digits=0)])
    print_table("Table 2: summary", ["controller", "success", "median contact s",
                                     "least clearance on a success mm", "rejected before moving",
                                     "largest arm force N"], summary)
    print_table("Table 3: cost of one of our steps at a pose near the rim (median of 20)",
                ["step", "ms", "of the 0.1 s period", "one simulated 0.1 s (ms)",
                 "of that"], step_costs())
    return 0


if __name__ == "__main__":
    sys.exit(main())
