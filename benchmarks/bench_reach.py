"""Time to converge over the reach target set: our JacobianTransposeIntegrator side by side with
Drake's DifferentialInverseKinematicsIntegrator driving the same drooping arm to the same points
under the same joint velocity limit.

Run from the repository root as ``python -m benchmarks.bench_reach`` (or
``python benchmarks/bench_reach.py``). Prints the machine, a per-target table and a summary
table; progress goes to stderr. ``--quick`` runs 3 targets.

Both controllers feed the right arm's part of the plant's desired state through the same
JointCommandMux, into MultibodyPlant's built-in joint PD with the same gains and no gravity
feed-forward, so both fight the same droop. For every target (the hand's start position in
``pelvis`` plus one of reach_rig.TARGET_OFFSETS, the tests' target set) the diagram runs
``--duration`` s of simulated time and the hand error is sampled every 0.05 s; time to converge
is the first sample from which the error stays below 1 cm to the end of the run, the final
error is the last sample.

Drake's DiffIK: a separate control plant parsed from models/robot.sdf, the pelvis welded to the
world at the simulated pelvis pose, the end effector the ``r_hand`` frame measured in ``pelvis``
(the ``frame_A`` overload, input ``X_AE_desired``); translation only (end-effector velocity flag
[0, 0, 0, 1, 1, 1]); joint velocity limits ±max_step/period on the six right-arm joints and 0 on
the waist and neck (so they cannot move); joint position limits from the model. Its integrator
starts from the measured joint angles (its initialization event reads ``robot_state``) and runs
open loop (``use_robot_state`` = False), as the integrator is meant to be used; the commanded
velocity is the finite difference of its successive joint positions.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from pydrake.math import RigidTransform  # noqa: E402
from pydrake.multibody.inverse_kinematics import (  # noqa: E402
    DifferentialInverseKinematicsIntegrator,
    DifferentialInverseKinematicsParameters,
)
from pydrake.multibody.parsing import Parser  # noqa: E402
from pydrake.multibody.plant import MultibodyPlant  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem  # noqa: E402
from pydrake.systems.primitives import ConstantVectorSource, MatrixGain  # noqa: E402

from benchmarks.reach_rig import TARGET_OFFSETS, Rig, reach_config  # noqa: E402
from benchmarks.report import print_header, print_table, progress  # noqa: E402
from diagram.config import Config  # noqa: E402
from diagram.scene import add_scene, set_start_pose, start_positions  # noqa: E402
from diagram.systems.gravity_feedforward import GravityFeedForward  # noqa: E402
from diagram.systems.joint_command import JointCommandMux  # noqa: E402
from models import MODELS_DIR  # noqa: E402

SAMPLE = 0.05          # s between hand-error samples
THRESHOLD = 0.01       # m, "converged" below this
HAND, BASE = "r_hand", "pelvis"
DASH = "—"


# ------------------------------------------------------------------------------ measurement
@dataclass
class Run:
    """One controller driving the hand to one target."""

    times: np.ndarray
    errors: np.ndarray      # m, |p_goal − p_hand| at each sample
    wall: float             # s of wall time for the simulation
    command_error: float | None = None   # m, DiffIK's own FK of its commanded q vs the goal

    @property
    def converge_time(self) -> float:
        """First sample time from which the error stays below THRESHOLD (inf: never)."""
        above = np.nonzero(self.errors >= THRESHOLD)[0]
        if above.size == 0:
            return float(self.times[0])
        last = int(above[-1])
        return math.inf if last == len(self.errors) - 1 else float(self.times[last + 1])

    @property
    def final_error(self) -> float:
        return float(self.errors[-1])


def hand_in_pelvis(plant, plant_context) -> np.ndarray:
    return plant.CalcPointsPositions(plant_context, plant.GetFrameByName(HAND), np.zeros(3),
                                     plant.GetFrameByName(BASE)).reshape(3)


def sample_errors(simulator: Simulator, plant, plant_context, goal: np.ndarray,
                  duration: float) -> Run:
    steps = round(duration / SAMPLE)
    times = np.arange(steps + 1) * SAMPLE
    errors = np.empty(steps + 1)
    errors[0] = np.linalg.norm(goal - hand_in_pelvis(plant, plant_context))
    start = time.perf_counter()
    for k in range(1, steps + 1):
        simulator.AdvanceTo(times[k])
        errors[k] = np.linalg.norm(goal - hand_in_pelvis(plant, plant_context))
    return Run(times, errors, time.perf_counter() - start)


# ------------------------------------------------------------------------------ ours
def run_ours(offset, mode: str, duration: float, gravity_ff: bool = False) -> Run:
    """reach_rig.Rig, as the tests use it: bare scene, StampedTransformStore and
    JacobianTransposeIntegrator, the goal fixed on the integrator's input as a PointStamped in
    pelvis."""
    rig = Rig(plant={"gravity_feedforward": True} if gravity_ff else None, mode=mode)
    plant = rig.built.plant
    goal = hand_in_pelvis(plant, rig.pc) + np.asarray(offset, float)
    rig.goal(goal)
    return sample_errors(rig.sim, plant, rig.pc, goal, duration)


# ------------------------------------------------------------------------------ Drake's DiffIK
class DiffIkArmCommand(LeafSystem):
    """DiffIK's joint positions -> the arm's desired state [q_arm, v_arm] for JointCommandMux.

    v_arm is the finite difference of DiffIK's successive outputs: an update at DiffIK's own
    period and phase stores the output as it was before DiffIK's simultaneous update, so after
    both have run the output is (q_k − q_{k−1}) / h, without delay. ``velocity="zero"``
    commands zero velocities instead.
    """

    def __init__(self, *, num_positions: int, arm_q_indices, time_step: float,
                 velocity: str = "fd") -> None:
        super().__init__()
        self._idx = np.asarray(arm_q_indices, int)
        self._h = float(time_step)
        self._fd = velocity == "fd"
        n = len(self._idx)
        self._q_port = self.DeclareVectorInputPort("joint_positions", num_positions)
        self._q_prev = self.DeclareDiscreteState(n)
        self.DeclarePeriodicDiscreteUpdateEvent(self._h, 0.0, self._store)
        self.DeclareVectorOutputPort("arm_desired_state", BasicVector(2 * n), self._calc)

    def _store(self, context, discrete_state) -> None:
        q = np.asarray(self._q_port.Eval(context))[self._idx]
        discrete_state.get_mutable_vector(self._q_prev).SetFromVector(q)

    def _calc(self, context, output) -> None:
        q = np.asarray(self._q_port.Eval(context))[self._idx]
        if self._fd:
            v = (q - context.get_discrete_state(self._q_prev).get_value()) / self._h
        else:
            v = np.zeros_like(q)
        output.SetFromVector(np.concatenate([q, v]))


@dataclass
class DiffIkRig:
    """The same scene as ours, with Drake's DiffIK in place of the JacobianTransposeIntegrator."""

    diagram: object
    simulator: Simulator
    plant: MultibodyPlant
    plant_context: object
    diffik: DifferentialInverseKinematicsIntegrator
    diffik_context: object
    control_plant: MultibodyPlant     # kept alive: DiffIK holds a reference to it


