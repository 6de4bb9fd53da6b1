"""The plant and scene graph: the seated robot in the vehicle cabin, its PD gains and the
hand's collision filter, the named frames, and the start pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    CollisionFilterDeclaration,
    GeometrySet,
)
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import PdControllerGains, RevoluteJoint

from diagram.config import Config
from diagram.render_scene import RenderScene
from models import MODELS_DIR

# Approach "none" (position only): the hand and forearm may pass through the wheel and the
# shifter (_filter_hand_controls; the planning scene filters the same pairs).
HAND_CONTROL_FILTER = (("r_hand_link", "r_wrist", "r_larm", "r_finger_a_link",
                        "r_finger_b_link"), ("steering_wheel", "shifter"))

# docs/architecture.md frame name -> the plant frame that carries it.
NAMED_FRAMES = {
    "pelvis": "pelvis",
    "head": "head",
    "left_camera_optical_frame": "left_camera_optical_frame",
    "right_camera_optical_frame": "right_camera_optical_frame",
    "r_hand": "r_hand",
    "r_palm": "r_palm",
    "utorso": "utorso",
}
# The published frame tree: child -> (parent, plant frame of the child).
FRAME_TREE = {
    "pelvis": ("world", "pelvis"),
    "utorso": ("pelvis", "utorso"),
    "head": ("utorso", "head"),
    "left_camera_optical_frame": ("head", "left_camera_optical_frame"),
    "right_camera_optical_frame": ("head", "right_camera_optical_frame"),
    "r_hand": ("pelvis", "r_hand"),
    "r_palm": ("pelvis", "r_palm"),
}


def welded_edges(plant: MultibodyPlant, tree: dict = FRAME_TREE) -> tuple[str, ...]:
    """Children of ``tree`` whose pose in their parent can never change (only welds between the
    two bodies): the store records those once, as static transforms."""
    out = []
    for child, (parent, plant_name) in tree.items():
        parent_frame = (plant.world_frame() if parent == "world"
                        else plant.GetFrameByName(tree[parent][1]))
        child_body = plant.GetFrameByName(plant_name).body()
        welded = {b.index() for b in plant.GetBodiesWeldedTo(child_body)}
        if parent_frame.body().index() in welded or parent_frame.body().index() == \
                child_body.index():
            out.append(child)
    return tuple(out)


@dataclass
class Scene:
    """Handles to what add_scene built."""

    plant: MultibodyPlant
    scene_graph: object
    robot: object            # ModelInstanceIndex
    vehicle: object
    actuated_joints: tuple   # joint names in the robot's actuator order
    render: RenderScene      # the render engines' own scene graph (diagram/render_scene.py)


def add_models(parser: Parser, plant: MultibodyPlant):
    """The vehicle and the robot, the pelvis welded to the seat: (vehicle, robot) instances.
    Every copy of the scene (the simulated plant, the planning scene of the feasibility check
    and the path planner, Drake DiffIK's in the benchmarks) is made with this."""
    (vehicle,) = parser.AddModels(str(MODELS_DIR / "vehicle.sdf"))
    (robot,) = parser.AddModels(str(MODELS_DIR / "robot.sdf"))
    plant.WeldFrames(plant.GetFrameByName("seat", vehicle), plant.GetFrameByName("pelvis", robot))
    return vehicle, robot


def add_scene(builder, config: Config) -> Scene:
    """Adds the discrete (SAP) plant and its scene graph, both models, welds, actuators with PD
    gains and the hand's collision filter, and the render scene (its VTK engine); returns the
    finalized plant."""
    plant_config = MultibodyPlantConfig(
        time_step=config.plant.time_step,
        discrete_contact_approximation="sap",
        contact_model=config.plant.contact_model,
    )
    plant, scene_graph = AddMultibodyPlant(plant_config, builder)
    vehicle, robot = add_models(Parser(plant), plant)

    names = []
    for joint_index in plant.GetJointIndices(robot):
        joint = plant.get_joint(joint_index)
        if not isinstance(joint, RevoluteJoint) or not plant.HasJointActuatorNamed(
                joint.name(), robot):
            continue      # welds, and the coupled finger (its <effort> is 0: no actuator)
        name = joint.name()
        if name not in config.gains.kp:
            raise ValueError(f"joint {name!r} has no PD gain in GainsConfig.kp "
                             f"(known: {sorted(config.gains.kp)})")
        # The SDF's <effort> limit already made an actuator for every actuated joint.
        actuator = plant.GetJointActuatorByName(name, robot)
        actuator.set_controller_gains(PdControllerGains(p=config.gains.kp[name],
                                                        d=config.gains.kd[name]))
        names.append(name)
    # The second finger follows the actuated one (SAP's coupler constraint): one command
    # closes both.
    hand = config.hand
    plant.AddCouplerConstraint(joint0=plant.GetJointByName(hand.follower, robot),
                               joint1=plant.GetJointByName(hand.joint, robot),
                               gear_ratio=1.0, offset=0.0)
    plant.Finalize()

    if config.reach.approach == "none":
        _filter_hand_controls(plant, scene_graph, robot, vehicle)
    return Scene(plant, scene_graph, robot, vehicle, tuple(names),
                 RenderScene(builder, plant, scene_graph))


def _filter_hand_controls(plant, scene_graph, robot, vehicle) -> None:
    """Approach "none" drives r_hand onto picked surface points, position only, as the 2013
    notes did (no orientation, no path planning): the hand and forearm then pass through the
    wheel rim and the shifter, and still collide with the dashboard, console, cabin and robot.
    With an approach the palm stops on the surface by contact, unfiltered."""
    hand, control = HAND_CONTROL_FILTER
    hand_geoms = GeometrySet()
    for body_name in hand:
        hand_geoms.Add(plant.GetCollisionGeometriesForBody(plant.GetBodyByName(body_name, robot)))
    controls = GeometrySet()
    for body_name in control:
        controls.Add(plant.GetCollisionGeometriesForBody(plant.GetBodyByName(body_name, vehicle)))
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(hand_geoms, controls))


def set_start_pose(plant: MultibodyPlant, plant_context, config: Config) -> None:
    for name, q in config.pose.joints.items():
        plant.GetJointByName(name).set_angle(plant_context, q)


def start_positions(scene: Scene, config: Config) -> np.ndarray:
    """The start pose in the robot's actuator order."""
    return np.array([config.pose.joints[n] for n in scene.actuated_joints])
