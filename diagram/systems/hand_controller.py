"""The two-finger hand's controller: closes when a grasp's palm has touched, detects "closed on
an object" from contact on both fingers, and opens on command or for the next goal.

``finger_contact_forces`` is the pure part (contact results in, per-finger forces out);
``HandController`` the system. See docs/architecture.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import ContactResults
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from diagram.config import HandConfig
from diagram.contact_forces import contacts_between
from diagram.types import HandStatus, OperatorCommand, ReachStatus

FINGER_BODIES = ("r_finger_a_link", "r_finger_b_link")
GRASP_PHASES = ("contact", "holding")


def finger_contact_forces(results: ContactResults, fingers: tuple, robot_bodies: frozenset
                          ) -> tuple[dict, dict]:
    """For each finger body, {other body index (int): |F| (N)} of its point contacts with
    bodies that are not the robot's (``contact_forces.contacts_between``)."""
    forces: tuple[dict, dict] = ({}, {})
    for k, finger in enumerate(fingers):
        for c in contacts_between(results, (finger,), exclude=robot_bodies):
            forces[k][c.other] = forces[k].get(c.other, 0.0) + c.force
    return forces


@dataclass(frozen=True)
class _Hand:
    status: HandStatus
    command_seq: int = 0           # the last operator command handled
    touch_since: float | None = None
    lost_since: float | None = None

    def __deepcopy__(self, memo):
        return self                # immutable all the way down: a Context copy may share it


