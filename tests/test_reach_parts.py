"""The reach's pure parts (diagram/reach/): the sequencer's rules, the stall watch and the
smallest rotation, each without a plant."""

from __future__ import annotations

import numpy as np
import pytest

from diagram.config import ReachConfig
from diagram.reach import sequencer as seq
from diagram.reach import stall
from diagram.reach.maths import palm_alignment, rotation_between, scale_to_max_step

CFG = ReachConfig()
N = np.array([-1.0, 0.0, 0.0])
P = np.array([0.6, -0.3, 0.2])


def _state(phase: str, **kw) -> seq.SequencerState:
    return seq.SequencerState(p_goal=P, normal=N, goal_time=0.0, phase=phase, phase_time=0.0,
                              standoff=CFG.standoff, **kw)


def test_pregrasp_becomes_approach_within_tolerance_and_cone_only():
    at = P + CFG.standoff * N
    far = seq.advance(_state("pregrasp"), seq.Measurement(t=1.0, p=at + [0, 0, 0.05],
                                                          z_palm=-N), CFG)
    assert far.state.phase == "pregrasp" and far.lead == "max"
    tilted = seq.advance(_state("pregrasp"), seq.Measurement(
        t=1.0, p=at, angle=CFG.approach_cone_deg + 1, z_palm=-N), CFG)
    assert tilted.state.phase == "pregrasp"
    there = seq.advance(_state("pregrasp"), seq.Measurement(t=1.0, p=at, z_palm=-N), CFG)
    assert there.state.phase == "approach" and there.state.pregrasp_time == 1.0
    np.testing.assert_array_equal(there.state.approach_axis, -N)
    on_way = seq.advance(_state("pregrasp", way_to="start", path=((0.0,),)),
                         seq.Measurement(t=1.0, p=at, z_palm=-N), CFG)
    assert on_way.state.phase == "pregrasp"


def test_the_approach_sub_goal_stays_a_lead_ahead_and_a_touch_decides_contact_or_block():
    """(A touch found at a step is contact wherever it is, as the reach always took it; the
    goal check between steps blocks one CONTACT_WINDOW before the surface.)"""
    s = _state("approach")
    far = P + 0.06 * N                     # the palm 6 cm out
    step = seq.advance(s, seq.Measurement(t=1.0, p=far, dt=CFG.period), CFG)
    ahead = min(CFG.approach_lead, CFG.press_depth + 0.3 * 0.06)
    assert step.state.standoff == pytest.approx(max(CFG.standoff - CFG.approach_speed
                                                    * CFG.period, 0.06 - ahead))
    touched = seq.advance(s, seq.Measurement(t=1.0, p=P + 0.005 * N,
                                             force=CFG.contact_force + 1), CFG)
    assert touched.state.phase == "contact" and touched.lead == "contact"
    np.testing.assert_allclose(touched.target, P + (0.005 - CFG.press_depth) * N)
    early = seq.Measurement(t=1.0, p=P + (seq.CONTACT_WINDOW + 0.01) * N,
                            force=CFG.contact_force + 1)
    state, why = seq.touch(s, early, CFG)            # between steps: an obstacle
    assert state.phase == "approach" and "touched an obstacle" in why
    assert seq.advance(s, early, CFG).state.phase == "contact"    # at a step: contact
    past = seq.advance(s, seq.Measurement(t=1.0, p=P - (CFG.overtravel + 0.001) * N), CFG)
    assert "no contact" in past.blocked


def test_contact_holds_after_hold_settle_and_a_depart_ends_by_its_after_depart():
    contact = _state("contact", hold_target=P)
    assert seq.advance(contact, seq.Measurement(t=CFG.hold_settle / 2, p=P), CFG
                       ).state.phase == "contact"
    assert seq.advance(contact, seq.Measurement(t=CFG.hold_settle, p=P), CFG
                       ).state.phase == "holding"
    back = P + CFG.standoff * N
    for after, phase, event in (("retreated", "retreated", ""), ("undo", "depart", "undo"),
                                ("pregrasp", "pregrasp", "home")):
        step = seq.advance(_state("depart", depart_target=back, after_depart=after),
                           seq.Measurement(t=2.0, p=back), CFG)
        assert (step.state.phase, step.event) == (phase, event)


def test_release_waits_for_the_open_hand_then_times_out():
    class Hand:
        def __init__(self, state):
            self.state, self.angle = state, 0.3

    s = _state("release", depart_target=P + CFG.standoff * N)
    assert seq.advance(s, seq.Measurement(t=1.0, p=P, hand=Hand("open")), CFG
                       ).state.phase == "depart"
    assert seq.advance(s, seq.Measurement(t=1.0, p=P, hand=Hand("opening")), CFG
                       ).state.phase == "release"
    late = seq.advance(s, seq.Measurement(t=seq.RELEASE_TIMEOUT + 0.1, p=P,
                                          hand=Hand("opening")), CFG)
    assert "did not open" in late.blocked


def test_every_phase_has_a_row_and_bumped_phases_lead_with_contact_lead():
    for name, phase in seq.PHASES.items():
        assert phase.name == name and phase.lead in ("max", "contact", "bump")
    m = seq.Measurement(t=0.0, p=P, arm_force=CFG.contact_force + 1)
    assert seq.lead(_state("pregrasp"), m, CFG) == "contact"
    assert seq.lead(_state("approach"), m, CFG) == "max"


def test_the_stall_watch_blocks_on_no_progress_and_on_a_pinned_command():
    window = stall.Window(None, None)
    pinned, window, why = stall.watch(t=0.0, err=0.1, last_error=None, pinned_steps=0,
                                      window=window, is_pinned=False, watching=True,
                                      angle=None, cfg=CFG)
    assert not why and window.start == 0.0
    _, _, why = stall.watch(t=CFG.stall_time, err=0.1, last_error=0.1, pinned_steps=0,
                            window=window, is_pinned=False, watching=True, angle=None, cfg=CFG)
    assert why.startswith("no progress")
    steps, why = 0, ""
    for k in range(stall.PINNED_STEPS):
        steps, _, why = stall.watch(t=0.01 * k, err=0.1, last_error=0.1, pinned_steps=steps,
                                    window=stall.Window(0.1, 0.0), is_pinned=True,
                                    watching=True, angle=None, cfg=CFG)
    assert why.startswith("pressing on an obstacle")
    q = np.array([1.0, 0.0])
    assert stall.pinned(q, np.array([0.1, 0.0]), q - 1, q)
    assert not stall.pinned(q, np.array([-0.1, 0.0]), q - 1, q)


def test_one_smallest_rotation_for_the_palm_and_the_markers():
    rng = np.random.default_rng(2)
    for _ in range(5):
        a, b = rng.normal(size=3), rng.normal(size=3)
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        vec, deg = palm_alignment(a, b)
        R = rotation_between(a, b).matrix()
        np.testing.assert_allclose(R @ a, b, atol=1e-12)
        assert np.degrees(np.linalg.norm(vec)) == pytest.approx(deg)
        np.testing.assert_allclose([vec @ a, vec @ b], 0.0, atol=1e-12)
    assert palm_alignment(N, -N)[1] == 180.0
    np.testing.assert_allclose(scale_to_max_step(np.array([0.3, -0.6]), 0.1), [0.05, -0.1])
