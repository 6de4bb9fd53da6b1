"""The hand_follow_hmi node of W. Newman's 2013 point-cloud HMI notes as a Drake system, with
an approach: Jacobian-transpose steps, integrated into a smooth joint-space command on the arm
joints only, step-clamped, limit-clamped and without wind-up, bring the palm to a pre-grasp
pose out along the picked surface's normal, then along the normal until it touches, and hold
there; or (approach "none") bring the r_hand point onto the goal, position only, as in 2013.

``jacobian_transpose_step``, ``palm_alignment`` and ``smooth_move`` are the pure maths;
``JacobianTransposeIntegrator`` the system. See docs/architecture.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.common.value import AbstractValue
from pydrake.geometry import QueryObject
from pydrake.math import RotationMatrix
from pydrake.multibody.plant import ContactResults
from pydrake.multibody.tree import BodyIndex, JacobianWrtVariable, JointActuatorIndex
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from diagram.config import ReachConfig
from diagram.systems.arm_postures import (
    UndoPose,
    arrived_phase,
    joint_way,
    remember,
    restored,
    way_left,
)
from diagram.systems.scratch import declare_scratch_plant_context, scratch_context
from diagram.systems.transform_buffer import TransformBuffer, TransformError
from diagram.types import ApproachTarget, HandStatus, Header, OperatorCommand, ReachStatus
from models.geometry import FINGER_THICKNESS, HAND_SIZE

PELVIS = "pelvis"
RETREAT_STEPS = 30          # at most this many steps backing out after a blocked goal
RETREAT_TOLERANCE = 0.03    # rad: backed out once every joint is this close to the free pose
RETREAT_REST = 0.05         # rad/s: ... or commanded there and every joint slower than this
MODES = ("commanded", "actual")
APPROACHES = ("normal", "ray", "none")
CONTACT_WINDOW = 0.02       # m: a touch farther than this before the picked surface is an obstacle
PALM_FRAME = "r_palm"
HAND_BODY = "r_hand_link"
ARM_BODIES = ("r_uarm", "r_larm", "r_wrist", "r_hand_link", "r_finger_a_link",
              "r_finger_b_link")
RELEASE_TIMEOUT = 3.0       # s for the hand to open before a grasp's release ends blocked
CENTRING_STEP = 0.001       # m per step the palm gives way towards the one touching finger
CENTRING_LIMIT = 0.012      # m, at most this far from where it touched
PLAN_TOLERANCE = 0.05       # rad: the joint-space move to the planned pre-grasp posture ends
                            # once every arm joint is this close to it
# Bodies this near the goal point are the touched surface: the palm face's half-diagonal
# (half the hand's width plus a folded finger, half its thickness) and 1 cm: touching the
# dashboard near its top edge brings the hand's side 5 mm from the dash top.
ON_ROBOT = 0.005            # m: a goal point this near the robot's own body (and nearer it than
                            # anything else) is on the robot: its arm hides what was clicked
TOUCH_RADIUS = float(np.hypot(HAND_SIZE[1] / 2 + FINGER_THICKNESS, HAND_SIZE[0] / 2)) + 0.01
PATH_DRAW_STEP = 0.05       # rad between the drawn palm points of a planned path
PATH_SLOWEST = 0.4          # of max_step: a planned path's speed at safety_distance ...
PATH_FULL_SPEED = 0.03      # m beyond safety_distance: ... rising to full speed here
HAND_PARTS = ("r_wrist", "r_hand_link", "r_finger_a_link", "r_finger_b_link")


def jacobian_transpose_step(J: np.ndarray, error: np.ndarray, gain: float | None,
                            max_step: float) -> np.ndarray:
    """dq = α·Jᵀ·e, scaled down as a whole so that max|dq| ≤ max_step (the 2013 notes' clamp).

    ``gain=None`` picks α = ⟨e, JJᵀe⟩ / |JJᵀe|², the step that minimises the linearised error
    along Jᵀe (Buss, "Introduction to inverse kinematics with Jacobian transpose, pseudoinverse
    and damped least squares methods", 2004); a number is a fixed α (rad per m²).
    """
    g = J.T @ error
    if gain is None:
        jg = J @ g
        denom = float(jg @ jg)
        alpha = float(error @ jg) / denom if denom > 1e-18 else 0.0
    else:
        alpha = gain
    dq = alpha * g
    biggest = float(np.max(np.abs(dq))) if dq.size else 0.0
    if biggest > max_step:
        dq *= max_step / biggest
    return dq


def straight_step(q_from: np.ndarray, q_to: np.ndarray, max_step: float) -> np.ndarray:
    """The step from q_from towards q_to along the straight line in joint space, scaled as a
    whole so that no joint moves more than max_step (clipping each joint on its own would bend
    the way off the line, off a planned path's checked edge)."""
    dq = np.asarray(q_to, float) - np.asarray(q_from, float)
    biggest = float(np.max(np.abs(dq))) if dq.size else 0.0
    return dq * (max_step / biggest) if biggest > max_step else dq


def palm_alignment(z_palm: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, float]:
    """The smallest rotation taking the palm axis ``z_palm`` onto ``direction`` (both unit,
    same frame), as a rotation vector (axis·angle, rad), and the angle in degrees. The roll
    about the axis is left free: the vector is perpendicular to both."""
    cross = np.cross(z_palm, direction)
    sin, cos = float(np.linalg.norm(cross)), float(z_palm @ direction)
    angle = float(np.arctan2(sin, cos))
    if sin < 1e-12:
        if cos > 0:
            return np.zeros(3), 0.0
        # Opposite: any axis perpendicular to z_palm.
        axis = np.cross(z_palm, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(z_palm, [0.0, 1.0, 0.0])
        return axis / np.linalg.norm(axis) * np.pi, 180.0
    return cross / sin * angle, float(np.degrees(angle))


def palm_pose_error(R_palm: np.ndarray, z_target: np.ndarray, x_target: np.ndarray | None
                    ) -> tuple[np.ndarray, float]:
    """The rotation (rotation vector, rad, in the frame of R_palm's columns) taking the palm's
    frame onto the target's, and its angle in degrees: with ``x_target`` None only the palm
    axis is aligned with ``z_target`` (``palm_alignment``, roll free); else the whole frame,
    x along ``x_target`` (made perpendicular to z), as a grasp needs."""
    if x_target is None:
        return palm_alignment(R_palm[:, 2], z_target)
    z = z_target / np.linalg.norm(z_target)
    x = x_target - (x_target @ z) * z
    x /= np.linalg.norm(x)
    R_target = np.column_stack([x, np.cross(z, x), z])
    aa = AngleAxis(RotationMatrix(R_target @ R_palm.T).matrix())
    angle = float(aa.angle())
    return np.asarray(aa.axis()) * angle, float(np.degrees(angle))


def smooth_move(q_from: np.ndarray, q_to: np.ndarray, t0: float, duration: float, t: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk interpolation from q_from (at t0) to q_to (at t0 + duration): (q, v)."""
    if duration <= 0:
        return q_to.copy(), np.zeros_like(q_to)
    s = min(max((t - t0) / duration, 0.0), 1.0)
    blend = s ** 3 * (10 - 15 * s + 6 * s * s)
    rate = 30 * s * s * (1 - s) ** 2 / duration
    delta = q_to - q_from
    return q_from + blend * delta, rate * delta


class _PendingCheck:
    """A goal message whose feasibility check runs in the FeasibilityWorker (real-time mode):
    its seq, the Future of the verdict (the one datum from outside the Context, as the stereo
    worker's), the goal prepared from the message, and the check's arguments (to repeat it on
    the simulation thread if the worker fails)."""

    def __init__(self, seq: int, future, prepared: dict, args: tuple, kwargs: dict) -> None:
        self.seq, self.future, self.prepared = seq, future, prepared
        self.args, self.kwargs = args, kwargs

    def __deepcopy__(self, memo):
        return self                          # never changed after it is made


@dataclass(frozen=True)
class _Goal:
    """The integrator's non-vector state: the current goal and what happened to it."""

    p_goal: np.ndarray | None = None        # picked point in pelvis (m), None: hold
    normal: np.ndarray | None = None        # unit approach normal in pelvis (towards the robot)
    goal_seq: int = 0                        # seq of the last goal message handled
    active_seq: int = 0                      # seq of the goal the arm pursues or holds (p_goal's)
    refused_seq: int = 0                     # seq of the last goal message refused, and ...
    refused_reason: str = ""                 # ... why: set when one is refused, and only then
    note: str = ""                           # the last undo's outcome (until a goal is taken)
    goal_stamp: float | None = None
    goal_time: float | None = None           # simulation time the goal was accepted
    rejected_reason: str = ""                # why the last goal message was rejected, or ""
    blocked_reason: str = ""                 # why the current goal ended blocked, or ""
    phase: str = "idle"                      # see ReachStatus
    phase_time: float | None = None          # when the phase began
    standoff: float = 0.0                    # m along the normal of the approach sub-goal
    approach_axis: np.ndarray | None = None  # palm axis held during the approach (pelvis)
    depart_target: np.ndarray | None = None  # "depart": back out of the last contact to here
    depart_axis: np.ndarray | None = None    # ... keeping this palm axis
    undo_pose: UndoPose | None = None        # where undo leads: the pose before the last goal
    undo_to: UndoPose | None = None          # an undo under way leads there (after a depart)
    undone: bool = False                     # at an undo's pose: the command holds there
    arrivals: tuple = ()                     # arm postures of the last arrivals (check seeds)
    way_to: str = ""                         # a joint-space way wanted or followed: "start"
                                             # (the start pose, then the pre-grasp) or "undo"
    way_q: np.ndarray | None = None          # ... to these arm joints
    way_info: dict | None = None             # the last such way (arm_postures.joint_way)
    grasp: str = ""                          # a grasp goal ("wheel", "handle"), "" a point
    palm_x: np.ndarray | None = None         # a grasp's palm x axis (pelvis), None: roll free
    after_depart: str = "pregrasp"           # where "depart" leads: the goal's pre-grasp, or
                                             # "retreated" (held at the pre-grasp pose)
    command_seq: int = 0                     # seq of the last operator command handled
    clearance: float | None = None           # m, least arm-to-obstacle distance (within ρ)
    goal_clearance: float | None = None      # ... over the current goal so far
    target_body: int | None = None           # BodyIndex of the body the goal lies on
    touch_bodies: tuple = ()                 # ... and every body within TOUCH_RADIUS of it
    left_bodies: tuple = ()                  # the last goal's touched bodies, which the hand
                                             # is leaving ("release", "depart")
    q_plan: np.ndarray | None = None         # the feasibility check's pre-grasp posture
    q_pregrasp: np.ndarray | None = None     # ... kept for the path planner (plan_posture or
                                             # not)
    path: tuple | None = None                # planned arm waypoints being followed, or None
    path_index: int = 0                      # the waypoint followed now
    path_ref: np.ndarray | None = None       # where on the path the arm should be now
    path_info: dict | None = None            # the plan: why, waypoints, checks, seconds
    feasibility: dict | None = None          # the check's verdict on the last goal message
    checking: _PendingCheck | None = None    # a goal message being checked in the worker
    repelled: tuple = ()                     # arm bodies the repulsion pushed at the last step
    hold_target: np.ndarray | None = None    # palm target while in contact
    touch_point: np.ndarray | None = None    # the hold target before a grasp's centring
    pregrasp_time: float | None = None       # s after the goal
    contact_time: float | None = None        # s after the goal
    contact_angle: float | None = None       # deg, palm axis vs -normal at contact
    angle: float | None = None               # deg, palm axis vs -normal now
    force: float = 0.0                       # N on the hand now
    last_error: float | None = None          # |e| at the previous step
    pinned_steps: int = 0                    # steps in a row pinned at the lead limit
    window_error: float | None = None        # |e| at the start of the progress window
    window_start: float | None = None        # s, start of the progress window
    arrived: bool = False
    q_free: np.ndarray | None = None         # the command of the last arrival (or the start)
    retreat_steps: int = 0                   # > 0: backing out towards q_free, steps left
    retreat_home: bool = False               # ... towards q_home instead (after a depart)
    q_home: np.ndarray | None = None         # the arm's start pose (the first command)
    p_hand: np.ndarray = field(default_factory=lambda: np.zeros(3))   # controlled point
    error: np.ndarray = field(default_factory=lambda: np.zeros(3))    # to its target now
    num_goals: int = 0
    num_rejected: int = 0

    def __deepcopy__(self, memo):
        return self                          # immutable; arrays are never written


class JacobianTransposeIntegrator(LeafSystem):
    """Integrates Jacobian-transpose steps into the right arm's joint-space command.

    .. pydrake_system::

        name: JacobianTransposeIntegrator
        input_ports:
        - goal (optional)
        - transforms
        - robot_state
        - contact_results (optional)
        - query_object (optional)
        - operator_command (optional)
        output_ports:
        - desired_state
        - status

    Every ``goal_check_period`` s a new goal (an ApproachTarget whose ``seq`` changed) is
    transformed into ``pelvis`` at its own stamp through the TransformBuffer on
    ``transforms`` (the point moved, the normal rotated); if that fails (too old, unknown
    frame) it is rejected and the previous goal kept.

    Approach "normal" (or "ray": the reversed camera ray instead of the surface normal), every
    ``period`` s: dq = α·J_wᵀ·e_w with J_w = [w·J_ω; J_v] the spatial Jacobian of ``r_palm``
    in ``pelvis`` on the masked joints and e_w = [w·θ·axis, p_target − p_palm], θ·axis the
    smallest rotation taking the palm's +z onto −n (roll left free). The target is first the
    pre-grasp point, ``standoff`` out along n ("pregrasp", done within pregrasp_tolerance and
    the approach cone); then a sub-goal that moves along −n at approach_speed ("approach")
    until the hand feels more than contact_force on ``contact_results`` ("contact"); then the
    palm's contact point pressed press_depth into the surface ("holding" after hold_settle).
    Approach "none": dq = α·J_vᵀ·(p_goal − p_hand) on the ``r_hand`` point, as in 2013.

    dq is scaled so max|dq| ≤ max_step and added to the previous command (mode
    ``commanded``, the 2013 notes' integral behaviour) or to the measured angles (mode
    ``actual``), clamped to the joint limits and, with anti-windup, to within max_lead of the
    measured angles. A goal ends "blocked", with a reason, when the command stays pinned at that
    lead for 3 steps (pressing on an obstacle), when the error falls by less than
    stall_progress in stall_time (a slow creep, a joint limit, an orientation out of reach),
    or when the approach passes overtravel beyond the point without contact: the command then
    holds until the next goal, which starts with bookkeeping of its own, after backing out of
    the jam towards the pose of the last arrival (joint space, max_step per step). Between
    steps ``desired_state`` follows a minimum-jerk move of move_duration from the previous
    command to the new one. Before any goal the command is the measured pose.

    The discrete state is [q_from, q_to, t0]; the goal and its bookkeeping are abstract state.
    """

    def __init__(self, *, plant, config: ReachConfig, hand_frame: str = "r_hand",
                 palm_frame: str = PALM_FRAME, base_frame: str = PELVIS,
                 feasibility=None, planner=None, feasibility_worker=None) -> None:
        super().__init__()
        if config.mode not in MODES:
            raise ValueError(f"mode={config.mode!r} must be one of {MODES}")
        if config.approach not in APPROACHES:
            raise ValueError(f"approach={config.approach!r} must be one of {APPROACHES}")
        for name, value in (("period", config.period), ("max_step", config.max_step),
                            ("max_lead", config.max_lead), ("stall_time", config.stall_time),
                            ("stall_progress", config.stall_progress),
                            ("approach_speed", config.approach_speed),
                            ("rotation_weight", config.rotation_weight),
                            ("contact_force", config.contact_force)):
            if not value > 0:
                raise ValueError(f"{name}={value!r} must be positive")
        if not 0 < config.approach_cone_deg < 90:
            raise ValueError(f"approach_cone_deg={config.approach_cone_deg!r} must be in "
                             f"(0, 90)")
        if config.standoff < 0 or config.move_duration < 0:
            raise ValueError(f"standoff={config.standoff!r} and move_duration="
                             f"{config.move_duration!r} must be >= 0")
        self._plant = plant
        self._cfg = config
        self._hand = plant.GetFrameByName(hand_frame)
        self._palm = plant.GetFrameByName(palm_frame)
        self._base = plant.GetFrameByName(base_frame)
        self._base_name = base_frame
        hand = plant.GetBodyByName(HAND_BODY)
        self._hand_body = hand.index()
        self._hand_bodies = frozenset({hand.index()})
        self._robot_bodies = frozenset(plant.GetBodyIndices(hand.model_instance()))
        self._arm_bodies = frozenset(plant.GetBodyByName(b).index() for b in ARM_BODIES)
        self._hand_parts = frozenset(plant.GetBodyByName(b).index() for b in HAND_PARTS)
        # Plan before execute: a PregraspFeasibility (diagram/systems/feasibility.py) checks
        # each new goal; its diagram Context is scratch data in a cache entry of ours.
        self._feasibility = feasibility
        # Real-time mode: the same check in a process of its own (FeasibilityWorker), so that
        # a click never stops the simulation while InverseKinematics runs; the goal is taken
        # (or refused) at the first goal check after the verdict, the old goal going on.
        self._worker = feasibility_worker if feasibility is not None else None
        # The way out of a local minimum: an ArmPathPlanner (path_planner.py), used at most once
        # per goal, to the feasibility check's posture.
        self._planner = planner
        self._feasibility_scratch = (feasibility.declare_context(self)
                                     if feasibility is not None else None)
        joints = []
        for name in config.joints:
            try:
                joints.append(plant.GetJointByName(name))
            except RuntimeError as e:
                raise ValueError(f"joint mask names {name!r}, which the plant does not have") from e
        self._q_idx = np.array([j.position_start() for j in joints], int)
        self._v_idx = np.array([j.velocity_start() for j in joints], int)
        self._lo = np.array([j.position_lower_limits()[0] for j in joints])
        self._hi = np.array([j.position_upper_limits()[0] for j in joints])
        self._n = len(joints)
        self._nq = plant.num_positions()
        # The arm joints' PD stiffness (the actuators' gains; 0 where a joint has none): a
        # planned path's command adds the droop Kp⁻¹·τ_g the arm has without gravity
        # feed-forward, so that the measured arm, not only its command, keeps to the path.
        kp = np.zeros(self._n)
        for i in range(plant.num_actuators()):
            actuator = plant.get_joint_actuator(JointActuatorIndex(i))
            if actuator.joint().index() in [j.index() for j in joints] and \
                    actuator.has_controller():
                kp[[j.index() for j in joints].index(actuator.joint().index())] = \
                    actuator.get_controller_gains().p
        self._kp = kp
        self._scratch = declare_scratch_plant_context(self, plant)

        self._goal_port = self.DeclareAbstractInputPort(
            "goal", AbstractValue.Make(ApproachTarget(Header(-1.0, PELVIS), np.zeros(3),
                                                      np.array([-1.0, 0.0, 0.0]))))
        self._transforms_port = self.DeclareAbstractInputPort(
            "transforms", AbstractValue.Make(TransformBuffer()))
        self._state_port = self.DeclareVectorInputPort("robot_state",
                                                       plant.num_multibody_states())
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults()))
        self._query_port = self.DeclareAbstractInputPort(
            "query_object", AbstractValue.Make(QueryObject()))
        self._command_port = self.DeclareAbstractInputPort(
            "operator_command", AbstractValue.Make(OperatorCommand("stop", 0)))
        self._hand_port = self.DeclareAbstractInputPort(
            "hand_status", AbstractValue.Make(HandStatus()))
        # Constant for the system's life: which body each collision geometry belongs to.
        self._geometry_body = {g: plant.get_body(BodyIndex(b)).index()
                               for b in range(plant.num_bodies())
                               for g in plant.GetCollisionGeometriesForBody(
                                   plant.get_body(BodyIndex(b)))}
        n = self._n
        self._xd = self.DeclareDiscreteState(2 * n + 1)
        self._goal_state = self.DeclareAbstractState(AbstractValue.Make(_Goal()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        # The first step one period after the start: at t = 0 only the initialization runs.
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, config.period, self._update)
        if config.goal_check_period > 0:
            # Accept (or reject) a new goal between steps, so a click becomes the goal within
            # milliseconds; offset by half a check period so it never coincides with a step.
            self.DeclarePeriodicUnrestrictedUpdateEvent(
                config.goal_check_period, config.goal_check_period / 2, self._check_goal)
        self._desired_port = self.DeclareVectorOutputPort(
            "desired_state", BasicVector(2 * n), self._calc_desired,
            {self.time_ticket(), self.discrete_state_ticket(self._xd)})
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(ReachStatus()), self._calc_status,
            {self.abstract_state_ticket(self._goal_state), self.discrete_state_ticket(self._xd)})

    # ------------------------------------------------------------------ accessors
    def goal_input_port(self):
        return self._goal_port

    def transforms_input_port(self):
        return self._transforms_port

    def robot_state_input_port(self):
        return self._state_port

    def contact_results_input_port(self):
        return self._contact_port

    def query_object_input_port(self):
        return self._query_port

    def operator_command_input_port(self):
        return self._command_port

    def hand_status_input_port(self):
        return self._hand_port

    def desired_state_output_port(self):
        return self._desired_port

    def status_output_port(self):
        return self._status_port

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self._lo.copy(), self._hi.copy()

    def command(self, context) -> np.ndarray:
        """The latest integrated joint command (the end of the current smooth move)."""
        x = context.get_discrete_state(self._xd).get_value()
        return x[self._n:2 * self._n].copy()

    # ------------------------------------------------------------------ maths on the plant
    def hand_and_jacobian(self, context, q_full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p_PelvisHand_Pelvis and its translational Jacobian wrt the masked joints."""
        pc = scratch_context(self._scratch, context)
        self._plant.SetPositions(pc, q_full)
        p = self._plant.CalcPointsPositions(pc, self._hand, np.zeros(3), self._base).reshape(3)
        J = self._plant.CalcJacobianTranslationalVelocity(
            pc, JacobianWrtVariable.kV, self._hand, np.zeros(3), self._base, self._base)
        return p, J[:, self._v_idx]

    def palm_and_jacobian(self, context, q_full: np.ndarray):
        """X_PelvisPalm and the palm's 6×n spatial Jacobian (angular rows first) in pelvis."""
        pc = scratch_context(self._scratch, context)
        self._plant.SetPositions(pc, q_full)
        X = self._palm.CalcPose(pc, self._base)
        J = self._plant.CalcJacobianSpatialVelocity(
            pc, JacobianWrtVariable.kV, self._palm, np.zeros(3), self._base, self._base)
        return X, J[:, self._v_idx]

    def _contact_force(self, context, bodies) -> float:
        """|F| of every point contact between one of ``bodies`` and a body that is not the
        robot's (N; the plant's contact model is "point" by default), 0 without contact
        results. The arm touching the robot itself is an obstacle, not the target."""
        if not self._contact_port.HasValue(context):
            return 0.0
        results = self._contact_port.Eval(context)
        total = 0.0
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            a, b = info.bodyA_index(), info.bodyB_index()
            if (a in bodies and b not in self._robot_bodies) or (
                    b in bodies and a not in self._robot_bodies):
                total += float(np.linalg.norm(info.contact_force()))
        return total

    def _hand_force(self, context) -> float:
        return self._contact_force(context, self._hand_bodies)

    def _arm_force(self, context) -> float:
        return self._contact_force(context, self._arm_bodies)

    # ------------------------------------------------------------------ events
    def _measured(self, context) -> tuple[np.ndarray, np.ndarray]:
        x = self._state_port.Eval(context)
        q_full = np.asarray(x[: self._nq])
        return q_full, q_full[self._q_idx]

    def _controlled_point(self, context, q_full) -> np.ndarray:
        if self._cfg.approach == "none":
            return self.hand_and_jacobian(context, q_full)[0]
        return self.palm_and_jacobian(context, q_full)[0].translation()

    def _initialize(self, context, state):
        q_full, q_arm = self._measured(context)
        q_arm = np.clip(q_arm, self._lo, self._hi)
        t = context.get_time()
        state.get_mutable_discrete_state(self._xd).set_value(
            np.concatenate([q_arm, q_arm, [t]]))
        state.get_mutable_abstract_state(self._goal_state).set_value(
            _Goal(p_hand=self._controlled_point(context, q_full), q_free=q_arm.copy(),
                  q_home=q_arm.copy()))
        return EventStatus.Succeeded()

    def _new_goal(self, context, goal_state: _Goal) -> _Goal:
        """The goal state after looking at the goal port: unchanged (the same object) if there
        is no new goal message (or its check is still running in the worker)."""
        if not self._goal_port.HasValue(context):
            return goal_state
        msg = self._goal_port.Eval(context)
        pending = goal_state.checking
        if pending is not None and msg.seq == pending.seq:
            if not pending.future.done():
                return goal_state
            return self._decided(context, _replace(goal_state, checking=None), pending.prepared,
                                 self._worker_verdict(context, pending))
        if msg.seq <= 0 or msg.seq == goal_state.goal_seq:
            return goal_state
        buffer = self._transforms_port.Eval(context)
        try:
            X = buffer.lookup(self._base_name, msg.header.frame_id, msg.header.stamp)
        except TransformError as e:
            # The notes' try/catch: a point too old for the cache is skipped, not fatal.
            return _refused(_replace(goal_state, checking=None), msg.seq,
                            f"goal seq {msg.seq} rejected: {e}")
        normal = msg.normal
        if self._cfg.approach == "ray":
            # Back along the viewing ray: from the point towards the frame's origin (the camera).
            length = float(np.linalg.norm(msg.point))
            if length > 1e-9:
                normal = -msg.point / length
        p = X @ msg.point
        n = X.rotation() @ normal
        palm_x = None
        if msg.palm_x is not None and self._cfg.approach != "none":
            # Either sense of the hinge axis closes the fingers around the same tube: take the
            # one nearer the palm's x now (less wrist roll to reach).
            palm_x = X.rotation() @ msg.palm_x
            q_full, _ = self._measured(context)
            x_now = self.palm_and_jacobian(context, q_full)[0].rotation().matrix()[:, 0]
            if float(palm_x @ x_now) < 0:
                palm_x = -palm_x
        n = n / np.linalg.norm(n)
        p = np.asarray(p, float)
        target_body, touch, on_robot = self._bodies_at(context, p)
        if on_robot and self._cfg.approach != "none":
            # A point on the robot's own arm or body (the arm between the camera and what was
            # clicked): there is nothing there to touch once the arm moves.
            return _refused(_replace(goal_state, checking=None), msg.seq, (
                f"goal seq {msg.seq} rejected before moving: the picked point is on the "
                f"robot's own {on_robot} (the arm is between the camera and what was "
                f"clicked: click again once it is out of the way)"))
        prepared = {"p": p, "n": n, "stamp": msg.header.stamp, "seq": msg.seq,
                    "grasp": msg.grasp, "palm_x": palm_x, "target_body": target_body,
                    "touch": touch}
        if self._feasibility is None:
            return self._decided(context, goal_state, prepared, None)
        q_full, _ = self._measured(context)
        approach = self._cfg.approach != "none"
        args = (q_full, p + self._cfg.standoff * n if approach else p, n if approach else None,
                palm_x)
        kwargs = {"contact_point": p if approach else None, "target_bodies": touch,
                  "postures": goal_state.arrivals}
        if self._worker is not None:
            if pending is not None:
                pending.future.cancel()              # superseded (if it has not started)
            try:
                future = self._worker.submit(*args, **kwargs)
            except Exception as e:  # noqa: BLE001 - a dead worker: check here instead
                return self._decided(context, _replace(goal_state, checking=None), prepared,
                                     self._check_here(context, args, kwargs, e))
            return _replace(goal_state, checking=_PendingCheck(
                msg.seq, future, prepared, args, kwargs))
        result = self._feasibility.check(
            scratch_context(self._feasibility_scratch, context), *args, **kwargs)
        return self._decided(context, _replace(goal_state, checking=None), prepared, result)

    def _check_here(self, context, args: tuple, kwargs: dict, error: Exception):
        """The check on the simulation thread, its reason saying why the worker did not."""
        result = self._feasibility.check(
            scratch_context(self._feasibility_scratch, context), *args, **kwargs)
        return dataclasses.replace(result, reason=(
            result.reason + f" (checked on the simulation thread: the feasibility worker "
            f"failed: {type(error).__name__}: {error})").lstrip())

    def _worker_verdict(self, context, pending: _PendingCheck):
        """The worker's verdict; if the worker failed, the same check here (and why)."""
        try:
            return pending.future.result()
        except Exception as e:     # noqa: BLE001 - a dead worker must not end the loop
            return self._check_here(context, pending.args, pending.kwargs, e)

    def _decided(self, context, goal_state: _Goal, prepared: dict, result) -> _Goal:
        """The goal state once a goal message's check (``result``, None without one) is in:
        refused before moving (the old goal kept), or the new goal."""
        seq = prepared["seq"]
        q_plan, verdict = None, None
        if result is not None:
            verdict = result.to_dict()
            if not result.feasible:
                # Plan before execute: rejected before any joint moves, the old goal kept.
                return _refused(_replace(goal_state, feasibility=verdict), seq,
                                f"goal seq {seq} rejected before moving: {result.reason}")
            q_plan = result.q_arm
        fresh = self._fresh(context, goal_state, prepared["p"], prepared["n"],
                            prepared["stamp"], seq, grasp=prepared["grasp"],
                            palm_x=prepared["palm_x"])
        # Found only from another seed than the measured pose: no collision-free pre-grasp
        # near where the arm is; go by the start pose (a checked joint-space way), then reach.
        via_start = result is not None and result.seed not in ("current", "") and \
            self._cfg.approach != "none"
        return _replace(fresh, q_plan=q_plan if self._cfg.plan_posture else None,
                        q_pregrasp=q_plan, feasibility=verdict,
                        target_body=prepared["target_body"], touch_bodies=prepared["touch"],
                        **(self._way_home(fresh) if via_start else {}))

    def close(self) -> None:
        """Ends the feasibility worker's process (real-time mode), if there is one."""
        if self._worker is not None:
            self._worker.close()

    def _bodies_at(self, context, p_pelvis: np.ndarray) -> tuple[int | None, tuple, str]:
        """(the body whose collision geometry is nearest the goal point, every body within
        TOUCH_RADIUS of it, the name of the robot's own body if the point lies on it): the
        target, and the surfaces the touching hand may come near (the dashboard's face and the
        cabin's dash top at its edge), none of them an obstacle for the hand. On the robot:
        within ON_ROBOT of one of its bodies and nearer that than anything else."""
        if not self._query_port.HasValue(context):
            return None, (), ""
        q_full, _ = self._measured(context)
        pc = scratch_context(self._scratch, context)
        self._plant.SetPositions(pc, q_full)
        p_W = self._base.CalcPoseInWorld(pc) @ p_pelvis
        query = self._query_port.Eval(context)
        every = query.ComputeSignedDistanceToPoint(p_W, max(TOUCH_RADIUS, 0.05))
        hits = [h for h in every if self._geometry_body.get(h.id_G) not in self._robot_bodies]
        own = [h for h in every if self._geometry_body.get(h.id_G) in self._robot_bodies]
        on_robot = ""
        if own:
            closest = min(own, key=lambda h: h.distance)
            if closest.distance <= ON_ROBOT and all(h.distance > closest.distance
                                                    for h in hits):
                on_robot = self._plant.get_body(self._geometry_body[closest.id_G]).name()
        if not hits or min(h.distance for h in hits) > 0.05:
            return None, (), on_robot
        nearest = self._geometry_body[min(hits, key=lambda h: h.distance).id_G]
        near = {self._geometry_body[h.id_G] for h in hits if h.distance <= TOUCH_RADIUS}
        return nearest, tuple(sorted(near | {nearest})), on_robot

    def _fresh(self, context, goal_state: _Goal, p, n, stamp, seq, grasp: str = "",
               palm_x=None) -> _Goal:
        """A goal at p with normal n (pelvis), its bookkeeping started afresh; the arm's pose
        now (and the goal it held) is kept for undo."""
        _, q_meas = self._measured(context)
        undo_pose = UndoPose(q_meas.copy(), self.command(context), _held(goal_state),
                             goal_state.phase,
                             f"the pose the arm held before goal seq {seq}")
        return _replace(goal_state, p_goal=p, normal=n, undo_pose=undo_pose, grasp=grasp,
                        palm_x=palm_x, after_depart="pregrasp", active_seq=seq, note="",
                        undo_to=None, undone=False, way_to="", way_q=None,
                        retreat_home=False, retreat_steps=0,
                        goal_seq=seq, goal_stamp=stamp,
                        goal_time=context.get_time(), rejected_reason="", blocked_reason="",
                        phase="reaching" if self._cfg.approach == "none" else "pregrasp",
                        phase_time=context.get_time(), standoff=self._cfg.standoff,
                        approach_axis=None, depart_target=None, depart_axis=None,
                        hold_target=None, touch_point=None, pregrasp_time=None, contact_time=None,
                        contact_angle=None, last_error=None, pinned_steps=0, window_error=None,
                        goal_clearance=None, q_plan=None, target_body=None, q_pregrasp=None,
                        touch_bodies=(),
                        path=None, path_index=0, path_info=None, path_ref=None,
                        window_start=None, arrived=False, num_goals=goal_state.num_goals + 1)

    def _accept_goal(self, context, old: _Goal) -> _Goal:
        """Looks for a new goal; a new one describes the error to it at once. After a blocked
        goal the arm first backs out, in joint space, towards the pose of its last arrival:
        the way it came in is free, while a Jacobian-transpose step from the jam may well push
        on the obstacle again (under the dashboard's lip, say)."""
        new = self._new_goal(context, old)
        if new is old or new.goal_seq == old.goal_seq or new.rejected_reason:
            return new
        q_full, _ = self._measured(context)
        p = self._controlled_point(context, q_full)
        blocked = bool(old.blocked_reason and old.q_free is not None)
        retreat = RETREAT_STEPS if blocked and not self._checked_ways() else 0
        new = _replace(new, retreat_home=new.retreat_home and not blocked)
        if blocked and self._checked_ways():
            # Out of the jam by a collision-checked joint-space way to the start pose.
            new = _replace(new, **self._way_home(new))
        if old.phase in ("contact", "holding", "release") and old.normal is not None and \
                not blocked:
            # Leave a touched surface the way the palm came: back out along its normal by the
            # standoff, keeping the orientation, then by the start pose to the new pre-grasp.
            # From a grasp, the hand opens first ("release").
            new = _replace(new, phase="release" if old.grasp else "depart",
                           phase_time=context.get_time(), left_bodies=old.touch_bodies,
                           depart_target=p + self._cfg.standoff * old.normal,
                           depart_axis=-old.normal)
        return _replace(new, p_hand=p, error=self._target(new) - p,
                        retreat_steps=retreat or new.retreat_steps)

    def _checked_ways(self) -> bool:
        """The reach's ways back to the start pose are collision-checked joint-space ways
        (a planner, and an approach; approach "none" keeps the 2013 retreat)."""
        return self._planner is not None and self._cfg.approach != "none"

    def _way_home(self, g: _Goal) -> dict:
        """The changes that send the arm to the start pose first (then the pre-grasp): a
        checked joint-space way, planned at the next step; without a planner the old retreat
        (straight, unchecked, at most RETREAT_STEPS)."""
        if g.q_home is None:
            return {}
        if self._checked_ways():
            return {"way_to": "start", "way_q": g.q_home, "retreat_steps": 0,
                    "retreat_home": False}
        return {"retreat_home": True, "retreat_steps": RETREAT_STEPS}

    def _target(self, g: _Goal) -> np.ndarray:
        """Where the controlled point should be now."""
        if self._cfg.approach == "none":
            return g.p_goal
        if g.phase in ("contact", "holding") and g.hold_target is not None:
            return g.hold_target
        if g.phase in ("depart", "release", "retreated") and g.depart_target is not None:
            return g.depart_target
        return g.p_goal + g.standoff * g.normal

    def _apply_command(self, context, state, g: _Goal) -> _Goal:
        """The operator's stop (hold where the arm is now, until a new goal or undo) or undo
        (back to the goal before the current one, from the start of its approach)."""
        if not self._command_port.HasValue(context):
            return g
        cmd = self._command_port.Eval(context)
        if cmd.seq <= g.command_seq:
            return g
        g = _replace(g, command_seq=cmd.seq)
        n, t = self._n, context.get_time()
        if cmd.kind == "open" and g.grasp and g.phase in ("contact", "holding"):
            # Let go: wait for the fingers to open, then back off to the pre-grasp pose.
            return _replace(g, phase="release", phase_time=t, after_depart="retreated",
                            depart_target=g.p_goal + self._cfg.standoff * g.normal,
                            depart_axis=-g.normal)
        if cmd.kind in ("open", "close"):
            return g                    # the hand controller's
        if g.checking is not None:
            # Stop and undo drop a goal still being checked (it would start the arm after
            # them); undo then has done its work: the goal before that one goes on.
            g.checking.future.cancel()
            g = _refused(_replace(g, checking=None), g.checking.seq,
                         f"goal seq {g.checking.seq} dropped: {cmd.kind} came while it was "
                         f"being checked")
            if cmd.kind == "undo":
                return g
        if cmd.kind == "stop":
            x = context.get_discrete_state(self._xd).get_value()
            q_now, _ = smooth_move(x[:n], x[n:2 * n], x[2 * n], self._cfg.move_duration, t)
            state.get_mutable_discrete_state(self._xd).set_value(
                np.concatenate([q_now, q_now, [t]]))
            return _replace(g, phase="stopped", phase_time=t, blocked_reason="", retreat_steps=0,
                            arrived=False, way_to="", way_q=None, path=None, path_ref=None,
                            undo_to=None, undone=False)
        if cmd.kind == "undo":
            return self._undo(context, g)
        return g

    def _undo(self, context, g: _Goal) -> _Goal:
        """Undo: back, in joint space, to the pose the arm held before the last goal (recorded
        when that goal was taken), along a collision-checked way (the straight line, or the
        planner's path where that is not free), not into the old goal's approach again; from
        a touch the palm first departs along the normal. Undo records the pose it leaves, so a
        second undo swaps back. While the hand is closed on a grasp it does nothing (open the
        hand first), and says so."""
        t = context.get_time()
        pose = g.undo_pose
        if pose is None:
            return _replace(g, note="undo: nothing to return to: no goal has been taken yet")
        hand = self._hand_port.Eval(context) if self._hand_port.HasValue(context) else None
        if (g.grasp and g.phase in ("contact", "holding", "release")) or (
                hand is not None and hand.closed_on_object):
            # Also after a stop: the phase is then "stopped", the hand still on the object.
            return _replace(g, note=f"undo: nothing done: the hand holds the {g.grasp} grasp "
                                    f"(open the hand first, then undo)")
        _, q_meas = self._measured(context)
        left = UndoPose(q_meas.copy(), self.command(context), _held(g), g.phase,
                        f"the pose the arm held when undo came (goal seq {g.active_seq}, "
                        f"{g.phase})" if g.active_seq else
                        "the pose the arm held when undo came (no goal)")
        g = _replace(g, undo_pose=left, undo_to=pose, blocked_reason="", retreat_steps=0,
                     path=None, path_ref=None, path_index=0, q_plan=None, checking=None,
                     note=f"undo: back to {pose.label}")
        if g.phase in ("contact", "holding") and g.normal is not None and \
                self._cfg.approach != "none":
            q_full, _ = self._measured(context)
            here = self._controlled_point(context, q_full)
            return _replace(g, phase="depart", phase_time=t, after_depart="undo",
                            left_bodies=g.touch_bodies, window_start=None,
                            depart_target=here + self._cfg.standoff * g.normal,
                            depart_axis=-g.normal, arrived=False)
        return self._begin_undo(g, t)

    def _begin_undo(self, g: _Goal, t: float) -> _Goal:
        """The undo's joint-space move starts: the goal it returns to (None: the start, before
        any goal) is the arm's goal again, the way there planned at the next step."""
        return _replace(g, **restored(g.undo_to, t, self._cfg.standoff))

    def _check_goal(self, context, state):
        old = context.get_abstract_state(self._goal_state).get_value()
        commanded = self._apply_command(context, state, old)
        if commanded is not old:
            state.get_mutable_abstract_state(self._goal_state).set_value(commanded)
            return EventStatus.Succeeded()
        new = self._accept_goal(context, old)
        if new is old and old.phase == "approach" and old.retreat_steps == 0:
            # Between steps, so that the palm stops within a few millimetres of the touch.
            force = self._hand_force(context)
            if force > self._cfg.contact_force:
                new = self._touch(context, state, old, force)
        if new is old:
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._goal_state).set_value(new)
        return EventStatus.Succeeded()

    def _touch(self, context, state, g: _Goal, force: float) -> _Goal:
        """Contact during the approach: stop the command where it is now and hold the palm
        press_depth into the surface from where it touched."""
        n, t = self._n, context.get_time()
        x = context.get_discrete_state(self._xd).get_value()
        q_now, _ = smooth_move(x[:n], x[n:2 * n], x[2 * n], self._cfg.move_duration, t)
        state.get_mutable_discrete_state(self._xd).set_value(np.concatenate([q_now, q_now, [t]]))
        q_full, _ = self._measured(context)
        X, _ = self.palm_and_jacobian(context, q_full)
        _, angle = palm_alignment(X.rotation().matrix()[:, 2], -g.normal)
        along = float((X.translation() - g.p_goal) @ g.normal)
        if along > CONTACT_WINDOW:
            # Something else is in the way: the picked surface is still far ahead.
            return _replace(g, phase="blocked", blocked_reason=(
                f"touched an obstacle ({force:.1f} N on the hand) {along * 1000:.0f} mm before "
                f"the picked surface"), force=force, angle=angle)
        return _replace(g, phase="contact", phase_time=t, contact_time=t - g.goal_time,
                        contact_angle=angle, angle=angle, force=force,
                        hold_target=X.translation() - self._cfg.press_depth * g.normal)

    def _update(self, context, state):
        cfg, n = self._cfg, self._n
        t = context.get_time()
        g = self._apply_command(context, state,
                                context.get_abstract_state(self._goal_state).get_value())
        g = self._accept_goal(context, g)
        x = state.get_discrete_state().get_vector(self._xd).get_value()
        q_from, q_to, t0 = x[:n], x[n:2 * n], x[2 * n]
        q_now_cmd, _ = smooth_move(q_from, q_to, t0, cfg.move_duration, t)
        q_full, q_meas = self._measured(context)
        force = self._hand_force(context)

        def commit(q_new, goal):
            state.get_mutable_discrete_state(self._xd).set_value(
                np.concatenate([q_now_cmd, q_new, [t]]))
            state.get_mutable_abstract_state(self._goal_state).set_value(goal)
            return EventStatus.Succeeded()

        if g.phase == "release":
            # Holding still while the fingers open; then away ("depart").
            hand = self._hand_port.Eval(context) if self._hand_port.HasValue(context) else None
            if hand is None or hand.state == "open":
                g = _replace(g, phase="depart", phase_time=t, window_start=None)
            elif t - g.phase_time > RELEASE_TIMEOUT:
                g = _replace(g, blocked_reason=(
                    f"the hand did not open within {RELEASE_TIMEOUT:g} s (it is {hand.state}, "
                    f"at {hand.angle:.2f} rad)"), phase="blocked")
            else:
                p = self._controlled_point(context, q_full)
                return commit(q_to.copy(), _replace(g, p_hand=p, force=force,
                                                    error=self._target(g) - p))
        if g.way_to and g.path is None and g.phase in ("pregrasp", "undo") and \
                not g.blocked_reason:
            g = self._plan_way(context, g, q_full, q_meas)
        if g.phase == "undo":
            return self._step_undo(context, g, q_full, q_meas, q_to, force, commit)
        if g.p_goal is None or g.blocked_reason or g.phase == "stopped" or g.undone:
            p = self._controlled_point(context, q_full)
            g = _replace(g, p_hand=p, force=force, error=np.zeros(3) if g.undone else (
                self._target(g) - p if g.p_goal is not None else g.error))
            state.get_mutable_abstract_state(self._goal_state).set_value(g)
            return EventStatus.Succeeded()
        if g.retreat_steps > 0:
            # Backing out: straight towards the last free pose (after a depart: the start
            # pose), max_step per step, within the lead; done there, or after RETREAT_STEPS.
            back = g.q_home if (g.retreat_home and g.q_home is not None) else g.q_free
            q_new = q_to + straight_step(q_to, back, cfg.max_step)
            if cfg.anti_windup:
                q_new = np.clip(q_new, q_meas - cfg.max_lead, q_meas + cfg.max_lead)
            # Done there, or once the command is there and the arm has come to rest (it
            # hangs below its command by its droop: the start pose is a measured one).
            v_arm = np.asarray(self._state_port.Eval(context)[self._nq:])[self._v_idx]
            done = float(np.max(np.abs(q_meas - back))) < RETREAT_TOLERANCE or (
                float(np.max(np.abs(q_to - back))) < 1e-9
                and float(np.max(np.abs(v_arm))) < RETREAT_REST)
            p = self._controlled_point(context, q_full)
            return commit(np.clip(q_new, self._lo, self._hi), _replace(
                g, p_hand=p, error=self._target(g) - p, force=force, last_error=None,
                window_start=None, retreat_steps=0 if done else g.retreat_steps - 1))

        if cfg.approach == "none":
            p, J = self.hand_and_jacobian(context, q_full)
            error = g.p_goal - p
            err = float(np.linalg.norm(error))
            dq = jacobian_transpose_step(J, error, cfg.gain, cfg.max_step)
            angle, arrived, phase = None, err <= cfg.arrive_tolerance, g.phase
            phase = "arrived" if arrived else "reaching"
            updates = {}
        else:
            X, J6 = self.palm_and_jacobian(context, q_full)
            p = X.translation()
            rot, angle = palm_pose_error(X.rotation().matrix(), -g.normal, g.palm_x)
            departing = g.phase == "depart"
            g, updates = self._advance_phase(g, t, p, angle, force, X.rotation().matrix()[:, 2])
            if departing and g.phase != "depart" and g.undo_pose is not None and \
                    g.undo_pose.phase in ("contact", "holding"):
                # Undo never drives the palm back into a surface in joint space (arriving on
                # the rim that way pressed 75 N): a touch's undo pose is where its depart ends,
                # the standoff out along the normal.
                g = _replace(g, undo_pose=dataclasses.replace(
                    g.undo_pose, q_arm=q_meas.copy(), q_command=q_to.copy(),
                    phase="retreated"))
            if departing and g.phase != "depart" and (
                    g.phase == "undo" or g.way_to or g.retreat_steps):
                # Off the touched surface: the joint-space way back (to the start pose, or an
                # undo's) from the next step on. Not a Jᵀ step towards the new goal now: from
                # the shifter that swept the hand into the rim (the goal's own body, against
                # which the damper left the hand free), 881 N.
                return commit(q_to.copy(), _replace(g, p_hand=p, force=force))
            target = self._target(g)
            error = target - p
            w = cfg.rotation_weight
            err = float(np.linalg.norm(np.concatenate([w * rot, error])))
            # Once within the cone, the approach keeps the palm axis it had at the pre-grasp:
            # the last degrees (often against a wrist limit) must not slow the way in.
            axis = -g.normal if g.approach_axis is None else g.approach_axis
            palm_x = g.palm_x
            if g.phase == "depart":
                axis = g.depart_axis
                if g.after_depart != "retreated":
                    palm_x = None           # leaving for another goal: only the axis kept
            if g.approach_axis is not None or g.phase == "depart":
                rot, _ = palm_pose_error(X.rotation().matrix(), axis, palm_x)
            w_now = w if g.phase in ("pregrasp", "depart") else w * cfg.approach_rotation_share
            dq = self._pose_step(context, q_full, J6, rot, error, target, axis, w_now, palm_x)
            if g.phase == "pregrasp" and g.q_plan is not None:
                # Plan, then execute: first straight in joint space to the feasibility
                # check's collision-free pre-grasp posture, then Jᵀ from there.
                if float(np.max(np.abs(q_meas - g.q_plan))) < PLAN_TOLERANCE:
                    g = _replace(g, q_plan=None)
                else:
                    dq = straight_step(q_to, g.q_plan, cfg.max_step)
            following = g.phase == "pregrasp" and g.path is not None
            if following:
                # Around a local minimum, or back to the start pose: the path in joint space.
                dq, g, done = self._follow(context, g, q_full, q_meas, q_to)
                if done:
                    g = _replace(g, path=None, path_ref=None, window_start=None,
                                 last_error=None, way_to="", way_q=None)
                    following = False
            if cfg.repulsion and g.phase in ("pregrasp", "depart", "approach"):
                # Khatib's potential field in the same Jᵀ step: each arm body within the
                # influence distance of the cabin or the robot's other bodies is pushed away
                # at its closest point (the hand not from the goal's own body near the goal
                # point, and not at all while it approaches its target).
                # (Along a planned path the terms only measure: the path keeps its clearance,
                # and a corrected step would leave it.)
                dq, clearance, repelled = self._repulsion(
                    context, q_full, dq, exempt_hand=g.phase == "approach",
                    target=g.target_body, act=not following,
                    goal=(g.p_goal, g.normal) if g.normal is not None else None,
                    touch=g.touch_bodies if g.phase == "approach" else (
                        g.left_bodies if g.phase == "depart" else ()))
                biggest = float(np.max(np.abs(dq)))
                if biggest > cfg.max_step:
                    dq *= cfg.max_step / biggest
                least = clearance if g.goal_clearance is None or clearance is None else min(
                    clearance, g.goal_clearance)
                g = _replace(g, clearance=clearance, repelled=repelled,
                             goal_clearance=least if least is not None else g.goal_clearance)
            phase = g.phase
            arrived = phase in ("contact", "holding", "retreated")
            if arrived:
                shifted = self._centre_on_object(context, g, X)
                if shifted is not None:
                    # Closing with one finger on the object: the hand gives way towards it
                    # (the compliance a fixed object needs from a hand whose fingers close
                    # together), a bounded step per period.
                    g = shifted
                    target = self._target(g)
                    rot, _ = palm_pose_error(X.rotation().matrix(), -g.normal, g.palm_x)
                    dq = self._pose_step(context, q_full, J6, rot, target - p, target,
                                         -g.normal, w * cfg.approach_rotation_share, g.palm_x)
                    q_new = np.clip(q_to + dq, q_meas - cfg.contact_lead,
                                    q_meas + cfg.contact_lead)
                    return commit(np.clip(q_new, self._lo, self._hi), _replace(
                        g, p_hand=p, error=target - p, angle=angle, force=force, arrived=True,
                        arrivals=g.arrivals if g.arrived else remember(g.arrivals, q_meas)))
                # Touching: hold the command the touch stopped at; the press stays what the
                # arm had on at the touch (the sub-goal at most a few mm ahead). (Letting the
                # palm settle flat from here swung the forearm into the shifter at the dashboard:
                # that needs the collision-aware reach.)
                return commit(q_to.copy(), _replace(
                    g, p_hand=p, error=error, angle=angle, force=force, arrived=True,
                    q_free=g.q_free,
                    arrivals=g.arrivals if g.arrived else remember(g.arrivals, q_meas)))
            # Progress in the approach is the palm's way along the normal, not the error to
            # a sub-goal that moves; along a planned path, the joint-space way left (rad).
            if phase == "approach":
                err = float((p - g.p_goal) @ g.normal)
            elif following:
                err = way_left(q_meas, g.path, g.path_index)
        base = q_to if cfg.mode == "commanded" else q_meas
        q_new = base + dq
        pinned_steps, blocked = g.pinned_steps, updates.get("blocked_reason", "")
        window_error, window_start = g.window_error, g.window_start
        if cfg.anti_windup:
            # Touching the target, or bumping into something on the way: press gently.
            bumped = phase in ("pregrasp", "depart") and \
                self._arm_force(context) > cfg.contact_force
            lead = cfg.contact_lead if (phase in ("contact", "holding") or bumped) else \
                cfg.max_lead
            lead_lo, lead_hi = q_meas - lead, q_meas + lead
            # Pinned: most of the step would push joints further past their lead limits (the
            # hand is pressing on something); a step that backs off is not pinned.
            pushing = ((q_new >= lead_hi) & (dq > 0)) | ((q_new <= lead_lo) & (dq < 0))
            norm = float(np.linalg.norm(dq))
            pinned = norm > 0 and float(np.linalg.norm(dq[pushing])) > 0.5 * norm
            q_new = np.clip(q_new, lead_lo, lead_hi)
            progress = (g.last_error - err) if g.last_error is not None else 1.0
            watching = not arrived
            pinned_steps = pinned_steps + 1 if (pinned and watching
                                                and progress < cfg.progress_eps) else 0
            if not watching or window_start is None:
                window_error, window_start = err, t
            elif t - window_start >= cfg.stall_time - 1e-9:
                if window_error - err < cfg.stall_progress and not blocked:
                    blocked = (f"no progress: the error went from {window_error * 1000:.1f} "
                               f"to {err * 1000:.1f} mm in the last {t - window_start:.1f} s "
                               f"(less than stall_progress={cfg.stall_progress * 1000:g} mm "
                               f"per stall_time={cfg.stall_time:g} s)")
                    if angle is not None and angle > cfg.approach_cone_deg:
                        blocked += (f"; the palm is {angle:.0f}° off the approach axis "
                                    f"(cone {cfg.approach_cone_deg:g}°)")
                    else:
                        blocked += ": an obstacle or a joint limit is in the way"
                window_error, window_start = err, t
            if pinned_steps >= 3 and not blocked:
                blocked = (f"pressing on an obstacle: the command has led the measured angles "
                           f"by max_lead={cfg.max_lead:g} rad for {pinned_steps} steps and the "
                           f"error stays at {err * 1000:.1f} mm")
            if blocked and g.repelled:
                blocked += "; a local minimum of the repulsion near " + ", ".join(
                    sorted({r.split("/")[1] for r in g.repelled}))
            if blocked and self._can_plan(g, phase):
                # Not the end yet: a planned joint-space way around, once per goal.
                # (The hand is not exempt against the target's body here: the way to the
                # pre-grasp must not pass through it.)
                path = self._planner.plan(q_full, g.q_pregrasp, seed=g.goal_seq)
                info = {"why": blocked, "found": path.found, "waypoints": len(path.waypoints),
                        "checks": path.checks, "seconds": path.seconds,
                        "length": path.length(q_meas), "reason": path.reason,
                        "palm_pelvis": self._palm_points(context, q_full, path.waypoints)}
                g = _replace(g, path_info=info)
                if path.found:
                    # From the measured pose, where the plan starts (the command may lead
                    # it, pressing on the obstacle); stuck on the way in, back out to the
                    # planned pre-grasp posture and in again from there.
                    g = _replace(g, path=path.waypoints, path_index=0, path_ref=q_meas.copy(),
                                 phase="pregrasp", phase_time=t, standoff=cfg.standoff,
                                 approach_axis=None)
                    phase = "pregrasp"
                    blocked, pinned_steps, window_start = "", 0, None
                    dq = np.zeros(n)
                    q_new = q_to.copy()
                else:
                    blocked += "; no way around either: " + path.reason
        if blocked:
            q_new = q_to.copy()         # hold: press with the bounded lead, do not integrate
        q_new = np.clip(q_new, self._lo, self._hi)
        q_new = q_to + np.clip(q_new - q_to, -cfg.max_step, cfg.max_step)
        q_new = np.clip(q_new, self._lo, self._hi)
        return commit(q_new, _replace(
            g, p_hand=p, error=error, angle=angle, force=force, last_error=err,
            pinned_steps=pinned_steps, window_error=window_error, window_start=window_start,
            arrived=arrived, blocked_reason=blocked,
            phase="blocked" if blocked else phase,
            q_free=q_new.copy() if (arrived and not blocked) else g.q_free,
            arrivals=remember(g.arrivals, q_meas) if (arrived and not blocked
                                                      and not g.arrived) else g.arrivals))

    def _palm_points(self, context, q_full: np.ndarray, waypoints) -> tuple:
        """Where the palm passes (pelvis, m) along straight joint-space segments from
        ``q_full``'s arm joints through ``waypoints``, every PATH_DRAW_STEP rad: what Meshcat
        draws of a planned path."""
        pc = scratch_context(self._scratch, context)
        points = [q_full[self._q_idx]] + [np.asarray(w) for w in waypoints]
        out = []
        q = q_full.copy()
        for a, b in zip(points, points[1:], strict=False):
            n = max(int(np.ceil(float(np.max(np.abs(b - a))) / PATH_DRAW_STEP)), 1)
            for i in range(n + (b is points[-1])):
                q[self._q_idx] = a + (b - a) * (i / n)
                self._plant.SetPositions(pc, q)
                p = self._palm.CalcPose(pc, self._base).translation()
                out.append(tuple(float(c) for c in p))
        return tuple(out)

    def _droop(self, context, q_full: np.ndarray, q_arm: np.ndarray) -> np.ndarray:
        """−Kp⁻¹·τ_g on the arm joints at ``q_arm`` (the rest of ``q_full`` as it is): how far
        the PD-held arm hangs below its command there, at rest."""
        pc = scratch_context(self._scratch, context)
        q = q_full.copy()
        q[self._q_idx] = q_arm
        self._plant.SetPositions(pc, q)
        tau_g = self._plant.CalcGravityGeneralizedForces(pc)[self._v_idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self._kp > 0, -tau_g / self._kp, 0.0)

    def _follow(self, context, g: _Goal, q_full, q_meas, q_to):
        """(dq, goal, done) of one step along the path being followed: waypoint by waypoint
        in joint space, the command max_step per step; the last one is done when the measured
        arm is there. Slower near obstacles (the arm lags its command): PATH_SLOWEST of
        max_step at safety_distance, full speed PATH_FULL_SPEED beyond it. The command is the
        reference plus the droop the PD-held arm has."""
        cfg = self._cfg
        waypoint = g.path[g.path_index]
        near = g.clearance if g.clearance is not None else cfg.influence_distance
        share = (near - cfg.safety_distance) / PATH_FULL_SPEED
        step = cfg.max_step * float(np.clip(share, PATH_SLOWEST, 1.0))
        ref = g.path_ref + straight_step(g.path_ref, waypoint, step)
        dq = ref + self._droop(context, q_full, ref) - q_to
        last = g.path_index == len(g.path) - 1
        at = float(np.max(np.abs(waypoint - ref))) <= 1e-9
        g = _replace(g, path_ref=ref)
        if at and not last:
            g = _replace(g, path_index=g.path_index + 1)
        done = at and last and float(np.max(np.abs(q_meas - waypoint))) < PLAN_TOLERANCE
        return dq, g, done

    def _plan_way(self, context, g: _Goal, q_full, q_meas) -> _Goal:
        """The joint-space way ``way_to`` asks for (arm_postures.joint_way), from the measured
        pose: then followed. None for an undo: blocked, with the reason; none to the start
        pose: the reach goes on from here (the damper, and a planned path if it stalls)."""
        undo = g.way_to == "undo"
        to = g.undo_to.label if undo else "the start pose"
        waypoints, info = joint_way(self._planner, q_full, g.way_q, to=to, seed=g.goal_seq)
        if waypoints:
            return _replace(g, path=waypoints, path_index=0, path_ref=q_meas.copy(),
                            way_info=info, window_start=None, last_error=None,
                            note=f"{g.note}, by {info['reason']}" if undo else g.note)
        if undo:
            return _replace(g, way_to="", way_q=None, way_info=info, phase="blocked",
                            blocked_reason=f"undo: no collision-free way back to {to}: "
                                           f"{info['reason']}")
        return _replace(g, way_to="", way_q=None, way_info=info)

    def _step_undo(self, context, g: _Goal, q_full, q_meas, q_to, force, commit):
        """One step of an undo's joint-space way; at its end the arm holds the pose ("idle"
        at the start pose, else "arrived", or "holding" where it touched then). Blocked when
        the way left falls by less than stall_progress (rad) in stall_time."""
        cfg, t = self._cfg, context.get_time()
        p = self._controlled_point(context, q_full)
        _, clearance = self._near_pairs(context, q_full, exempt_hand=False)
        least = clearance if g.goal_clearance is None or clearance is None else min(
            clearance, g.goal_clearance)
        g = _replace(g, p_hand=p, force=force, clearance=clearance, repelled=(),
                     goal_clearance=least if least is not None else g.goal_clearance,
                     error=np.zeros(3))
        dq, g, done = self._follow(context, g, q_full, q_meas, q_to)
        q_new = q_to + dq
        if cfg.anti_windup:
            q_new = np.clip(q_new, q_meas - cfg.max_lead, q_meas + cfg.max_lead)
        q_new = np.clip(q_new, self._lo, self._hi)
        if done:
            # Held with the command of then (a touching palm presses as it did then).
            phase = arrived_phase(g.undo_to, g.p_goal is not None)
            q_held = np.clip(g.undo_to.q_command, q_meas - cfg.max_lead, q_meas + cfg.max_lead)
            return commit(np.clip(q_held, self._lo, self._hi), _replace(
                g, phase=phase, phase_time=t, way_to="", way_q=None, path=None, path_ref=None,
                undo_to=None, undone=True, arrived=g.p_goal is not None,
                note=g.note + ": there"))
        left = way_left(q_meas, g.path, g.path_index)
        if g.window_start is None:
            g = _replace(g, window_start=t, window_error=left)
        elif t - g.window_start >= cfg.stall_time - 1e-9:
            if g.window_error - left < cfg.stall_progress:
                return commit(q_to.copy(), _replace(g, phase="blocked", blocked_reason=(
                    f"undo: no progress on the way back: {left:.3f} rad of it left, "
                    f"{g.window_error - left:.3f} rad gained in the last "
                    f"{t - g.window_start:.1f} s")))
            g = _replace(g, window_start=t, window_error=left)
        return commit(q_new, g)

    def _can_plan(self, g: _Goal, phase: str) -> bool:
        """A stall on the way to the pre-grasp that a planned path may get round: a planner,
        the check's posture, and no plan made for this goal yet."""
        return (self._planner is not None and phase in ("pregrasp", "approach")
                and g.path is None and g.path_info is None and g.q_pregrasp is not None)

    def _centre_on_object(self, context, g: _Goal, X) -> _Goal | None:
        """A grasp closing with exactly one finger on the object: the hold target moved
        CENTRING_STEP towards that finger's side (the palm's +y for finger a), at most
        CENTRING_LIMIT from where the palm touched; None otherwise."""
        if not (g.grasp and g.hold_target is not None and self._hand_port.HasValue(context)):
            return None
        hand = self._hand_port.Eval(context)
        if hand.state != "closing" or hand.touching[0] == hand.touching[1]:
            return None
        side = 1.0 if hand.touching[0] else -1.0
        y = X.rotation().matrix()[:, 1]
        moved = g.hold_target + side * CENTRING_STEP * y
        if g.touch_point is None:
            # The first step also eases the press (back onto the surface), so the palm can
            # slide sideways.
            moved = moved + self._cfg.press_depth * g.normal
        origin = g.touch_point if g.touch_point is not None else g.hold_target
        offset = moved - origin
        if float(np.linalg.norm(offset)) > CENTRING_LIMIT:
            return None
        return _replace(g, hold_target=moved,
                        touch_point=origin if g.touch_point is not None else g.hold_target)

    def _near_pairs(self, context, q_full, exempt_hand: bool, target: int | None = None,
                    touch: tuple = (), goal: tuple | None = None):
        """The arm bodies within the influence distance ρ of the cabin or the robot's other
        bodies: ([(J_n, d, "arm body/obstacle")], least distance). J_n is the row n·J of the
        body's closest point (n the unit normal away from the other body, pelvis frame; J its
        translational Jacobian on the masked joints): J_n·dq is how fast that point moves
        away. The hand does not count against ``touch``: while the palm approaches its target
        the bodies within TOUCH_RADIUS of the goal point, while it departs the last goal's
        (which it leaves from 0 mm: that was each next goal's least clearance). While the palm
        approaches (``exempt_hand``) no arm body counts against the goal's own body (a grasp
        wraps the rim with the forearm a centimetre from it). On the way to the pre-grasp the
        hand does not count against the goal's body where its closest point is within
        standoff + TOUCH_RADIUS of the goal point and on the approach's side of it (``goal``:
        the point and the normal, pelvis); elsewhere it does (it did not at all: from below the
        rim, over the shifter, a finger swept through the rim 2 cm from a rim goal on its way
        round to the pre-grasp, 260 N). Every other body counts all the way in."""
        cfg = self._cfg
        if not self._query_port.HasValue(context):
            return [], None
        query = self._query_port.Eval(context)
        inspector = query.inspector()
        pc = scratch_context(self._scratch, context)
        self._plant.SetPositions(pc, q_full)
        X_WP = self._base.CalcPoseInWorld(pc)
        R_PW = X_WP.rotation().inverse()
        goal_W = X_WP @ goal[0] if goal is not None else None
        normal_W = X_WP.rotation() @ goal[1] if goal is not None else None
        out, clearance = [], None
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(cfg.influence_distance):
            a, b = self._geometry_body[pair.id_A], self._geometry_body[pair.id_B]
            p_G, normal = pair.p_ACa, pair.nhat_BA_W          # normal points from B to A
            geometry = pair.id_A
            if b in self._arm_bodies and a not in self._arm_bodies:
                a, b, p_G, normal, geometry = b, a, pair.p_BCb, -pair.nhat_BA_W, pair.id_B
            if a not in self._arm_bodies or b in self._arm_bodies:
                continue
            if (exempt_hand and b == target) or (a in self._hand_parts and b in touch):
                continue
            body = self._plant.get_body(a)
            p_BC = inspector.GetPoseInFrame(geometry) @ p_G
            if b == target and a in self._hand_parts:
                if goal_W is None:
                    continue
                off = body.body_frame().CalcPoseInWorld(pc) @ p_BC - goal_W
                if float(np.linalg.norm(off)) <= self._cfg.standoff + TOUCH_RADIUS and \
                        float(off @ normal_W) >= 0.0:
                    continue
            d = float(pair.distance)
            clearance = d if clearance is None else min(clearance, d)
            J = self._plant.CalcJacobianTranslationalVelocity(
                pc, JacobianWrtVariable.kV, body.body_frame(), p_BC, self._base, self._base)
            out.append(((R_PW @ normal) @ J[:, self._v_idx], d,
                        f"{body.name()}/{self._plant.get_body(b).name()}"))
        return out, clearance

    def _repulsion(self, context, q_full, dq: np.ndarray, exempt_hand: bool,
                   target: int | None = None, touch: tuple = (), act: bool = True,
                   goal: tuple | None = None):
        """The Jᵀ step ``dq`` made collision-aware: (dq, least clearance m, "arm body/obstacle"
        of each pair that acted).

        1. Khatib's push: each near pair adds Jᵀ of its closest point times
           k(d) = repulsion_gain·((ρ − d)/(ρ − d_safe))² (at most 4× repulsion_gain, inside
           d_safe) along the normal away from the other body (Buss's α per pair).
        2. A velocity damper (Faverjon and Tournassoud's constraint, here a projection): no
           closest point may approach its obstacle by more than damper_rate·(d − d_safe) in
           one step; a step that would is corrected along J_nᵀ by the least amount (three
           sweeps over the pairs), aiming at d_safe + damper_margin so that the arm's lag
           behind its command stays outside d_safe. The push gets a body out of the way; the
           damper keeps it
           from closing in, which a push alone does not (it balances the task instead, and the
           hand stalls short of its pre-grasp)."""
        cfg = self._cfg
        pairs, clearance = self._near_pairs(context, q_full, exempt_hand, target, touch, goal)
        if not pairs or not act:
            return dq, clearance, ()
        rho, safe = cfg.influence_distance, cfg.safety_distance
        acted = set()
        for J_n, d, label in pairs:
            push = cfg.repulsion_gain * min(((rho - d) / (rho - safe)) ** 2, 4.0)
            dq = dq + jacobian_transpose_step(J_n[None, :], np.array([push]), None,
                                              cfg.max_step)
            acted.add(label)
        for _ in range(3):
            for J_n, d, _ in pairs:
                allowed = cfg.damper_rate * (d - safe - cfg.damper_margin)
                rate = float(J_n @ dq)
                norm2 = float(J_n @ J_n)
                if rate < -allowed and norm2 > 1e-12:
                    dq = dq + (-allowed - rate) / norm2 * J_n
        return dq, clearance, tuple(sorted(acted))

    def _pose_step(self, context, q_full, J6, rot, error, target, axis, w, palm_x=None
                   ) -> np.ndarray:
        """dq of ``iterations`` Jacobian-transpose steps towards the palm target on the model
        (the first from the measured pose, each next one from where the last would put the
        arm), scaled as a whole to max|dq| ≤ max_step. One iteration is the plain Jᵀ step;
        a few let the slow directions of an ill-conditioned J catch up within one period."""
        cfg = self._cfg
        q = q_full.copy()
        total = np.zeros(self._n)
        for i in range(cfg.iterations):
            if i:
                X, J6 = self.palm_and_jacobian(context, q)
                rot, _ = palm_pose_error(X.rotation().matrix(), axis, palm_x)
                error = target - X.translation()
            Jw = np.vstack([w * J6[:3], J6[3:]])
            e = np.concatenate([w * rot, error])
            dq = jacobian_transpose_step(Jw, e, cfg.gain, cfg.max_step)
            # A joint at its limit that the step pushes further cannot help: take its column
            # out and step again with the others (else Jᵀ stalls against the limit).
            qi = q[self._q_idx]
            stuck = ((qi >= self._hi - 1e-6) & (dq > 0)) | ((qi <= self._lo + 1e-6) & (dq < 0))
            if stuck.any() and not stuck.all():
                dq = jacobian_transpose_step(Jw * ~stuck, e, cfg.gain, cfg.max_step)
            total += dq
            q[self._q_idx] = np.clip(q[self._q_idx] + dq, self._lo, self._hi)
        biggest = float(np.max(np.abs(total)))
        return total * (cfg.max_step / biggest) if biggest > cfg.max_step else total

    def _advance_phase(self, g: _Goal, t: float, p: np.ndarray, angle: float, force: float,
                       z_palm: np.ndarray) -> tuple[_Goal, dict]:
        """The approach's phase machine: pregrasp → approach → contact → holding."""
        cfg = self._cfg
        since = t - g.goal_time
        if g.phase == "depart":
            if float(np.linalg.norm(g.depart_target - p)) <= cfg.pregrasp_tolerance:
                if g.after_depart == "retreated":
                    return _replace(g, phase="retreated", phase_time=t), {}
                if g.after_depart == "undo":
                    return self._begin_undo(g, t), {}
                # Off the surface: back to the start pose in joint space (from there every
                # control has a free way in; a collision-checked way, the shifter's to the
                # start pose passes through the rim), then the pre-grasp.
                return _replace(g, phase="pregrasp", phase_time=t, window_start=None,
                                **self._way_home(g)), {}
            return g, {}
        if g.phase == "pregrasp":
            off = float(np.linalg.norm(g.p_goal + g.standoff * g.normal - p))
            on_way = bool(g.way_to) and g.path is not None     # still on the way home
            if off <= cfg.pregrasp_tolerance and angle <= cfg.approach_cone_deg and not on_way:
                # A grasp keeps its whole target orientation on the way in.
                return _replace(g, phase="approach", phase_time=t, pregrasp_time=since,
                                window_start=None,
                                approach_axis=None if g.grasp else z_palm.copy()), {}
            return g, {}
        if g.phase == "approach":
            if force > cfg.contact_force:
                hold = p - cfg.press_depth * g.normal
                return _replace(g, phase="contact", phase_time=t, contact_time=since,
                                contact_angle=angle, hold_target=hold), {}
            # The sub-goal moves along -n at approach_speed, never more than a lead ahead of
            # the palm (a drooping arm lags; a sub-goal far ahead would hit hard), and the lead
            # shrinks to press_depth as the palm nears the picked surface: the touch is soft.
            along = float((p - g.p_goal) @ g.normal)
            lead = min(cfg.approach_lead, cfg.press_depth + 0.3 * max(along, 0.0))
            standoff = max(g.standoff - cfg.approach_speed * cfg.period, along - lead)
            if along < -cfg.overtravel:
                return g, {"blocked_reason": (
                    f"no contact: the palm went {cfg.overtravel * 1000:.0f} mm beyond the "
                    f"picked point along the approach without touching anything")}
            return _replace(g, standoff=standoff), {}
        if g.phase == "contact" and t - g.phase_time >= cfg.hold_settle - 1e-9:
            return _replace(g, phase="holding", phase_time=t), {}
        return g, {}

    # ------------------------------------------------------------------ outputs
    def _calc_desired(self, context, output) -> None:
        n = self._n
        x = context.get_discrete_state(self._xd).get_value()
        q, v = smooth_move(x[:n], x[n:2 * n], x[2 * n], self._cfg.move_duration,
                           context.get_time())
        output.SetFromVector(np.concatenate([q, v]))

    def _calc_status(self, context, out) -> None:
        g = context.get_abstract_state(self._goal_state).get_value()
        has_goal = g.p_goal is not None
        undoing = g.phase == "undo" or (g.phase == "depart" and g.after_depart == "undo")
        if not has_goal and not undoing and not g.blocked_reason:
            mode = "idle"
        elif g.phase == "stopped":
            mode = "stopped"
        elif g.blocked_reason:
            mode = "blocked"
        elif g.arrived and not undoing:
            mode = "arrived"
        else:
            mode = "reaching"
        approach = self._cfg.approach != "none"

        def vec(v):
            return tuple(float(c) for c in v) if v is not None else None

        err = float(np.linalg.norm(g.error)) if has_goal else None
        out.set_value(ReachStatus(
            mode=mode, phase=g.phase if (has_goal or mode != "idle") else "idle",
            grasp=g.grasp,
            palm_x_pelvis=vec(g.palm_x),
            approach=self._cfg.approach,
            control_mode=self._cfg.mode, anti_windup=self._cfg.anti_windup,
            goal_pelvis=vec(g.p_goal), normal_pelvis=vec(g.normal) if approach else None,
            pregrasp_pelvis=vec(g.p_goal + self._cfg.standoff * g.normal)
            if (approach and has_goal) else None,
            target_pelvis=vec(self._target(g)) if has_goal else None,
            goal_seq=g.goal_seq, goal_stamp=g.goal_stamp, goal_time=g.goal_time,
            hand_pelvis=vec(g.p_hand), hand_error=vec(g.error) if has_goal else None,
            hand_error_norm=err,
            palm_error=float(np.linalg.norm(g.p_hand - g.p_goal)) if has_goal else None,
            approach_angle_deg=g.angle, contact_angle_deg=g.contact_angle,
            contact_force=g.force, pregrasp_time=g.pregrasp_time, contact_time=g.contact_time,
            min_clearance=g.clearance, repelled=g.repelled,
            goal_min_clearance=g.goal_clearance, feasibility=g.feasibility,
            checking=g.checking.seq if g.checking is not None else 0,
            path=g.path_info,
            rejected=bool(g.rejected_reason),
            reason=g.rejected_reason or g.blocked_reason or g.note,
            active_seq=g.active_seq, refused_seq=g.refused_seq,
            refused_reason=g.refused_reason, blocked_seq=g.active_seq if g.blocked_reason
            else 0, blocked_reason=g.blocked_reason, undo=g.note, way=g.way_info,
            arrived=g.arrived, blocked=bool(g.blocked_reason), num_goals=g.num_goals,
            num_rejected=g.num_rejected, command=vec(self.command(context))))


def _replace(goal: _Goal, **changes) -> _Goal:
    return dataclasses.replace(goal, **changes)


def _refused(goal: _Goal, seq: int, reason: str) -> _Goal:
    """The goal message ``seq`` refused (the arm's goal kept): the newest message's outcome
    (goal_seq, rejected_reason) and the refusal's own record (refused_seq, refused_reason)."""
    return _replace(goal, goal_seq=seq, rejected_reason=reason, refused_seq=seq,
                    refused_reason=reason, num_rejected=goal.num_rejected + 1)


def _held(g: _Goal) -> tuple | None:
    """The goal the arm holds, as an UndoPose keeps it; None when there is none."""
    if g.p_goal is None:
        return None
    return (g.p_goal, g.normal, g.goal_stamp, g.active_seq, g.grasp, g.palm_x)


def finite_difference_jacobian(system: JacobianTransposeIntegrator, context, q_full: np.ndarray,
                               h: float = 1e-6) -> np.ndarray:
    """Central differences of p_PelvisHand wrt the masked joints (to check the Jacobian)."""
    cols = []
    for i in system._q_idx:
        qp, qm = q_full.copy(), q_full.copy()
        qp[i] += h
        qm[i] -= h
        pp, _ = system.hand_and_jacobian(context, qp)
        pm, _ = system.hand_and_jacobian(context, qm)
        cols.append((pp - pm) / (2 * h))
    return np.stack(cols, axis=1)


__all__ = ["JacobianTransposeIntegrator", "ReachStatus", "jacobian_transpose_step", "smooth_move",
           "finite_difference_jacobian"]
