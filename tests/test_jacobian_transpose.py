"""JacobianTransposeIntegrator: convergence despite droop, the joint mask, step and limit
clamps, wind-up against the dashboard, stale goals, and the Jacobian itself."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.reach_rig import TARGET_OFFSETS, Rig
from diagram.config import NECK_JOINTS, RIGHT_ARM_JOINTS, WAIST_JOINTS
from diagram.systems.jacobian_transpose import (
    finite_difference_jacobian,
    jacobian_transpose_step,
    smooth_move,
)

pytestmark = pytest.mark.timeout(300)

DASH_GOAL = np.array([0.68, -0.30, 0.25])     # 10 cm inside the dashboard (pelvis frame)
FREE_GOAL = np.array([0.45, -0.29, 0.29])     # straight back from the dashboard, in free space
SETTLE = 1.0                                  # s a target run goes on after it arrived


def test_jacobian_matches_finite_differences():
    rig = Rig()
    rng = np.random.default_rng(4)
    q = rig.built.plant.GetPositions(rig.pc)
    for _ in range(3):
        q_try = q.copy()
        q_try[rig.reach._q_idx] += rng.uniform(-0.3, 0.3, len(rig.reach._q_idx))
        _, J = rig.reach.hand_and_jacobian(rig.rc, q_try)
        J_fd = finite_difference_jacobian(rig.reach, rig.rc, q_try)
        np.testing.assert_allclose(J, J_fd, atol=1e-6)


def test_step_is_jacobian_transpose_scaled_to_max_step():
    J = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 2.0], [0.3, 0.0, 1.0]])
    e = np.array([0.3, -0.2, 0.1])
    dq = jacobian_transpose_step(J, e, gain=10.0, max_step=0.05)
    assert np.max(np.abs(dq)) == pytest.approx(0.05)
    g = J.T @ e
    np.testing.assert_allclose(dq / np.linalg.norm(dq), g / np.linalg.norm(g))
    small = jacobian_transpose_step(J, e * 1e-3, gain=1.0, max_step=0.05)
    np.testing.assert_allclose(small, J.T @ e * 1e-3)
    # Buss's adaptive step does not increase the linearised error.
    auto = jacobian_transpose_step(J, e * 1e-2, gain=None, max_step=1.0)
    assert np.linalg.norm(e * 1e-2 - J @ auto) < np.linalg.norm(e * 1e-2)


def test_smooth_move_starts_and_ends_at_rest():
    a, b = np.zeros(2), np.array([1.0, -2.0])
    q0, v0 = smooth_move(a, b, 1.0, 0.3, 1.0)
    q1, v1 = smooth_move(a, b, 1.0, 0.3, 1.3)
    qm, _ = smooth_move(a, b, 1.0, 0.3, 1.15)
    np.testing.assert_allclose(q0, a)
    np.testing.assert_allclose(q1, b)
    np.testing.assert_allclose(v0, 0, atol=1e-12)
    np.testing.assert_allclose(v1, 0, atol=1e-12)
    np.testing.assert_allclose(qm, (a + b) / 2)


def _run_targets(mode: str) -> list[float]:
    """Each target's hand error at the end: 6 s after the goal at most. A run ends earlier
    once its error can change no more: the goal arrived within 1 cm and held there for
    SETTLE s more (commanded mode), or the reach gave up for lack of progress (actual mode's
    droop: blocked, the command frozen)."""
    errors = []
    for offset in TARGET_OFFSETS:
        rig = Rig(mode=mode)
        rig.goal(rig.hand() + np.array(offset))
        arrived_at = None
        while rig.context.get_time() < 6.0 - 1e-9:
            rig.sim.AdvanceTo(min(6.0, rig.context.get_time() + 0.25))
            status = rig.status()
            if status.phase == "blocked":
                break
            if arrived_at is None and status.phase == "arrived" and \
                    status.hand_error_norm < 0.01:
                arrived_at = rig.context.get_time()
            if arrived_at is not None and rig.context.get_time() >= arrived_at + SETTLE:
                break
        errors.append(rig.status().hand_error_norm)
    return errors


def test_commanded_mode_reaches_every_target_within_1cm_in_6s_despite_droop():
    errors = _run_targets("commanded")
    print("commanded-mode final errors (mm):", np.round(np.array(errors) * 1000, 2))
    assert len(errors) >= 10
    assert max(errors) < 0.01


def test_actual_mode_keeps_the_droop_error_and_it_is_larger():
    actual = _run_targets("actual")
    print("actual-mode residual droop errors (mm):", np.round(np.array(actual) * 1000, 1),
          "median", round(float(np.median(actual)) * 1000, 1))
    assert np.median(actual) > 0.01      # the seed: "less accurate convergence ... droop"


def test_only_masked_joints_move_and_no_update_exceeds_max_step_or_a_limit():
    rig = Rig()
    mux = rig.built.systems["joint_command"]
    mux_ctx = mux.GetMyContextFromRoot(rig.context)
    names = rig.built.scene.actuated_joints
    held = [names.index(n) for n in WAIST_JOINTS + NECK_JOINTS]
    x0 = mux.desired_state_output_port().Eval(mux_ctx).copy()
    still0 = rig.angles(WAIST_JOINTS + NECK_JOINTS)
    lo, hi = rig.reach.joint_limits
    # A far, partly unreachable goal makes every step a clamped one.
    rig.goal(rig.hand() + np.array([-0.25, 0.1, -0.45]))
    period = rig.built.config.reach.period
    rig.sim.AdvanceTo(1e-4)                          # the first update, at t = 0
    previous = rig.reach.command(rig.rc)
    biggest = 0.0
    for k in range(1, 61):
        rig.sim.AdvanceTo(k * period + 1e-4)
        command = rig.reach.command(rig.rc)
        biggest = max(biggest, float(np.max(np.abs(command - previous))))
        assert np.all(command >= lo - 1e-12) and np.all(command <= hi + 1e-12)
        previous = command
        x = mux.desired_state_output_port().Eval(mux_ctx)
        np.testing.assert_array_equal(x[held], x0[held])
    print(f"largest command change in one update: {biggest:.4f} rad")
    assert biggest <= rig.built.config.reach.max_step + 1e-12
    assert biggest > 0.5 * rig.built.config.reach.max_step
    assert np.max(np.abs(rig.angles(WAIST_JOINTS + NECK_JOINTS) - still0)) < np.radians(0.5)
    assert rig.built.config.reach.joints == RIGHT_ARM_JOINTS


def _press_dashboard(anti_windup: bool) -> tuple[list[float], float, float]:
    """10 s pressing towards a goal inside the dashboard, then 5 s towards free space."""
    # Anti-windup alone: the force guard (diagram/reach/force_guard.py) bounds the press by
    # itself (without anti-windup, 82 N at most with it on against 106 N rising).
    rig = Rig(anti_windup=anti_windup, force_guard=0.0)
    rig.goal(DASH_GOAL)
    peaks = []
    for second in range(10):
        peak = 0.0
        for j in range(20):
            rig.sim.AdvanceTo(second + (j + 1) * 0.05)
            peak = max(peak, rig.contact_force())
        peaks.append(peak)
    start = rig.hand()
    rig.goal(FREE_GOAL)
    direction = (FREE_GOAL - start) / np.linalg.norm(FREE_GOAL - start)
    overshoot = 0.0
    for j in range(100):
        rig.sim.AdvanceTo(10.0 + (j + 1) * 0.05)
        overshoot = max(overshoot, float((rig.hand() - FREE_GOAL) @ direction))
    return peaks, overshoot, rig.status().hand_error_norm


def test_wind_up_against_the_dashboard_is_bounded_with_anti_windup_and_grows_without():
    peaks_on, over_on, final_on = _press_dashboard(True)
    peaks_off, over_off, final_off = _press_dashboard(False)
    print("peak hand-dashboard force per second, anti-windup on (N): ", np.round(peaks_on, 1))
    print("peak hand-dashboard force per second, anti-windup off (N):", np.round(peaks_off, 1))
    print(f"overshoot after release: on {over_on * 100:.1f} cm (final error "
          f"{final_on * 1000:.1f} mm), off {over_off * 100:.1f} cm")
    assert max(peaks_on) > 5.0, "the hand never touched the dashboard"
    # Bounded and flat: the last 5 s press no harder than 1.25x the first contact seconds.
    first_contact = next(i for i, p in enumerate(peaks_on) if p > 5.0)
    assert max(peaks_on[first_contact + 2:]) <= 1.25 * max(peaks_on[first_contact:
                                                                     first_contact + 2])
    # Without anti-windup the push grows.
    assert max(peaks_off[5:]) > 1.5 * max(peaks_on)
    assert over_on < 0.02
    assert final_on < 0.01


def test_stale_goal_is_rejected_and_the_previous_goal_kept():
    rig = Rig()
    good = rig.hand() + np.array([0.0, 0.0, -0.1])
    rig.goal(good)
    rig.sim.AdvanceTo(11.0)
    # Stamped 0.5 s: older than the 10 s cache at t = 11 s.
    rig.goal(good + np.array([0.0, 0.0, -0.1]), frame="left_camera_optical_frame", stamp=0.5)
    rig.sim.AdvanceTo(11.5)
    status = rig.status()
    assert status.rejected
    assert "0.500" in status.reason and "pelvis" in status.reason
    np.testing.assert_allclose(status.goal_pelvis, good)
    rig.sim.AdvanceTo(12.0)                           # the loop keeps running
    assert rig.status().hand_error_norm < 0.01


def _advance_until(rig, mode: str, limit: float, step: float = 0.1) -> float:
    """Steps until the status reads ``mode``; the simulated seconds it took (inf if never)."""
    t0 = rig.context.get_time()
    while rig.context.get_time() - t0 < limit - 1e-9:
        rig.sim.AdvanceTo(rig.context.get_time() + step)
        if rig.status().mode == mode:
            return rig.context.get_time() - t0
    return float("inf")


def test_reach_then_blocked_then_reach_again():
    rig = Rig()
    assert rig.status().mode == "idle"
    rig.goal(rig.hand() + np.array([0.0, 0.0, -0.1]))
    assert _advance_until(rig, "arrived", 4.0) < 4.0
    # Into the dashboard: blocked, with a reason, within a bounded time.
    rig.goal(DASH_GOAL)
    took = _advance_until(rig, "blocked", 8.0)
    status = rig.status()
    print(f"blocked {took:.1f} s after the goal: {status.reason}")
    assert took < 8.0 and status.blocked and "obstacle" in status.reason
    # The next goal clears the block and its bookkeeping, and is reached.
    rig.goal(FREE_GOAL)
    rig.sim.AdvanceTo(rig.context.get_time() + 0.15)
    assert rig.status().mode == "reaching" and rig.status().reason == ""
    assert _advance_until(rig, "arrived", 6.0) < 6.0
    assert rig.status().hand_error_norm < 0.01


def test_an_unreachable_goal_in_free_space_ends_blocked_for_lack_of_progress():
    rig = Rig()
    rig.goal(rig.hand() + np.array([-0.1, -0.6, 0.5]))      # beyond the arm's reach
    took = _advance_until(rig, "blocked", 12.0)
    status = rig.status()
    print(f"blocked {took:.1f} s after the goal at {status.hand_error_norm * 1000:.0f} mm: "
          f"{status.reason}")
    assert took < 12.0 and status.reason
    # It then holds: the command stops changing.
    command = rig.reach.command(rig.rc)
    rig.sim.AdvanceTo(rig.context.get_time() + 1.0)
    np.testing.assert_array_equal(rig.reach.command(rig.rc), command)


def test_the_reported_sequence_shifter_dashboard_wheel_shifter_reaches_every_control():
    """An operator's session (pelvis-frame goals of picks on the shifter handle, the dashboard
    face and the wheel rim), position only: with the 0.30 + 0.28 m arm the dashboard blocked and
    the wheel after it stayed blocked; now each goal ends, and the wheel and the shifter after
    the dashboard are reached."""
    shifter, dash, wheel = (0.436, -0.284, 0.184), (0.581, -0.301, 0.169), (0.460, -0.164, 0.360)
    rig = Rig()
    times = []
    for goal, ends, limit in ((shifter, ("arrived",), 4.0), (dash, ("arrived", "blocked"), 12.0),
                              (wheel, ("arrived",), 6.0), (shifter, ("arrived",), 6.0)):
        rig.goal(np.array(goal))
        t0 = rig.context.get_time()
        while rig.context.get_time() - t0 < limit and (
                rig.status().goal_seq != rig.seq or rig.status().mode not in ends):
            rig.sim.AdvanceTo(rig.context.get_time() + 0.1)
        times.append(rig.context.get_time() - t0)
        assert rig.status().mode in ends, (goal, rig.status())
    print("shifter, dashboard, wheel, shifter after:", np.round(times, 1), "s")
