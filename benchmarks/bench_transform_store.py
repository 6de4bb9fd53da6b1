"""Speed of the TransformBuffer and of the StampedTransformStore in a stepped diagram.

Run from the repository root as ``python -m benchmarks.bench_transform_store`` or
``python benchmarks/bench_transform_store.py``. Prints one table; ``--quick`` runs shorter.
"""

from __future__ import annotations

import argparse
import copy
import math
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from pydrake.math import RigidTransform, RollPitchYaw  # noqa: E402
from pydrake.multibody.plant import MultibodyPlant  # noqa: E402
from pydrake.multibody.tree import FixedOffsetFrame, RevoluteJoint, SpatialInertia  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import DiagramBuilder  # noqa: E402

from benchmarks.report import print_table  # noqa: E402
from diagram.systems.transform_buffer import TransformBuffer  # noqa: E402
from diagram.systems.transform_store import StampedTransformStore  # noqa: E402
from diagram.types import Header, PointStamped  # noqa: E402

PLANT_STEP = 0.001  # s, discrete plant time step
PLANT_STEP_SCENE = 0.002  # s, the robot scene's plant step (Config().plant.time_step)
STORE_PERIOD = 0.01  # s, 100 Hz
CACHE = 10.0  # s, the store's default cache_duration


def chain_plant(n_links: int) -> tuple[MultibodyPlant, dict[str, tuple[str, str]]]:
    """``n_links`` bodies on revolute joints in a chain (axes alternate z, y), and its tree."""
    plant = MultibodyPlant(time_step=PLANT_STEP)
    inertia = SpatialInertia.SolidBoxWithMass(1.0, 0.1, 0.1, 0.1)
    parent_frame = plant.world_frame()
    tree = {}
    parent_name = "world"
    for i in range(n_links):
        body = plant.AddRigidBody(f"link{i + 1}", inertia)
        axis = [0, 0, 1] if i % 2 == 0 else [0, 1, 0]
        plant.AddJoint(RevoluteJoint(f"j{i + 1}", parent_frame, body.body_frame(), axis))
        parent_frame = plant.AddFrame(
            FixedOffsetFrame(f"link{i + 1}_tip", body.body_frame(), RigidTransform([0.3, 0, 0]))
        )
        tree[body.name()] = (parent_name, body.name())
        parent_name = body.name()
    plant.Finalize()
    return plant, tree


