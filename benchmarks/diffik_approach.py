"""Drake's DifferentialInverseKinematicsSystem doing our approach, in the same scene as ours: the
rig bench_reach's approach table runs against reach_rig.Rig(approach="normal").

The Drake side (``build_diffik_approach``):

- The simulated scene is ours: ``diagram.scene.add_scene`` (discrete SAP plant, PD on the joints
  through the desired-state port, no gravity feed-forward, so the arm droops as ours does), the
  arm's desired state through ``JointCommandMux``; the other joints hold the start pose.
- ``DifferentialInverseKinematicsSystem`` runs on a separate copy of the plant made with
  ``RobotDiagramBuilder`` (vehicle + robot, the pelvis welded to the seat as in add_scene, plus a
  frame ``r_palm_back`` 0.15 m behind the palm along its axis), with a
  ``SceneGraphCollisionChecker`` over that copy (the system requires one; the recipe has no
  CollisionConstraint, so it only supplies the plant). Recipe: a ``LeastSquaresCost`` that
  tracks the positions only (mask [0, 0, 0, 1, 1, 1]) of two frames, ``pickreach_robot::r_palm``
  and ``pickreach_robot::r_palm_back``, and a ``JointVelocityLimitConstraint`` of ±max_step/period
  (our step limit as a rate) with the model's position limits. Active dofs: the six arm joints
  only (the output is their six velocities). Task frame ``pickreach_robot::pelvis``.
- Roll free: the palm centre at the pre-grasp point p + standoff·n and the back point at
  p + (standoff + 0.15)·n put the palm's +z along −n and leave the roll about it to the QP.
- ``DiffIkApproachCommand`` (ours, a small LeafSystem) runs the reach's own approach sequencer
  (``diagram.reach.sequencer``: the same phases, targets and transition rules as our
  integrator's, no phase machine of its own) and integrates: every Δt it feeds the measured
  positions and the sequencer's target to the QP, reads the commanded velocity and integrates
  it into the arm's desired positions (q(t) = q_k + v_k·(t − t_k) between steps, v_d = v_k,
  clamped to the joint limits), the same closed loop as our commanded mode (error from the
  measured pose, integrated onto the command). "pregrasp" until the palm is within
  pregrasp_tolerance of the pre-grasp point and within approach_cone_deg of −n; "approach":
  the target moves along −n at approach_speed, at most the sequencer's lead ahead of the palm;
  "contact" once the hand feels more than contact_force from a cabin body (checked at ours'
  goal_check_period between steps and at every step): the command freezes where it is, as
  ours does at the touch; "holding" hold_settle later. A touch more than CONTACT_WINDOW before
  the picked surface, or overtravel past it without one, ends "blocked" (the command frozen).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from pydrake.common import Parallelism
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import DifferentialInverseKinematicsSystem
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import ContactResults
from pydrake.multibody.tree import BodyIndex, FixedOffsetFrame, ScopedName
from pydrake.planning import (
    CollisionCheckerParams,
    DofMask,
    JointLimits,
    RobotDiagramBuilder,
    SceneGraphCollisionChecker,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import (
    BasicVector,
    BusValue,
    DiagramBuilder,
    EventStatus,
    LeafSystem,
)
from pydrake.systems.primitives import ConstantVectorSource, MatrixGain

from benchmarks.reach_rig import add_scene_with_command
from diagram.config import Config, ReachConfig
from diagram.contact_forces import contacts_between, total_force
from diagram.reach import sequencer as seq
from diagram.reach.collision_terms import ARM_BODIES
from diagram.reach.integrator import HAND_BODY, PALM_FRAME
from diagram.scene import add_models, set_start_pose

ROBOT = "pickreach_robot"
BASE = "pelvis"
BACK_FRAME = "r_palm_back"
BACK_DISTANCE = 0.15          # m behind the palm centre along the palm axis
POSITION_ONLY = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])   # [ω; v] mask


# ------------------------------------------------------------------------------ shared measures
def palm_pose(plant, plant_context) -> RigidTransform:
    """X_PelvisPalm."""
    return plant.GetFrameByName(PALM_FRAME).CalcPose(plant_context, plant.GetFrameByName(BASE))


def palm_angle_deg(X_palm: RigidTransform, normal: np.ndarray) -> float:
    """Angle between the palm's +z and −n (deg)."""
    z = X_palm.rotation().matrix()[:, 2]
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(z, -normal)), z @ -normal)))


