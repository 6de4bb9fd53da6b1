"""The arm on the plant, for the reach: the masked joints, their limits and PD stiffness, the
controlled points' Jacobians, the droop, the palm's points along a joint-space path, and the
iterated Jacobian-transpose pose step. Kinematics run on a scratch plant Context held in a
cache entry of the owning system."""

from __future__ import annotations

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable, JointActuatorIndex

from diagram.reach.maths import jacobian_transpose_step, palm_pose_error, scale_to_max_step
from diagram.systems.scratch import declare_scratch_plant_context, scratch_context

PATH_DRAW_STEP = 0.05       # rad between the drawn palm points of a planned path


class ArmModel:
    """The reach's arm joints (``joints``, by name) on ``plant``, with the ``hand`` point
    frame, the ``palm`` frame and the ``base`` frame the reach works in."""

    def __init__(self, system, plant, joints, *, hand_frame: str, palm_frame: str,
                 base_frame: str) -> None:
        self.plant = plant
        self.hand = plant.GetFrameByName(hand_frame)
        self.palm = plant.GetFrameByName(palm_frame)
        self.base = plant.GetFrameByName(base_frame)
        found = []
        for name in joints:
            try:
                found.append(plant.GetJointByName(name))
            except RuntimeError as e:
                raise ValueError(f"joint mask names {name!r}, which the plant does not have") from e
        self.q_idx = np.array([j.position_start() for j in found], int)
        self.v_idx = np.array([j.velocity_start() for j in found], int)
        self.lo = np.array([j.position_lower_limits()[0] for j in found])
        self.hi = np.array([j.position_upper_limits()[0] for j in found])
        self.n = len(found)
        self.nq = plant.num_positions()
        # The arm joints' PD stiffness (the actuators' gains; 0 where a joint has none): a
        # planned path's command adds the droop Kp⁻¹·τ_g the arm has without gravity
        # feed-forward, so that the measured arm, not only its command, keeps to the path.
        index = [j.index() for j in found]
        kp = np.zeros(self.n)
        for i in range(plant.num_actuators()):
            actuator = plant.get_joint_actuator(JointActuatorIndex(i))
            if actuator.joint().index() in index and actuator.has_controller():
                kp[index.index(actuator.joint().index())] = actuator.get_controller_gains().p
        self.kp = kp
        self._scratch = declare_scratch_plant_context(system, plant)

    def scratch(self, context):
        """The scratch plant Context in ``context`` (the owning system's)."""
        return scratch_context(self._scratch, context)

    def hand_and_jacobian(self, context, q_full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p_PelvisHand_Pelvis and its translational Jacobian wrt the masked joints."""
        pc = self.scratch(context)
        self.plant.SetPositions(pc, q_full)
        p = self.plant.CalcPointsPositions(pc, self.hand, np.zeros(3), self.base).reshape(3)
        J = self.plant.CalcJacobianTranslationalVelocity(
            pc, JacobianWrtVariable.kV, self.hand, np.zeros(3), self.base, self.base)
        return p, J[:, self.v_idx]

    def palm_and_jacobian(self, context, q_full: np.ndarray):
        """X_PelvisPalm and the palm's 6×n spatial Jacobian (angular rows first) in pelvis."""
        pc = self.scratch(context)
        self.plant.SetPositions(pc, q_full)
        X = self.palm.CalcPose(pc, self.base)
        J = self.plant.CalcJacobianSpatialVelocity(
            pc, JacobianWrtVariable.kV, self.palm, np.zeros(3), self.base, self.base)
        return X, J[:, self.v_idx]

    def droop(self, context, q_full: np.ndarray, q_arm: np.ndarray) -> np.ndarray:
        """−Kp⁻¹·τ_g on the arm joints at ``q_arm`` (the rest of ``q_full`` as it is): how far
        the PD-held arm hangs below its command there, at rest."""
        pc = self.scratch(context)
        q = q_full.copy()
        q[self.q_idx] = q_arm
        self.plant.SetPositions(pc, q)
        tau_g = self.plant.CalcGravityGeneralizedForces(pc)[self.v_idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.kp > 0, -tau_g / self.kp, 0.0)

    def palm_points(self, context, q_full: np.ndarray, waypoints) -> tuple:
        """Where the palm passes (pelvis, m) along straight joint-space segments from
        ``q_full``'s arm joints through ``waypoints``, every PATH_DRAW_STEP rad: what Meshcat
        draws of a planned path."""
        pc = self.scratch(context)
        points = [q_full[self.q_idx]] + [np.asarray(w) for w in waypoints]
        out = []
        q = q_full.copy()
        for a, b in zip(points, points[1:], strict=False):
            n = max(int(np.ceil(float(np.max(np.abs(b - a))) / PATH_DRAW_STEP)), 1)
            for i in range(n + (b is points[-1])):
                q[self.q_idx] = a + (b - a) * (i / n)
                self.plant.SetPositions(pc, q)
                p = self.palm.CalcPose(pc, self.base).translation()
                out.append(tuple(float(c) for c in p))
        return tuple(out)

    def pose_step(self, context, q_full, J6, rot, error, target, axis, w, cfg, palm_x=None
                  ) -> np.ndarray:
        """dq of ``cfg.iterations`` Jacobian-transpose steps towards the palm target on the
        model (the first from the measured pose, each next one from where the last would put
        the arm), scaled as a whole to max|dq| ≤ max_step. One iteration is the plain Jᵀ step;
        a few let the slow directions of an ill-conditioned J catch up within one period."""
        q = q_full.copy()
        total = np.zeros(self.n)
        for i in range(cfg.iterations):
            if i:
                X, J6 = self.palm_and_jacobian(context, q)
                rot, _ = palm_pose_error(X.rotation().matrix(), axis, palm_x)
                error = target - X.translation()
            Jw = np.vstack([w * J6[:3], J6[3:]])
            e = np.concatenate([w * rot, error])
            dq = jacobian_transpose_step(Jw, e, cfg.gain, cfg.max_step)
            # A joint at its limit that the step pushes further cannot help: take its column
            # out and step again with the others (else Jᵀ stalls against the limit).
            qi = q[self.q_idx]
            stuck = ((qi >= self.hi - 1e-6) & (dq > 0)) | ((qi <= self.lo + 1e-6) & (dq < 0))
            if stuck.any() and not stuck.all():
                dq = jacobian_transpose_step(Jw * ~stuck, e, cfg.gain, cfg.max_step)
            total += dq
            q[self.q_idx] = np.clip(q[self.q_idx] + dq, self.lo, self.hi)
        return scale_to_max_step(total, cfg.max_step)


def finite_difference_jacobian(system, context, q_full: np.ndarray, h: float = 1e-6
                               ) -> np.ndarray:
    """Central differences of p_PelvisHand wrt the masked joints of ``system`` (the integrator
    or the ReachController: its ``arm`` and ``hand_and_jacobian``), to check the Jacobian."""
    cols = []
    for i in system.arm.q_idx:
        qp, qm = q_full.copy(), q_full.copy()
        qp[i] += h
        qm[i] -= h
        pp, _ = system.hand_and_jacobian(context, qp)
        pm, _ = system.hand_and_jacobian(context, qm)
        cols.append((pp - pm) / (2 * h))
    return np.stack(cols, axis=1)
