"""A collision-free joint-space path for the arm: the way out of the Jᵀ reach's local minima.

The Jacobian-transpose step with its velocity damper (jacobian_transpose.py) is a local
method: behind the rim or below it, the task pulls the forearm or the upper arm against an
obstacle, the damper holds it at the safety distance, and the palm stops short. When that
happens, the integrator asks ``ArmPathPlanner`` for a path in the six arm joints from where the
arm is to the collision-free pre-grasp posture the plan-before-execute check found
(feasibility.py), follows it, and then goes on with Jᵀ.

The planner is RRT-Connect (Kuffner and LaValle, 2000) with random shortcutting, on the
process's planning scene (diagram/reach/planning_scene.py: one RobotDiagram and its
``SceneGraphCollisionChecker``, shared with the feasibility check). A configuration is valid
when every arm body is farther than ``clearance`` from the cabin and the robot's other bodies,
except pairs that are already closer at the path's start or goal: those may not get closer
than they are there less 1 mm (the arm at rest has its upper arm a few millimetres off the
torso). The hand never counts against the target's own body, nor the arm against itself. For
one plan those rules are the checker's paddings (``SetPaddingBetween``), and edges are checked
by the checker every ``edge_step`` rad of the fastest joint: ``MeasureEdgeCollisionFree``, which
walks the edge from its start and says how far it is free, so that an edge counts the
configurations up to its first collision, as the planner counted them before the scene was
shared. (``CheckEdgeCollisionFree`` gives the same answers on the same configurations,
bench_planning, but looks at the edge's end first and cannot say how many it looked at:
counted whole, the plans' checks doubled and the max_checks budget with them.) Everything is
deterministic: the random numbers come from a generator seeded per call, and the limits are
counted in collision checks, not seconds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from diagram.reach.planning_scene import PlanningScene

RANDOM_SEED = 29          # the planner's generator; the same call gives the same path
START_SLACK = 0.001       # m: a pair already nearer than clearance may come this much nearer


@dataclass(frozen=True)
class PlannedPath:
    """A planner's answer. ``waypoints``: arm joint vectors from the start (excluded) to the
    goal (included), or () when none was found; ``reason``: why not; ``checks``: configurations
    checked; ``seconds``: wall time (reported, never used in a decision)."""

    waypoints: tuple
    reason: str
    checks: int
    seconds: float
    nodes: int

    @property
    def found(self) -> bool:
        return bool(self.waypoints)

    def length(self, q_start: np.ndarray) -> float:
        """The path's length in joint space (rad, Euclidean over the arm joints)."""
        points = [np.asarray(q_start)] + list(self.waypoints)
        return float(sum(np.linalg.norm(b - a) for a, b in zip(points, points[1:], strict=False)))


