"""Meshcat markers: the picked point, the goal and the hand's trail."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from diagram.scene import declare_scratch_plant_context, scratch_context
from diagram.systems.transform_store import TransformBuffer
from diagram.types import Header, PointStamped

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
                                                          AbstractValue.Make(dict()))
        self._trail = self.DeclareAbstractState(AbstractValue.Make(np.zeros((0, 3))))
        self.DeclarePeriodicUnrestrictedUpdateEvent(publish_period, 0.0, self._sample)
        self.DeclarePeriodicPublishEvent(publish_period, 0.0, self._draw)
        meshcat.SetObject(f"{prefix}/picked_point", Sphere(0.012), Rgba(1.0, 0.5, 0.0, 0.9))
        meshcat.SetObject(f"{prefix}/goal", Sphere(0.016), Rgba(0.1, 0.9, 0.2, 0.5))
        meshcat.SetProperty(f"{prefix}/picked_point", "visible", False)
        meshcat.SetProperty(f"{prefix}/goal", "visible", False)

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

    def _sample(self, context, state) -> None:
        trail = context.get_abstract_state(self._trail).get_value()
        p = self._hand_in_world(context)
        if len(trail) and np.linalg.norm(trail[-1] - p) < 1e-3:
            return
        state.get_mutable_abstract_state(self._trail).set_value(
            np.vstack([trail[-(TRAIL_POINTS - 1):], p[None, :]]))

    def _draw(self, context) -> None:
        m, pre = self._meshcat, self._prefix
        trail = context.get_abstract_state(self._trail).get_value()
        if len(trail) >= 2:
            m.SetLine(f"{pre}/hand_trail", trail.T, 2.0, Rgba(0.2, 0.4, 1.0, 1.0))
        if self._picked_port.HasValue(context) and self._transforms_port.HasValue(context):
            picked = self._picked_port.Eval(context)
            if picked.seq > 0:
                try:
                    p_W = self._transforms_port.Eval(context).transform_point(picked, "world").point
                except LookupError:
                    p_W = None
                if p_W is not None:
                    m.SetTransform(f"{pre}/picked_point", RigidTransform(p_W))
                    m.SetProperty(f"{pre}/picked_point", "visible", True)
        if self._status_port.HasValue(context):
            status = self._status_port.Eval(context)
            goal = status.get("goal_pelvis")
            if goal is not None:
                pc = scratch_context(self._scratch, context)
                X_WP = self._plant.GetFrameByName("pelvis").CalcPoseInWorld(pc)
                m.SetTransform(f"{pre}/goal", RigidTransform(X_WP @ np.asarray(goal)))
                m.SetProperty(f"{pre}/goal", "visible", True)
