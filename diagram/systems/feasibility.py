"""Plan before execute (MoveIt's habit, issue 13): before the arm moves towards a new target,
Drake's InverseKinematics decides whether the reach can get there without coming too close to
anything.

``PregraspFeasibility`` works on the process's planning scene (diagram/reach/
planning_scene.py: one RobotDiagram of the same models, so the same collision geometry and
filters, and its SceneGraphCollisionChecker, shared with the path planner) and solves, from a
few deterministic seeds, for arm joints that put the palm at the pre-grasp point, its axis
within the approach cone of −normal (and, for a grasp, its x within the cone of palm_x), every
collision pair at least ``bound`` apart (safety_distance, plus damper_margin when the damper is
on: where the damper holds the arm), the other joints where they are. For an approach it then
asks the same of the touch: the palm on the point itself, the hand's pairs with the target's
own body filtered out for that solve (through the checker, and back after it). A target whose
pre-grasp is clear but whose touch is not (the forearm against the rim behind it) is refused
here instead of stalling at the end of the approach. With the path planner on, the posture
handed on (``q_arm``, where a planned path leads) is re-solved near the touch's and
path_clearance from everything. SNOPT is in Drake's wheel. The integrator keeps a Context of
the checker in a cache entry (scratch data in the Context, as Drake's systems keep theirs); the
IK's distance constraint reads that Context's scene graph, where the checker keeps its filters.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.tree import BodyIndex
from pydrake.solvers import SnoptSolver, Solve
from pydrake.systems.framework import LeafSystem, ValueProducer

from diagram.reach.planning_scene import PlanningScene

SEEDS = 4                 # the measured pose, the start pose, then random arm poses
MAJOR_ITERATIONS = 60     # SNOPT's major iteration limit per seed: bounds the time
RANDOM_SEED = 13          # for the random seeds: the verdict is deterministic
POSITION_TOLERANCE = 0.005  # m, half-width of the box around the pre-grasp point
INFLUENCE_OFFSET = 0.05   # m beyond the bound where distances enter the constraint


@dataclass(frozen=True)
class Feasibility:
    """The verdict on one target. ``q_arm``: a collision-free pre-grasp posture of the arm
    joints (None if none was found); ``seconds``: the solve's wall time (reported, never used
    in a decision); ``tries``: seeds tried."""

    feasible: bool
    reason: str
    q_arm: np.ndarray | None
    seconds: float
    tries: int
    min_distance: float | None = None
    # Which seed found the posture: "current" (the measured pose, or the kinematic solution
    # from it), "start" (the start pose), "arrival" (a posture of an earlier arrival),
    # "random"; "" when none did. Not "current": no collision-free pre-grasp near where the
    # arm is; the reach then goes by the start pose (jacobian_transpose.py).
    seed: str = ""

    def to_dict(self) -> dict:
        return {"feasible": self.feasible, "reason": self.reason, "seconds": self.seconds,
                "tries": self.tries, "min_distance": self.min_distance, "seed": self.seed,
                "q_arm": [float(q) for q in self.q_arm] if self.q_arm is not None else None}


class PregraspFeasibility:
    """Collision-free pre-grasp IK on the planning scene (see the module docstring).
    ``scene``: the PlanningScene (the process's shared one for ``config`` by default)."""

    def __init__(self, *, config, arm_joints, hand_parts=(), palm_frame: str = "r_palm",
                 hand_frame: str = "r_hand", base_frame: str = "pelvis",
                 scene: PlanningScene | None = None) -> None:
        self.scene = PlanningScene.shared(config) if scene is None else scene
        self.diagram = self.scene.diagram
        self.plant = self.scene.plant
        self._hand_parts = [self.plant.GetBodyByName(n) for n in hand_parts]
        self._cfg = config.reach
        self._palm = self.plant.GetFrameByName(palm_frame)
        self._hand = self.plant.GetFrameByName(hand_frame)
        self._base = self.plant.GetFrameByName(base_frame)
        joints = [self.plant.GetJointByName(n) for n in arm_joints]
        self._q_idx = np.array([j.position_start() for j in joints], int)
        self._lo = np.array([j.position_lower_limits()[0] for j in joints])
        self._hi = np.array([j.position_upper_limits()[0] for j in joints])
        self._q_start = np.array([config.pose.joints[n] for n in arm_joints])
        self._q_lo_all = self.plant.GetPositionLowerLimits()
        self._q_hi_all = self.plant.GetPositionUpperLimits()
        self._snopt = SnoptSolver()
        # The clearance asked of every posture: where the damper holds the arm
        # (safety_distance + damper_margin), so that "feasible" means the reach can get there.
        self.bound = self._cfg.safety_distance + (self._cfg.damper_margin
                                                  if self._cfg.repulsion else 0.0)
        self.solves = 0             # check() calls in this process (for tests and benchmarks)

    def declare_context(self, system: LeafSystem):
        """A cache entry of ``system`` holding a Context of the planning scene's checker
        (scratch; a cloned system Context gets a new one)."""
        return system.DeclareCacheEntry(
            description="feasibility scratch context",
            value_producer=ValueProducer(
                allocate=lambda: AbstractValue.Make(self.scene.make_context()),
                calc=lambda context, value: None),
            prerequisites_of_calc={system.nothing_ticket()})

    def check(self, diagram_context, q_full: np.ndarray, p_pregrasp: np.ndarray,
              normal: np.ndarray | None, palm_x: np.ndarray | None = None, *,
              contact_point: np.ndarray | None = None,
              target_bodies=(), postures=()) -> Feasibility:
        """Is there a collision-free pre-grasp at ``p_pregrasp`` (pelvis), the palm axis within
        approach_cone_deg of −normal (and x within it of palm_x)? ``normal`` None: the position
        of r_hand only (approach "none").

        With ``contact_point`` (pelvis), the touch itself must be possible too: the palm at that
        point, in the same cone, every pair the check's bound apart except the hand's with
        ``target_bodies`` (the body the point lies on and those right beside it, filtered for
        this solve only). A target
        the arm cannot touch without coming closer than that to something else is rejected
        here rather than found blocked at the end of the approach.

        Seeds (``_seeded``), every one deterministic, for the pose alone and then with the
        clearance: the measured pose (the cost draws the arm towards it), the start pose, two
        random poses; if none gives a solution, the problem again drawn towards the start pose
        and towards each of ``postures`` (arm joints of earlier arrivals), each from itself.
        ``Feasibility.seed`` says which found the posture.

        ``diagram_context``: the scratch, a Context from ``declare_context``'s entry (or any
        Context of the planning scene's checker); a Context of ``diagram`` itself, as callers
        made before the scene was shared, is taken for the scene's own scratch."""
        cfg = self._cfg
        t0 = time.perf_counter()
        self.solves += 1
        diagram_context = self.scene.checker_context(diagram_context)
        plant_context = diagram_context.plant_context()
        problem = (plant_context, q_full, p_pregrasp, normal, palm_x)
        rng = np.random.default_rng(RANDOM_SEED)
        randoms = [rng.uniform(self._lo, self._hi) for _ in range(SEEDS - 2)]
        # Kinematics alone first (cheap): without a pose at all, no collision check is needed.
        _, _, _, reach, reach_seed, tries = self._seeded(problem, None, [], postures, randoms)
        if reach is None:
            return Feasibility(False, (
                f"no pre-grasp pose in reach: the {self._where(normal, palm_x)} is out of the "
                f"arm's joint limits"), None, time.perf_counter() - t0, tries)
        ik, q, prog, q_sol, seed, more = self._seeded(
            problem, self.bound, [(reach[self._q_idx], reach_seed)], postures, randoms)
        tries += more
        q_touch = None
        if q_sol is not None and contact_point is not None:
            touch, q_touch = self._touch(diagram_context, q_full, q_sol, contact_point, normal,
                                         palm_x, target_bodies, postures, randoms)
            if touch:
                return Feasibility(False, touch, None, time.perf_counter() - t0, tries + 1)
        if q_sol is not None and cfg.path_planning:
            # The posture a planned path leads to (jacobian_transpose.py): near the touch's
            # (so that the straight way in from it stays clear), and a little further from
            # everything (the arm sags and lags its command on the way).
            if q_touch is not None:
                prog.AddQuadraticErrorCost(10.0 * np.eye(len(self._q_idx)),
                                           q_touch[self._q_idx], q[self._q_idx])
            if cfg.path_clearance > self.bound:
                ik.AddMinimumDistanceLowerBoundConstraint(cfg.path_clearance, INFLUENCE_OFFSET)
            seeds = [q_touch[self._q_idx]] if q_touch is not None else []
            roomy, _ = self._solve(prog, q, q_full, [*seeds, q_sol[self._q_idx]])
            q_sol = roomy if roomy is not None else q_sol
        if q_sol is not None:
            self.plant.SetPositions(plant_context, q_sol)
            return Feasibility(True, "", q_sol[self._q_idx].copy(), time.perf_counter() - t0,
                               tries, self._min_distance(diagram_context)[0], seed)
        # Why: the closest pair where the arm can reach the pose without the clearance.
        self.plant.SetPositions(plant_context, reach)
        distance, pair = self._min_distance(diagram_context)
        return Feasibility(False, (
            f"no collision-free pre-grasp with the {self._where(normal, palm_x)}: reaching it "
            f"puts {pair} {_gap(distance)}, and no other posture keeps every body "
            f"{self.bound * 1000:g} mm from the others"), None,
            time.perf_counter() - t0, tries, distance)

    def _touch(self, diagram_context, q_full, q_pregrasp, point, normal, palm_x,
               target_bodies, postures=(), randoms=()) -> tuple[str, np.ndarray | None]:
        """("", the touching posture) if the palm can touch ``point`` (the cone, every body
        safety_distance from the others, the hand's pair with the target exempt), else (why
        not, None). Drawn towards the pre-grasp posture and seeded from it first, then as
        ``_seeded`` does."""
        plant_context = diagram_context.plant_context()
        exempt = contextlib.nullcontext()
        if target_bodies:
            exempt = self.scene.filtered_between(
                self._hand_parts, [self.plant.get_body(BodyIndex(int(b))) for b in target_bodies])
        with exempt:
            return self._touch_solve(diagram_context, plant_context, q_full, q_pregrasp, point,
                                     normal, palm_x, postures, randoms)

    def _touch_solve(self, diagram_context, plant_context, q_full, q_pregrasp, point, normal,
                     palm_x, postures, randoms) -> tuple[str, np.ndarray | None]:
        """``_touch``'s solves, the hand's pairs with the target filtered."""
        cfg = self._cfg
        problem = (plant_context, q_full, point, normal, palm_x)
        near = q_pregrasp[self._q_idx]
        _, _, _, reach, _, _ = self._seeded(problem, None, [(near, "pregrasp")], postures,
                                            randoms, near=near)
        if reach is None:
            return (f"the palm cannot touch the point within the {cfg.approach_cone_deg:g}° "
                    f"cone (joint limits)"), None
        _, _, _, touching, _, _ = self._seeded(
            problem, self.bound, [(near, "pregrasp"), (reach[self._q_idx], "reach")],
            postures, randoms, near=near)
        if touching is not None:
            return "", touching
        self.plant.SetPositions(plant_context, reach)
        distance, pair = self._min_distance(diagram_context)
        return (f"no collision-free touch: a pre-grasp exists, but touching the point with "
                f"the {self._where(normal, palm_x)} puts {pair} {_gap(distance)}, "
                f"and no other posture keeps every body "
                f"{self.bound * 1000:g} mm from the others"), None

    def _seeded(self, problem, bound, hints, postures, randoms, near=None):
        """(ik, q, prog, solution or None, seed label, tries) of the pose problem (with the
        minimum-distance constraint at ``bound``; None: kinematics alone). First drawn towards
        ``near`` (the measured pose by default), from ``hints`` ((seed, label) pairs), the
        measured and start poses and ``randoms``; then, if none of those solves it, drawn
        towards the start pose and each of ``postures``, each from itself. SNOPT's 60
        iterations from one seed can fail where another succeeds; a refusal should mean that
        none of these postures is collision-free, not that the one near the arm is not."""
        plant_context, q_full, point, normal, palm_x = problem
        q_now = q_full[self._q_idx]
        seeds = [h[0] for h in hints] + [q_now, self._q_start, *randoms]
        labels = [h[1] for h in hints] + ["current", "start"] + ["random"] * len(randoms)
        anchors = [("start", self._q_start)] if float(
            np.max(np.abs(q_now - self._q_start))) > 1e-6 else []
        anchors += [("arrival", np.asarray(a, float)) for a in postures]
        first = q_now if near is None else near
        trials = [(first, seeds, labels)] + [(a, [a], [label]) for label, a in anchors]
        tries = 0
        for anchor, seeds, labels in trials:
            ik, q, prog = self._pose_problem(plant_context, q_full, point, normal, palm_x,
                                             anchor)
            if bound is not None:
                ik.AddMinimumDistanceLowerBoundConstraint(bound, INFLUENCE_OFFSET)
            solution, found = self._solve(prog, q, q_full, seeds)
            tries += len(seeds) if solution is None else found + 1
            if solution is not None:
                return ik, q, prog, solution, labels[found], tries
        return ik, q, prog, None, "", tries

    def _pose_problem(self, plant_context, q_full, point, normal, palm_x, q_near):
        """(ik, q, prog): the palm (r_hand when ``normal`` is None) within POSITION_TOLERANCE of
        ``point``, its axis within the cone of −normal (and x of palm_x), the other joints
        where they are in ``q_full``, the arm joints drawn towards ``q_near``; SNOPT's major
        iterations bounded."""
        self.plant.SetPositions(plant_context, q_full)
        ik = InverseKinematics(self.plant, plant_context)
        q = ik.q()
        prog = ik.get_mutable_prog()
        others = np.setdiff1d(np.arange(self.plant.num_positions()), self._q_idx)
        if len(others):
            # Where they are, within their limits, and on the linear equalities the program
            # has on them: InverseKinematics adds a plant's coupler constraints (the simulated
            # plant's r_finger_b = r_finger_a, which SAP keeps only to a few µrad: held as
            # measured, two fingers 3 µrad apart made every goal "out of the arm's joint
            # limits"). The planning scene's plant is continuous and has none; the projection
            # stays for a scene that has them.
            held = np.clip(q_full[others], self._q_lo_all[others], self._q_hi_all[others])
            held = _onto_equalities(prog, q, others, held)
            prog.AddBoundingBoxConstraint(held, held, q[others])
        frame = self._hand if normal is None else self._palm
        p = np.asarray(point, float)
        ik.AddPositionConstraint(frame, np.zeros(3), self._base, p - POSITION_TOLERANCE,
                                 p + POSITION_TOLERANCE)
        cone = math.radians(self._cfg.approach_cone_deg)
        if normal is not None:
            ik.AddAngleBetweenVectorsConstraint(self._base, -np.asarray(normal, float),
                                                self._palm, np.array([0.0, 0.0, 1.0]), 0.0, cone)
        if palm_x is not None:
            ik.AddAngleBetweenVectorsConstraint(self._base, np.asarray(palm_x, float),
                                                self._palm, np.array([1.0, 0.0, 0.0]), 0.0, cone)
        prog.AddQuadraticErrorCost(np.eye(len(self._q_idx)), np.asarray(q_near, float),
                                   q[self._q_idx])
        prog.SetSolverOption(self._snopt.solver_id(), "Major iterations limit",
                             MAJOR_ITERATIONS)
        return ik, q, prog

    def _where(self, normal, palm_x) -> str:
        if normal is None:
            return "r_hand at the point"
        return (f"palm within the {self._cfg.approach_cone_deg:g}° cone"
                + (" (axis and roll)" if palm_x is not None else ""))

    def _solve(self, prog, q, q_full, seeds) -> tuple[np.ndarray | None, int]:
        """(the first solution, the index of the seed that gave it), (None, -1) if none."""
        for i, seed in enumerate(seeds):
            guess = q_full.copy()
            guess[self._q_idx] = np.clip(seed, self._lo, self._hi)
            result = self._snopt.Solve(prog, guess) if self._snopt.available() else \
                Solve(prog, guess)
            if result.is_success():
                return result.GetSolution(q), i
        return None, -1

    def _min_distance(self, diagram_context) -> tuple[float | None, str]:
        """The smallest signed distance between unfiltered collision pairs (within 0.2 m)
        and "body A and body B" of that pair."""
        return self.scene.closest_pair(diagram_context, 0.2)


def _onto_equalities(prog, q, others: np.ndarray, held: np.ndarray) -> np.ndarray:
    """``held`` (values of the variables q[others]) moved the least way onto each linear
    equality constraint of ``prog`` that is on those variables alone (the hand's coupler)."""
    index = {q[int(i)].get_id(): k for k, i in enumerate(others)}
    held = np.asarray(held, float).copy()
    for binding in prog.linear_equality_constraints():
        ids = [v.get_id() for v in binding.variables()]
        if not all(i in index for i in ids):
            continue
        A = binding.evaluator().GetDenseA()
        b = binding.evaluator().lower_bound()
        k = [index[i] for i in ids]
        x = held[k]
        held[k] = x - A.T @ np.linalg.lstsq(A @ A.T, A @ x - b, rcond=None)[0]
    return held


def _gap(distance: float | None) -> str:
    """A signed distance in words: "4 mm apart", "36 mm into each other"."""
    if distance is None:
        return "closer than the bound"
    if distance < 0:
        return f"{-distance * 1000:.0f} mm into each other"
    return f"{distance * 1000:.0f} mm apart"


# ------------------------------------------------------------------ the check in a process
# pydrake's Solve holds the GIL, and every system of the diagram is Python: a check in a thread
# would stop the simulation just as one on its own thread does. In real-time mode the checks
# run in a process of their own, which builds the same PregraspFeasibility from the same
# arguments (and so the process's own planning scene, once), so that a verdict is the one the
# simulation thread would have reached.
_WORKER: tuple | None = None      # (checker, its diagram Context), in the worker process only


def _worker_init(kwargs: dict) -> None:
    global _WORKER
    checker = PregraspFeasibility(**kwargs)
    _WORKER = (checker, checker.scene.make_context())


def _worker_ready() -> bool:
    return _WORKER is not None


def _worker_check(args: tuple, kwargs: dict) -> Feasibility:
    checker, context = _WORKER
    return checker.check(context, *args, **kwargs)


class FeasibilityWorker:
    """PregraspFeasibility.check in a separate process (spawned, one at a time, in order).

    ``submit`` takes ``check``'s arguments after the Context and returns a Future of the
    Feasibility; target bodies are passed as integers (BodyIndex does not pickle). The process
    starts at once (importing pydrake and building the scene takes a few seconds), so that the
    first goal does not wait for it. ``close`` ends it."""

    def __init__(self, **kwargs) -> None:
        import concurrent.futures
        import multiprocessing

        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init, initargs=(kwargs,))
        self._pool.submit(_worker_ready)
        self.submitted = 0          # checks submitted (for tests)

    def submit(self, q_full, p_pregrasp, normal, palm_x=None, *, contact_point=None,
               target_bodies=(), postures=()):
        self.submitted += 1
        args = (np.asarray(q_full, float), np.asarray(p_pregrasp, float),
                None if normal is None else np.asarray(normal, float),
                None if palm_x is None else np.asarray(palm_x, float))
        return self._pool.submit(_worker_check, args, {
            "contact_point": None if contact_point is None else np.asarray(contact_point, float),
            "target_bodies": tuple(int(b) for b in target_bodies),
            "postures": tuple(np.asarray(a, float) for a in postures)})

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