def control_plant_at(X_W_pelvis: RigidTransform) -> MultibodyPlant:
    """robot.sdf alone, the pelvis welded to the world where the simulated pelvis is."""
    plant = MultibodyPlant(time_step=0.0)
    (robot,) = Parser(plant).AddModels(str(MODELS_DIR / "robot.sdf"))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("pelvis", robot), X_W_pelvis)
    plant.Finalize()
    return plant


def state_selector(sim_plant, control_plant, robot) -> np.ndarray:
    """Matrix mapping the simulated plant's full state to the control plant's, by joint name
    (the joints of model instance ``robot`` of the simulated plant)."""
    S = np.zeros((control_plant.num_multibody_states(), sim_plant.num_multibody_states()))
    nq_c, nq_s = control_plant.num_positions(), sim_plant.num_positions()
    for index in control_plant.GetJointIndices():
        joint = control_plant.get_joint(index)
        if joint.num_positions() == 0:
            continue
        if joint.num_positions() != 1 or joint.num_velocities() != 1:
            raise ValueError(f"joint {joint.name()!r}: only 1-dof joints are mapped")
        sim_joint = sim_plant.GetJointByName(joint.name(), robot)
        S[joint.position_start(), sim_joint.position_start()] = 1.0
        S[nq_c + joint.velocity_start(), nq_s + sim_joint.velocity_start()] = 1.0
    return S


