"""Reach benchmarks against Drake, in two sections, both real Drake simulations of the same plant.

Run from the repository root as ``python -m benchmarks.bench_reach`` (or
``python benchmarks/bench_reach.py``); ``--quick`` for a short run, ``--section`` for one of
the two. Prints the machine and the tables; progress goes to stderr.

**approach** (the issue "Reach with an approach"): on the scene's named targets (their visible
surface point and true normal as seen from the left camera at the start pose,
diagram.ground_truth), our JacobianTransposeIntegrator with approach "normal" (reach_rig.Rig)
against Drake's DifferentialInverseKinematicsSystem (benchmarks/diffik_approach.py: a
LeastSquaresCost on two position-only points, the palm centre and a point 0.15 m behind it along
the palm axis, so that the roll stays free, and a JointVelocityLimitConstraint of ±max_step/period
on the six arm joints, the only active dofs; its velocities integrated into the arm's desired
positions, fed to the same PD through the same JointCommandMux, so both droop alike). Both go
pre-grasp (palm at p + standoff·n, axis along −n; reached within pregrasp_tolerance and the
approach cone) → approach (along −n at approach_speed) → contact (> contact_force on the hand
from a cabin body; the command freezes) → holding. Measured per target and side: time to
pre-grasp and to contact (s simulated from the goal), palm +z vs −n and palm centre to the
picked point at contact, peak arm-cabin contact force and deepest arm-cabin penetration over the
run (every plant step, through a Simulator monitor), and the wall cost of one controller step:
the median over the steps while reaching (pre-grasp and approach) of one call timed on a clone
of the diagram's context at the step's own state, its inputs evaluated first (so plant, contact
and transform-store work is not counted): ours JacobianTransposeIntegrator._update (its
periodic step), theirs the commanded_velocity output calc of DifferentialInverseKinematicsSystem
(kinematics and the QP). Pass: our time to contact ≤ --target-ratio × theirs.

**position** (the 2013 notes' position-only reach): time to converge over the reach target set:
our JacobianTransposeIntegrator side by side with Drake's DifferentialInverseKinematicsIntegrator
driving the same drooping arm to the same points under the same joint velocity limit.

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
import contextlib
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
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
from pydrake.systems.framework import (  # noqa: E402
    BasicVector,
    DiagramBuilder,
    EventStatus,
    LeafSystem,
)
from pydrake.systems.primitives import ConstantVectorSource, MatrixGain  # noqa: E402

from benchmarks.diffik_approach import (  # noqa: E402
    DiffIkSetup,
    arm_cabin_contacts,
    build_diffik_approach,
    palm_angle_deg,
    palm_pose,
)
from benchmarks.reach_rig import (  # noqa: E402
    TARGET_OFFSETS,
    Rig,
    add_scene_with_command,
    reach_config,
)
from benchmarks.report import print_header, print_table, progress  # noqa: E402
from diagram.config import Config  # noqa: E402
from diagram.ground_truth import visible_surface_normal, visible_surface_point  # noqa: E402
from diagram.scene import set_start_pose  # noqa: E402
from diagram.systems.gravity_feedforward import GravityFeedForward  # noqa: E402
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
    scene, mux = add_scene_with_command(builder, config)
    plant = scene.plant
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


# ============================================================================== approach section
APPROACH_TARGETS = ("shifter_handle", "steering_wheel", "steering_wheel_hub", "dashboard")
CAMERA = "left_camera_optical_frame"
REACHING = ("depart", "pregrasp", "approach")
TOUCHED = ("contact", "holding")


@contextlib.contextmanager
def quiet_c_stdout():
    """OSQP (DiffIK's QP solver here) prints "Polishing not needed ..." from C to fd 1 on many
    solves; the tables are on stdout, so fd 1 goes to /dev/null while Drake's side runs."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.close(devnull)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


@dataclass
class ApproachRun:
    """One side's approach to one named target (s simulated from the goal, m, N, deg)."""

    pregrasp_time: float | None = None
    contact_time: float | None = None
    contact_angle: float | None = None     # palm +z vs −n at contact, deg
    contact_error: float | None = None     # palm centre to the picked point at contact, m
    peak_force: float = 0.0                # N, arm bodies vs cabin, over the run
    peak_at: float | None = None           # s simulated, when
    peak_pair: tuple = ()                  # (arm body, cabin body) of the largest contact then
    max_depth: float = 0.0                 # m, deepest arm-cabin penetration over the run
    costs: list = field(default_factory=list)   # s of wall time per controller step
    phase: str = ""                        # at the end of the run
    reason: str = ""
    steps: int = 0                         # Drake: QP evaluations
    zero_steps: int = 0                    # Drake: QP outputs exactly zero, palm off target
    sim_time: float = 0.0
    wall: float = 0.0

    @property
    def cost(self) -> float | None:
        return float(np.median(self.costs)) if self.costs else None


def target_in_world(plant, plant_context, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The named target's visible surface point and its normal (world) from the left camera."""
    cam = plant.GetFrameByName(CAMERA).CalcPoseInWorld(plant_context).translation()
    return visible_surface_point(name, cam), visible_surface_normal(name, cam)


def drive(simulator, plant, plant_context, robot, *, period: float, phase, step_cost,
          p_goal: np.ndarray, normal: np.ndarray, duration: float, hold: float,
          run: ApproachRun) -> ApproachRun:
    """Runs to ``hold`` s after contact (or the end of ``duration``, or a block), the controller
    step by step: before each of its steps (events at the boundary are still pending after
    AdvanceTo) ``step_cost()`` times that step while reaching. A monitor after every simulator
    step records the arm-cabin force and depth, and the palm at the first touched step."""

    def monitor(_root_context):
        force, depth, names = arm_cabin_contacts(plant, plant_context, robot)
        if force > run.peak_force:
            run.peak_force, run.peak_pair = force, names
            run.peak_at = plant_context.get_time()
        run.max_depth = max(run.max_depth, depth)
        if run.contact_angle is None and phase() in TOUCHED:
            X = palm_pose(plant, plant_context)
            run.contact_angle = palm_angle_deg(X, normal)
            run.contact_error = float(np.linalg.norm(X.translation() - p_goal))
        return EventStatus.DidNothing()

    simulator.set_monitor(monitor)
    start = time.perf_counter()
    t_stop = duration
    k = 0
    while True:
        k += 1
        t = k * period
        if t > t_stop + 1e-9:
            break
        simulator.AdvanceTo(t)
        ph = phase()
        if ph in REACHING:
            run.costs.append(step_cost())
        elif ph in TOUCHED and t_stop == duration:
            t_stop = min(duration, t + hold)
        elif ph == "blocked":
            break
    simulator.clear_monitor()
    run.wall = time.perf_counter() - start
    run.sim_time = simulator.get_context().get_time()
    run.phase = phase()
    return run


def run_ours_approach(name: str, duration: float, hold: float) -> ApproachRun:
    rig = Rig(approach="normal")
    plant, pc = rig.built.plant, rig.pc
    robot = rig.built.scene.robot
    p_W, n_W = target_in_world(plant, pc, name)
    X_PW = plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
    t_goal = rig.context.get_time()
    rig.goal(p_W, frame="world", normal=n_W)
    reach = rig.built.systems["reach.integrator"]

    def phase() -> str:
        return rig.status().phase

    def step_cost() -> float:
        # JacobianTransposeIntegrator's periodic step on a clone of the root context, its
        # inputs evaluated first; the new state goes into a second clone.
        clone, out = rig.context.Clone(), rig.context.Clone()
        rc = reach.GetMyContextFromRoot(clone)
        for port in (reach.verdict_input_port(), reach.transforms_input_port(),
                     reach.robot_state_input_port(), reach.contact_results_input_port()):
            port.EvalAbstract(rc)
        state = reach.GetMyMutableContextFromRoot(out).get_mutable_state()
        start = time.perf_counter()
        reach._update(rc, state)
        return time.perf_counter() - start

    run = drive(rig.sim, plant, pc, robot, period=rig.built.config.reach.period, phase=phase,
                step_cost=step_cost, p_goal=X_PW @ p_W, normal=X_PW.rotation() @ n_W,
                duration=duration, hold=hold, run=ApproachRun())
    s = rig.status()
    if s.pregrasp_time is not None:
        run.pregrasp_time = s.goal_time + s.pregrasp_time - t_goal
    if s.contact_time is not None:
        run.contact_time = s.goal_time + s.contact_time - t_goal
    run.reason = s.reason
    return run


def run_drake_approach(name: str, setup: DiffIkSetup, duration: float, hold: float
                       ) -> ApproachRun:
    config = reach_config(approach="normal")
    with quiet_c_stdout():
        rig = build_diffik_approach(config, setup)
        plant, pc = rig.plant, rig.plant_context
        p_W, n_W = target_in_world(plant, pc, name)
        X_PW = plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
        p, n = X_PW @ p_W, X_PW.rotation() @ n_W
        rig.goal(p, n)
        run = drive(rig.simulator, plant, pc, rig.robot, period=setup.time_step,
                    phase=lambda: rig.state().phase, step_cost=rig.time_step_cost,
                    p_goal=p, normal=n, duration=duration, hold=hold, run=ApproachRun())
    s = rig.state()
    run.pregrasp_time, run.contact_time = s.pregrasp_time, s.contact_time
    run.steps, run.zero_steps = s.steps, s.zero_steps
    if s.reason:
        run.reason = s.reason
    elif s.contact_time is None:
        run.reason = ("no pre-grasp" if s.pregrasp_time is None else "no contact") + \
            f" in {duration:g} s"
    return run


def fmt_opt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return DASH if x is None or not math.isfinite(x) else f"{x * scale:.{digits}f}"


def pair(a: str, b: str) -> str:
    return f"{a} | {b}"


def contact_verdict(ours: ApproachRun, theirs: ApproachRun, target: float
                    ) -> tuple[str, str, float | None]:
    """(ratio cell, verdict cell, ratio) for our time to contact against theirs."""
    a, b = ours.contact_time, theirs.contact_time
    if a is None and b is None:
        return DASH, "n/a", None
    if a is None:
        return DASH, "FAIL", None
    if b is None:
        return DASH, "PASS*", None
    ratio = a / b
    return f"{ratio:.2f}", "PASS" if ratio <= target else "FAIL", ratio


def approach_section(args) -> None:
    config = reach_config(approach="normal")
    r = config.reach
    names = list(args.targets or APPROACH_TARGETS)
    setup = DiffIkSetup(time_step=args.approach_step, k_vx=args.kvx)
    variants = [] if (args.quick or args.no_variants) else [
        DiffIkSetup(time_step=0.02, k_vx=setup.k_vx), DiffIkSetup(time_step=setup.time_step,
                                                                  k_vx=0.5)]
    variants = [v for v in variants if v != setup]
    D, T = args.approach_duration, args.hold
    print(f"== approach: ours (JacobianTransposeIntegrator, approach \"normal\", mode "
          f"{r.mode}, period {r.period:g} s, {r.iterations} Jᵀ iterations per step) against "
          f"Drake's DifferentialInverseKinematicsSystem (LeastSquaresCost on r_palm + "
          f"r_palm_back, position only; JointVelocityLimitConstraint ±"
          f"{r.max_step / r.period:g} rad/s; Δt {setup.time_step:g} s, K_VX {setup.k_vx:g})")
    print(f"   standoff {r.standoff:g} m, pre-grasp within {r.pregrasp_tolerance * 100:g} cm and "
          f"{r.approach_cone_deg:g}°, approach {r.approach_speed:g} m/s, contact > "
          f"{r.contact_force:g} N on r_hand_link from a cabin body; each run ends {T:g} s after "
          f"contact or at {D:g} s; arm PD without gravity feed-forward (droop) on both sides")
    print(flush=True)

    results = []
    for i, name in enumerate(names):
        ours = run_ours_approach(name, D, T)
        progress(f"[{i + 1}/{len(names)}] {name} ours: pre-grasp "
                 f"{fmt_opt(ours.pregrasp_time)} s, contact {fmt_opt(ours.contact_time)} s, "
                 f"{ours.phase}, {ours.wall:.1f} s wall")
        theirs = run_drake_approach(name, setup, D, T)
        progress(f"[{i + 1}/{len(names)}] {name} Drake: pre-grasp "
                 f"{fmt_opt(theirs.pregrasp_time)} s, contact {fmt_opt(theirs.contact_time)} s, "
                 f"{theirs.phase}, zero QP outputs {theirs.zero_steps}/{theirs.steps}, "
                 f"{theirs.wall:.1f} s wall")
        extra = []
        for v in variants:
            run = run_drake_approach(name, v, D, T)
            extra.append(run)
            progress(f"[{i + 1}/{len(names)}] {name} Drake Δt {v.time_step:g} K_VX {v.k_vx:g}: "
                     f"contact {fmt_opt(run.contact_time)} s, {run.wall:.1f} s wall")
        results.append((name, ours, theirs, extra))

    rows, ratios, verdicts = [], [], []
    for name, ours, theirs, _ in results:
        ratio_cell, verdict, ratio = contact_verdict(ours, theirs, args.target_ratio)
        verdicts.append(verdict)
        if ratio is not None:
            ratios.append(ratio)
        rows.append([
            name,
            pair(fmt_opt(ours.pregrasp_time), fmt_opt(theirs.pregrasp_time)),
            pair(fmt_opt(ours.contact_time), fmt_opt(theirs.contact_time)),
            ratio_cell, verdict,
            pair(fmt_opt(ours.contact_angle, digits=1), fmt_opt(theirs.contact_angle, digits=1)),
            pair(fmt_opt(ours.contact_error, 1000, 1), fmt_opt(theirs.contact_error, 1000, 1)),
            pair(fmt_opt(ours.peak_force, digits=1), fmt_opt(theirs.peak_force, digits=1)),
            pair(fmt_opt(ours.max_depth, 1000, 2), fmt_opt(theirs.max_depth, 1000, 2)),
            pair(fmt_opt(ours.cost, 1e6, 0), fmt_opt(theirs.cost, 1e6, 0)),
            pair(ours.phase, theirs.phase),
        ])
    all_ours = [c for _, o, _, _ in results for c in o.costs]
    all_theirs = [c for _, _, t, _ in results for c in t.costs]
    print_table(
        f"Approach per target, ours | Drake DiffIK (Δt {setup.time_step:g} s, K_VX "
        f"{setup.k_vx:g}); ratio and verdict: our time to contact / theirs <= "
        f"{args.target_ratio:g}",
        ["target", "pre-grasp (s)", "contact (s)", "ratio", "verdict", "angle (deg)",
         "palm-point (mm)", "peak F (N)", "depth (mm)", "cost/step (µs)", "end phase"], rows,
        notes=[
            "times: s simulated from the goal; angle: palm +z vs −n at contact; palm-point: "
            "palm centre to the picked point at contact; peak F and depth: arm bodies vs "
            "cabin over the run",
            "cost/step: median wall µs of one step while reaching, on a cloned context at the "
            "step's state, inputs pre-evaluated: ours JacobianTransposeIntegrator._update "
            f"(every {r.period:g} s), theirs the commanded_velocity calc (every "
            f"{setup.time_step:g} s)",
            "PASS* = ours touched and Drake never did; — = never reached"])
    for name, ours, theirs, _ in results:
        for side, run in (("ours", ours), ("Drake", theirs)):
            where = (f"peak {run.peak_force:.1f} N at t = {run.peak_at:.2f} s, "
                     f"{' on '.join(run.peak_pair)}" if run.peak_at is not None else "no contact")
            print(f"  {name}, {side}: {where}" + (f"; {run.reason}" if run.reason else ""))
    zero = sum(t.zero_steps for _, _, t, _ in results)
    steps = sum(t.steps for _, _, t, _ in results)
    print(f"Drake QP outputs exactly zero with the palm > 1 mm off its target (a failed QP "
          f"returns zero velocity): {zero} of {steps} steps")
    cost_o = fmt_opt(float(np.median(all_ours)) if all_ours else None, 1e6, 0)
    cost_t = fmt_opt(float(np.median(all_theirs)) if all_theirs else None, 1e6, 0)
    print(f"cost per step over all targets (median): ours {cost_o} µs, Drake {cost_t} µs")
    both = sum(v in ("PASS", "FAIL") for v in verdicts)
    passed = sum(v == "PASS" for v in verdicts)
    only_ours = [name for (name, *_), v in zip(results, verdicts, strict=True) if v == "PASS*"]
    failed = [name for (name, *_), v in zip(results, verdicts, strict=True) if v == "FAIL"]
    median = f"{np.median(ratios):.2f}x" if ratios else DASH
    overall = "FAIL" if failed or not (both or only_ours) else "PASS"
    print(f"ours / Drake, time to contact (target <= {args.target_ratio:g}x): {passed}/{both} "
          f"of the targets both touched pass, median ratio {median}"
          + (f"; only ours touched: {', '.join(only_ours)}" if only_ours else "")
          + (f"; failed: {', '.join(failed)}" if failed else "") + f" -> {overall}")
    print(flush=True)

    if variants:
        rows = []
        for name, ours, theirs, extra in results:
            for v, run in zip([setup, *variants], [theirs, *extra], strict=True):
                ratio_cell, verdict, _ = contact_verdict(ours, run, args.target_ratio)
                rows.append([name, f"{v.time_step:g}", f"{v.k_vx:g}",
                             fmt_opt(run.pregrasp_time), fmt_opt(run.contact_time),
                             ratio_cell, verdict, fmt_opt(run.contact_angle, digits=1),
                             fmt_opt(run.contact_error, 1000, 1),
                             fmt_opt(run.peak_force, digits=1), fmt_opt(run.max_depth, 1000, 2),
                             fmt_opt(run.cost, 1e6, 0), f"{run.zero_steps}/{run.steps}"])
        print_table("Drake DiffIK settings (sensitivity; ratio = our time to contact / this one's)",
                    ["target", "Δt (s)", "K_VX", "pre-grasp (s)", "contact (s)", "ratio",
                     "verdict", "angle (deg)", "palm-point (mm)", "peak F (N)", "depth (mm)",
                     "cost/step (µs)", "zero QP"], rows)


def position_section(args) -> None:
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

    print(f"== position only: JacobianTransposeIntegrator (approach \"none\") against Drake's "
          f"DifferentialInverseKinematicsIntegrator; targets: {len(offsets)} offsets (m, "
          f"pelvis) from the hand's start position; "
          f"{T:g} s simulated each, error sampled every {SAMPLE:g} s; converged = below "
          f"{THRESHOLD * 100:g} cm from then on; joint velocity limit {v_max:g} rad/s "
          f"(max_step {config.reach.max_step:g} rad / period {period:g} s) on each arm joint; "
          f"arm PD without gravity feed-forward (droop) unless marked")
    print(flush=True)

    results: dict[str, list[Run]] = {c.key: [] for c in controllers}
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_reach",
        description="Reach benchmarks against Drake on the same plant (real simulations). "
                    "approach: our approach (pre-grasp, along the normal, contact) against "
                    "Drake's DifferentialInverseKinematicsSystem on the named targets; "
                    "position: the position-only reach against Drake's "
                    "DifferentialInverseKinematicsIntegrator over the reach target set.")
    parser.add_argument("--quick", action="store_true",
                        help="a short run: the approach table without the DiffIK-settings "
                             "table, 3 position targets instead of 12")
    parser.add_argument("--section", choices=("all", "approach", "position"), default="all",
                        help="which comparison to run (default all)")
    parser.add_argument("--target-ratio", type=float, default=1.2,
                        help="pass when ours/Drake's time (to contact; median to 1 cm in the "
                             "position section) is at most this (default 1.2)")
    group = parser.add_argument_group("approach section")
    group.add_argument("--targets", nargs="+", choices=APPROACH_TARGETS, metavar="NAME",
                       help=f"named targets (default all: {', '.join(APPROACH_TARGETS)})")
    group.add_argument("--approach-step", type=float, default=None,
                       help="Δt of Drake's DifferentialInverseKinematicsSystem and of the "
                            "integration of its velocities, s (default: our period, 0.1)")
    group.add_argument("--kvx", type=float, default=1.0,
                       help="its K_VX: Vd = K_VX·(X_desired − X_now)/Δt (default 1, Drake's "
                            "typical value)")
    group.add_argument("--approach-duration", type=float, default=12.0,
                       help="simulated seconds at most per target and side (default 12)")
    group.add_argument("--hold", type=float, default=1.0,
                       help="simulated seconds run on after contact (default 1)")
    group.add_argument("--no-variants", action="store_true",
                       help="skip the table of other DiffIK settings (Δt 0.02 s; K_VX 0.5)")
    group = parser.add_argument_group("position section")
    group.add_argument("--duration", type=float, default=8.0,
                       help="simulated seconds per target (default 8)")
    group.add_argument("--diffik-step", type=float, default=0.01,
                       help="DiffIK's integration time step in s (default 0.01; an extra row "
                            "always runs it at our period)")
    group.add_argument("--diffik-velocity", choices=("fd", "zero"), default="fd",
                       help="desired joint velocities fed with DiffIK's positions: finite "
                            "difference of successive outputs (default) or zero")
    args = parser.parse_args(argv)
    if args.approach_step is None:
        args.approach_step = reach_config().reach.period
    if min(args.duration, args.diffik_step, args.approach_step, args.approach_duration,
           args.kvx) <= 0 or args.hold < 0:
        parser.error("durations, steps and --kvx must be positive, --hold >= 0")

    logging.getLogger("drake").setLevel(logging.ERROR)   # texture notes, DiffIK "stuck" logs
    print_header("Reach benchmark: ours against Drake's differential IK"
                 + (" (--quick)" if args.quick else ""))
    wall_start = time.perf_counter()
    if args.section in ("all", "approach"):
        approach_section(args)
    if args.section in ("all", "position"):
        position_section(args)
    print(f"total wall time: {time.perf_counter() - wall_start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
