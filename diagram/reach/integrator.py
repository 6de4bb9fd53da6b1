"""The Jacobian-transpose integrator: the reach's control step as a Drake system.

Jacobian-transpose steps, integrated into a smooth joint-space command on the arm joints only,
step-clamped, limit-clamped and without wind-up, bring the palm to a pre-grasp pose out along
the picked surface's normal, then along the normal until it touches, and hold there; or
(approach "none") bring the r_hand point onto the goal, position only, as in W. Newman's 2013
point-cloud HMI notes. The phases are the sequencer's (sequencer.py), the goal intake
intake.py's, the stall watch stall.py's, the joint-space ways paths.py's, the operator's stop
and undo commands.py's. See docs/architecture.md.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import QueryObject
from pydrake.multibody.plant import ContactResults
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from diagram.config import ReachConfig
from diagram.contact_forces import total_force
from diagram.reach import commands, paths
from diagram.reach import sequencer as seq
from diagram.reach.collision_terms import CollisionTerms
from diagram.reach.damper import SOLVERS
from diagram.reach.force_guard import ForceGuard, guard_now, guard_step
from diagram.reach.goal import ReachGoal, replace
from diagram.reach.goal_intake import GoalIntake
from diagram.reach.goal_intake_system import GoalVerdict
from diagram.reach.intake import BodiesAt
from diagram.reach.kinematics import ArmModel
from diagram.reach.maths import palm_alignment, smooth_move, straight_step
from diagram.reach.status import reach_status
from diagram.reach.task_step import TaskStep
from diagram.types import ApproachTarget, HandStatus, Header, OperatorCommand, ReachStatus

PELVIS = "pelvis"
PALM_FRAME = "r_palm"
HAND_BODY = "r_hand_link"
MODES = ("commanded", "actual")
APPROACHES = ("normal", "ray", "none")
RETREAT_STEPS = 30          # at most this many steps backing out after a blocked goal
RETREAT_TOLERANCE = 0.03    # rad: backed out once every joint is this close to the free pose
RETREAT_REST = 0.05         # rad/s: ... or commanded there and every joint slower than this
STEP_LAG = 1e-6             # s: a step deferred at a period's instant (a goal message came
                            # then, which the intake takes at that instant) runs this later;
                            # the planning event runs this long before each step


def check_config(config: ReachConfig) -> None:
    """Raises ValueError naming the first value of ``config`` out of its range."""
    if config.mode not in MODES:
        raise ValueError(f"mode={config.mode!r} must be one of {MODES}")
    if config.approach not in APPROACHES:
        raise ValueError(f"approach={config.approach!r} must be one of {APPROACHES}")
    for name in ("period", "max_step", "max_lead", "stall_time", "stall_progress",
                 "approach_speed", "rotation_weight", "contact_force"):
        value = getattr(config, name)
        if not value > 0:
            raise ValueError(f"{name}={value!r} must be positive")
    if not 0 < config.approach_cone_deg < 90:
        raise ValueError(f"approach_cone_deg={config.approach_cone_deg!r} must be in (0, 90)")
    if config.damper not in ("qp", "sweeps") or config.damper_solver not in SOLVERS:
        raise ValueError(f"damper={config.damper!r} must be 'qp' or 'sweeps' and "
                         f"damper_solver={config.damper_solver!r} one of {SOLVERS}")
    if config.standoff < 0 or config.move_duration < 0:
        raise ValueError(f"standoff={config.standoff!r} and move_duration="
                         f"{config.move_duration!r} must be >= 0")


class JacobianTransposeIntegrator(LeafSystem):
    """Integrates Jacobian-transpose steps into the right arm's joint-space command.

    .. pydrake_system::

        name: JacobianTransposeIntegrator
        input_ports:
        - verdict (optional)
        - goal (optional)
        - robot_state
        - contact_results (optional)
        - query_object (optional)
        - operator_command (optional)
        - hand_status (optional)
        output_ports:
        - desired_state
        - status
        - goal_state

    Every ``goal_check_period`` s a new verdict of the goal intake (GoalIntakeSystem, on
    ``verdict``: a goal message taken in at its own stamp and checked before moving, accepted or
    refused with its reason; each seq taken once) goes into the goal state (goal_intake.py: a
    refusal keeps the previous goal); operator commands are applied, and a touch in the approach
    is caught (sequencer.touch). Every ``period`` s (STEP_LAG later when a goal message came at
    that instant: the intake decides it then) one step: the sequencer's phase rule, the Jᵀ step
    towards its target (task_step.py), dq scaled so max|dq| ≤ max_step and added to the previous
    command (mode ``commanded``) or the measured angles (``actual``), clamped to the joint
    limits and, with anti-windup, to within the phase's lead of the measured angles; the stall
    watch (stall.py) ends a goal "blocked", or a way round is asked of the planning event
    (paths.py). Between steps ``desired_state`` follows a minimum-jerk move of move_duration
    from the previous command to the new one.

    The discrete state is [q_from, q_to, t0]; the goal and its bookkeeping are abstract state
    (goal.ReachGoal), on ``goal_state`` for the intake (which seq was handled, the arrivals).
    """

    def __init__(self, *, plant, config: ReachConfig, hand_frame: str = "r_hand",
                 palm_frame: str = PALM_FRAME, base_frame: str = PELVIS,
                 planner=None) -> None:
        super().__init__()
        check_config(config)
        self._plant = plant
        self._cfg = config
        self.arm = ArmModel(self, plant, config.joints, hand_frame=hand_frame,
                            palm_frame=palm_frame, base_frame=base_frame)
        hand = plant.GetBodyByName(HAND_BODY)
        self._robot_bodies = frozenset(plant.GetBodyIndices(hand.model_instance()))
        self.robot_bodies = self._robot_bodies
        # As ints for contact_forces (a BodyIndex converts slowly: 0.8 ms a step for the robot).
        self._hand_ints = frozenset({int(hand.index())})
        self._robot_ints = frozenset(int(b) for b in self._robot_bodies)
        # The way out of a local minimum: an ArmPathPlanner (path_planner.py), used at most once
        # per goal, to the feasibility check's posture.
        self._planner = planner
        self.intake = GoalIntake(self, config)
        self.terms = CollisionTerms(self.arm, config,
                                    BodiesAt(plant, self._robot_bodies).geometry_body)
        self._arm_ints = frozenset(int(b) for b in self.terms.arm_bodies)
        self.force_guard = ForceGuard(plant, self.terms.arm_bodies, self._robot_bodies,
                                      self.arm.v_idx)
        self.task = TaskStep(self)
        self._declare_ports(plant)
        n = self.arm.n
        self._xd = self.DeclareDiscreteState(2 * n + 1)
        self._goal_state = self.DeclareAbstractState(AbstractValue.Make(ReachGoal()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        # The first step one period after the start: at t = 0 only the initialization runs. A
        # goal message that came at a step's instant (as rigs fix one) is taken by the intake
        # at that instant; the step waits for its verdict, STEP_LAG, and then takes it, as a
        # step took a goal when the intake was part of it.
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, config.period, self._step)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, config.period + STEP_LAG,
                                                    self._deferred_step)
        if config.goal_check_period > 0:
            # Accept (or reject) a new goal between steps, so a click becomes the goal within
            # milliseconds; offset by half a check period so it never coincides with a step.
            self.DeclarePeriodicUnrestrictedUpdateEvent(
                config.goal_check_period, config.goal_check_period / 2, self._check_goal)
        # The planner's ways (paths.plan_way, plan_around: RRT-Connect) in an event of their
        # own just before each step (after the intake), never inside the step.
        if planner is not None:
            self.DeclarePeriodicUnrestrictedUpdateEvent(
                config.period, config.period - STEP_LAG, self._plan)
        self._desired_port = self.DeclareVectorOutputPort(
            "desired_state", BasicVector(2 * n), self._calc_desired,
            {self.time_ticket(), self.discrete_state_ticket(self._xd)})
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(ReachStatus()), self._calc_status,
            {self.abstract_state_ticket(self._goal_state), self.discrete_state_ticket(self._xd)})
        self._goal_state_port = self.DeclareAbstractOutputPort(
            "goal_state", lambda: AbstractValue.Make(ReachGoal()),
            lambda context, out: out.set_value(self.goal_state(context)),
            {self.abstract_state_ticket(self._goal_state)})

    def _declare_ports(self, plant) -> None:
        self._verdict_port = self.DeclareAbstractInputPort(
            "verdict", AbstractValue.Make(GoalVerdict()))
        self._goal_port = self.DeclareAbstractInputPort(
            "goal", AbstractValue.Make(ApproachTarget(Header(-1.0, PELVIS), np.zeros(3),
                                                      np.array([-1.0, 0.0, 0.0]))))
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

    # ------------------------------------------------------------------ accessors
    def verdict_input_port(self):
        return self._verdict_port

    def goal_input_port(self):
        return self._goal_port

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

    def goal_state_output_port(self):
        return self._goal_state_port

    @property
    def config(self) -> ReachConfig:
        return self._cfg

    @property
    def planner(self):
        return self._planner

    @property
    def _q_idx(self) -> np.ndarray:
        return self.arm.q_idx

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arm.lo.copy(), self.arm.hi.copy()

    def command(self, context) -> np.ndarray:
        """The latest integrated joint command (the end of the current smooth move)."""
        x = context.get_discrete_state(self._xd).get_value()
        return x[self.arm.n:2 * self.arm.n].copy()

    def goal_state(self, context) -> ReachGoal:
        return context.get_abstract_state(self._goal_state).get_value()

    def hand_and_jacobian(self, context, q_full: np.ndarray):
        return self.arm.hand_and_jacobian(context, q_full)

    def palm_and_jacobian(self, context, q_full: np.ndarray):
        return self.arm.palm_and_jacobian(context, q_full)

    # ------------------------------------------------------------------ inputs, measured
    def measured(self, context) -> tuple[np.ndarray, np.ndarray]:
        x = self._state_port.Eval(context)
        q_full = np.asarray(x[: self.arm.nq])
        return q_full, q_full[self.arm.q_idx]

    def arm_velocity(self, context) -> np.ndarray:
        return np.asarray(self._state_port.Eval(context)[self.arm.nq:])[self.arm.v_idx]

    def query(self, context):
        return self._query_port.Eval(context) if self._query_port.HasValue(context) else None

    def hand_status(self, context):
        return self._hand_port.Eval(context) if self._hand_port.HasValue(context) else None

    def goal_message(self, context):
        return self._goal_port.Eval(context) if self._goal_port.HasValue(context) else None

    def verdict(self, context):
        return (self._verdict_port.Eval(context) if self._verdict_port.HasValue(context)
                else None)

    def operator_command(self, context):
        return (self._command_port.Eval(context) if self._command_port.HasValue(context)
                else None)

    def _contact_force(self, context, bodies) -> float:
        """|F| of every point contact between one of ``bodies`` and a body that is not the
        robot's (N), 0 without contact results. The arm touching the robot itself is an
        obstacle, not the target."""
        if not self._contact_port.HasValue(context):
            return 0.0
        return total_force(self._contact_port.Eval(context), bodies, self._robot_ints)

    def hand_force(self, context) -> float:
        return self._contact_force(context, self._hand_ints)

    def arm_force(self, context) -> float:
        return self._contact_force(context, self._arm_ints)

    def controlled_point(self, context, q_full) -> np.ndarray:
        if self._cfg.approach == "none":
            return self.arm.hand_and_jacobian(context, q_full)[0]
        return self.arm.palm_and_jacobian(context, q_full)[0].translation()

    def target(self, g: ReachGoal) -> np.ndarray:
        """Where the controlled point should be now."""
        return seq.target(g, self._cfg.approach)

    def smooth_now(self, context) -> np.ndarray:
        """The command's minimum-jerk move evaluated now."""
        n, x = self.arm.n, context.get_discrete_state(self._xd).get_value()
        return smooth_move(x[:n], x[n:2 * n], x[2 * n], self._cfg.move_duration,
                           context.get_time())[0]

    def freeze(self, context, state) -> None:
        """The command stops where its move is now."""
        q_now = self.smooth_now(context)
        state.get_mutable_discrete_state(self._xd).set_value(
            np.concatenate([q_now, q_now, [context.get_time()]]))

    # ------------------------------------------------------------------ events
    def _initialize(self, context, state):
        q_full, q_arm = self.measured(context)
        q_arm = np.clip(q_arm, self.arm.lo, self.arm.hi)
        t = context.get_time()
        state.get_mutable_discrete_state(self._xd).set_value(
            np.concatenate([q_arm, q_arm, [t]]))
        state.get_mutable_abstract_state(self._goal_state).set_value(
            ReachGoal(p_hand=self.controlled_point(context, q_full), q_free=q_arm.copy(),
                      q_home=q_arm.copy()))
        return EventStatus.Succeeded()

    def _check_goal(self, context, state):
        old = self.goal_state(context)
        guarded = guard_now(self, context, old) if old.phase == "approach" else None
        if guarded is not None:
            # (In the approach only, where the touch check reads the contact results anyway.)
            q_g, g = guarded
            state.get_mutable_discrete_state(self._xd).set_value(
                np.concatenate([q_g, q_g, [context.get_time()]]))
            state.get_mutable_abstract_state(self._goal_state).set_value(g)
            return EventStatus.Succeeded()
        commanded = commands.apply(self, context, state, old)
        if commanded is not old:
            state.get_mutable_abstract_state(self._goal_state).set_value(commanded)
            return EventStatus.Succeeded()
        new = self.intake.accept(context, old)
        if new is old and old.phase == "approach" and old.retreat_steps == 0:
            # Between steps, so that the palm stops within a few millimetres of the touch.
            force = self.hand_force(context)
            if force > self._cfg.contact_force:
                new = self._touch(context, state, old, force)
        if new is old:
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._goal_state).set_value(new)
        return EventStatus.Succeeded()

    def _touch(self, context, state, g: ReachGoal, force: float) -> ReachGoal:
        """Contact during the approach (sequencer.touch): the command stops where it is now;
        contact holds the palm press_depth into the surface from where it touched."""
        self.freeze(context, state)
        q_full, _ = self.measured(context)
        X, _ = self.arm.palm_and_jacobian(context, q_full)
        # The contact angle here is the palm axis's to −n alone (a grasp's roll not counted).
        _, angle = palm_alignment(X.rotation().matrix()[:, 2], -g.normal)
        m = self.task.measure(context, g, q_full, force, X, angle)
        g, blocked = seq.touch(g, m, self._cfg)
        if blocked:
            return replace(g, phase="blocked", blocked_reason=blocked, force=force,
                           angle=m.angle)
        return replace(g, angle=m.angle, force=force)

    def commit(self, context, state, q_new, goal: ReachGoal):
        """The step's command ``q_new`` (a move from where the command is now) and goal."""
        n, t = self.arm.n, context.get_time()
        x = state.get_discrete_state().get_vector(self._xd).get_value()
        q_now, _ = smooth_move(x[:n], x[n:2 * n], x[2 * n], self._cfg.move_duration, t)
        q_full, q_meas = self.measured(context)
        q_new, goal = guard_step(self, context, q_full, q_meas, x[n:2 * n].copy(), q_new, goal)
        state.get_mutable_discrete_state(self._xd).set_value(np.concatenate([q_now, q_new, [t]]))
        state.get_mutable_abstract_state(self._goal_state).set_value(goal)
        return EventStatus.Succeeded()

    def _step(self, context, state):
        """The periodic step, deferred (to _deferred_step) while a goal message the intake has
        not seen yet is on the goal port."""
        msg, v = self.goal_message(context), self.verdict(context)
        g = self.goal_state(context)
        if msg is not None and msg.seq > 0 and msg.seq != g.goal_seq and (
                v is None or msg.seq not in (v.seq, v.checking)):
            state.get_mutable_abstract_state(self._goal_state).set_value(
                replace(g, deferred=True))
            return EventStatus.Succeeded()
        return self._update(context, state)

    def _deferred_step(self, context, state):
        if not self.goal_state(context).deferred:
            return EventStatus.DidNothing()
        return self._update(context, state)

    def _update(self, context, state):
        g = self.goal_state(context)
        g = commands.apply(self, context, state, replace(g, deferred=False) if g.deferred else g)
        g = self.intake.accept(context, g)
        q_to = state.get_discrete_state().get_vector(self._xd).get_value()[
            self.arm.n:2 * self.arm.n].copy()
        q_full, q_meas = self.measured(context)
        force = self.hand_force(context)
        if g.phase == "release":
            # Holding still while the fingers open; then away ("depart").
            m = seq.Measurement(t=context.get_time(), p=self.controlled_point(context, q_full),
                                hand=self.hand_status(context))
            g, blocked, _ = seq.transition(g, m, self._cfg)
            if blocked:
                g = replace(g, blocked_reason=blocked, phase="blocked")
            elif g.phase == "release":
                return self.commit(context, state, q_to, replace(
                    g, p_hand=m.p, force=force, error=self.target(g) - m.p))
        if self._wants_way(g):
            if self._planner is not None:
                # Planned in the planning event before the next step; until then the command
                # holds (an undo or a goal taken at this very step).
                return self.commit(context, state, q_to, replace(
                    g, p_hand=self.controlled_point(context, q_full), force=force))
            g = paths.plan_way(None, g, q_full, q_meas)      # the straight line, unchecked
        if g.plan_around:
            return self.commit(context, state, q_to, g)
        if g.phase == "undo":
            return commands.step_undo(self, context, state, g, q_full, q_meas, q_to, force)
        if g.p_goal is None or g.blocked_reason or g.phase == "stopped" or g.undone:
            p = self.controlled_point(context, q_full)
            g = replace(g, p_hand=p, force=force, error=np.zeros(3) if g.undone else (
                self.target(g) - p if g.p_goal is not None else g.error))
            state.get_mutable_abstract_state(self._goal_state).set_value(g)
            return EventStatus.Succeeded()
        if g.retreat_steps > 0:
            return self._retreat(context, state, g, q_full, q_meas, q_to, force)
        return self.task.step(context, state, g, q_full, q_meas, q_to, force)

    @staticmethod
    def _wants_way(g: ReachGoal) -> bool:
        """A joint-space way is asked for (``way_to``) and not planned yet."""
        return bool(g.way_to and g.path is None and g.phase in ("pregrasp", "undo")
                    and not g.blocked_reason)

    def _plan(self, context, state):
        """The planning event: the way a goal state asks for (to the start pose, an undo's
        pose: paths.plan_way), or the way round a stall (paths.plan_around), planned from the
        measured pose; nothing when none is asked for."""
        g = self.goal_state(context)
        if self._planner is None or not (self._wants_way(g) or g.plan_around):
            return EventStatus.DidNothing()
        q_full, q_meas = self.measured(context)
        state.get_mutable_abstract_state(self._goal_state).set_value(paths.plan_asked(
            self._planner, self.arm, context, g, q_full, q_meas, self._wants_way(g),
            self._cfg.standoff))
        return EventStatus.Succeeded()

    def _retreat(self, context, state, g: ReachGoal, q_full, q_meas, q_to, force):
        """Backing out: straight towards the last free pose (after a depart: the start pose),
        max_step per step, within the lead; done there, or after RETREAT_STEPS."""
        cfg = self._cfg
        back = g.q_home if (g.retreat_home and g.q_home is not None) else g.q_free
        q_new = q_to + straight_step(q_to, back, cfg.max_step)
        if cfg.anti_windup:
            q_new = np.clip(q_new, q_meas - cfg.max_lead, q_meas + cfg.max_lead)
        # Done there, or once the command is there and the arm has come to rest (it hangs
        # below its command by its droop: the start pose is a measured one).
        done = float(np.max(np.abs(q_meas - back))) < RETREAT_TOLERANCE or (
            float(np.max(np.abs(q_to - back))) < 1e-9
            and float(np.max(np.abs(self.arm_velocity(context)))) < RETREAT_REST)
        p = self.controlled_point(context, q_full)
        return self.commit(context, state, np.clip(q_new, self.arm.lo, self.arm.hi), replace(
            g, p_hand=p, error=self.target(g) - p, force=force, last_error=None,
            window_start=None, retreat_steps=0 if done else g.retreat_steps - 1))

    # ------------------------------------------------------------------ outputs
    def _calc_desired(self, context, output) -> None:
        n = self.arm.n
        x = context.get_discrete_state(self._xd).get_value()
        q, v = smooth_move(x[:n], x[n:2 * n], x[2 * n], self._cfg.move_duration,
                           context.get_time())
        output.SetFromVector(np.concatenate([q, v]))

    def _calc_status(self, context, out) -> None:
        out.set_value(reach_status(self.goal_state(context), self._cfg, self.command(context)))
