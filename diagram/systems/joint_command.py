"""Assembles the plant's desired-state input: the start pose for every actuated joint, the
neck's optional scan, the arm command where an arm controller is connected, and the hand's
where a hand controller is. ``JointCommand`` (Drake primitives, what build_diagram uses) and
``JointCommandMux`` (one Python leaf, inputs optional, for rigs that leave them open) give the
same values."""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import AffineSystem, ConstantVectorSource, Multiplexer, Sine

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


class JointCommand(Diagram):
    """JointCommandMux's desired state from Drake primitives, evaluated in C++ every plant step
    (the leaf's Python output cost 20-60 µs per step, 500 steps per simulated second).

    .. pydrake_system::

        name: JointCommand
        input_ports:
        - arm_desired_state (when arm_joints)
        - hand_desired_state (when hand_joints)
        output_ports:
        - desired_state

    Inside: a ``Sine`` (the neck scan: a·sin(ωt) and a·ω·cos(ωt), when enabled), a
    ``Multiplexer`` of the connected commands and the scan, and one ``AffineSystem`` without
    state, y = D·u + y₀, that scatters them into actuator order over the start pose y₀. Unlike
    the leaf, the arm and hand inputs are required when their joints are given (build_diagram
    connects them exactly then); the leaf stays for rigs that leave them open.
    """

    def __init__(self, *, joint_names, q_start, arm_joints=(), hand_joints=(),
                 neck_joint: str = "neck_ry", neck_scan: NeckScanConfig | None = None) -> None:
        super().__init__()
        names = tuple(joint_names)
        q0 = np.asarray(q_start, float).copy()
        if q0.shape != (len(names),):
            raise ValueError(f"q_start has {q0.size} values for {len(names)} joints")
        missing = [n for n in (*arm_joints, *hand_joints) if n not in names]
        if missing:
            raise ValueError(f"arm or hand joints {missing} are not actuated joints {names}")
        n = len(names)
        scan = neck_scan or NeckScanConfig()
        builder = DiagramBuilder()
        y0 = np.concatenate([q0, np.zeros(n)])
        columns: list[np.ndarray] = []       # D's columns, one per multiplexed input element
        sizes: list[int] = []
        for group in (arm_joints, hand_joints):
            idx = [names.index(j) for j in group]
            if not idx:
                continue
            for offset in (0, n):            # q then v, as the commands are [q; v]
                for i in idx:
                    col = np.zeros(2 * n)
                    col[offset + i] = 1.0
                    columns.append(col)
                    y0[offset + i] = 0.0
            sizes.append(2 * len(idx))
        neck = names.index(neck_joint) if neck_joint in names else None
        with_scan = scan.enabled and neck is not None
        self._neck_q0 = q0[neck] if neck is not None else 0.0
        self._scan = scan
        if with_scan:
            for offset in (0, n):            # a·sin(ωt) onto q, a·ω·cos(ωt) onto v
                col = np.zeros(2 * n)
                col[offset + neck] = 1.0
                columns.append(col)
                sizes.append(1)
        self._arm_port = self._hand_port = None
        if not columns:
            source = builder.AddNamedSystem("start_pose", ConstantVectorSource(y0))
            out = source.get_output_port()
        else:
            mux = builder.AddNamedSystem("mux", Multiplexer(sizes))
            D = np.array(columns).T
            scatter = builder.AddNamedSystem("scatter", AffineSystem(
                np.zeros((0, 0)), np.zeros((0, D.shape[1])), np.zeros(0),
                np.zeros((2 * n, 0)), D, y0))
            builder.Connect(mux.get_output_port(0), scatter.get_input_port())
            out = scatter.get_output_port()
            k = 0
            if arm_joints:
                self._arm_port = builder.ExportInput(mux.get_input_port(k), "arm_desired_state")
                k += 1
            if hand_joints:
                self._hand_port = builder.ExportInput(mux.get_input_port(k),
                                                      "hand_desired_state")
                k += 1
            if with_scan:
                w = 2 * math.pi / scan.period
                sine = builder.AddNamedSystem("neck_scan", Sine(
                    amplitude=scan.amplitude, frequency=w, phase=0.0, size=1,
                    is_time_based=True))
                builder.Connect(sine.get_output_port(0), mux.get_input_port(k))
                builder.Connect(sine.get_output_port(1), mux.get_input_port(k + 1))
        builder.ExportOutput(out, "desired_state")
        builder.BuildInto(self)

    def arm_desired_state_input_port(self):
        if self._arm_port is None:
            raise RuntimeError("this JointCommand was built without arm_joints")
        return self.get_input_port(self._arm_port)

    def hand_desired_state_input_port(self):
        if self._hand_port is None:
            raise RuntimeError("this JointCommand was built without hand_joints")
        return self.get_input_port(self._hand_port)

    def desired_state_output_port(self):
        return self.get_output_port(0)

    def neck_angle(self, t: float) -> tuple[float, float]:
        """Neck angle and rate commanded at time t (as JointCommandMux.neck_angle)."""
        if not self._scan.enabled:
            return self._neck_q0, 0.0
        w = 2 * math.pi / self._scan.period
        a = self._scan.amplitude
        return self._neck_q0 + a * math.sin(w * t), a * w * math.cos(w * t)
