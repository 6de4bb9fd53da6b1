"""The contact-force guard: in every phase, an arm contact pressing harder than a limit makes
the command give way.

The arm is PD-held: what it presses with is the stiffness times how far its command leads
the measured angles beyond the droop the PD has under gravity (τ = Kp·(q_cmd − q − Kp⁻¹·τ_g)
at rest). So when any one point contact between an arm body and something outside the robot
carries more than ``force_guard`` N, the command becomes the measured pose plus that droop
(no press left) plus a back-off step: the joint step that moves every contact point over the
soft limit ``force_backoff`` m out along its contact normal (damped least squares over the
contacts' rows), within the step bound and the joint limits. The guard looks at every
control step, and in the approach also at every goal check (where the touch check reads the
contact results anyway). A contact over ``force_soft`` N may not be pressed further by a
step: the step's component into it is taken out (``into_contacts_removed``).

``ForceGuard`` reads the plant (contact rows); ``backoff_step``, ``into_contacts_removed``
and ``guarded_command`` are the pure maths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.multibody.tree import BodyIndex, JacobianWrtVariable

from diagram.contact_forces import contacts_between

DAMPING = 0.01          # m of damped least squares: a contact row near singular moves little


@dataclass(frozen=True)
class ContactRow:
    """One arm contact as the guard sees it: n̂ᵀ·J at its point (n̂ the way out, world; J the
    point's translational Jacobian on the arm joints), its force, and "arm body/other"."""

    row: np.ndarray
    force: float
    label: str


def backoff_step(rows, distance: float, max_step: float) -> np.ndarray:
    """dq moving each row's point ``distance`` m out along its normal: Aᵀ(AAᵀ + λ²I)⁻¹·d,
    scaled as a whole to max|dq| ≤ max_step."""
    if not rows:
        return np.zeros(0)
    A = np.vstack(rows)
    d = np.full(A.shape[0], distance)
    dq = A.T @ np.linalg.solve(A @ A.T + DAMPING ** 2 * np.eye(A.shape[0]), d)
    biggest = float(np.max(np.abs(dq)))
    return dq * (max_step / biggest) if biggest > max_step else dq


def into_contacts_removed(dq: np.ndarray, rows) -> np.ndarray:
    """``dq`` without its components that press further into the contacts of ``rows`` (each
    row's rate made ≥ 0 by the least change; three sweeps, the rows are few and far apart)."""
    dq = np.asarray(dq, float).copy()
    for _ in range(3):
        for a in rows:
            rate, norm2 = float(a @ dq), float(a @ a)
            if rate < 0 and norm2 > 1e-12:
                dq -= rate / norm2 * a
    return dq


def guarded_command(q_cmd: np.ndarray, q_meas: np.ndarray, droop: np.ndarray, rows,
                    distance: float, max_step: float, lo: np.ndarray, hi: np.ndarray
                    ) -> np.ndarray:
    """The command that presses no more (the measured arm plus its droop) and backs the
    contact points ``distance`` out along their normals, at most max_step per joint from the
    command ``q_cmd`` (the step bound holds for the guard too)."""
    q = q_meas + droop + backoff_step(rows, distance, max_step)
    q = q_cmd + np.clip(q - q_cmd, -max_step, max_step)
    return np.clip(q, lo, hi)


class ForceGuard:
    """The arm's point contacts with anything outside the robot, as ContactRows."""

    def __init__(self, plant, arm_bodies, robot_bodies, v_idx: np.ndarray) -> None:
        self._plant = plant
        self._arm = tuple(int(b) for b in arm_bodies)
        self._robot = tuple(int(b) for b in robot_bodies)
        self._v_idx = v_idx
        self._world = plant.world_frame()

    def contacts(self, results, plant_context, over: float) -> list[ContactRow]:
        """Every arm contact carrying more than ``over`` N in ``results``, with its row at
        the positions in ``plant_context``."""
        out = []
        for c in contacts_between(results, self._arm, self._robot):
            if c.force <= over:
                continue
            body = self._plant.get_body(BodyIndex(c.body))
            X_WB = body.body_frame().CalcPoseInWorld(plant_context)
            p_BC = X_WB.inverse() @ np.asarray(c.point)
            J = self._plant.CalcJacobianTranslationalVelocity(
                plant_context, JacobianWrtVariable.kV, body.body_frame(), p_BC, self._world,
                self._world)[:, self._v_idx]
            out.append(ContactRow(np.asarray(c.normal) @ J, c.force,
                                  f"{body.name()}/"
                                  f"{self._plant.get_body(BodyIndex(c.other)).name()}"))
        return out


__all__ = ["ContactRow", "ForceGuard", "guard_now", "guard_step", "backoff_step", "guarded_command",
           "into_contacts_removed"]


def _rows(reach, context, q_full, over: float) -> list[ContactRow]:
    port = reach.contact_results_input_port()
    if not port.HasValue(context):
        return []
    pc = reach.arm.scratch(context)
    reach.arm.plant.SetPositions(pc, q_full)
    return reach.force_guard.contacts(port.Eval(context), pc, over)


def _note(context, rows, limit: float) -> str:
    worst = max(rows, key=lambda r: r.force)
    return (f"backed off at t={context.get_time():.2f} s: {worst.label} {worst.force:.1f} N "
            f"> force_guard={limit:g} N")


def guard_step(reach, context, q_full, q_meas, q_to, q_new, g):
    """The step's command ``q_new`` through the guard (the reach integrator's commit): a
    contact over force_guard N: the guarded command; over force_soft N: the step's part
    pressing further into it taken out. (q_new, goal)."""
    from dataclasses import replace
    cfg = reach.config
    if cfg.force_guard <= 0:
        return q_new, g
    if g.guard_time is not None and g.guard_time > context.get_time() - cfg.period:
        # The guard acted since the last step: its command is this period's step.
        return q_to.copy(), replace(g, guard_time=None, guard_from=None)
    rows = _rows(reach, context, q_full, min(cfg.force_soft, cfg.force_guard))
    hard = [r for r in rows if r.force > cfg.force_guard]
    lo, hi = reach.arm.lo, reach.arm.hi
    if hard:
        q_g = guarded_command(q_to, q_meas, reach.arm.droop(context, q_full, q_meas),
                              [r.row for r in hard], cfg.force_backoff, cfg.max_step, lo, hi)
        return q_g, replace(g, guard=_note(context, hard, cfg.force_guard))
    if rows:
        dq = into_contacts_removed(q_new - q_to, [r.row for r in rows])
        return np.clip(q_to + dq, lo, hi), g
    return q_new, g


def guard_now(reach, context, g):
    """Between steps (goal checks in the approach): the command the guard sets at once, and
    the goal; None if no contact is over force_guard N. At most max_step from the command of
    the last step however often it acts between."""
    from dataclasses import replace
    cfg = reach.config
    if cfg.force_guard <= 0 or g.q_home is None:
        return None
    q_full, q_meas = reach.measured(context)
    hard = _rows(reach, context, q_full, cfg.force_guard)
    if not hard:
        return None
    t = context.get_time()
    since = g.guard_time is not None and g.guard_time > t - cfg.period
    start = g.guard_from if since else reach.command(context)
    q_g = guarded_command(start, q_meas, reach.arm.droop(context, q_full, q_meas),
                          [r.row for r in hard], cfg.force_backoff, cfg.max_step,
                          reach.arm.lo, reach.arm.hi)
    return q_g, replace(g, guard=_note(context, hard, cfg.force_guard), guard_time=t,
                        guard_from=start)
