"""The planning scene: one ``RobotDiagram`` of the cabin and the robot (the models and welds of
diagram/scene.py, no contact solver, no renderer) and one ``SceneGraphCollisionChecker`` over
it, built once per process and shared by the plan-before-execute check (feasibility.py: its
InverseKinematics runs on Contexts the checker keeps, so the checker's collision filters hold
there), the arm's path planner (path_planner.py: configuration and edge checks, robot
clearance) and the feasibility worker's process (which builds its own, once).

Collision filters are the checker's: Drake's adjacent and welded bodies as the simulated
plant filters them (the same unfiltered pairs), the two fingers against each other (FINGERS:
their distance is the hand's, not the arm's), approach "none"'s hand-against-controls
pairs (scene.HAND_CONTROL_FILTER), and, for one touch solve at a time, the hand against the
target's own body (``filtered_between``). The checker pushes every change to the SceneGraph
Context of each Context it keeps (``make_context``), and the IK's distance constraint reads
those. Paddings are the checker's too; at rest every pair's is 0 (distances are the
geometry's), a planner sets its own for one plan (``padded``) and they come back after.
"""

from __future__ import annotations

import contextlib
import threading

import numpy as np
from pydrake.common import Parallelism
from pydrake.multibody.parsing import Parser
from pydrake.multibody.tree import BodyIndex
from pydrake.planning import (
    CollisionCheckerContext,
    CollisionCheckerParams,
    RobotDiagramBuilder,
    SceneGraphCollisionChecker,
)

from diagram.scene import HAND_CONTROL_FILTER, add_models

FINGERS = ("r_finger_a_link", "r_finger_b_link")   # the hand's two fingers
EDGE_STEP = 0.02          # rad: the checker's default edge step (a planner sets its own)
# m: the padding of a pair a check leaves out (a planner's pairs without the arm, the hand's with
# the target): no two bodies here are a metre into each other.
IGNORED = -1.0
_SHARED: dict = {}        # filter_hand_controls -> the process's PlanningScene
_SHARED_LOCK = threading.Lock()


class PlanningContext:
    """A Context the scene's checker keeps (a ``CollisionCheckerContext``): scratch for one
    system's checks. A copy (a system Context cloned) is a new Context of the same checker,
    not a C++ clone (which the checker would not keep, so filter changes would miss it)."""

    def __init__(self, scene: PlanningScene) -> None:
        self.scene = scene
        self.value: CollisionCheckerContext = scene.checker.MakeStandaloneModelContext()

    def __deepcopy__(self, memo):
        return PlanningContext(self.scene)

    def __copy__(self):
        return PlanningContext(self.scene)