def simulate(n_links: int, with_store: bool, warmup: float, seconds: float) -> dict[str, float]:
    """Wall time per plant step over ``seconds`` of simulation after ``warmup`` seconds (which
    fills the store's cache); with the store, also the time spent inside its update handler and
    the deep copies of its buffer that the framework makes (count and time)."""
    handler_times: list[float] = []
    copy_times: list[float] = []

    class TimedStore(StampedTransformStore):
        def _record(self, context, state):
            start = time.perf_counter()
            super()._record(context, state)
            handler_times.append(time.perf_counter() - start)

    builder = DiagramBuilder()
    plant, tree = chain_plant(n_links)
    builder.AddSystem(plant)
    if with_store:
        store = builder.AddSystem(
            TimedStore(plant=plant, tree=tree, period=STORE_PERIOD, cache_duration=CACHE)
        )
        builder.Connect(plant.get_state_output_port(), store.robot_state_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    plant_context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    plant.SetVelocities(plant_context, np.linspace(0.5, 1.5, plant.num_velocities()))
    simulator.Initialize()
    simulator.AdvanceTo(warmup)

    handler_times.clear()
    start = time.perf_counter()
    simulator.AdvanceTo(warmup + seconds)
    wall = time.perf_counter() - start

    if with_store:  # a short extra run with the buffer's __deepcopy__ instrumented
        original = TransformBuffer.__deepcopy__

        def timed_deepcopy(self, memo):
            start = time.perf_counter()
            result = original(self, memo)
            copy_times.append(time.perf_counter() - start)
            return result

        TransformBuffer.__deepcopy__ = timed_deepcopy
        try:
            updates_before = len(handler_times)
            simulator.AdvanceTo(warmup + seconds + 0.5)
            updates = len(handler_times) - updates_before
        finally:
            TransformBuffer.__deepcopy__ = original
    steps = round(seconds / PLANT_STEP)
    return {
        "step_us": wall / steps * 1e6,
        "handler_us": float(np.median(handler_times)) * 1e6 if handler_times else math.nan,
        "copies_per_update": len(copy_times) / updates if copy_times else math.nan,
        "copy_us": float(np.median(copy_times)) * 1e6 if copy_times else math.nan,
    }


def best_of(repeats: int, fn: Callable[[], dict[str, float]]) -> dict[str, float]:
    """The run with the lowest per-step time (the least disturbed by other processes)."""
    return min((fn() for _ in range(repeats)), key=lambda r: r["step_us"])


def per_call_us(fn: Callable[[], object], min_seconds: float) -> float:
    """Wall time of ``fn`` in µs: the best mean over 5 rounds of batches of ``min_seconds / 5``."""
    fn()
    best = math.inf
    for _ in range(5):
        calls, elapsed = 0, 0.0
        while elapsed < min_seconds / 5:
            start = time.perf_counter()
            for _ in range(100):
                fn()
            elapsed += time.perf_counter() - start
            calls += 100
        best = min(best, elapsed / calls * 1e6)
    return best


def faults_per_call(fn: Callable[[], object], calls: int) -> float:
    """Minor page faults per call of ``fn`` (fresh memory being touched)."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(calls):
        fn()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / calls


def filled_buffer(n_edges: int, n_samples: int, chain: bool) -> TransformBuffer:
    """``n_edges`` edges (one chain, or all children of world) with ``n_samples`` samples each
    at 100 Hz."""
    buf = TransformBuffer(cache_duration=n_samples * STORE_PERIOD)
    rng = np.random.default_rng(0)
    names = ["world"] + [f"f{i}" for i in range(n_edges)]
    for k in range(n_samples + 5):  # a few extra so that the rings have wrapped
        t = k * STORE_PERIOD
        for i in range(n_edges):
            parent = names[i] if chain else "world"
            X = RigidTransform(RollPitchYaw(rng.uniform(-1, 1, 3)), rng.uniform(-1, 1, 3))
            buf.set_transform(parent, names[i + 1], t, X)
    return buf


def _robot_scene(with_store: bool):
    from pydrake.systems.primitives import ConstantVectorSource

    from diagram.config import Config
    from diagram.scene import FRAME_TREE, add_scene, set_start_pose, start_positions, welded_edges
    from diagram.systems.joint_command import JointCommandMux

    cfg = Config()
    builder = DiagramBuilder()
    scene = add_scene(builder, cfg)
    plant = scene.plant
    mux = builder.AddSystem(JointCommandMux(joint_names=scene.actuated_joints,
                                            q_start=start_positions(scene, cfg),
                                            arm_joints=cfg.reach.joints))
    builder.Connect(mux.desired_state_output_port(),
                    plant.get_desired_state_input_port(scene.robot))
    zero = builder.AddSystem(ConstantVectorSource([0.0] * plant.num_actuated_dofs(scene.robot)))
    builder.Connect(zero.get_output_port(), plant.get_actuation_input_port(scene.robot))
    if with_store:
        StampedTransformStore.AddToBuilder(builder, plant=plant, tree=FRAME_TREE,
                                           static=welded_edges(plant))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    set_start_pose(plant, plant.GetMyMutableContextFromRoot(context), cfg)
    return cfg, scene, diagram, context


def robot_scene_step_us(with_store: bool, warmup: float, seconds: float) -> float:
    """Wall µs per plant step of the real robot-in-cabin plant (the frames of
    docs/architecture.md), with or without the store recording them at 100 Hz."""
    cfg, _, diagram, context = _robot_scene(with_store)
    sim = Simulator(diagram, context)
    sim.AdvanceTo(warmup)
    t0 = time.perf_counter()
    sim.AdvanceTo(warmup + seconds)
    return (time.perf_counter() - t0) / (seconds / cfg.plant.time_step) * 1e6


def robot_store_update_us(seconds: float) -> float:
    """Wall µs of one store update on the robot's frames, the store alone (its input fixed to
    the robot's start state), so the number is not buried in the plant's run-to-run noise."""
    from pydrake.systems.primitives import ConstantVectorSource

    from diagram.scene import FRAME_TREE, welded_edges

    _, scene, diagram, context = _robot_scene(False)
    plant = scene.plant
    x = plant.GetPositionsAndVelocities(plant.GetMyContextFromRoot(context))
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource(x))
    store = builder.AddSystem(StampedTransformStore(plant=plant, tree=FRAME_TREE,
                                                    static=welded_edges(plant)))
    builder.Connect(source.get_output_port(), store.robot_state_input_port())
    sim = Simulator(builder.Build())
    sim.AdvanceTo(CACHE + 0.5)                       # rings full: the steady state
    t0 = time.perf_counter()
    sim.AdvanceTo(CACHE + 0.5 + seconds)
    return (time.perf_counter() - t0) / (seconds / STORE_PERIOD) * 1e6


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="shorter runs, noisier numbers")
    args = parser.parse_args(argv)
    min_seconds = 0.05 if args.quick else 0.3
    warmup = 1.0 if args.quick else CACHE + 0.5
    seconds = 0.5 if args.quick else 2.0

    rows: list[tuple[str, str]] = []

    chain3 = filled_buffer(3, 1000, chain=True)
    t_latest = chain3.latest_common_time("world", "f2")
    t_mid = t_latest - 3.5 * STORE_PERIOD - 0.001
    point = PointStamped(header=Header(stamp=t_mid, frame_id="f2"), point=np.array([0.1, 0.2, 1]))
    rows += [
        (
            "lookup, 3-edge chain, latest (µs)",
            f"{per_call_us(lambda: chain3.lookup('world', 'f2'), min_seconds):.1f}",
        ),
        (
            "lookup, 3-edge chain, interpolated (µs)",
            f"{per_call_us(lambda: chain3.lookup('world', 'f2', t_mid), min_seconds):.1f}",
        ),
        (
            "can_transform, 3-edge chain (µs)",
            f"{per_call_us(lambda: chain3.can_transform('world', 'f2', t_mid), min_seconds):.1f}",
        ),
        (
            "transform_point, 3-edge chain (µs)",
            f"{per_call_us(lambda: chain3.transform_point(point, 'world'), min_seconds):.1f}",
        ),
    ]

    buf8 = filled_buffer(8, 1000, chain=False)
    deepcopy_us = per_call_us(lambda: copy.deepcopy(buf8), min_seconds)
    faults = faults_per_call(lambda: copy.deepcopy(buf8), 500)
    rows += [
        ("deepcopy, 8 edges x 1000 samples (µs)", f"{deepcopy_us:.1f}"),
        # ~0 when malloc reuses freed memory; ~60 when glibc trimmed the heap after each free.
        ("  minor page faults per deepcopy", f"{faults:.0f}"),
    ]
    X = RigidTransform(RollPitchYaw(0.1, 0.2, 0.3), [1.0, 2.0, 3.0])
    clock = [buf8.latest_common_time("world", "f0")]

    def insert_8() -> None:
        clock[0] += STORE_PERIOD
        for i in range(8):
            buf8.set_transform("world", f"f{i}", clock[0], X)

    rows.append(
        ("set_transform x 8 edges, full rings (µs)", f"{per_call_us(insert_8, min_seconds):.1f}")
    )

    repeats = 1 if args.quick else 3
    for n_links in (2, 8):
        bare = best_of(repeats, lambda n=n_links: simulate(n, False, warmup, seconds))
        stored = best_of(repeats, lambda n=n_links: simulate(n, True, warmup, seconds))
        label = f"{n_links}-link plant, {n_links} frames"
        rows += [
            (f"{label}: store handler per 100 Hz update (µs)", f"{stored['handler_us']:.1f}"),
            (f"{label}: framework deep copies per update", f"{stored['copies_per_update']:.1f}"),
            (f"{label}: one framework deep copy, in the loop (µs)", f"{stored['copy_us']:.1f}"),
            (f"{label}: diagram per 1 ms step, no store (µs)", f"{bare['step_us']:.1f}"),
            (f"{label}: diagram per 1 ms step, with store (µs)", f"{stored['step_us']:.1f}"),
            (f"{label}: ratio with / without", f"{stored['step_us'] / bare['step_us']:.2f}"),
            (
                f"{label}: store cost per update, all included (µs)",
                f"{(stored['step_us'] - bare['step_us']) * STORE_PERIOD / PLANT_STEP:.1f}",
            ),
        ]

    # The real scene: 9-DOF robot in the cabin, SAP, 2 ms steps; the store records the six
    # frames of docs/architecture.md (three of them welded, so static) every 5th step. Best of
    # several runs:
    # this VM's step time wanders by +-20% between runs, more than the store costs.
    scene_seconds = 1.0 if args.quick else 3.0
    step_us = min(robot_scene_step_us(False, 0.5, scene_seconds)
                  for _ in range(max(repeats, 2) + 1))
    update_us = min(robot_store_update_us(scene_seconds * 2) for _ in range(max(repeats, 2) + 1))
    per_step = update_us * PLANT_STEP_SCENE / STORE_PERIOD
    rows += [
        ("robot scene: diagram per 2 ms plant step, no store (µs)", f"{step_us:.1f}"),
        ("robot scene: one store update, 3 moving + 3 static frames (µs)", f"{update_us:.1f}"),
        ("robot scene: store per plant step, amortized (µs)", f"{per_step:.1f}"),
        ("robot scene: store share of a step (target <= 5%)", f"{per_step / step_us:.1%}"),
    ]

    print_table(
        f"StampedTransformStore / TransformBuffer (cache {CACHE:g} s at "
        f"{1 / STORE_PERIOD:g} Hz, plant step {PLANT_STEP * 1e3:g} ms, warm-up {warmup:g} s)",
        ["measurement", "value"],
        rows,
    )


if __name__ == "__main__":
    main()
