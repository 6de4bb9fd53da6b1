"""ContactMonitor: the deepest penetration and the largest force between the arm and anything
that is not the robot, every plant step, per goal and over the whole run."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import ContactResults
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.types import ReachStatus


@dataclass(frozen=True)
class ArmContactStats:
    """Arm-versus-cabin contact, from the plant's point contacts (m, N).

    ``goal_*`` cover the current goal (since its ``goal_seq`` appeared on the reach status),
    ``run_*`` the whole run; ``*_pair`` names the (arm body, other body) of the maximum.
    """

    goal_seq: int = 0
    goal_max_depth: float = 0.0
    goal_max_force: float = 0.0
    goal_depth_pair: tuple = ()
    run_max_depth: float = 0.0
    run_max_force: float = 0.0
    run_depth_pair: tuple = ()

    def __deepcopy__(self, memo):
        return self                # immutable (numbers and tuples of names): copies may share it

    def to_dict(self) -> dict:
        return {"goal_seq": self.goal_seq, "goal_max_depth": self.goal_max_depth,
                "goal_max_force": self.goal_max_force, "goal_depth_pair": list(
                    self.goal_depth_pair), "run_max_depth": self.run_max_depth,
                "run_max_force": self.run_max_force,
                "run_depth_pair": list(self.run_depth_pair)}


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
    per-goal maxima start again when the reach status shows a new goal_seq. Contacts of the
    arm with the robot itself are not counted.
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
        seq = (self._status_port.Eval(context).goal_seq if self._status_port.HasValue(context)
               else old.goal_seq)
        depth, force, pair = 0.0, 0.0, ()
        results = self._contact_port.Eval(context)
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            a, b = int(info.bodyA_index()), int(info.bodyB_index())
            if b in self._arm:
                a, b = b, a
            if a not in self._arm or b in self._robot:
                continue
            d = float(info.point_pair().depth)
            force = max(force, float(np.linalg.norm(info.contact_force())))
            if d > depth:
                depth, pair = d, (self._names[a], self._names[b])
        if seq == old.goal_seq and depth <= old.goal_max_depth and force <= old.goal_max_force:
            return EventStatus.DidNothing()
        fresh = seq != old.goal_seq
        g_depth = 0.0 if fresh else old.goal_max_depth
        g_force = 0.0 if fresh else old.goal_max_force
        g_pair = () if fresh else old.goal_depth_pair
        state.get_mutable_abstract_state(self._stats).set_value(ArmContactStats(
            goal_seq=seq, goal_max_depth=max(g_depth, depth),
            goal_max_force=max(g_force, force),
            goal_depth_pair=pair if depth > g_depth else g_pair,
            run_max_depth=max(old.run_max_depth, depth),
            run_max_force=max(old.run_max_force, force),
            run_depth_pair=pair if depth > old.run_max_depth else old.run_depth_pair))
        return EventStatus.Succeeded()