def hand_force(plant, plant_context, robot) -> float:
    """|F| summed over the point contacts between the hand and a body that is not the robot's
    (N): what JacobianTransposeIntegrator.hand_force sums, from the plant's contact results."""
    results = plant.get_contact_results_output_port().Eval(plant_context)
    return hand_force_from(results, plant, robot)


def hand_force_from(results: ContactResults, plant, robot) -> float:
    return total_force(results, [plant.GetBodyByName(HAND_BODY).index()],
                       plant.GetBodyIndices(robot))


def arm_cabin_contacts(plant, plant_context, robot) -> tuple[float, float, tuple]:
    """(total |F| N, deepest penetration m, (arm body, other body) of the largest force) over
    the contacts between an arm body (reach.collision_terms.ARM_BODIES) and a body that is not
    the robot's: reach_rig.Rig.arm_contacts summed, for either diagram."""
    results = plant.get_contact_results_output_port().Eval(plant_context)
    arm = [plant.GetBodyByName(n).index() for n in ARM_BODIES]
    found = contacts_between(results, arm, plant.GetBodyIndices(robot))
    if not found:
        return 0.0, 0.0, ()
    biggest = max(found, key=lambda c: c.force)
    names = ((plant.get_body(BodyIndex(biggest.body)).name(),
              plant.get_body(BodyIndex(biggest.other)).name()) if biggest.force > 0 else ())
    return (sum(c.force for c in found), max(max(c.depth for c in found), 0.0), names)


# ------------------------------------------------------------------------------ Drake's side
def control_model():
    """A separate copy of the plant for DiffIK and its collision checker: RobotDiagramBuilder,
    vehicle + robot as add_scene adds them, plus ``r_palm_back``. Returns (robot_diagram,
    robot instance)."""
    builder = RobotDiagramBuilder(time_step=0.0)
    plant = builder.plant()
    _, robot = add_models(Parser(plant), plant)
    palm = plant.GetFrameByName(PALM_FRAME, robot)
    plant.AddFrame(FixedOffsetFrame(BACK_FRAME, palm, RigidTransform([0.0, 0.0, -BACK_DISTANCE])))
    plant.Finalize()
    return builder.Build(), robot


def frame_for_key(plant, key: str):
    """The frame a BusValue / axis-mask key names; raises if none does. DiffIK 1.51 accepts a
    mask key that names no frame and then tracks all six axes of the frame silently, so every
    key is checked here before it is used."""
    scoped = ScopedName.Parse(key)
    if not plant.HasModelInstanceNamed(scoped.get_namespace()):
        raise ValueError(f"{key!r}: no model instance {scoped.get_namespace()!r}")
    instance = plant.GetModelInstanceByName(scoped.get_namespace())
    if not plant.HasFrameNamed(scoped.get_element(), instance):
        raise ValueError(f"{key!r}: no frame {scoped.get_element()!r} in {scoped.get_namespace()}")
    return plant.GetFrameByName(scoped.get_element(), instance)


@dataclass(frozen=True)
class DiffIkSetup:
    time_step: float = 0.1           # s, Δt of the QP and of the integration (our period)
    k_vx: float = 1.0                # Vd = K_VX·(X_desired − X_now)/Δt
    linear_limit: float = math.inf   # m/s, Vd_TG_limit on the translational rows
    qp_weight: float = 1.0           # LeastSquaresCost cartesian_qp_weight
    # With collision_safety (m), a CollisionConstraint ingredient too (issue 13: 0.005 m,
    # influence 0.1 m); collision_exempt names bodies the hand may touch (the target's).
    collision_safety: float | None = None
    collision_influence: float = 0.1
    collision_exempt: tuple = ()