class HandController(LeafSystem):
    """Position commands for the hand's actuated finger joint.

    .. pydrake_system::

        name: HandController
        input_ports:
        - robot_state
        - contact_results
        - reach_status (optional)
        - operator_command (optional)
        output_ports:
        - desired_state
        - status

    Every ``config.period`` s: when the reach goal is a grasp (``ReachStatus.grasp``) and its
    palm has touched (phase contact or holding), the command closes at ``closing_speed``;
    once both fingers touch the same body that is not the robot's, it stops ``squeeze`` ahead of
    the measured angle, and after ``settle`` s of both contacts the state is "grasped"
    (``closed_on_object``). Reaching the closed limit without both contacts, or losing them
    for ``settle`` s, is "missed". An operator "open" or a new reach goal opens the hand at
    ``opening_speed`` from where the fingers are ("opening", then "open" within
    ``open_tolerance``); "close" closes it by hand.
    """

    def __init__(self, *, plant, config: HandConfig) -> None:
        super().__init__()
        for name, value in (("period", config.period), ("closing_speed", config.closing_speed),
                            ("opening_speed", config.opening_speed),
                            ("settle", config.settle), ("touch_force", config.touch_force)):
            if not value > 0:
                raise ValueError(f"{name}={value!r} must be positive")
        if not config.open_angle < config.closed_angle:
            raise ValueError(f"open_angle={config.open_angle!r} must be below closed_angle="
                             f"{config.closed_angle!r}")
        self._cfg = config
        joint = plant.GetJointByName(config.joint)
        self._q = joint.position_start()
        self._nq = plant.num_positions()
        robot = joint.model_instance()
        self._robot_bodies = frozenset(plant.GetBodyIndices(robot))
        self._fingers = tuple(plant.GetBodyByName(b, robot).index() for b in FINGER_BODIES)
        self._state_port = self.DeclareVectorInputPort("robot_state",
                                                       plant.num_multibody_states())
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults()))
        self._reach_port = self.DeclareAbstractInputPort(
            "reach_status", AbstractValue.Make(ReachStatus()))
        self._command_port = self.DeclareAbstractInputPort(
            "operator_command", AbstractValue.Make(OperatorCommand("stop", 0)))
        initial = _Hand(HandStatus(angle=config.open_angle, target=config.open_angle))
        self._hand = self.DeclareAbstractState(AbstractValue.Make(initial))
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)
        self._desired_port = self.DeclareVectorOutputPort(
            "desired_state", BasicVector(2), self._calc_desired,
            {self.abstract_state_ticket(self._hand)})
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(initial.status),
            lambda ctx, out: out.set_value(ctx.get_abstract_state(self._hand).get_value().status),
            {self.abstract_state_ticket(self._hand)})

    def robot_state_input_port(self):
        return self._state_port

    def contact_results_input_port(self):
        return self._contact_port

    def reach_status_input_port(self):
        return self._reach_port

    def operator_command_input_port(self):
        return self._command_port

    def desired_state_output_port(self):
        return self._desired_port

    def status_output_port(self):
        return self._status_port

    def _calc_desired(self, context, output) -> None:
        h = context.get_abstract_state(self._hand).get_value()
        output.SetFromVector([h.status.target, 0.0])

    def _update(self, context, state):
        cfg, t = self._cfg, context.get_time()
        h = context.get_abstract_state(self._hand).get_value()
        s = h.status
        angle = float(self._state_port.Eval(context)[self._q])
        per_body = (finger_contact_forces(self._contact_port.Eval(context), self._fingers,
                                          self._robot_bodies)
                    if self._contact_port.HasValue(context) else ({}, {}))
        forces = (sum(per_body[0].values()), sum(per_body[1].values()))
        touched = [{b for b, f in side.items() if f > cfg.touch_force} for side in per_body]
        touching = (bool(touched[0]), bool(touched[1]))
        # The operator first, then the reach goal; then the closing or opening goes on.
        changes: dict = {}
        h = self._operator(context, h, angle, changes, t)
        if not changes:
            self._follow_reach(context, s, angle, changes, t)
        target = changes.pop("target", s.target)
        h, target = self._progress(h, angle, target, touched, touching, changes, t)
        new = dataclasses.replace(s, angle=angle, target=float(target), touching=touching,
                                  finger_forces=forces, **changes)
        state.get_mutable_abstract_state(self._hand).set_value(dataclasses.replace(h, status=new))
        return EventStatus.Succeeded()

    def _operator(self, context, h: _Hand, angle: float, changes: dict, t: float) -> _Hand:
        """An operator "open" or "close" not yet handled: its state change into ``changes``;
        the hand with the command's number taken."""
        if not self._command_port.HasValue(context):
            return h
        cmd, s = self._command_port.Eval(context), h.status
        if cmd.seq <= h.command_seq:
            return h
        if cmd.kind not in ("open", "close"):
            return dataclasses.replace(h, command_seq=cmd.seq)
        if cmd.kind == "open":
            _become(changes, "opening", t, command="open", target=min(s.target, angle),
                    closed_on_object=False, reason="opened by the operator")
        else:
            _become(changes, "closing", t, command="close", goal_seq=0, closed_on_object=False,
                    reason="closed by the operator", target=max(s.target, angle))
        return dataclasses.replace(h, command_seq=cmd.seq, touch_since=None, lost_since=None)

    def _follow_reach(self, context, s: HandStatus, angle: float, changes: dict,
                      t: float) -> None:
        """Closing once a grasp's palm has touched; opening for a new goal."""
        if not self._reach_port.HasValue(context):
            return
        # The goal the arm pursues or holds (active_seq), not the newest one handled
        # (goal_seq): a goal refused before moving leaves the arm, and the hand, as they were.
        reach = self._reach_port.Eval(context)
        seq = reach.active_seq
        grasp_goal = bool(reach.grasp) and seq > 0
        if grasp_goal and reach.phase in GRASP_PHASES and seq != s.goal_seq \
                and s.state in ("open", "opening"):
            _become(changes, "closing", t, command="close", goal_seq=seq,
                    closed_on_object=False, reason="", target=max(s.target, angle))
        elif s.goal_seq and seq != s.goal_seq and s.state in (
                "closing", "grasped", "missed"):
            _become(changes, "opening", t, command="open", target=min(s.target, angle),
                    goal_seq=0, closed_on_object=False, reason="a new goal")

    def _progress(self, h: _Hand, angle: float, target: float, touched: list, touching: tuple,
                  changes: dict, t: float) -> tuple[_Hand, float]:
        """The state the hand is in (after ``changes``) carried on a period: closing until
        both fingers hold one body (or "missed"), holding the grasp, opening until open.
        Returns the hand with its touch and loss clocks, and the finger target."""
        cfg, s = self._cfg, h.status
        state_now = changes.get("state", s.state)
        touch_since, lost_since = h.touch_since, h.lost_since
        # Closed on an object: both fingers on the same body (one finger on the rim and the
        # other on the dashboard is not a grasp).
        both = bool(touched[0] & touched[1])
        if state_now == "closing":
            if both:
                if touch_since is None:
                    touch_since = t
                target = min(angle + cfg.squeeze, cfg.closed_angle)
                if t - touch_since >= cfg.settle - 1e-9:
                    _become(changes, "grasped", t, closed_on_object=True, reason="")
            else:
                touch_since = None
                target = self._closing_target(s, angle, target, touching, changes, t)
        elif state_now == "grasped":
            if both:
                lost_since = None
            else:
                lost_since = t if lost_since is None else lost_since
                if t - lost_since >= cfg.settle - 1e-9:
                    _become(changes, "missed", t, closed_on_object=False,
                            reason="lost the contact on one side")
        elif state_now == "opening":
            # At opening_speed from where the fingers are (the squeeze let go at once).
            target = max(target - cfg.opening_speed * cfg.period, cfg.open_angle)
            if abs(angle - cfg.open_angle) <= cfg.open_tolerance:
                _become(changes, "open", t)
        return dataclasses.replace(h, touch_since=touch_since, lost_since=lost_since), target

    def _closing_target(self, s: HandStatus, angle: float, target: float, touching: tuple,
                        changes: dict, t: float) -> float:
        """Closing without both contacts: the next target, and "missed" at the closed limit or
        when the fingers have stalled."""
        cfg = self._cfg
        target = min(target + cfg.closing_speed * cfg.period, cfg.closed_angle)
        if touching[0] or touching[1]:
            # One side on something: press with a third of the squeeze while the arm centres
            # the hand (the integrator gives way towards that finger).
            target = min(target, angle + cfg.squeeze / 3)
        stalled = (target - angle > 0.2 and s.since is not None
                   and t - s.since > (cfg.closed_angle - cfg.open_angle)
                   / cfg.closing_speed + 1.0)
        if angle >= cfg.closed_angle - 0.05 or stalled:
            side = ("finger a" if touching[0] else "finger b" if touching[1]
                    else "neither finger")
            _become(changes, "missed", t, closed_on_object=False,
                    reason=f"closed to {angle:.2f} rad with only {side} touching")
        return target


def _become(changes: dict, name: str, t: float, **more) -> None:
    """Records a change of the hand's state to ``name`` at time ``t`` (with ``more`` fields)."""
    changes.update(state=name, since=t, **more)
