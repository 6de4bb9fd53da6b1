"""Collision-aware reach (issue 13): the arm goes around what is in its way instead of into it,
and a target with no collision-free pre-grasp is refused before anything moves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.bench_collision import TARGETS, Watch, _body_near
from benchmarks.reach_rig import Rig
from diagram.config import RIGHT_ARM_JOINTS

pytestmark = pytest.mark.timeout(300)


def _run(name: str, seconds: float = 7.0, **reach):
    p, n = TARGETS[name]
    rig = Rig(approach="normal", **reach)
    rig.sim.AdvanceTo(0.1)
    watch = Watch(rig.built.plant, rig.pc, _body_near(rig.built.plant, rig.pc, p))
    rig.goal(p, frame="world", normal=n)
    t = 0.1
    while t < seconds:
        t += 0.02
        rig.sim.AdvanceTo(t)
        watch.sample()
        if rig.status().phase in ("holding", "blocked"):
            break
    return rig, watch


def test_a_target_behind_the_rim_fails_without_the_collision_terms_and_succeeds_with_them():
    """The rim's lowest point, from the start pose: on the plain Jᵀ reach's way the forearm
    presses into the robot's own torso (-2.5 mm, 370 N) and the goal ends blocked; with the
    damper the forearm slides along the torso 12 mm off it, the palm reaches the rim and
    holds, every arm body at least safety_distance from every other body on the way."""
    name = "rim bottom (column, knee)"
    without, watch_off = _run(name, feasibility_check=False, repulsion=False)
    with_terms, watch_on = _run(name, feasibility_check=False, repulsion=True)
    off, on = without.status(), with_terms.status()
    safety = with_terms.built.config.reach.safety_distance
    print(f"without: {off.phase} ({off.reason[:80]}), least clearance "
          f"{watch_off.clearance * 1000:.1f} mm {watch_off.pair}, peak {watch_off.peak:.0f} N; "
          f"with: {on.phase} contact {on.contact_time} s, least clearance "
          f"{watch_on.clearance * 1000:.1f} mm {watch_on.pair}, peak {watch_on.peak:.0f} N")
    assert off.phase == "blocked"
    assert on.phase == "holding", on.reason
    assert watch_on.clearance >= safety
    assert on.goal_min_clearance is not None and on.goal_min_clearance >= safety


def test_an_infeasible_target_is_refused_before_any_joint_moves_and_the_page_says_why():
    from examples.hmi_reach import page_status

    rig = Rig(approach="normal", feasibility_check=True)
    rig.sim.AdvanceTo(0.1)
    before = rig.angles(RIGHT_ARM_JOINTS)
    command = rig.reach.command(rig.rc)
    p, n = TARGETS["dashboard behind the wheel (rim, hub)"]
    rig.goal(p, frame="world", normal=n)
    rig.sim.AdvanceTo(1.5)
    status = rig.status()
    print(status.reason, status.feasibility["seconds"])
    assert status.rejected and status.mode == "idle"
    assert "rejected before moving: no collision-free pre-grasp" in status.reason
    assert status.feasibility["feasible"] is False
    np.testing.assert_array_equal(rig.reach.command(rig.rc), command)
    # The arm only settles under gravity (a few mrad), as it does with no goal at all.
    assert np.max(np.abs(rig.angles(RIGHT_ARM_JOINTS) - before)) < math.radians(1.0)
    shown = page_status(rig.built, rig.context)          # what /api/status serves
    assert "no collision-free pre-grasp" in shown["arm"]["reason"]
    assert shown["arm"]["rejected"] is True