class PlanningScene:
    """The RobotDiagram, its plant and scene graph, and the SceneGraphCollisionChecker (module
    docstring). ``shared`` gives the process's scene; building one directly gives a private
    one (tests, the benchmark)."""

    def __init__(self, *, filter_hand_controls: bool = False) -> None:
        builder = RobotDiagramBuilder(time_step=0.0)
        plant = builder.plant()
        # The Parser is a temporary of this call: it must not outlive what it parses into.
        self.vehicle, self.robot = add_models(Parser(plant), plant)
        plant.Finalize()
        self.diagram = builder.Build()
        self.plant = self.diagram.plant()
        self.scene_graph = self.diagram.scene_graph()
        self.checker = SceneGraphCollisionChecker(CollisionCheckerParams(
            model=self.diagram, robot_model_instances=[self.robot], edge_step_size=EDGE_STEP,
            env_collision_padding=0.0, self_collision_padding=0.0,
            # An edge's length is its largest joint change: Drake samples it every edge_step
            # of that (the planner's rule before the scene was shared).
            configuration_distance_function=_largest_joint_change,
            implicit_context_parallelism=Parallelism(1)))  # checks run on the caller's thread
        # The two fingers against each other: how far apart they are is the hand's angle
        # alone, which no arm posture changes. Unfiltered, a hand closed on the wheel's rim
        # (0.80 rad: the fingers 12.7 mm apart, under the 13 mm bound) made every posture
        # "collide", and every goal was refused ("reaching it puts r_finger_a_link and
        # r_finger_b_link 13 mm apart"), though the hand opens before the arm moves.
        self.set_filtered([self.body(FINGERS[0], self.robot)],
                          [self.body(FINGERS[1], self.robot)], True)
        self.filter_hand_controls = bool(filter_hand_controls)
        if self.filter_hand_controls:
            hand, controls = HAND_CONTROL_FILTER
            self.set_filtered([self.body(n, self.robot) for n in hand],
                              [self.body(n, self.vehicle) for n in controls], True)
        self._context: PlanningContext | None = None

    @classmethod
    def shared(cls, config=None) -> PlanningScene:
        """The process's planning scene for ``config`` (None: the default's filters): built at
        the first call, the same object afterwards. Only approach "none" builds a second (its
        filtered hand-against-controls pairs)."""
        key = config is not None and config.reach.approach == "none"
        with _SHARED_LOCK:
            if key not in _SHARED:
                _SHARED[key] = cls(filter_hand_controls=key)
            return _SHARED[key]

    # ------------------------------------------------------------------ contexts
    def make_context(self) -> PlanningContext:
        """A new Context kept by the checker (scratch for one system or one process)."""
        return PlanningContext(self)

    def checker_context(self, context=None) -> CollisionCheckerContext:
        """The checker's Context for ``context``: a PlanningContext's, a CollisionCheckerContext
        itself; anything else (None, a Context of ``diagram`` as callers made before the
        scene was shared) is the scene's own scratch, made at the first call."""
        if isinstance(context, PlanningContext):
            return context.value
        if isinstance(context, CollisionCheckerContext):
            return context
        if self._context is None:
            self._context = self.make_context()
        return self._context.value

    def plant_context(self, context=None):
        """The plant Context of ``checker_context(context)`` (mutable: positions are set)."""
        return self.checker_context(context).plant_context()

    # ------------------------------------------------------------------ bodies and distances
    def body(self, name: str, instance=None):
        return (self.plant.GetBodyByName(name) if instance is None
                else self.plant.GetBodyByName(name, instance))

    def body_name(self, index) -> str:
        return self.plant.get_body(BodyIndex(int(index))).name()

    def closest_pair(self, context=None, within: float = 0.2) -> tuple[float | None, str]:
        """The smallest signed distance between unfiltered pairs (the checker's filters) within
        ``within`` m at the positions in ``context``, and "body A and body B" of that pair
        (None, "" if none is that near)."""
        query = self.checker_context(context).GetQueryObject()
        pairs = query.ComputeSignedDistancePairwiseClosestPoints(within)
        if not pairs:
            return None, ""
        best = min(pairs, key=lambda p: p.distance)
        inspector = query.inspector()
        names = [self.plant.GetBodyFromFrameId(inspector.GetFrameId(g)).name()
                 for g in (best.id_A, best.id_B)]
        return float(best.distance), f"{names[0]} and {names[1]}"

    # ------------------------------------------------------------------ filters and padding
    def set_filtered(self, bodies_a, bodies_b, filtered: bool) -> None:
        """Filter (or allow) every pair of a body of ``bodies_a`` with one of ``bodies_b``,
        through the checker (one update of its matrix, pushed to every Context it keeps)."""
        matrix = self.checker.GetFilteredCollisionMatrix().copy()
        for a in bodies_a:
            for b in bodies_b:
                i, j = int(a.index()), int(b.index())
                if i != j and (self.checker.IsPartOfRobot(a) or self.checker.IsPartOfRobot(b)):
                    matrix[i, j] = matrix[j, i] = 1 if filtered else 0
        self.checker.SetCollisionFilterMatrix(matrix)

    @contextlib.contextmanager
    def filtered_between(self, bodies_a, bodies_b):
        """Within the block, the pairs of ``bodies_a`` with ``bodies_b`` are filtered; after
        it the checker's filters are what they were."""
        before = self.checker.GetFilteredCollisionMatrix().copy()
        self.set_filtered(bodies_a, bodies_b, True)
        try:
            yield
        finally:
            self.checker.SetCollisionFilterMatrix(before)

    @contextlib.contextmanager
    def padded(self, padding: dict, edge_step: float):
        """Within the block: the pairs in ``padding`` ({(body index, body index): m}) padded
        so (SetPaddingBetween), every other pair with a robot body IGNORED; edges checked
        every ``edge_step`` (of the fastest joint). A configuration is collision free when
        every unfiltered pair is farther apart than its padding. After the block the paddings
        and the edge step are what they were."""
        before = self.checker.GetPaddingMatrix().copy()
        step = self.checker.edge_step_size()
        self.checker.SetPaddingAllRobotEnvironmentPairs(IGNORED)
        self.checker.SetPaddingAllRobotRobotPairs(IGNORED)
        for (i, j), value in padding.items():
            self.checker.SetPaddingBetween(BodyIndex(int(i)), BodyIndex(int(j)), float(value))
        self.checker.set_edge_step_size(edge_step)
        try:
            yield
        finally:
            self.checker.SetPaddingMatrix(before)
            self.checker.set_edge_step_size(step)


def _largest_joint_change(q1: np.ndarray, q2: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(q2) - np.asarray(q1))))
