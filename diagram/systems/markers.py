"""Meshcat markers: the picked point, the goal and the hand's trail."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.systems.scratch import declare_scratch_plant_context, scratch_context
from diagram.systems.transform_store import TransformBuffer
from diagram.types import Header, PointStamped, ReachStatus

TRAIL_POINTS = 400


class MeshcatMarkers(LeafSystem):
    """Draws the picked point (orange), the reach goal (green) and the hand's trail (blue).

    .. pydrake_system::

        name: MeshcatMarkers
        input_ports:
        - robot_state
        - picked_point (optional)
        - transforms (optional)
        - reach_status (optional)

    The trail is the last TRAIL_POINTS hand positions, sampled every publish period into the
    Context's abstract state; drawing happens in a periodic publish event.
    """

    def __init__(self, *, meshcat: Meshcat, plant, publish_period: float = 0.05,
                 prefix: str = "/pickreach") -> None:
        super().__init__()
        self._meshcat = meshcat
        self._plant = plant
        self._prefix = prefix
        self._hand = plant.GetFrameByName("r_hand")
        self._scratch = declare_scratch_plant_context(self, plant)
        self._state_port = self.DeclareVectorInputPort("robot_state",
                                                       plant.num_multibody_states())
        self._picked_port = self.DeclareAbstractInputPort(
            "picked_point", AbstractValue.Make(PointStamped(Header(-1.0, ""), np.zeros(3), 0)))
        self._transforms_port = self.DeclareAbstractInputPort(
            "transforms", AbstractValue.Make(TransformBuffer()))
        self._status_port = self.DeclareAbstractInputPort("reach_status",
                                                          AbstractValue.Make(ReachStatus()))
        self._trail = self.DeclareAbstractState(AbstractValue.Make(np.zeros((0, 3))))
        # At t = 0 only the initialization creates the objects; sampling and drawing start one
        # period later.
        self.DeclareInitializationPublishEvent(self._create)
        self.DeclarePeriodicUnrestrictedUpdateEvent(publish_period, publish_period, self._sample)
        self.DeclarePeriodicPublishEvent(publish_period, publish_period, self._draw)

    def robot_state_input_port(self):
        return self._state_port

    def picked_point_input_port(self):
        return self._picked_port

    def transforms_input_port(self):
        return self._transforms_port

    def reach_status_input_port(self):
        return self._status_port

    def _hand_in_world(self, context) -> np.ndarray:
        pc = scratch_context(self._scratch, context)
        self._plant.SetPositionsAndVelocities(pc, self._state_port.Eval(context))
        return self._hand.CalcPoseInWorld(pc).translation()

    def _sample(self, context, state):
        trail = context.get_abstract_state(self._trail).get_value()
        p = self._hand_in_world(context)
        if len(trail) and np.linalg.norm(trail[-1] - p) < 1e-3:
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._trail).set_value(
            np.vstack([trail[-(TRAIL_POINTS - 1):], p[None, :]]))
        return EventStatus.Succeeded()

    def _create(self, context) -> None:
        m, pre = self._meshcat, self._prefix
        m.Delete(pre)
        m.SetObject(f"{pre}/picked_point", Sphere(0.012), Rgba(1.0, 0.5, 0.0, 0.9))
        m.SetObject(f"{pre}/goal", Sphere(0.016), Rgba(0.1, 0.9, 0.2, 0.5))
        m.SetProperty(f"{pre}/picked_point", "visible", False)
        m.SetProperty(f"{pre}/goal", "visible", False)

    def _draw(self, context) -> None:
        m, pre = self._meshcat, self._prefix
        trail = context.get_abstract_state(self._trail).get_value()
        if len(trail) >= 2:
            m.SetLine(f"{pre}/hand_trail", trail.T, 2.0, Rgba(0.2, 0.4, 1.0, 1.0))
        if not self._transforms_port.HasValue(context):
            return
        buffer = self._transforms_port.Eval(context)
        if self._picked_port.HasValue(context):
            picked = self._picked_port.Eval(context)
            if picked.seq > 0:
                self._place(f"{pre}/picked_point", buffer, picked)
        if self._status_port.HasValue(context):
            status = self._status_port.Eval(context)
            goal = status.goal_pelvis
            if goal is not None:
                # The goal lives in pelvis; place it with the newest pelvis pose tf holds
                # (None: a static chain, valid at any stamp).
                try:
                    stamp = buffer.latest_common_time("world", "pelvis")
                except LookupError:
                    return
                self._place(f"{pre}/goal", buffer,
                            PointStamped(Header(stamp or 0.0, "pelvis"), goal, 1))

    def _place(self, path: str, buffer: TransformBuffer, point: PointStamped) -> None:
        """Puts a marker at ``point`` (any frame, its own stamp) in the world, if tf can."""
        try:
            p_W = buffer.transform_point(point, "world").point
        except LookupError:
            return
        self._meshcat.SetTransform(path, RigidTransform(p_W))
        self._meshcat.SetProperty(path, "visible", True)
