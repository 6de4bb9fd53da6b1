"""The planning scene (issue 24): one RobotDiagram and SceneGraphCollisionChecker per process,
shared by the feasibility check and the path planner, with the simulated plant's collision
pairs, the checker's own filters and paddings (changed for one solve or plan, then back), and
edges checked the way the planner samples them."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from benchmarks.bench_collision import TARGETS, _touched
from diagram.config import RIGHT_ARM_JOINTS, Config
from diagram.reach.planning_scene import FINGERS, IGNORED, PlanningScene
from diagram.scene import HAND_CONTROL_FILTER, add_scene, set_start_pose
from diagram.systems.feasibility import PregraspFeasibility
from diagram.systems.jacobian_transpose import ARM_BODIES, HAND_PARTS
from diagram.systems.path_planner import ArmPathPlanner

pytestmark = pytest.mark.timeout(300)


def _pairs(plant, query) -> set:
    """The unfiltered body pairs (names, sorted) within 10 m."""
    inspector = query.inspector()
    return {tuple(sorted(plant.GetBodyFromFrameId(inspector.GetFrameId(g)).name()
                         for g in (p.id_A, p.id_B)))
            for p in query.ComputeSignedDistancePairwiseClosestPoints(10.0)}


def _start(scene: PlanningScene, config: Config) -> np.ndarray:
    pc = scene.plant_context()
    set_start_pose(scene.plant, pc, config)
    return scene.plant.GetPositions(pc)


def test_the_check_and_the_planner_share_one_scene_with_no_renderer_and_the_simulated_pairs():
    config = Config()
    check = PregraspFeasibility(config=config, arm_joints=RIGHT_ARM_JOINTS, hand_parts=HAND_PARTS)
    again = PregraspFeasibility(config=config, arm_joints=RIGHT_ARM_JOINTS)
    planner = ArmPathPlanner(arm_joints=RIGHT_ARM_JOINTS, arm_bodies=ARM_BODIES,
                             hand_parts=HAND_PARTS, clearance=0.015)
    scene = check.scene
    assert again.scene is scene and planner.scene is scene and planner.checker is scene.checker
    assert check.diagram is scene.diagram and check.plant is scene.plant
    assert scene.scene_graph.RendererCount() == 0         # no VTK for planning
    assert scene.plant.time_step() == 0.0                  # no contact solver either

    builder = DiagramBuilder()
    simulated = add_scene(builder, config)
    diagram = builder.Build()
    sim_query = simulated.plant.get_geometry_query_input_port().Eval(
        simulated.plant.GetMyContextFromRoot(diagram.CreateDefaultContext()))
    kept = scene.make_context()
    ours = _pairs(scene.plant, kept.value.GetQueryObject())
    print(len(ours), "unfiltered pairs")
    # The simulated pairs but the fingers' against each other (the hand's, not the arm's).
    assert ours == _pairs(simulated.plant, sim_query) - {FINGERS} and len(ours) > 20
    assert simulated.plant.num_positions() == scene.plant.num_positions()

    hand, controls = HAND_CONTROL_FILTER
    none = PlanningScene.shared(config.with_overrides(reach={"approach": "none"}))
    assert none is not scene and none is PlanningScene.shared(
        config.with_overrides(reach={"approach": "none"}))
    filtered = {tuple(sorted((h, c))) for h in hand for c in controls}
    none_pairs = _pairs(none.plant, none.make_context().value.GetQueryObject())
    assert filtered & ours and not filtered & none_pairs
    assert none_pairs == ours - filtered


def test_a_transient_filter_reaches_every_kept_context_and_comes_back():
    """The touch's exemption (the hand against the target's body) through the checker: every
    Context the checker keeps (one made before, a copy of one as a cloned system Context
    gets) loses the pair within the block and has it again after."""
    scene = PlanningScene()
    before = scene.make_context()
    copied = copy.deepcopy(before)
    assert copied is not before and copied.value is not before.value
    hand = [scene.body(n, scene.robot) for n in HAND_PARTS]
    wheel = [scene.body("steering_wheel", scene.vehicle)]
    pair = ("r_hand_link", "steering_wheel")
    contexts = (before, copied)
    assert all(pair in _pairs(scene.plant, c.value.GetQueryObject()) for c in contexts)
    with scene.filtered_between(hand, wheel):
        later = scene.make_context()
        for c in (*contexts, later):
            assert pair not in _pairs(scene.plant, c.value.GetQueryObject())
        assert scene.checker.IsCollisionFilteredBetween(hand[1], wheel[0])
    for c in (*contexts, later):
        assert pair in _pairs(scene.plant, c.value.GetQueryObject())
    assert not scene.checker.IsCollisionFilteredBetween(hand[1], wheel[0])

    with pytest.raises(RuntimeError, match="boom"), scene.filtered_between(hand, wheel):
        raise RuntimeError("boom")
    assert not scene.checker.IsCollisionFilteredBetween(hand[1], wheel[0])


def test_paddings_hold_for_one_plan_and_edges_are_checked_at_every_step_of_the_fastest_joint():
    config = Config()
    scene = PlanningScene()
    checker = scene.checker
    q0 = _start(scene, config)
    arm = [int(scene.body(n, scene.robot).index()) for n in ARM_BODIES]
    others = [i for i in range(scene.plant.num_bodies()) if i not in arm]
    rest = checker.GetPaddingMatrix().copy()
    assert not rest.any()
    assert checker.CheckConfigCollisionFree(q0)              # the start pose touches nothing
    far = {(a, b): 0.5 for a in arm for b in others}         # half a metre from everything
    with scene.padded(far, edge_step=0.05):
        assert not checker.CheckConfigCollisionFree(q0)
        assert checker.edge_step_size() == 0.05
        assert checker.GetPaddingBetween(scene.body("r_larm", scene.robot),
                                         scene.body("r_uarm", scene.robot)) == IGNORED
    np.testing.assert_array_equal(checker.GetPaddingMatrix(), rest)
    assert checker.edge_step_size() != 0.05

    planner = ArmPathPlanner(arm_joints=RIGHT_ARM_JOINTS, arm_bodies=ARM_BODIES,
                             hand_parts=HAND_PARTS, clearance=0.015, scene=scene)
    joints = [scene.plant.GetJointByName(n) for n in RIGHT_ARM_JOINTS]
    idx = np.array([j.position_start() for j in joints])
    lo = np.array([j.position_lower_limits()[0] for j in joints])
    hi = np.array([j.position_upper_limits()[0] for j in joints])
    rng = np.random.default_rng(3)
    near = {(a, b): 0.015 for a in arm for b in others}
    outcomes = []
    with scene.padded(near, edge_step=planner.edge_step):
        for _ in range(12):
            a, b = q0.copy(), q0.copy()
            a[idx] = q0[idx] + rng.uniform(-0.3, 0.3, len(idx)).clip(lo - q0[idx], hi - q0[idx])
            b[idx] = rng.uniform(lo, hi)
            steps = int(np.ceil(np.max(np.abs(b - a)) / planner.edge_step))
            sampled = all(checker.CheckConfigCollisionFree(a + (b - a) * (i / steps))
                          for i in range(steps + 1))
            assert checker.CheckEdgeCollisionFree(a, b) == sampled
            measure = checker.MeasureEdgeCollisionFree(a, b)
            assert measure.completely_free() == sampled
            if not sampled:       # free up to the configuration before the first collision
                first = next(i for i in range(steps + 1)
                             if not checker.CheckConfigCollisionFree(a + (b - a) * (i / steps)))
                assert measure.partially_free() == (first > 0)
                if first > 0:
                    assert measure.alpha() == pytest.approx((first - 1) / steps)
            outcomes.append(sampled)
    print("edges free:", outcomes)
    assert True in outcomes and False in outcomes          # both kinds were checked


def test_the_checks_scratch_is_a_kept_context_and_a_cloned_system_context_gets_its_own():
    config = Config()
    check = PregraspFeasibility(config=config, arm_joints=RIGHT_ARM_JOINTS, hand_parts=HAND_PARTS)

    class Host(LeafSystem):
        def __init__(self):
            super().__init__()
            self.entry = check.declare_context(self)

    host = Host()
    context = host.CreateDefaultContext()
    scratch = host.entry.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
    clone = context.Clone()
    other = host.entry.get_mutable_cache_entry_value(clone).GetMutableValueOrThrow()
    assert scratch.scene is check.scene and other.scene is check.scene
    assert other.value is not scratch.value

    # The same verdict on the system's scratch as on the scene's own (a diagram Context).
    scene = check.scene
    q0 = _start(scene, config)
    pc = scene.plant_context()
    X_PW = scene.plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
    p_W, n_W = TARGETS["dashboard behind the rim, low (rim, column)"]
    p, n = X_PW @ p_W, X_PW.rotation() @ n_W
    touched = [int(scene.body(b).index()) for b in _touched(scene.plant, pc, p_W)]
    args = (q0, p + config.reach.standoff * n, n)
    kwargs = {"contact_point": p, "target_bodies": touched}
    here = check.check(scratch, *args, **kwargs)
    there = check.check(check.diagram.CreateDefaultContext(), *args, **kwargs)
    print(here.reason)
    assert not here.feasible and (here.reason, here.tries) == (there.reason, there.tries)
    # The refusal names the pair and how near: the checker's filters back after the touch.
    assert " puts " in here.reason and " mm " in here.reason
    assert not scene.checker.IsCollisionFilteredBetween(
        scene.body("r_hand_link"), scene.body(_touched(scene.plant, pc, p_W)[0]))