def diffik_parameters(control_plant, arm_joints, time_step: float, v_max: float
                      ) -> DifferentialInverseKinematicsParameters:
    nq, nv = control_plant.num_positions(), control_plant.num_velocities()
    params = DifferentialInverseKinematicsParameters(nq, nv)
    params.set_time_step(time_step)
    # Position only: the rows of the spatial velocity in E are [ω; v]; drop ω.
    params.set_end_effector_velocity_flag(np.array([False, False, False, True, True, True]))
    v_hi = np.zeros(nv)
    for name in arm_joints:
        v_hi[control_plant.GetJointByName(name).velocity_start()] = v_max
    params.set_joint_velocity_limits((-v_hi, v_hi))     # 0 on the waist and neck: held
    params.set_joint_position_limits((control_plant.GetPositionLowerLimits(),
                                      control_plant.GetPositionUpperLimits()))
    return params


def build_diffik_rig(config: Config, time_step: float, velocity: str) -> DiffIkRig:
    builder = DiagramBuilder()
    scene = add_scene(builder, config)
    plant = scene.plant
    mux = builder.AddNamedSystem("joint_command", JointCommandMux(
        joint_names=scene.actuated_joints, q_start=start_positions(scene, config),
        arm_joints=config.reach.joints, neck_scan=config.neck_scan))
    builder.Connect(mux.desired_state_output_port(),
                    plant.get_desired_state_input_port(scene.robot))
    if config.plant.gravity_feedforward:
        gff = builder.AddNamedSystem("gravity_feedforward",
                                     GravityFeedForward(plant=plant, robot=scene.robot))
        builder.Connect(plant.get_state_output_port(), gff.get_input_port(0))
        builder.Connect(gff.get_output_port(0), plant.get_actuation_input_port(scene.robot))
    else:
        zero = builder.AddNamedSystem("zero_actuation", ConstantVectorSource(
            [0.0] * plant.num_actuated_dofs(scene.robot)))
        builder.Connect(zero.get_output_port(), plant.get_actuation_input_port(scene.robot))

    # The pelvis is welded to the seat, so its pose does not depend on the state.
    sim_context = plant.CreateDefaultContext()
    X_W_pelvis = plant.GetFrameByName(BASE).CalcPoseInWorld(sim_context)
    control = control_plant_at(X_W_pelvis)
    v_max = config.reach.max_step / config.reach.period
    params = diffik_parameters(control, config.reach.joints, time_step, v_max)
    diffik = builder.AddNamedSystem("diffik", DifferentialInverseKinematicsIntegrator(
        control, control.GetFrameByName(BASE), control.GetFrameByName(HAND), time_step, params))
    to_control = builder.AddNamedSystem("to_control_state",
                                        MatrixGain(state_selector(plant, control, scene.robot)))
    builder.Connect(plant.get_state_output_port(), to_control.get_input_port())
    builder.Connect(to_control.get_output_port(), diffik.GetInputPort("robot_state"))

    arm_q = [control.GetJointByName(n).position_start() for n in config.reach.joints]
    adapter = builder.AddNamedSystem("arm_command", DiffIkArmCommand(
        num_positions=control.num_positions(), arm_q_indices=arm_q, time_step=time_step,
        velocity=velocity))
    builder.Connect(diffik.GetOutputPort("joint_positions"), adapter.get_input_port(0))
    builder.Connect(adapter.get_output_port(0), mux.arm_desired_state_input_port())
    diagram = builder.Build()

    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    set_start_pose(plant, plant_context, config)
    diffik_context = diffik.GetMyMutableContextFromRoot(context)
    diffik.GetInputPort("use_robot_state").FixValue(diffik_context, False)
    # The adapter's "previous" positions start at the measured arm angles (as DiffIK's do).
    q0 = to_control.get_output_port().Eval(to_control.GetMyContextFromRoot(context))
    adapter_context = adapter.GetMyMutableContextFromRoot(context)
    adapter_context.SetDiscreteState(np.asarray(q0)[arm_q])
    return DiffIkRig(diagram, Simulator(diagram, context), plant, plant_context, diffik,
                     diffik_context, control)


