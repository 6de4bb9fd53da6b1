"""The collision damper of the Jacobian-transpose step as a small quadratic program.

The Jᵀ step ``dq_ref`` is changed by the least amount (in the joint-space norm) that keeps
every near pair's velocity-damper constraint (Faverjon and Tournassoud, 1987; Kanoun's
formulation in joint space):

    minimise   ‖dq − dq_ref‖²
    subject to J_nᵀ·(lead + dq) ≥ −ξ·(d − d_s)        for each pair within the influence distance
               lo ≤ q_cmd + dq ≤ hi                     (the joint limits, on the command)
               −max_step ≤ dq ≤ max_step                (the step bound)

with J_n the row n̂ᵀ·J of the pair's closest point on the arm (n̂ away from the other body), d its
signed distance now, ξ the damper rate (a share of the distance beyond d_s per step), d_s the
safety distance plus the damper's margin, and ``lead`` how far the command already leads the
measured arm (the arm will move that far too: the constraint is on where the command puts the
closest point, not only on this step's increment). Solved by Clarabel (an interior-point
method: the constraints hold to its 1e-8 tolerance) or OSQP, through Drake's
MathematicalProgram.

Infeasible (a body already inside d_s with the step bound or a joint limit in the way of
getting out at ξ's rate): the same program with one non-negative slack per damper row, weighted
``SLACK_WEIGHT`` times the objective, so that the step gets as far out as the bounds allow and
says so. A solver failure falls back to the step ``dq_ref`` clipped to the bounds, and says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.solvers import ClarabelSolver, MathematicalProgram, OsqpSolver, SolverOptions

SOLVERS = ("clarabel", "osqp")
SLACK_WEIGHT = 1e6        # of the objective (rad²) per m² of slack: 1 mm of slack weighs 1 rad²


@dataclass(frozen=True)
class DamperResult:
    """The damped step, and how it was found."""

    dq: np.ndarray
    status: str            # "free" (no pair near), "exact", "relaxed", or "fallback"
    reason: str = ""       # why relaxed or fallen back ("" otherwise)
    worst: float = 0.0     # m: the largest violation of a damper row by dq (0: all hold)


def _solver(name: str) -> tuple:
    """(solver, options): OSQP's tolerances tightened (Drake polishes its solution; at its
    defaults, 1e-3, a row was left 0.5 mm short of its bound)."""
    if name not in SOLVERS:
        raise ValueError(f"damper solver {name!r} must be one of {SOLVERS}")
    if name == "clarabel":
        return ClarabelSolver(), None
    options = SolverOptions()
    for key, value in (("eps_abs", 1e-8), ("eps_rel", 1e-8),
                       ("max_iter", 20000)):
        options.SetOption(OsqpSolver.id(), key, value)
    return OsqpSolver(), options


def damper_rows(pairs, rate: float, safe: float, lead: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) of the damper's rows A·dq ≥ b: one per pair (J_n, d, label), b = −ξ·(d − d_s) −
    J_n·lead."""
    if not pairs:
        return np.zeros((0, 0)), np.zeros(0)
    A = np.vstack([np.asarray(J_n, float) for J_n, _, _ in pairs])
    b = np.array([-rate * (d - safe) for _, d, _ in pairs])
    if lead is not None:
        b = b - A @ lead
    return A, b


def damped_step(dq_ref: np.ndarray, pairs, *, q_cmd: np.ndarray, lo: np.ndarray,
                hi: np.ndarray, max_step: float, rate: float, safe: float,
                lead: np.ndarray | None = None, solver: str = "clarabel") -> DamperResult:
    """The Jᵀ step ``dq_ref`` with the damper's constraints for ``pairs`` ([(J_n, d, label)],
    as the reach's near-pair query gives them) held exactly (module docstring); ``safe`` is the
    distance the damper aims at (safety distance plus margin)."""
    dq_ref = np.asarray(dq_ref, float)
    n = dq_ref.size
    lower = np.maximum(-max_step, lo - q_cmd)
    upper = np.minimum(max_step, hi - q_cmd)
    # A command outside its limits (it never is: the reach clips it) must not make the box
    # empty: let it come back in.
    lower, upper = np.minimum(lower, 0.0), np.maximum(upper, 0.0)
    if not pairs:
        return DamperResult(np.clip(dq_ref, lower, upper), "free")
    A, b = damper_rows(pairs, rate, safe, lead)
    reason = ""
    for relaxed in (False, True):
        prog = MathematicalProgram()
        dq = prog.NewContinuousVariables(n, "dq")
        prog.AddQuadraticErrorCost(np.eye(n), dq_ref, dq)
        prog.AddBoundingBoxConstraint(lower, upper, dq)
        if relaxed:
            s = prog.NewContinuousVariables(len(b), "s")
            prog.AddBoundingBoxConstraint(0.0, np.inf, s)
            prog.AddQuadraticCost(2 * SLACK_WEIGHT * np.eye(len(b)), np.zeros(len(b)), s,
                                  is_convex=True)
            prog.AddLinearConstraint(np.hstack([A, np.eye(len(b))]), b,
                                     np.full(len(b), np.inf), np.concatenate([dq, s]))
        else:
            prog.AddLinearConstraint(A, b, np.full(len(b), np.inf), dq)
        engine, options = _solver(solver)
        result = engine.Solve(prog, None, options)
        if result.is_success():
            out = np.clip(result.GetSolution(dq), lower, upper)
            worst = float(np.max(np.maximum(b - A @ out, 0.0)))
            if not relaxed:
                return DamperResult(out, "exact", "", worst)
            return DamperResult(out, "relaxed", reason, worst)
        if not relaxed:
            names = ", ".join(label for _, _, label in pairs)
            reason = (f"the damper's constraints ({names}) cannot all hold within the step "
                      f"bound and the joint limits ({result.get_solution_result().name}): "
                      f"the least violation taken instead")
    fallback = np.clip(dq_ref, lower, upper)
    return DamperResult(fallback, "fallback",
                        f"the damper's QP failed ({result.get_solution_result().name}): the "
                        f"undamped step taken",
                        float(np.max(np.maximum(b - A @ fallback, 0.0))))


__all__ = ["DamperResult", "damped_step", "damper_rows", "SOLVERS"]