class ArmPathPlanner:
    """RRT-Connect over the arm joints on the planning scene's SceneGraphCollisionChecker
    (module docstring). ``scene``: the PlanningScene (the process's shared one by default)."""

    def __init__(self, *, arm_joints, arm_bodies, hand_parts, clearance: float,
                 edge_step: float = 0.02, extend_step: float = 0.25,
                 max_checks: int = 6000, shortcut_passes: int = 60,
                 scene: PlanningScene | None = None) -> None:
        for name, value in (("clearance", clearance), ("edge_step", edge_step),
                            ("extend_step", extend_step)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value!r} must be a positive number")
        if max_checks < 10:
            raise ValueError(f"max_checks={max_checks!r} must be at least 10")
        self.scene = PlanningScene.shared() if scene is None else scene
        self.plant = self.scene.plant
        self.checker = self.scene.checker
        robot = self.scene.robot
        joints = [self.plant.GetJointByName(n, robot) for n in arm_joints]
        self._q_idx = np.array([j.position_start() for j in joints], int)
        self._lo = np.array([j.position_lower_limits()[0] for j in joints])
        self._hi = np.array([j.position_upper_limits()[0] for j in joints])
        self._arm = {int(self.plant.GetBodyByName(n, robot).index()) for n in arm_bodies}
        self._hand = {int(self.plant.GetBodyByName(n, robot).index()) for n in hand_parts}
        self.clearance = float(clearance)
        self.edge_step = float(edge_step)
        self.extend_step = float(extend_step)
        self.max_checks = int(max_checks)
        self.shortcut_passes = int(shortcut_passes)
        self.plans = 0              # plan() calls (for tests and benchmarks)

    # ------------------------------------------------------------------ distances
    def _pairs(self, q_full: np.ndarray, exempt: int | None) -> dict:
        """{(arm body, other body): signed distance} for the arm bodies' pairs within
        2·clearance (the hand's pairs with ``exempt``, the target's body, left out). The
        scene's paddings at rest (0, outside ``plan``): the checker's clearance is the
        distance less the padding."""
        found = self.checker.CalcRobotClearance(q_full, 2.0 * self.clearance)
        out = {}
        for d, a, b in zip(found.distances(), found.robot_indices(),
                             found.other_indices(), strict=True):
            a, b = int(a), int(b)
            if a not in self._arm and b in self._arm:
                a, b = b, a
            if a not in self._arm or b in self._arm:
                continue
            if exempt is not None and b == exempt and a in self._hand:
                continue
            key = (a, b)
            out[key] = min(float(d), out.get(key, math.inf))
        return out

    def least_clearance(self, q_full: np.ndarray, exempt: int | None = None
                        ) -> tuple[float, str]:
        """The least arm-body distance at ``q_full`` (within 2·clearance; inf if none) and
        "arm body/other body" of that pair."""
        pairs = self._pairs(q_full, exempt)
        if not pairs:
            return math.inf, ""
        (a, b), d = min(pairs.items(), key=lambda item: item[1])
        names = [self.scene.body_name(i) for i in (a, b)]
        return d, "/".join(names)

    def clearance_along(self, q_full: np.ndarray, waypoints, step: float | None = None,
                        exempt: int | None = None) -> float:
        """The least arm-body distance (within 2·clearance; inf beyond) along the straight
        joint-space segments from ``q_full``'s arm joints through ``waypoints``, sampled every
        ``step`` rad (edge_step by default)."""
        step = self.edge_step if step is None else step
        q_full = np.asarray(q_full, float)
        points = [q_full[self._q_idx]] + [np.asarray(w, float) for w in waypoints]
        least = math.inf
        for a, b in zip(points, points[1:], strict=False):
            n = max(int(math.ceil(float(np.max(np.abs(b - a))) / step)), 1)
            for i in range(n + 1):
                d, _ = self.least_clearance(self._full(q_full, a + (b - a) * (i / n)), exempt)
                least = min(least, d)
        return least

    # ------------------------------------------------------------------ planning
    def plan(self, q_full: np.ndarray, q_goal_arm: np.ndarray, *, exempt: int | None = None,
             seed: int = 0) -> PlannedPath:
        """A path of the arm joints from ``q_full``'s to ``q_goal_arm`` (the other joints
        stay as in ``q_full``), or the reason there is none within max_checks checks.
        ``exempt``: the body index (in this planner's plant, the same numbering as the
        simulated plant's) the hand may be near."""
        t0 = time.perf_counter()
        self.plans += 1
        q_full = np.asarray(q_full, float).copy()
        start = q_full[self._q_idx].copy()
        goal = np.clip(np.asarray(q_goal_arm, float), self._lo, self._hi)
        limits = {}
        for q in (start, goal):
            for key, d in self._pairs(self._full(q_full, q), exempt).items():
                if d < self.clearance:
                    limits[key] = min(limits.get(key, self.clearance), d - START_SLACK)
        with self.scene.padded(self._padding(limits, exempt), self.edge_step):
            return self._plan(q_full, start, goal, seed, t0)

    def _padding(self, limits: dict, exempt: int | None) -> dict:
        """{(arm body, other body): padding} for one plan: clearance, or the pair's limit where
        it is closer at the start or the goal; the hand's pairs with ``exempt`` left out (the
        scene then ignores them, as it does the arm's pairs with itself)."""
        out = {}
        for a in self._arm:
            for b in range(self.plant.num_bodies()):
                if b in self._arm or (exempt is not None and b == exempt and a in self._hand):
                    continue
                out[(a, b)] = limits.get((a, b), self.clearance)
        return out

    def _plan(self, q_full: np.ndarray, start: np.ndarray, goal: np.ndarray, seed: int,
              t0: float) -> PlannedPath:
        """RRT-Connect from ``start`` to ``goal`` (arm joints) with the scene padded for it."""
        checks = [0]

        def edge_free(a: np.ndarray, b: np.ndarray) -> bool:
            """The checker's edge check from ``a`` on; counted as the configurations it
            looked at beyond ``a`` (the free part and the first in collision); an edge the
            budget ends before its end is not free."""
            steps = int(math.ceil(float(np.max(np.abs(b - a))) / self.edge_step))
            if checks[0] >= self.max_checks:
                return False
            measure = self.checker.MeasureEdgeCollisionFree(self._full(q_full, a),
                                                            self._full(q_full, b))
            needed = (steps if measure.completely_free() else
                      int(round(measure.alpha() * steps)) + 1 if measure.partially_free()
                      else 1)                          # alpha() is only for a free start
            free = measure.completely_free() and checks[0] + needed <= self.max_checks
            checks[0] = min(checks[0] + needed, self.max_checks)   # the budget ends an edge
            return free

        def done(path, reason=""):
            return PlannedPath(tuple(np.array(p) for p in path), reason, checks[0],
                               time.perf_counter() - t0, nodes)

        nodes = 0
        if edge_free(start, goal):
            return done([goal])
        rng = np.random.default_rng(RANDOM_SEED + seed)
        trees = ([start], [-1]), ([goal], [-1])     # (nodes, parent indices) from each end

        def extend(tree, target) -> int | None:
            """One step of at most extend_step from the tree's nearest node towards target:
            the new node's index, or None if the step collides."""
            points, parents = tree
            stack = np.asarray(points)
            near = int(np.argmin(np.linalg.norm(stack - target, axis=1)))
            step = target - points[near]
            length = float(np.linalg.norm(step))
            new = target if length <= self.extend_step else \
                points[near] + step * (self.extend_step / length)
            if not edge_free(points[near], new):
                return None
            points.append(new)
            parents.append(near)
            return len(points) - 1

        grow, other = trees
        while checks[0] < self.max_checks:
            sample = rng.uniform(self._lo, self._hi)
            added = extend(grow, sample)
            if added is not None:
                nodes += 1
                # Connect: the other tree steps towards the new node until it gets there.
                target = grow[0][added]
                while checks[0] < self.max_checks:
                    reached = extend(other, target)
                    if reached is None:
                        break
                    nodes += 1
                    if np.allclose(other[0][reached], target):
                        path = self._join(grow, added, other, reached, trees[0] is grow)
                        return done(self._shortcut(path, edge_free, rng, checks))
            grow, other = other, grow
        return done([], (f"no collision-free path to the pre-grasp posture within "
                         f"max_checks={self.max_checks} collision checks ({nodes} nodes)"))

    def _full(self, q_full: np.ndarray, q_arm: np.ndarray) -> np.ndarray:
        q = q_full.copy()
        q[self._q_idx] = q_arm
        return q

    @staticmethod
    def _join(grow, i_grow, other, i_other, grow_is_start: bool) -> list:
        def back(tree, i):
            points, parents = tree
            out = []
            while i >= 0:
                out.append(points[i])
                i = parents[i]
            return out
        a, b = back(grow, i_grow), back(other, i_other)
        start_half, goal_half = (a, b) if grow_is_start else (b, a)
        return start_half[::-1] + goal_half[1:]

    def _shortcut(self, path: list, edge_free, rng, checks) -> list:
        """Random shortcutting: a pair of points on the path joined straight where that edge
        is free; then the start dropped (the arm is there)."""
        path = list(path)
        for _ in range(self.shortcut_passes):
            if len(path) <= 2 or checks[0] >= self.max_checks:
                break
            i, j = sorted(rng.choice(len(path), size=2, replace=False))
            if j - i < 2:
                continue
            if edge_free(path[i], path[j]):
                path = path[:i + 1] + path[j:]
        return path[1:]
