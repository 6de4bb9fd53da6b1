"""The contact-force guard's maths (diagram/reach/force_guard.py): the back-off moves each
contact point out along its normal, within the step bound; a step presses no further into a
contact over the soft limit; the guarded command is the measured arm plus its droop."""

import numpy as np

from diagram.reach.force_guard import backoff_step, guarded_command, into_contacts_removed

N = 6


def test_the_backoff_moves_every_contact_point_out_by_the_distance():
    rng = np.random.default_rng(1)
    rows = [rng.normal(size=N) * 0.4 for _ in range(2)]
    dq = backoff_step(rows, 0.003, max_step=0.1)
    np.testing.assert_allclose([r @ dq for r in rows], [0.003, 0.003], rtol=0.01)
    big = backoff_step(rows, 1.0, max_step=0.1)           # scaled as a whole to the bound
    assert np.max(np.abs(big)) <= 0.1 + 1e-12
    assert all(r @ big > 0 for r in rows)


def test_a_step_into_a_pressed_contact_loses_only_that_part():
    row = np.eye(N)[0]
    dq = np.array([-0.05, 0.02, 0.0, 0.01, 0.0, 0.0])     # into the contact on joint 0
    out = into_contacts_removed(dq, [row])
    assert row @ out >= -1e-12
    np.testing.assert_allclose(out[1:], dq[1:])
    away = into_contacts_removed(-dq, [row])              # a step out is left alone
    np.testing.assert_allclose(away, -dq)


def test_the_guarded_command_presses_no_more_and_keeps_the_step_bound():
    q_meas, droop = np.zeros(N), np.full(N, 0.01)
    row = np.eye(N)[2] * 0.5
    q_cmd = np.full(N, 0.08)                              # leading the arm: pressing
    q = guarded_command(q_cmd, q_meas, droop, [row], 0.003, 0.1, -np.ones(N), np.ones(N))
    expected = droop + backoff_step([row], 0.003, 0.1)
    np.testing.assert_allclose(q, expected)
    far = np.full(N, 0.5)                                 # farther than a step away
    q = guarded_command(far, q_meas, droop, [row], 0.003, 0.1, -np.ones(N), np.ones(N))
    assert np.max(np.abs(q - far)) <= 0.1 + 1e-12 and np.all(q < far)
