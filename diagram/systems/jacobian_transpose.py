"""The hand_follow_hmi node of W. Newman's 2013 point-cloud HMI notes as a Drake system: drive
the r_hand point to a stamped goal with Jacobian-transpose steps integrated into a smooth
joint-space command, arm joints only, step-clamped, limit-clamped, and without wind-up.

``jacobian_transpose_step`` is the pure maths; ``JacobianTransposeIntegrator`` the system.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from diagram.config import ReachConfig
from diagram.systems.scratch import declare_scratch_plant_context, scratch_context
from diagram.systems.transform_store import TransformBuffer, TransformError
from diagram.types import Header, PointStamped, ReachStatus

PELVIS = "pelvis"
RETREAT_STEPS = 30          # at most this many steps backing out after a blocked goal
RETREAT_TOLERANCE = 0.03    # rad: backed out once every joint is this close to the free pose
MODES = ("commanded", "actual")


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


@dataclass(frozen=True)
class _Goal:
    """The integrator's non-vector state: the current goal and what happened to it."""

    p_goal: np.ndarray | None = None        # goal in pelvis (m), None: hold where the hand is
    goal_seq: int = 0                        # seq of the last goal message handled
    goal_stamp: float | None = None
    goal_time: float | None = None           # simulation time the goal was accepted
    rejected_reason: str = ""                # why the last goal message was rejected, or ""
    blocked_reason: str = ""                 # why the current goal ended blocked, or ""
    last_error: float | None = None          # |e| at the previous step
    pinned_steps: int = 0                    # steps in a row pinned at the lead limit
    window_error: float | None = None        # |e| at the start of the progress window
    window_start: float | None = None        # s, start of the progress window
    arrived: bool = False
    q_free: np.ndarray | None = None         # the command of the last arrival (or the start)
    retreat_steps: int = 0                   # > 0: backing out towards q_free, steps left
    p_hand: np.ndarray = field(default_factory=lambda: np.zeros(3))
    error: np.ndarray = field(default_factory=lambda: np.zeros(3))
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
        output_ports:
        - desired_state
        - status

    Every ``goal_check_period`` s a new goal (a PointStamped whose ``seq`` changed) is
    transformed into
    ``pelvis`` at its own stamp through the TransformBuffer on ``transforms``; if that fails
    (too old, unknown frame) it is rejected and the previous goal kept. Then
    dq = α·Jᵀ·(p_goal − p_hand) with J the translational Jacobian of ``r_hand`` in ``pelvis``
    restricted to the masked joints, scaled so max|dq| ≤ max_step, added to the previous
    command (mode ``commanded``, the 2013 notes' integral behaviour) or to the measured angles (mode
    ``actual``), clamped to the joint limits and, with anti-windup, to within max_lead of the
    measured angles. A goal ends "blocked", with a reason, when the command stays pinned at that
    lead for 3 steps (pressing on an obstacle), or when the hand error falls by less than
    stall_progress in stall_time (a slow creep, or a joint limit): the command then holds until
    the next goal, which starts with bookkeeping of its own, after backing out of the jam
    towards the pose of the last arrival (joint space, max_step per step). Between steps
    ``desired_state``
    follows a minimum-jerk move of
    move_duration from the previous command to the new one. Before any goal (and at
    initialization) the command is the measured pose: the hand holds where it is.

    The discrete state is [q_from, q_to, t0]; the goal and its bookkeeping are abstract state.
    """

    def __init__(self, *, plant, config: ReachConfig, hand_frame: str = "r_hand",
                 base_frame: str = PELVIS) -> None:
        super().__init__()
        if config.mode not in MODES:
            raise ValueError(f"mode={config.mode!r} must be one of {MODES}")
        for name, value in (("period", config.period), ("max_step", config.max_step),
                            ("max_lead", config.max_lead), ("stall_time", config.stall_time),
                            ("stall_progress", config.stall_progress)):
            if not value > 0:
                raise ValueError(f"{name}={value!r} must be positive")
        if config.move_duration < 0:
            raise ValueError(f"move_duration={config.move_duration!r} must be >= 0")
        self._plant = plant
        self._cfg = config
        self._hand = plant.GetFrameByName(hand_frame)
        self._base = plant.GetFrameByName(base_frame)
        self._base_name = base_frame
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
        self._scratch = declare_scratch_plant_context(self, plant)

        self._goal_port = self.DeclareAbstractInputPort(
            "goal", AbstractValue.Make(PointStamped(Header(-1.0, PELVIS), np.zeros(3), 0)))
        self._transforms_port = self.DeclareAbstractInputPort(
            "transforms", AbstractValue.Make(TransformBuffer()))
        self._state_port = self.DeclareVectorInputPort("robot_state",
                                                       plant.num_multibody_states())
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

    # ------------------------------------------------------------------ events
    def _measured(self, context) -> tuple[np.ndarray, np.ndarray]:
        x = self._state_port.Eval(context)
        q_full = np.asarray(x[: self._nq])
        return q_full, q_full[self._q_idx]

    def _initialize(self, context, state) -> None:
        q_full, q_arm = self._measured(context)
        q_arm = np.clip(q_arm, self._lo, self._hi)
        t = context.get_time()
        state.get_mutable_discrete_state(self._xd).set_value(
            np.concatenate([q_arm, q_arm, [t]]))
        p_hand, _ = self.hand_and_jacobian(context, q_full)
        state.get_mutable_abstract_state(self._goal_state).set_value(
            _Goal(p_hand=p_hand, q_free=q_arm.copy()))

    def _new_goal(self, context, goal_state: _Goal) -> _Goal:
        """The goal state after looking at the goal port: unchanged (the same object) if there
        is no new goal message."""
        if not self._goal_port.HasValue(context):
            return goal_state
        msg = self._goal_port.Eval(context)
        if msg.seq <= 0 or msg.seq == goal_state.goal_seq:
            return goal_state
        buffer = self._transforms_port.Eval(context)
        try:
            p = buffer.transform_point(msg, self._base_name).point
        except TransformError as e:
            # The notes' try/catch: a point too old for the cache is skipped, not fatal.
            return _replace(goal_state, goal_seq=msg.seq,
                            rejected_reason=f"goal seq {msg.seq} rejected: {e}",
                            num_rejected=goal_state.num_rejected + 1)
        return _replace(goal_state, p_goal=np.asarray(p, float), goal_seq=msg.seq,
                        goal_stamp=msg.header.stamp, goal_time=context.get_time(),
                        rejected_reason="", blocked_reason="", last_error=None,
                        pinned_steps=0, window_error=None, window_start=None, arrived=False,
                        num_goals=goal_state.num_goals + 1)

    def _accept_goal(self, context, old: _Goal) -> _Goal:
        """Looks for a new goal; a new one describes the hand's error to it at once. After a
        blocked goal the arm first backs out, in joint space, towards the pose of its last
        arrival: the way it came in is free, while a Jacobian-transpose step from the jam
        may well push on the obstacle again (under the dashboard's lip, say)."""
        new = self._new_goal(context, old)
        if new is old or new.goal_seq == old.goal_seq or new.rejected_reason:
            return new
        q_full, _ = self._measured(context)
        p_hand, _ = self.hand_and_jacobian(context, q_full)
        retreat = RETREAT_STEPS if (old.blocked_reason and old.q_free is not None) else 0
        return _replace(new, p_hand=p_hand, error=new.p_goal - p_hand, retreat_steps=retreat)

    def _check_goal(self, context, state):
        old = context.get_abstract_state(self._goal_state).get_value()
        new = self._accept_goal(context, old)
        if new is old:
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._goal_state).set_value(new)
        return EventStatus.Succeeded()

    def _update(self, context, state):
        cfg, n = self._cfg, self._n
        t = context.get_time()
        goal_state = self._accept_goal(
            context, context.get_abstract_state(self._goal_state).get_value())
        x = context.get_discrete_state(self._xd).get_value()
        q_from, q_to, t0 = x[:n], x[n:2 * n], x[2 * n]
        q_now_cmd, _ = smooth_move(q_from, q_to, t0, cfg.move_duration, t)
        q_full, q_meas = self._measured(context)
        p_hand, J = self.hand_and_jacobian(context, q_full)
        goal_state = _replace(goal_state, p_hand=p_hand)
        if goal_state.p_goal is None or goal_state.blocked_reason:
            if goal_state.p_goal is not None:
                goal_state = _replace(goal_state, error=goal_state.p_goal - p_hand)
            state.get_mutable_abstract_state(self._goal_state).set_value(goal_state)
            return EventStatus.Succeeded()
        error = goal_state.p_goal - p_hand
        err = float(np.linalg.norm(error))
        if goal_state.retreat_steps > 0:
            # Backing out: straight towards the last free pose, max_step per step, within the
            # lead; done there, or after RETREAT_STEPS steps.
            q_free = goal_state.q_free
            q_new = q_to + np.clip(q_free - q_to, -cfg.max_step, cfg.max_step)
            if cfg.anti_windup:
                q_new = np.clip(q_new, q_meas - cfg.max_lead, q_meas + cfg.max_lead)
            q_new = np.clip(q_new, self._lo, self._hi)
            done = float(np.max(np.abs(q_meas - q_free))) < RETREAT_TOLERANCE
            state.get_mutable_discrete_state(self._xd).set_value(
                np.concatenate([q_now_cmd, q_new, [t]]))
            state.get_mutable_abstract_state(self._goal_state).set_value(_replace(
                goal_state, error=error, last_error=None, window_start=None,
                retreat_steps=0 if done else goal_state.retreat_steps - 1))
            return EventStatus.Succeeded()
        arrived = err <= cfg.arrive_tolerance
        dq = jacobian_transpose_step(J, error, cfg.gain, cfg.max_step)
        base = q_to if cfg.mode == "commanded" else q_meas
        q_new = base + dq
        pinned_steps, blocked = goal_state.pinned_steps, ""
        window_error, window_start = goal_state.window_error, goal_state.window_start
        if cfg.anti_windup:
            lead_lo, lead_hi = q_meas - cfg.max_lead, q_meas + cfg.max_lead
            # Pinned: most of the step would push joints further past their lead limits (the
            # hand is pressing on something); a step that backs off is not pinned.
            pushing = ((q_new >= lead_hi) & (dq > 0)) | ((q_new <= lead_lo) & (dq < 0))
            norm = float(np.linalg.norm(dq))
            pinned = norm > 0 and float(np.linalg.norm(dq[pushing])) > 0.5 * norm
            q_new = np.clip(q_new, lead_lo, lead_hi)
            progress = (goal_state.last_error - err) if goal_state.last_error is not None else 1.0
            pinned_steps = pinned_steps + 1 if (pinned and not arrived
                                                and progress < cfg.progress_eps) else 0
            if arrived or window_start is None:
                window_error, window_start = err, t
            elif t - window_start >= cfg.stall_time - 1e-9:
                if window_error - err < cfg.stall_progress:
                    blocked = (f"no progress: the hand error went from "
                               f"{window_error * 1000:.1f} to {err * 1000:.1f} mm in the last "
                               f"{t - window_start:.1f} s (less than stall_progress="
                               f"{cfg.stall_progress * 1000:g} mm per stall_time="
                               f"{cfg.stall_time:g} s): an obstacle or a joint limit is in "
                               f"the way")
                window_error, window_start = err, t
            if pinned_steps >= 3:
                blocked = (f"pressing on an obstacle: the command has led the measured angles "
                           f"by max_lead={cfg.max_lead:g} rad for {pinned_steps} steps and the "
                           f"hand error stays at {err * 1000:.1f} mm")
            if blocked:
                q_new = q_to.copy()     # hold: press with the bounded lead, do not integrate
        q_new = np.clip(q_new, self._lo, self._hi)
        q_new = q_to + np.clip(q_new - q_to, -cfg.max_step, cfg.max_step)
        q_new = np.clip(q_new, self._lo, self._hi)
        state.get_mutable_discrete_state(self._xd).set_value(
            np.concatenate([q_now_cmd, q_new, [t]]))
        state.get_mutable_abstract_state(self._goal_state).set_value(_replace(
            goal_state, last_error=err, pinned_steps=pinned_steps, window_error=window_error,
            window_start=window_start, arrived=arrived, error=error, blocked_reason=blocked,
            q_free=q_new.copy() if arrived else goal_state.q_free))
        return EventStatus.Succeeded()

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
        if not has_goal:
            mode = "idle"
        elif g.blocked_reason:
            mode = "blocked"
        elif g.arrived:
            mode = "arrived"
        else:
            mode = "reaching"
        out.set_value(ReachStatus(
            mode=mode, control_mode=self._cfg.mode, anti_windup=self._cfg.anti_windup,
            goal_pelvis=tuple(float(v) for v in g.p_goal) if has_goal else None,
            goal_seq=g.goal_seq, goal_stamp=g.goal_stamp, goal_time=g.goal_time,
            hand_pelvis=tuple(float(v) for v in g.p_hand),
            hand_error=tuple(float(v) for v in g.error) if has_goal else None,
            hand_error_norm=float(np.linalg.norm(g.error)) if has_goal else None,
            rejected=bool(g.rejected_reason), reason=g.blocked_reason or g.rejected_reason,
            arrived=g.arrived, blocked=bool(g.blocked_reason), num_goals=g.num_goals,
            num_rejected=g.num_rejected,
            command=tuple(float(v) for v in self.command(context))))


def _replace(goal: _Goal, **changes) -> _Goal:
    return dataclasses.replace(goal, **changes)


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