def make_diffik(reach: ReachConfig, setup: DiffIkSetup):
    """(DifferentialInverseKinematicsSystem, robot_diagram, checker, keys, arm velocity
    indices)."""
    robot_diagram, robot = control_model()
    plant = robot_diagram.plant()
    checker = SceneGraphCollisionChecker(CollisionCheckerParams(
        model=robot_diagram, robot_model_instances=[robot], edge_step_size=0.05,
        implicit_context_parallelism=Parallelism(1)))
    keys = tuple(plant.GetFrameByName(name, robot).scoped_name().get_full()
                 for name in (PALM_FRAME, BACK_FRAME))
    for key in keys:
        frame_for_key(plant, key)
    active = np.zeros(plant.num_velocities(), bool)
    arm_v = [plant.GetJointByName(n, robot).velocity_start() for n in reach.joints]
    active[arm_v] = True
    mask = DofMask(active.tolist())
    v_max = reach.max_step / reach.period
    position = JointLimits(plant, mask)
    n = mask.count()
    limits = JointLimits(
        position_lower=position.position_lower(), position_upper=position.position_upper(),
        velocity_lower=np.full(n, -v_max), velocity_upper=np.full(n, v_max),
        acceleration_lower=np.full(n, -np.inf), acceleration_upper=np.full(n, np.inf))
    Sys = DifferentialInverseKinematicsSystem
    recipe = Sys.Recipe()
    recipe.AddIngredient(Sys.LeastSquaresCost(Sys.LeastSquaresCost.Config(
        cartesian_qp_weight=setup.qp_weight,
        cartesian_axis_masks={k: POSITION_ONLY.copy() for k in keys})))
    recipe.AddIngredient(Sys.JointVelocityLimitConstraint(
        Sys.JointVelocityLimitConstraint.Config(), limits))
    if setup.collision_safety is not None:
        config = Sys.CollisionConstraint.Config()
        config.safety_distance = setup.collision_safety
        config.influence_distance = setup.collision_influence
        recipe.AddIngredient(Sys.CollisionConstraint(config))
        # The hand may touch its target, as ours may (the approach ends in contact).
        for name in setup.collision_exempt:
            other = plant.GetBodyByName(name)
            for part in ("r_hand_link", "r_finger_a_link", "r_finger_b_link", "r_wrist"):
                checker.SetCollisionFilteredBetween(plant.GetBodyByName(part, robot), other,
                                                    True)
    lin = setup.linear_limit
    diffik = Sys(recipe=recipe, task_frame=plant.GetFrameByName(BASE, robot).scoped_name()
                 .get_full(), collision_checker=checker, active_dof=mask,
                 time_step=setup.time_step, K_VX=setup.k_vx,
                 Vd_TG_limit=SpatialVelocity(np.full(3, np.inf), np.full(3, lin)))
    return diffik, robot_diagram, checker, keys, np.array(arm_v, int)


@dataclass(frozen=True)
class ApproachState(seq.SequencerState):
    """DiffIkApproachCommand's abstract state (pelvis frame, s of simulated time): the
    sequencer's fields (diagram/reach/sequencer.py), and the run's own counts."""

    reason: str = ""                     # why it ended blocked
    steps: int = 0                       # QP evaluations
    zero_steps: int = 0                  # QP outputs exactly zero with the palm off its target

    def __deepcopy__(self, memo):
        return self


