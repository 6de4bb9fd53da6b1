"""Goal intake, shared by the reach and the preview's check: what a goal message
(ApproachTarget) means in the reach's base frame.

``take`` looks the message's frame up in the TransformBuffer at the pick's own stamp, moves
the point and rotates the normal (approach "ray": the reversed viewing ray instead), turns a
grasp's palm x into the sense nearer the palm's x now, and finds the bodies the point lies on
(``BodiesAt``): the target body, every body within TOUCH_RADIUS of it (surfaces the touching
hand may come near), and the robot's own body if the point is on it. It raises TransformError
when the lookup fails; the callers word the refusal. ``IntakeInputs`` declares the four
inputs a goal is taken in from on a system and takes a message in at the robot's state now:
the reach's goal intake and the preview's check have them from there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import QueryObject
from pydrake.multibody.tree import BodyIndex

from diagram.systems.scratch import declare_scratch_plant_context, scratch_context
from diagram.systems.transform_buffer import TransformBuffer
from diagram.types import ApproachTarget, Header
from models.geometry import FINGER_THICKNESS, HAND_SIZE

# Bodies this near the goal point are the touched surface: the palm face's half-diagonal
# (half the hand's width plus a folded finger, half its thickness) and 1 cm: touching the
# dashboard near its top edge brings the hand's side 5 mm from the dash top.
TOUCH_RADIUS = float(np.hypot(HAND_SIZE[1] / 2 + FINGER_THICKNESS, HAND_SIZE[0] / 2)) + 0.01
ON_ROBOT = 0.005            # m: a goal point this near the robot's own body (and nearer it than
                            # anything else) is on the robot: its arm hides what was clicked
NEAR = 0.05                 # m: a goal point farther than this from every body lies on nothing


@dataclass(frozen=True)
class Intake:
    """A goal message taken into the base frame: point, unit normal (towards the robot), the
    grasp's palm x (None: roll free), the body it lies on, the bodies within TOUCH_RADIUS,
    the robot's own body it lies on ("" none), and the message's seq, stamp and grasp."""

    p: np.ndarray
    n: np.ndarray
    palm_x: np.ndarray | None
    target_body: int | None
    touch: tuple
    on_robot: str
    seq: int
    stamp: float
    grasp: str

    def __deepcopy__(self, memo):
        return self


class BodiesAt:
    """The bodies at a point, from a QueryObject: constant for a plant (which body each
    collision geometry belongs to, which bodies are the robot's)."""

    def __init__(self, plant, robot_bodies, touch_radius: float = TOUCH_RADIUS) -> None:
        self._plant = plant
        self._robot = frozenset(robot_bodies)
        self.touch_radius = float(touch_radius)
        self.geometry_body = {g: plant.get_body(BodyIndex(b)).index()
                              for b in range(plant.num_bodies())
                              for g in plant.GetCollisionGeometriesForBody(
                                  plant.get_body(BodyIndex(b)))}

    def __call__(self, query, p_W: np.ndarray) -> tuple[int | None, tuple, str]:
        """(the body whose collision geometry is nearest ``p_W``, every body within
        touch_radius of it, the name of the robot's own body if the point lies on it: within
        ON_ROBOT of one of its bodies and nearer that than anything else)."""
        every = query.ComputeSignedDistanceToPoint(p_W, max(self.touch_radius, NEAR))
        hits = [h for h in every if self.geometry_body.get(h.id_G) not in self._robot]
        own = [h for h in every if self.geometry_body.get(h.id_G) in self._robot]
        on_robot = ""
        if own:
            closest = min(own, key=lambda h: h.distance)
            if closest.distance <= ON_ROBOT and all(h.distance > closest.distance
                                                    for h in hits):
                on_robot = self._plant.get_body(self.geometry_body[closest.id_G]).name()
        if not hits or min(h.distance for h in hits) > NEAR:
            return None, (), on_robot
        nearest = self.geometry_body[min(hits, key=lambda h: h.distance).id_G]
        near = {self.geometry_body[h.id_G] for h in hits if h.distance <= self.touch_radius}
        return nearest, tuple(sorted(near | {nearest})), on_robot


def take(msg, buffer: TransformBuffer, base: str, approach: str, *, X_base_world, x_palm,
         bodies: BodiesAt | None, query) -> Intake:
    """The goal message ``msg`` in frame ``base`` (raises TransformError). ``X_base_world``:
    the base's pose in world now; ``x_palm``: the palm's x axis in the base frame now;
    ``bodies`` and ``query`` (None: no bodies found) for the touched bodies."""
    X = buffer.lookup(base, msg.header.frame_id, msg.header.stamp)
    normal = np.asarray(msg.normal, float)
    if approach == "ray":
        # Back along the viewing ray: from the point towards the frame's origin (the camera).
        length = float(np.linalg.norm(msg.point))
        if length > 1e-9:
            normal = -np.asarray(msg.point, float) / length
    p = np.asarray(X @ msg.point, float)
    n = X.rotation() @ normal
    n = n / np.linalg.norm(n)
    palm_x = None
    if msg.palm_x is not None and approach != "none":
        # Either sense of the hinge axis closes the fingers around the same tube: take the one
        # nearer the palm's x now (less wrist roll to reach).
        palm_x = X.rotation() @ msg.palm_x
        if float(palm_x @ x_palm) < 0:
            palm_x = -palm_x
    target_body, touch, on_robot = (bodies(query, X_base_world @ p)
                                    if bodies is not None and query is not None
                                    else (None, (), ""))
    return Intake(p, n, palm_x, target_body, touch, on_robot, msg.seq, msg.header.stamp,
                  msg.grasp)


def on_robot_reason(seq: int, body: str) -> str:
    """Why a goal on the robot's own ``body`` is refused."""
    return (f"goal seq {seq} rejected before moving: the picked point is on the robot's own "
            f"{body} (the arm is between the camera and what was clicked: click again once "
            f"it is out of the way)")


class IntakeInputs:
    """On ``system``: the goal message input (``goal_name``), ``transforms``, ``robot_state``
    and ``query_object`` (optional: the bodies the touch may come near), in that order, and a
    scratch plant Context; ``take`` takes a message in at the robot's state now."""

    def __init__(self, system, plant, goal_name: str, base_frame: str, palm_frame: str,
                 bodies: BodiesAt) -> None:
        self.plant, self.bodies, self.base_name = plant, bodies, base_frame
        self.base, self.palm = plant.GetFrameByName(base_frame), plant.GetFrameByName(palm_frame)
        self._scratch = declare_scratch_plant_context(system, plant)
        self.goal = system.DeclareAbstractInputPort(goal_name, AbstractValue.Make(
            ApproachTarget(Header(-1.0, base_frame), np.zeros(3), np.array([-1.0, 0.0, 0.0]))))
        self.transforms = system.DeclareAbstractInputPort(
            "transforms", AbstractValue.Make(TransformBuffer()))
        self.state = system.DeclareVectorInputPort("robot_state", plant.num_multibody_states())
        self.query = system.DeclareAbstractInputPort(
            "query_object", AbstractValue.Make(QueryObject()))

    def q_full(self, context) -> np.ndarray:
        """The robot's positions now."""
        return np.asarray(self.state.Eval(context))[:self.plant.num_positions()]

    def take(self, context, msg, approach: str) -> Intake:
        """``take`` of ``msg`` with the palm's x and the base's pose at the robot's state now
        (raises TransformError)."""
        pc = scratch_context(self._scratch, context)
        self.plant.SetPositions(pc, self.q_full(context))
        x_palm = self.plant.CalcRelativeTransform(pc, self.base, self.palm).rotation(
        ).matrix()[:, 0]
        query = self.query.Eval(context) if self.query.HasValue(context) else None
        return take(msg, self.transforms.Eval(context), self.base_name, approach,
                    X_base_world=self.base.CalcPoseInWorld(pc), x_palm=x_palm,
                    bodies=self.bodies, query=query)
