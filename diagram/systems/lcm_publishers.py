"""The systems that put the diagram's outputs on LCM: every pick once (PickPublisher), and the
converters whose outputs Drake's LcmPublisherSystem publishes (ReachStatusToLcm,
StereoCloudToLcm)."""

from __future__ import annotations

import numpy as np
from drake import lcmt_point_cloud
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.lcm.pickreach_lcm import goal_t, status_t
from diagram.systems.click_selector import SelectorStatus
from diagram.systems.lcm_commands import LcmInputStats
from diagram.systems.lcm_messages import cloud_message, goal_message, pick_message, status_message
from diagram.systems.stereo_frame import LEFT_FRAME
from diagram.types import CameraIntrinsics, Header, OperatorCommand, OrganizedCloud, ReachStatus


class PickPublisher(LeafSystem):
    """Publishes every selector outcome on one channel, once, in order.

    .. pydrake_system::

        name: PickPublisher
        input_ports:
        - selector_status

    The discrete state holds the last pick number and preview number published. A periodic
    publish (the side effect) sends ``SelectorStatus.since(published)`` and the newest preview
    if there is a new one; a periodic unrestricted update with the same period and offset then
    sets the state to the numbers that publish saw (both read the same status: the publish
    ends the step that reaches the period tick, the update starts the next, computed with the
    selector's from the same Context). An update computed twice, or on a cloned Context, sends
    nothing.
    """

    def __init__(self, *, lcm, channel: str, period: float) -> None:
        super().__init__()
        if not period > 0:
            raise ValueError(f"period={period!r} must be positive")
        self._lcm, self._channel = lcm, channel
        self._status_port = self.DeclareAbstractInputPort(
            "selector_status", AbstractValue.Make(SelectorStatus()))
        self._published = self.DeclareDiscreteState(2)      # [pick seq, preview count]
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)
        # Unrestricted, as the selector's update: computed from the same Context as it, so it
        # reads the status the last publish read (a discrete update would run after the
        # selector's had been applied).
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)

    def selector_status_input_port(self):
        return self._status_port

    def published(self, context) -> tuple[int, int]:
        seq, previews = context.get_discrete_state(self._published).get_value()
        return int(seq), int(previews)

    def _publish(self, context):
        status = self._status_port.Eval(context)
        seq, previews = self.published(context)
        results = status.since(seq)
        if not results and status.num_previews <= previews:
            return EventStatus.DidNothing()
        t = context.get_time()
        for result in results:
            self._lcm.Publish(self._channel, pick_message(result).encode(), t)
        if status.num_previews > previews and status.preview_result is not None:
            self._lcm.Publish(self._channel, pick_message(
                status.preview_result, preview=True, preview_seq=status.num_previews).encode(),
                t)
        return EventStatus.Succeeded()

    def _update(self, context, state):
        status = self._status_port.Eval(context)
        now = [status.seq, status.num_previews]
        if list(self.published(context)) == now:
            return EventStatus.DidNothing()
        state.get_mutable_discrete_state(self._published).set_value(np.array(now, float))
        return EventStatus.Succeeded()


class ReachStatusToLcm(LeafSystem):
    """ReachStatus as PICKREACH_GOAL and PICKREACH_STATUS messages (for LcmPublisherSystem).

    .. pydrake_system::

        name: ReachStatusToLcm
        input_ports:
        - reach_status
        - selector_status (optional)
        - lcm_input (optional)
        - operator_command (optional)
        output_ports:
        - goal
        - status
    """

    def __init__(self) -> None:
        super().__init__()
        self._reach_port = self.DeclareAbstractInputPort(
            "reach_status", AbstractValue.Make(ReachStatus()))
        self._selector_port = self.DeclareAbstractInputPort(
            "selector_status", AbstractValue.Make(SelectorStatus()))
        self._input_port = self.DeclareAbstractInputPort(
            "lcm_input", AbstractValue.Make(LcmInputStats()))
        self._command_port = self.DeclareAbstractInputPort(
            "operator_command", AbstractValue.Make(OperatorCommand("stop", 0)))
        self._goal_port = self.DeclareAbstractOutputPort(
            "goal", lambda: AbstractValue.Make(goal_t()), self._calc_goal)
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(status_t()), self._calc_status)

    def reach_status_input_port(self):
        return self._reach_port

    def selector_status_input_port(self):
        return self._selector_port

    def lcm_input_input_port(self):
        return self._input_port

    def operator_command_input_port(self):
        return self._command_port

    def goal_output_port(self):
        return self._goal_port

    def status_output_port(self):
        return self._status_port

    def _optional(self, port, context):
        return port.Eval(context) if port.HasValue(context) else None

    def _calc_goal(self, context, out) -> None:
        out.set_value(goal_message(self._reach_port.Eval(context), context.get_time()))

    def _calc_status(self, context, out) -> None:
        out.set_value(status_message(self._reach_port.Eval(context), context.get_time(),
                                     self._optional(self._selector_port, context),
                                     self._optional(self._input_port, context),
                                     self._optional(self._command_port, context)))


class StereoCloudToLcm(LeafSystem):
    """The stereo cloud as Drake's lcmt_point_cloud in world, within a point budget
    (lcm_messages.cloud_message), for LcmPublisherSystem on DRAKE_POINT_CLOUD_* (meldis).

    .. pydrake_system::

        name: StereoCloudToLcm
        input_ports:
        - point_cloud
        - camera_pose
        output_ports:
        - lcmt_point_cloud
    """

    def __init__(self, *, max_points: int) -> None:
        super().__init__()
        if not max_points >= 1:
            raise ValueError(f"max_points={max_points!r} must be >= 1")
        self._max_points = int(max_points)
        empty = OrganizedCloud(Header(-1.0, LEFT_FRAME), np.full((1, 1, 3), np.nan, np.float32),
                               np.zeros((1, 1, 3), np.uint8),
                               CameraIntrinsics(1, 1, 1.0, 1.0, 0.0, 0.0))
        self._cloud_port = self.DeclareAbstractInputPort(
            "point_cloud", AbstractValue.Make(empty))
        self._pose_port = self.DeclareAbstractInputPort(
            "camera_pose", AbstractValue.Make(RigidTransform()))
        self._out_port = self.DeclareAbstractOutputPort(
            "lcmt_point_cloud", lambda: AbstractValue.Make(lcmt_point_cloud()), self._calc)

    def point_cloud_input_port(self):
        return self._cloud_port

    def camera_pose_input_port(self):
        return self._pose_port

    def lcmt_point_cloud_output_port(self):
        return self._out_port

    def _calc(self, context, out) -> None:
        out.set_value(cloud_message(self._cloud_port.Eval(context), self._pose_port.Eval(context),
                                    self._max_points))