def run_diffik(offset, config: Config, time_step: float, velocity: str, duration: float) -> Run:
    rig = build_diffik_rig(config, time_step, velocity)
    plant, pc = rig.plant, rig.plant_context
    X_PE = plant.GetFrameByName(HAND).CalcPose(pc, plant.GetFrameByName(BASE))
    goal = X_PE.translation() + np.asarray(offset, float)
    rig.diffik.GetInputPort("X_AE_desired").FixValue(
        rig.diffik_context, RigidTransform(X_PE.rotation(), goal))
    rig.simulator.Initialize()
    run = sample_errors(rig.simulator, plant, pc, goal, duration)
    X_AE = rig.diffik.ForwardKinematics(rig.diffik_context)
    run.command_error = float(np.linalg.norm(X_AE.translation() - goal))
    return run


# ------------------------------------------------------------------------------ report
@dataclass(frozen=True)
class Controller:
    key: str
    label: str
    run: object          # offset -> Run


def fmt_time(t: float) -> str:
    return DASH if not math.isfinite(t) else f"{t:.2f}"


def fmt_mm(e: float | None) -> str:
    return DASH if e is None else f"{e * 1000:.1f}"


def summarize(runs: list[Run]) -> dict:
    times = np.array([r.converge_time for r in runs])
    finals = np.array([r.final_error for r in runs])
    return {
        "converged": int(np.isfinite(times).sum()),
        "n": len(runs),
        "median_t": float(np.median(times)),
        "worst_t": float(np.max(times)),
        "median_e": float(np.median(finals)),
        "worst_e": float(np.max(finals)),
        "wall": float(np.mean([r.wall for r in runs])),
    }


