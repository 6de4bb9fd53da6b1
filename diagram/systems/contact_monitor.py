"""ContactMonitor: the deepest penetration and the largest force between the arm and anything
that is not the robot, every plant step, per goal and over the whole run."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import ContactResults
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.contact_forces import contacts_between
from diagram.types import ReachStatus


@dataclass(frozen=True)
class ArmContactStats:
    """Arm-versus-cabin contact, from the plant's point contacts (m, N).

    ``goal_*`` cover the current goal (since its seq appeared as the reach status's
    ``active_seq``, the goal the arm pursues),
    ``run_*`` the whole run; ``*_depth_pair`` names the (arm body, other body) of the deepest
    contact, ``*_force_pair`` that of the largest force, ``*_force_phase`` the reach's phase
    (ReachStatus.phase: depart, pregrasp, approach, contact, holding, ...) at the step it was
    measured and ``*_force_time`` that step's time (s). The force is one point contact's.
    """

    goal_seq: int = 0
    goal_max_depth: float = 0.0
    goal_max_force: float = 0.0
    goal_depth_pair: tuple = ()
    goal_force_pair: tuple = ()
    goal_force_phase: str = ""
    goal_force_time: float | None = None
    run_max_depth: float = 0.0
    run_max_force: float = 0.0
    run_depth_pair: tuple = ()
    run_force_pair: tuple = ()
    run_force_phase: str = ""
    run_force_time: float | None = None

    def __deepcopy__(self, memo):
        return self                # immutable (numbers and tuples of names): copies may share it

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}


class ContactMonitor(LeafSystem):
    """Watches the arm's contacts with the cabin at every simulator step.

    .. pydrake_system::

        name: ContactMonitor
        input_ports:
        - contact_results
        - reach_status (optional)
        output_ports:
        - stats

    A per-step unrestricted update keeps the maxima in the Context (an ArmContactStats); the
    per-goal maxima start again when the reach status shows a new active_seq. Contacts of the
    arm with the robot itself are not counted (the plant's point contacts; the robot's own
    bodies' contacts are not a robot-cabin force).
    """

    def __init__(self, *, plant, arm_bodies, robot) -> None:
        super().__init__()
        self._arm = frozenset(int(plant.GetBodyByName(n).index()) for n in arm_bodies)
        self._robot = frozenset(int(b) for b in plant.GetBodyIndices(robot))
        self._names = {b: plant.get_body(BodyIndex(b)).name() for b in range(plant.num_bodies())}
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults()))
        self._status_port = self.DeclareAbstractInputPort(
            "reach_status", AbstractValue.Make(ReachStatus()))
        self._stats = self.DeclareAbstractState(AbstractValue.Make(ArmContactStats()))
        self.DeclarePerStepUnrestrictedUpdateEvent(self._update)
        self._stats_port = self.DeclareAbstractOutputPort(
            "stats", lambda: AbstractValue.Make(ArmContactStats()),
            lambda ctx, out: out.set_value(ctx.get_abstract_state(self._stats).get_value()),
            {self.abstract_state_ticket(self._stats)})

    def contact_results_input_port(self):
        return self._contact_port

    def reach_status_input_port(self):
        return self._status_port

    def stats_output_port(self):
        return self._stats_port

    def _update(self, context, state):
        old = context.get_abstract_state(self._stats).get_value()
        status = self._status_port.Eval(context) if self._status_port.HasValue(context) else None
        # The goal the arm pursues (a refused goal message moves nothing: its seq gets no
        # window of its own; an undo's way counts under the goal it returns to).
        seq = status.active_seq if status is not None else old.goal_seq
        depth, force, pair, force_pair = 0.0, 0.0, (), ()
        for c in contacts_between(self._contact_port.Eval(context), self._arm,
                                  exclude=self._robot):
            names = (self._names[c.body], self._names[c.other])
            if c.force > force:
                force, force_pair = c.force, names
            if c.depth > depth:
                depth, pair = c.depth, names
        if seq == old.goal_seq and depth <= old.goal_max_depth and force <= old.goal_max_force:
            return EventStatus.DidNothing()
        fresh = seq != old.goal_seq
        g = ArmContactStats(goal_seq=seq) if fresh else old
        t, phase = context.get_time(), status.phase if status is not None else ""
        goal_force = force > g.goal_max_force
        run_force = force > old.run_max_force
        state.get_mutable_abstract_state(self._stats).set_value(ArmContactStats(
            goal_seq=seq, goal_max_depth=max(g.goal_max_depth, depth),
            goal_max_force=max(g.goal_max_force, force),
            goal_depth_pair=pair if depth > g.goal_max_depth else g.goal_depth_pair,
            goal_force_pair=force_pair if goal_force else g.goal_force_pair,
            goal_force_phase=phase if goal_force else g.goal_force_phase,
            goal_force_time=t if goal_force else g.goal_force_time,
            run_max_depth=max(old.run_max_depth, depth),
            run_max_force=max(old.run_max_force, force),
            run_depth_pair=pair if depth > old.run_max_depth else old.run_depth_pair,
            run_force_pair=force_pair if run_force else old.run_force_pair,
            run_force_phase=phase if run_force else old.run_force_phase,
            run_force_time=t if run_force else old.run_force_time))
        return EventStatus.Succeeded()