class DiffIkApproachCommand(LeafSystem):
    """The reach's approach sequencer (diagram.reach.sequencer, the same phases and rules as
    our integrator's) driving Drake's DiffIK, and the integration of DiffIK's velocities into
    the arm's desired state.

    Inputs ``robot_state`` (the simulated plant's), ``contact_results`` and
    ``commanded_velocity`` (DiffIK's, the six arm joints); outputs ``desired_cartesian_poses``
    (BusValue for DiffIK: the sequencer's target for the palm, and a point BACK_DISTANCE out
    along n behind it) and ``arm_desired_state`` ([q, v] for JointCommandMux)."""

    def __init__(self, *, plant, robot, reach: ReachConfig, time_step: float, keys,
                 velocity_order) -> None:
        """``velocity_order[i]``: the entry of DiffIK's output (active dofs in the control
        plant's velocity order) that is reach.joints[i]'s."""
        super().__init__()
        self._order = np.asarray(velocity_order, int)
        self._plant, self._robot, self._cfg, self._h = plant, robot, reach, float(time_step)
        self._keys = tuple(keys)
        joints = [plant.GetJointByName(n) for n in reach.joints]
        self._q_idx = np.array([j.position_start() for j in joints], int)
        self._lo = np.array([j.position_lower_limits()[0] for j in joints])
        self._hi = np.array([j.position_upper_limits()[0] for j in joints])
        self._n = n = len(joints)
        self._nq = plant.num_positions()
        self._hand = (int(plant.GetBodyByName(HAND_BODY).index()),)
        self._robot_bodies = tuple(int(b) for b in plant.GetBodyIndices(robot))
        self._scratch = plant.CreateDefaultContext()    # kinematics only, never simulated
        self._state_port = self.DeclareVectorInputPort("robot_state",
                                                       plant.num_multibody_states())
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults()))
        self._v_port = self.DeclareVectorInputPort("commanded_velocity", n)
        self._xd = self.DeclareDiscreteState(2 * n + 1)      # [q_k, v_k, t_k]
        self._g = self.DeclareAbstractState(AbstractValue.Make(ApproachState()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._h, self._h, self._step)
        if reach.goal_check_period > 0:
            self.DeclarePeriodicUnrestrictedUpdateEvent(
                reach.goal_check_period, reach.goal_check_period / 2, self._check_contact)
        bus = BusValue()
        for k in self._keys:
            bus.Set(k, Value(RigidTransform()))
        self._poses_port = self.DeclareAbstractOutputPort(
            "desired_cartesian_poses", lambda: AbstractValue.Make(bus), self._calc_poses,
            # Not on commanded_velocity: DiffIK's output depends on these poses.
            {self.all_state_ticket(), self.time_ticket(),
             self.input_port_ticket(self._state_port.get_index()),
             self.input_port_ticket(self._contact_port.get_index())})
        self._desired_port = self.DeclareVectorOutputPort(
            "arm_desired_state", BasicVector(2 * n), self._calc_desired,
            {self.time_ticket(), self.discrete_state_ticket(self._xd)})

    # ports
    def robot_state_input_port(self):
        return self._state_port

    def contact_results_input_port(self):
        return self._contact_port

    def commanded_velocity_input_port(self):
        return self._v_port

    def desired_poses_output_port(self):
        return self._poses_port

    def arm_desired_state_output_port(self):
        return self._desired_port

    def state(self, context) -> ApproachState:
        return context.get_abstract_state(self._g).get_value()

    def set_goal(self, context, p_pelvis, n_pelvis) -> None:
        n = np.asarray(n_pelvis, float)
        t = context.get_time()
        context.get_mutable_abstract_state(self._g).set_value(ApproachState(
            p_goal=np.asarray(p_pelvis, float), normal=n / np.linalg.norm(n), goal_time=t,
            phase="pregrasp", phase_time=t, standoff=self._cfg.standoff))

    # measurement
    def _measured_palm(self, context) -> RigidTransform:
        x = self._state_port.Eval(context)
        self._plant.SetPositions(self._scratch, np.asarray(x[: self._nq]))
        return palm_pose(self._plant, self._scratch)

    def _force(self, context) -> float:
        return total_force(self._contact_port.Eval(context), self._hand, self._robot_bodies)

    def _measure(self, context, g: ApproachState) -> seq.Measurement:
        """What the sequencer needs, as our integrator measures it."""
        X = self._measured_palm(context)
        return seq.Measurement(t=context.get_time(), p=X.translation(),
                               angle=palm_angle_deg(X, g.normal),
                               z_palm=X.rotation().matrix()[:, 2], force=self._force(context),
                               dt=self._h)

    def _advance(self, context, g: ApproachState) -> seq.Step:
        """The sequencer's step at this state and time: the same in the output and in the
        step, so the QP evaluated in a step sees the targets of the state the step stores."""
        return seq.advance(g, self._measure(context, g), self._cfg)

    def _calc_poses(self, context, out) -> None:
        g = self.state(context)
        bus = out.get_mutable_value()
        if g.p_goal is None or g.phase not in ("pregrasp", "approach"):
            X = self._measured_palm(context)
            palm, back = X.translation(), X.translation() - BACK_DISTANCE * \
                X.rotation().matrix()[:, 2]
        else:
            palm = self._advance(context, g).target
            back = palm + BACK_DISTANCE * g.normal
        bus.Set(self._keys[0], Value(RigidTransform(palm)))
        bus.Set(self._keys[1], Value(RigidTransform(back)))

    def _command_now(self, context) -> np.ndarray:
        n = self._n
        x = context.get_discrete_state(self._xd).get_value()
        q = x[:n] + x[n:2 * n] * (context.get_time() - x[2 * n])
        return np.clip(q, self._lo, self._hi)

    def _calc_desired(self, context, output) -> None:
        n = self._n
        x = context.get_discrete_state(self._xd).get_value()
        q = self._command_now(context)
        v = np.where((q <= self._lo) | (q >= self._hi), 0.0, x[n:2 * n])
        output.SetFromVector(np.concatenate([q, v]))

    # events
    def _initialize(self, context, state):
        x = self._state_port.Eval(context)
        q = np.clip(np.asarray(x[: self._nq])[self._q_idx], self._lo, self._hi)
        state.get_mutable_discrete_state(self._xd).set_value(
            np.concatenate([q, np.zeros(self._n), [context.get_time()]]))
        return EventStatus.Succeeded()

    def _freeze(self, context, state) -> None:
        """The command stops where it is now (as ours at a touch or a block)."""
        q = self._command_now(context)
        state.get_mutable_discrete_state(self._xd).set_value(
            np.concatenate([q, np.zeros(self._n), [context.get_time()]]))

    def _settle(self, context, state, step: seq.Step) -> bool:
        """Stores a step that touched or ended blocked (the command frozen); False if the
        step goes on reaching."""
        g = step.state
        if step.blocked:
            self._freeze(context, state)
            state.get_mutable_abstract_state(self._g).set_value(dataclasses.replace(
                g, phase="blocked", reason=step.blocked))
            return True
        if g.phase not in ("pregrasp", "approach"):
            self._freeze(context, state)
            state.get_mutable_abstract_state(self._g).set_value(g)
            return True
        return False

    def _check_contact(self, context, state):
        """Between steps, as ours: a touch in the approach (sequencer.touch), and contact's
        hold_settle (the sequencer's rule)."""
        g = self.state(context)
        if g.phase == "approach":
            m = self._measure(context, g)
            if m.force > self._cfg.contact_force:
                touched, blocked = seq.touch(g, m, self._cfg)
                self._settle(context, state, seq.Step(touched, None, "contact", blocked))
                return EventStatus.Succeeded()
        if g.phase == "contact":
            step = seq.advance(g, self._measure(context, g), self._cfg)
            if step.state is not g:
                state.get_mutable_abstract_state(self._g).set_value(step.state)
                return EventStatus.Succeeded()
        return EventStatus.DidNothing()

    def _step(self, context, state):
        g = self.state(context)
        if g.phase not in ("pregrasp", "approach"):
            return EventStatus.DidNothing()
        step = self._advance(context, g)
        if self._settle(context, state, step):
            return EventStatus.Succeeded()
        # The QP, at this state and time (its targets step.target), in reach.joints order.
        v = np.asarray(self._v_port.Eval(context), float)[self._order]
        t = context.get_time()
        q = self._command_now(context)
        # Clamp so that the command stays within the limits over the coming step.
        v = (np.clip(q + v * self._h, self._lo, self._hi) - q) / self._h
        X = self._measured_palm(context)
        zero = not np.any(v) and float(np.linalg.norm(X.translation() - step.target)) > 1e-3
        state.get_mutable_discrete_state(self._xd).set_value(np.concatenate([q, v, [t]]))
        state.get_mutable_abstract_state(self._g).set_value(dataclasses.replace(
            step.state, steps=g.steps + 1, zero_steps=g.zero_steps + int(zero)))
        return EventStatus.Succeeded()


@dataclass
class DiffIkApproachRig:
    """The scene with Drake's DiffIK and DiffIkApproachCommand in place of our integrator."""

    diagram: object
    context: object
    simulator: Simulator
    plant: object
    plant_context: object
    robot: object
    diffik: DifferentialInverseKinematicsSystem
    command: DiffIkApproachCommand
    keys: tuple
    control: object            # the RobotDiagram copy and the checker, kept alive
    checker: object

    def goal(self, p_pelvis, n_pelvis) -> None:
        self.command.set_goal(self.command.GetMyMutableContextFromRoot(self.context),
                              p_pelvis, n_pelvis)

    def state(self) -> ApproachState:
        return self.command.state(self.command.GetMyContextFromRoot(self.context))

    def time_step_cost(self, repeats: int = 1) -> float:
        """Wall seconds of one evaluation of DiffIK's commanded_velocity output (its QP and
        kinematics) at the current state, on a clone of the context (the run is untouched),
        its inputs evaluated beforehand so that only DiffIK's own calc is timed."""
        clone = self.context.Clone()
        dc = self.diffik.GetMyContextFromRoot(clone)
        self.diffik.get_input_port_position().Eval(dc)
        self.diffik.get_input_port_desired_cartesian_poses().EvalAbstract(dc)
        start = time.perf_counter()
        self.diffik.get_output_port_commanded_velocity().Eval(dc)
        return time.perf_counter() - start


def build_diffik_approach(config: Config, setup: DiffIkSetup) -> DiffIkApproachRig:
    builder = DiagramBuilder()
    scene, mux = add_scene_with_command(builder, config)
    plant = scene.plant
    if config.plant.gravity_feedforward:
        raise ValueError("the approach comparison runs without gravity feed-forward, as ours")
    zero = builder.AddNamedSystem("zero_actuation", ConstantVectorSource(
        [0.0] * plant.num_actuated_dofs(scene.robot)))
    builder.Connect(zero.get_output_port(), plant.get_actuation_input_port(scene.robot))

    diffik, control, checker, keys, arm_v = make_diffik(config.reach, setup)
    builder.AddNamedSystem("diffik", diffik)
    cplant = control.plant()
    # Positions of the simulated plant -> the control copy's, joint by joint (same names).
    S = np.zeros((cplant.num_positions(), plant.num_multibody_states()))
    for index in cplant.GetJointIndices():
        joint = cplant.get_joint(index)
        for k in range(joint.num_positions()):
            S[joint.position_start() + k,
              plant.GetJointByName(joint.name()).position_start() + k] = 1.0
    to_q = builder.AddNamedSystem("to_control_positions", MatrixGain(S))
    builder.Connect(plant.get_state_output_port(), to_q.get_input_port())
    builder.Connect(to_q.get_output_port(), diffik.get_input_port_position())
    nominal = builder.AddNamedSystem("nominal_posture", ConstantVectorSource(
        cplant.GetPositions(cplant.CreateDefaultContext())))
    builder.Connect(nominal.get_output_port(), diffik.get_input_port_nominal_posture())

    command = builder.AddNamedSystem("approach_command", DiffIkApproachCommand(
        plant=plant, robot=scene.robot, reach=config.reach, time_step=setup.time_step,
        keys=keys, velocity_order=np.argsort(np.argsort(arm_v))))
    builder.Connect(plant.get_state_output_port(), command.robot_state_input_port())
    builder.Connect(plant.get_contact_results_output_port(),
                    command.contact_results_input_port())
    builder.Connect(diffik.get_output_port_commanded_velocity(),
                    command.commanded_velocity_input_port())
    builder.Connect(command.desired_poses_output_port(),
                    diffik.get_input_port_desired_cartesian_poses())
    builder.Connect(command.arm_desired_state_output_port(), mux.arm_desired_state_input_port())
    diagram = builder.Build()
    diagram.set_name("diffik_approach")

    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    set_start_pose(plant, plant_context, config)
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    return DiffIkApproachRig(diagram, context, simulator, plant, plant_context, scene.robot,
                             diffik, command, keys, control, checker)