def ratio_line(name: str, ours: dict, theirs: dict, target: float) -> str:
    a, b = ours["median_t"], theirs["median_t"]
    if not math.isfinite(b):
        verdict = ("n/a: Drake's median target never gets below 1 cm "
                   f"({theirs['converged']}/{theirs['n']} converge); ours "
                   f"{fmt_time(a)} s ({ours['converged']}/{ours['n']} converge)")
        return f"ours / {name}, median time to 1 cm: {verdict}"
    if not math.isfinite(a):
        return (f"ours / {name}, median time to 1 cm: ours never converges on the median "
                f"target, Drake {fmt_time(b)} s -> FAIL (target <= {target:.1f}x)")
    ratio = a / b
    verdict = "PASS" if ratio <= target else "FAIL"
    return (f"ours / {name}, median time to 1 cm: {fmt_time(a)} s / {fmt_time(b)} s = "
            f"{ratio:.2f}x (target <= {target:.1f}x) -> {verdict}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_reach",
        description="Time to converge over the reach target set: our JacobianTransposeIntegrator "
                    "vs Drake's DifferentialInverseKinematicsIntegrator, same drooping arm, same "
                    "targets, same joint velocity limit (max_step / period).")
    parser.add_argument("--quick", action="store_true", help="3 targets instead of all 12")
    parser.add_argument("--duration", type=float, default=8.0,
                        help="simulated seconds per target (default 8)")
    parser.add_argument("--diffik-step", type=float, default=0.01,
                        help="DiffIK's integration time step in s (default 0.01; an extra row "
                             "always runs it at our period)")
    parser.add_argument("--diffik-velocity", choices=("fd", "zero"), default="fd",
                        help="desired joint velocities fed with DiffIK's positions: finite "
                             "difference of successive outputs (default) or zero")
    parser.add_argument("--target-ratio", type=float, default=1.2,
                        help="pass when ours/Drake's median time is at most this (default 1.2)")
    args = parser.parse_args(argv)
    if args.duration <= 0 or args.diffik_step <= 0:
        parser.error("--duration and --diffik-step must be positive")

    logging.getLogger("drake").setLevel(logging.ERROR)   # texture notes, DiffIK "stuck" logs
    config = reach_config()
    period = config.reach.period
    v_max = config.reach.max_step / period
    no_droop = config.with_overrides(plant={"gravity_feedforward": True})
    offsets = TARGET_OFFSETS[::4] if args.quick else list(TARGET_OFFSETS)
    T = args.duration
    h, vel = args.diffik_step, args.diffik_velocity

    controllers = [
        Controller("ours", "ours, commanded mode",
                   lambda o: run_ours(o, "commanded", T)),
        Controller("diffik", f"Drake DiffIK, h={h:g} s",
                   lambda o: run_diffik(o, config, h, vel, T)),
        Controller("ours_actual", "ours, actual mode (extra)",
                   lambda o: run_ours(o, "actual", T)),
        Controller("diffik_period", f"Drake DiffIK, h={period:g} s = our period (extra)",
                   lambda o: run_diffik(o, config, period, vel, T)),
        Controller("diffik_nodroop", f"Drake DiffIK, h={h:g} s, gravity ff, no droop (ref.)",
                   lambda o: run_diffik(o, no_droop, h, vel, T)),
        Controller("ours_nodroop", "ours, commanded, gravity ff, no droop (ref.)",
                   lambda o: run_ours(o, "commanded", T, gravity_ff=True)),
    ]
    if math.isclose(h, period):
        controllers = [c for c in controllers if c.key != "diffik_period"]

    print_header("Reach benchmark: JacobianTransposeIntegrator against Drake's "
                 "DifferentialInverseKinematicsIntegrator" + (" (--quick)" if args.quick else ""))
    print(f"targets: {len(offsets)} offsets (m, pelvis) from the hand's start position; "
          f"{T:g} s simulated each, error sampled every {SAMPLE:g} s; converged = below "
          f"{THRESHOLD * 100:g} cm from then on; joint velocity limit {v_max:g} rad/s "
          f"(max_step {config.reach.max_step:g} rad / period {period:g} s) on each arm joint; "
          f"arm PD without gravity feed-forward (droop) unless marked")
    print(flush=True)

    results: dict[str, list[Run]] = {c.key: [] for c in controllers}
    wall_start = time.perf_counter()
    for i, offset in enumerate(offsets):
        for c in controllers:
            run = c.run(offset)
            results[c.key].append(run)
            progress(f"[{i + 1}/{len(offsets)}] {tuple(offset)} {c.key}: "
                     f"t(1 cm) {fmt_time(run.converge_time)} s, final "
                     f"{fmt_mm(run.final_error)} mm, {run.wall:.1f} s wall")

    rows = []
    for i, offset in enumerate(offsets):
        ours, dik = results["ours"][i], results["diffik"][i]
        rows.append([
            str(i + 1), "(" + ", ".join(f"{v:+.2f}" for v in offset) + ")",
            f"{np.linalg.norm(offset):.3f}",
            fmt_time(ours.converge_time), fmt_mm(ours.final_error),
            fmt_time(dik.converge_time), fmt_mm(dik.final_error), fmt_mm(dik.command_error),
        ])
    print_table(f"Per target (ours: commanded mode; Drake: DiffIK h={h:g} s, velocities {vel})",
                ["#", "offset (m)", "dist (m)", "ours t 1cm (s)", "ours final (mm)",
                 "DiffIK t 1cm (s)", "DiffIK final (mm)", "DiffIK cmd FK err (mm)"], rows,
                left=2)

    summaries = {c.key: summarize(results[c.key]) for c in controllers}
    rows = []
    for c in controllers:
        s = summaries[c.key]
        rows.append([c.label, f"{s['converged']}/{s['n']}", fmt_time(s["median_t"]),
                     fmt_time(s["worst_t"]), fmt_mm(s["median_e"]), fmt_mm(s["worst_e"]),
                     f"{s['wall']:.1f}"])
    print_table("Summary (time to converge below 1 cm and stay; final error at the end of the "
                "run)", ["controller", "converged", "median t (s)", "worst t (s)",
                         "median final (mm)", "worst final (mm)", "wall/run (s)"], rows)
    print(ratio_line(f"Drake DiffIK h={h:g} s", summaries["ours"], summaries["diffik"],
                     args.target_ratio))
    print(ratio_line("Drake DiffIK without droop (reference)", summaries["ours"],
                     summaries["diffik_nodroop"], args.target_ratio))
    print(ratio_line("Drake DiffIK, both without droop", summaries["ours_nodroop"],
                     summaries["diffik_nodroop"], args.target_ratio).replace(
                         "ours /", "ours without droop /"))
    print(f"total wall time: {time.perf_counter() - wall_start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
