"""The collision damper as a QP (diagram/reach/damper.py): its constraints hold exactly, the
bounds too, the step changes as little as they allow, and an infeasible program says so."""

import numpy as np
import pytest

from diagram.reach.damper import damped_step, damper_rows

N = 7
LO, HI = -np.ones(N), np.ones(N)


def _pairs(seed: int, count: int, distance: float):
    rng = np.random.default_rng(seed)
    return [(rng.normal(size=N) * 0.3, distance + 0.004 * k, f"body{k}/obstacle")
            for k in range(count)]


def _sweeps(dq, pairs, rate, safe):
    """Today's approximation: three projection sweeps over the pairs."""
    for _ in range(3):
        for J_n, d, _ in pairs:
            allowed = rate * (d - safe)
            r = float(J_n @ dq)
            if r < -allowed:
                dq = dq + (-allowed - r) / float(J_n @ J_n) * J_n
    return dq


@pytest.mark.parametrize("solver", ["clarabel", "osqp"])
def test_every_damper_row_and_bound_holds_where_the_sweeps_leave_some_violated(solver):
    safe, rate = 0.013, 0.5
    violated_by_sweeps = 0
    for seed in range(20):
        pairs = _pairs(seed, 4, 0.014)
        dq_ref = -0.08 * np.sum([J for J, _, _ in pairs], axis=0)   # straight at them
        dq_ref = np.clip(dq_ref, -0.1, 0.1)
        A, b = damper_rows(pairs, rate, safe)
        swept = _sweeps(dq_ref.copy(), pairs, rate, safe)
        violated_by_sweeps += bool(np.any(A @ swept < b - 1e-6))
        r = damped_step(dq_ref, pairs, q_cmd=np.zeros(N), lo=LO, hi=HI, max_step=0.1,
                        rate=rate, safe=safe, solver=solver)
        assert r.status == "exact", r.reason
        assert np.all(A @ r.dq >= b - 1e-6), (A @ r.dq - b)
        assert np.max(np.abs(r.dq)) <= 0.1 + 1e-9
    assert violated_by_sweeps > 0      # the case the QP is for


def test_an_unconstrained_step_is_left_alone_and_the_joint_limits_bind():
    dq_ref = np.full(N, 0.05)
    pairs = [(np.eye(N)[0], 0.05, "far/away")]           # moving away: no constraint active
    r = damped_step(dq_ref, pairs, q_cmd=np.zeros(N), lo=LO, hi=np.full(N, 0.02),
                    max_step=0.1, rate=0.5, safe=0.013)
    assert r.status == "exact"
    np.testing.assert_allclose(r.dq, np.full(N, 0.02), atol=1e-6)   # the limit binds
    free = damped_step(dq_ref, [], q_cmd=np.zeros(N), lo=LO, hi=HI, max_step=0.1, rate=0.5,
                       safe=0.013)
    assert free.status == "free"
    np.testing.assert_allclose(free.dq, dq_ref)


def test_an_infeasible_program_is_relaxed_and_says_why():
    # Inside the safety distance, the way out (joint 0 positive) closed by its limit.
    pairs = [(np.eye(N)[0] * 0.5, 0.0, "r_larm/steering_wheel")]
    r = damped_step(np.zeros(N), pairs, q_cmd=np.zeros(N), lo=LO, hi=np.full(N, 0.001),
                    max_step=0.1, rate=0.5, safe=0.013)
    assert r.status == "relaxed"
    assert "r_larm/steering_wheel" in r.reason and "cannot all hold" in r.reason
    assert r.dq[0] == pytest.approx(0.001, abs=1e-5)     # as far out as the limit allows
    assert r.worst > 0


def test_a_bad_solver_name_is_named():
    with pytest.raises(ValueError, match="'gurobi'"):
        damped_step(np.zeros(N), _pairs(0, 1, 0.02), q_cmd=np.zeros(N), lo=LO, hi=HI,
                    max_step=0.1, rate=0.5, safe=0.013, solver="gurobi")
