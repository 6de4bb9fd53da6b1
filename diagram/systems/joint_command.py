"""Assembles the plant's desired-state input: the start pose for every actuated joint, the
neck's optional scan, the arm command where an arm controller is connected, and the hand's
where a hand controller is."""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from diagram.config import NeckScanConfig


class JointCommandMux(LeafSystem):
    """The robot's desired state (q_d, v_d) in actuator order.

    .. pydrake_system::

        name: JointCommandMux
        input_ports:
        - arm_desired_state (optional)
        - hand_desired_state (optional)
        output_ports:
        - desired_state

    Joints not in ``arm_joints`` or ``hand_joints`` hold ``q_start``; the neck follows a slow
    sine around its start angle when the scan is enabled (a pure function of time, so no state
    is needed).
    """

    def __init__(self, *, joint_names, q_start, arm_joints, hand_joints=(),
                 neck_joint: str = "neck_ry", neck_scan: NeckScanConfig | None = None) -> None:
        super().__init__()
        self._names = tuple(joint_names)
        self._q0 = np.asarray(q_start, float).copy()
        if self._q0.shape != (len(self._names),):
            raise ValueError(f"q_start has {self._q0.size} values for {len(self._names)} joints")
        missing = [n for n in (*arm_joints, *hand_joints) if n not in self._names]
        if missing:
            raise ValueError(f"arm or hand joints {missing} are not actuated joints "
                             f"{self._names}")
        self._arm = np.array([self._names.index(n) for n in arm_joints], int)
        self._hand = np.array([self._names.index(n) for n in hand_joints], int)
        self._neck = self._names.index(neck_joint) if neck_joint in self._names else None
        self._scan = neck_scan or NeckScanConfig()
        n = len(self._names)
        self._arm_port = self.DeclareVectorInputPort("arm_desired_state", 2 * len(self._arm))
        self._hand_port = self.DeclareVectorInputPort("hand_desired_state",
                                                      2 * len(self._hand))
        self._out = self.DeclareVectorOutputPort("desired_state", BasicVector(2 * n), self._calc)

    def arm_desired_state_input_port(self):
        return self._arm_port

    def hand_desired_state_input_port(self):
        return self._hand_port

    def desired_state_output_port(self):
        return self._out

    def neck_angle(self, t: float) -> tuple[float, float]:
        """Neck angle and rate commanded at time t."""
        q0 = self._q0[self._neck] if self._neck is not None else 0.0
        if not self._scan.enabled:
            return q0, 0.0
        w = 2 * math.pi / self._scan.period
        a = self._scan.amplitude
        return q0 + a * math.sin(w * t), a * w * math.cos(w * t)

    def _calc(self, context, output) -> None:
        n = len(self._names)
        x = np.concatenate([self._q0, np.zeros(n)])
        if self._neck is not None:
            x[self._neck], x[n + self._neck] = self.neck_angle(context.get_time())
        if self._arm_port.HasValue(context):
            arm = self._arm_port.Eval(context)
            m = len(self._arm)
            x[self._arm] = arm[:m]
            x[n + self._arm] = arm[m:]
        if len(self._hand) and self._hand_port.HasValue(context):
            hand = self._hand_port.Eval(context)
            m = len(self._hand)
            x[self._hand] = hand[:m]
            x[n + self._hand] = hand[m:]
        output.SetFromVector(x)
