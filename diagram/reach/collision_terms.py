"""The reach's collision terms: the arm bodies near the cabin or the robot's other bodies
(``near_pairs``), and the Jᵀ step made collision-aware by Khatib's push and a velocity damper
(``repulsion``). Distances come from the scene graph's QueryObject at the robot's state; the
Jacobians from the arm's scratch kinematics (kinematics.ArmModel)."""

from __future__ import annotations

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable

from diagram.reach.damper import damped_step
from diagram.reach.intake import TOUCH_RADIUS
from diagram.reach.maths import jacobian_transpose_step

ARM_BODIES = ("r_uarm", "r_larm", "r_wrist", "r_hand_link", "r_finger_a_link",
              "r_finger_b_link")
HAND_PARTS = ("r_wrist", "r_hand_link", "r_finger_a_link", "r_finger_b_link")


class CollisionTerms:
    """Near pairs and the collision-aware step for the arm of ``arm`` (an ArmModel) on its
    plant; ``geometry_body`` maps collision geometries to bodies (intake.BodiesAt's)."""

    def __init__(self, arm, cfg, geometry_body: dict) -> None:
        plant = arm.plant
        self._arm = arm
        self._plant = plant
        self._cfg = cfg
        self._base = arm.base
        self._v_idx = arm.v_idx
        self._geometry_body = geometry_body
        self.arm_bodies = frozenset(plant.GetBodyByName(b).index() for b in ARM_BODIES)
        self.hand_parts = frozenset(plant.GetBodyByName(b).index() for b in HAND_PARTS)

    def near_pairs(self, query, context, q_full, exempt_hand: bool, target: int | None = None,
                    touch: tuple = (), goal: tuple | None = None, within: float | None = None):
        """The arm bodies within the influence distance ρ of the cabin or the robot's other
        bodies: ([(J_n, d, "arm body/obstacle")], least distance). J_n is the row n·J of the
        body's closest point (n the unit normal away from the other body, pelvis frame; J its
        translational Jacobian on the masked joints): J_n·dq is how fast that point moves
        away. The hand does not count against ``touch``: while the palm approaches its target
        the bodies within TOUCH_RADIUS of the goal point, while it departs the last goal's
        (which it leaves from 0 mm: that was each next goal's least clearance). While the palm
        approaches (``exempt_hand``) no arm body counts against the goal's own body (a grasp
        wraps the rim with the forearm a centimetre from it). On the way to the pre-grasp the
        hand does not count against the goal's body where its closest point is within
        standoff + TOUCH_RADIUS of the goal point and on the approach's side of it (``goal``:
        the point and the normal, pelvis); elsewhere it does (it did not at all: from below the
        rim, over the shifter, a finger swept through the rim 2 cm from a rim goal on its way
        round to the pre-grasp, 260 N). Every other body counts all the way in."""
        cfg = self._cfg
        if query is None:
            return [], None
        inspector = query.inspector()
        pc = self._arm.scratch(context)
        self._plant.SetPositions(pc, q_full)
        X_WP = self._base.CalcPoseInWorld(pc)
        R_PW = X_WP.rotation().inverse()
        goal_W = X_WP @ goal[0] if goal is not None else None
        normal_W = X_WP.rotation() @ goal[1] if goal is not None else None
        out, clearance = [], None
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(
                within or cfg.influence_distance):
            a, b = self._geometry_body[pair.id_A], self._geometry_body[pair.id_B]
            p_G, normal = pair.p_ACa, pair.nhat_BA_W          # normal points from B to A
            geometry = pair.id_A
            if b in self.arm_bodies and a not in self.arm_bodies:
                a, b, p_G, normal, geometry = b, a, pair.p_BCb, -pair.nhat_BA_W, pair.id_B
            if a not in self.arm_bodies or b in self.arm_bodies:
                continue
            if (exempt_hand and b == target) or (a in self.hand_parts and b in touch):
                continue
            body = self._plant.get_body(a)
            p_BC = inspector.GetPoseInFrame(geometry) @ p_G
            if b == target and a in self.hand_parts:
                if goal_W is None:
                    continue
                off = body.body_frame().CalcPoseInWorld(pc) @ p_BC - goal_W
                if float(np.linalg.norm(off)) <= self._cfg.standoff + TOUCH_RADIUS and \
                        float(off @ normal_W) >= 0.0:
                    continue
            d = float(pair.distance)
            if d <= cfg.influence_distance:
                clearance = d if clearance is None else min(clearance, d)
            J = self._plant.CalcJacobianTranslationalVelocity(
                pc, JacobianWrtVariable.kV, body.body_frame(), p_BC, self._base, self._base)
            out.append(((R_PW @ normal) @ J[:, self._v_idx], d,
                        f"{body.name()}/{self._plant.get_body(b).name()}"))
        return out, clearance

    def repulsion(self, query, context, q_full, dq: np.ndarray, exempt_hand: bool,
                   target: int | None = None, touch: tuple = (), act: bool = True,
                   goal: tuple | None = None, q_cmd: np.ndarray | None = None):
        """The Jᵀ step ``dq`` made collision-aware: (dq, least clearance m, "arm body/obstacle"
        of each pair that acted).

        1. Khatib's push: each near pair adds Jᵀ of its closest point times
           k(d) = repulsion_gain·((ρ − d)/(ρ − d_safe))² (at most 4× repulsion_gain, inside
           d_safe) along the normal away from the other body (Buss's α per pair).
        2. A velocity damper (Faverjon and Tournassoud's constraint, here a projection): no
           closest point may approach its obstacle by more than damper_rate·(d − d_safe) in
           one step; a step that would is corrected along J_nᵀ by the least amount (three
           sweeps over the pairs), aiming at d_safe + damper_margin so that the arm's lag
           behind its command stays outside d_safe. The push gets a body out of the way; the
           damper keeps it
           from closing in, which a push alone does not (it balances the task instead, and the
           hand stalls short of its pre-grasp)."""
        cfg = self._cfg
        # The QP damper (damper="qp") also bounds bodies out to damper_watch: one step may move
        # the hand farther than ρ (with the push on, from 6 cm out into the rim: 120 N).
        qp = cfg.damper == "qp" and q_cmd is not None
        within = max(cfg.damper_watch, cfg.influence_distance) if qp else None
        pairs, clearance = self.near_pairs(query, context, q_full, exempt_hand, target, touch,
                                           goal, within)
        if not pairs or not act:
            return dq, clearance, ()
        near = [p for p in pairs if p[1] <= cfg.influence_distance]
        rho, safe = cfg.influence_distance, cfg.safety_distance
        acted = set()
        for J_n, d, label in near:
            push = cfg.repulsion_gain * min(((rho - d) / (rho - safe)) ** 2, 4.0)
            dq = dq + jacobian_transpose_step(J_n[None, :], np.array([push]), None,
                                              cfg.max_step)
            acted.add(label)
        if qp:
            # The damper's constraints held exactly: a small QP (diagram/reach/damper.py).
            result = damped_step(dq, pairs, q_cmd=q_cmd, lo=self._arm.lo, hi=self._arm.hi,
                                 max_step=cfg.max_step, rate=cfg.damper_rate,
                                 safe=safe + cfg.damper_margin, solver=cfg.damper_solver)
            return result.dq, clearance, tuple(sorted(acted))
        for _ in range(3):
            for J_n, d, _ in near:
                allowed = cfg.damper_rate * (d - safe - cfg.damper_margin)
                rate = float(J_n @ dq)
                norm2 = float(J_n @ J_n)
                if rate < -allowed and norm2 > 1e-12:
                    dq = dq + (-allowed - rate) / norm2 * J_n
        return dq, clearance, tuple(sorted(acted))
