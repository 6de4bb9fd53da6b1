"""The plant and scene graph: the seated robot in the vehicle cabin, its PD gains, named frames,
the stereo cameras' render models, and the known positions of the scene's controls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    ClippingRange,
    CollisionFilterDeclaration,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    GeometrySet,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import JointActuatorIndex, PdControllerGains, RevoluteJoint
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer
from pydrake.systems.sensors import CameraInfo

from diagram.config import Config, StereoConfig
from diagram.types import CameraIntrinsics
from models import MODELS_DIR
from models import geometry as g

RENDERER = "vtk"
ROBOT_MODEL = "pickreach_robot"

# DESIGN.md frame name -> the plant frame that carries it.
NAMED_FRAMES = {
    "pelvis": "pelvis",
    "head": "head",
    "left_camera_optical_frame": "left_camera_optical_frame",
    "right_camera_optical_frame": "right_camera_optical_frame",
    "r_hand": "r_hand",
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


def add_scene(builder, config: Config) -> Scene:
    """Adds the discrete (SAP) plant, the scene graph with a VTK renderer, both models, welds,
    actuators with PD gains and the hand's collision filter; returns the finalized plant."""
    plant_config = MultibodyPlantConfig(
        time_step=config.plant.time_step,
        discrete_contact_approximation="sap",
        contact_model=config.plant.contact_model,
    )
    plant, scene_graph = AddMultibodyPlant(plant_config, builder)
    scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams()))
    parser = Parser(plant)
    (vehicle,) = parser.AddModels(str(MODELS_DIR / "vehicle.sdf"))
    (robot,) = parser.AddModels(str(MODELS_DIR / "robot.sdf"))
    plant.WeldFrames(plant.GetFrameByName("seat", vehicle), plant.GetFrameByName("pelvis", robot))

    names = []
    for joint_index in plant.GetJointIndices(robot):
        joint = plant.get_joint(joint_index)
        if not isinstance(joint, RevoluteJoint):
            continue
        name = joint.name()
        if name not in config.gains.kp:
            raise ValueError(f"joint {name!r} has no PD gain in GainsConfig.kp "
                             f"(known: {sorted(config.gains.kp)})")
        # The SDF's <effort> limit already made an actuator for every revolute joint.
        actuator = plant.GetJointActuatorByName(name, robot)
        actuator.set_controller_gains(PdControllerGains(p=config.gains.kp[name],
                                                        d=config.gains.kd[name]))
        names.append(name)
    plant.Finalize()

    # The palm is driven onto picked surface points (position only, as in the seed, with no
    # grasp or path planning), so the hand and forearm pass through the wheel rim and the
    # shifter; they do collide with the dashboard, the console, the cabin and the robot.
    hand_geoms = GeometrySet()
    for body_name in ("r_hand_link", "r_wrist", "r_larm"):
        hand_geoms.Add(plant.GetCollisionGeometriesForBody(plant.GetBodyByName(body_name, robot)))
    controls = GeometrySet()
    for body_name in ("steering_wheel", "shifter"):
        controls.Add(plant.GetCollisionGeometriesForBody(plant.GetBodyByName(body_name, vehicle)))
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(hand_geoms, controls))
    return Scene(plant, scene_graph, robot, vehicle, tuple(names))


def set_start_pose(plant: MultibodyPlant, plant_context, config: Config) -> None:
    for name, q in config.pose.joints.items():
        plant.GetJointByName(name).set_angle(plant_context, q)


def start_positions(scene: Scene, config: Config) -> np.ndarray:
    """The start pose in the robot's actuator order."""
    return np.array([config.pose.joints[n] for n in scene.actuated_joints])


def declare_scratch_plant_context(system: LeafSystem, plant: MultibodyPlant):
    """A cache entry holding a plant Context for scratch computations (Drake's idiom: scratch
    data lives in the system's Context, not in a Python member)."""
    return system.DeclareCacheEntry(
        description="scratch plant context",
        value_producer=ValueProducer(
            allocate=lambda: AbstractValue.Make(plant.CreateDefaultContext()),
            calc=lambda context, value: None),
        prerequisites_of_calc={system.nothing_ticket()})


def scratch_context(cache_entry, context):
    """The plant Context held in ``cache_entry`` of ``context`` (mutable scratch)."""
    return cache_entry.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()


class GravityFeedForward(LeafSystem):
    """Gravity torques of the robot's actuated joints, added to the PD actuation.

    .. pydrake_system::

        name: GravityFeedForward
        input_ports:
        - robot_state
        output_ports:
        - actuation
    """

    def __init__(self, *, plant: MultibodyPlant, robot) -> None:
        super().__init__()
        self._plant = plant
        self._robot = robot
        nu = plant.num_actuated_dofs(robot)
        # Gravity torque of each actuator's joint, in the robot's actuator order.
        self._v_rows = [plant.get_joint_actuator(JointActuatorIndex(int(i))).joint()
                        .velocity_start() for i in plant.GetJointActuatorIndices(robot)]
        self._state_port = self.DeclareVectorInputPort("robot_state",
                                                       plant.num_multibody_states())
        self._scratch = declare_scratch_plant_context(self, plant)
        self.DeclareVectorOutputPort("actuation", BasicVector(nu), self._calc,
                                     {self.input_port_ticket(self._state_port.get_index())})

    def _calc(self, context, output) -> None:
        plant_context = scratch_context(self._scratch, context)
        self._plant.SetPositionsAndVelocities(plant_context,
                                              self._state_port.Eval(context))
        tau_g = self._plant.CalcGravityGeneralizedForces(plant_context)
        output.SetFromVector(-tau_g[self._v_rows])


# ----------------------------------------------------------------------------------- cameras
def camera_intrinsics(stereo: StereoConfig) -> CameraIntrinsics:
    fx = (stereo.width / 2.0) / math.tan(math.radians(stereo.horizontal_fov_deg) / 2.0)
    return CameraIntrinsics(width=stereo.width, height=stereo.height, fx=fx, fy=fx,
                            cx=(stereo.width - 1) / 2.0, cy=(stereo.height - 1) / 2.0)


def render_cameras(stereo: StereoConfig) -> tuple[ColorRenderCamera, DepthRenderCamera]:
    k = camera_intrinsics(stereo)
    info = CameraInfo(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
    core = RenderCameraCore(RENDERER, info, ClippingRange(stereo.near, stereo.far),
                            RigidTransform())
    return (ColorRenderCamera(core, False),
            DepthRenderCamera(core, DepthRange(stereo.near * 1.01, stereo.far * 0.99)))


def camera_poses_in_head(plant: MultibodyPlant) -> tuple[RigidTransform, RigidTransform]:
    """X_HeadLeft, X_HeadRight: the optical frames in the head body's frame (fixed offsets)."""
    left = plant.GetFrameByName("left_camera_optical_frame")
    right = plant.GetFrameByName("right_camera_optical_frame")
    return left.GetFixedPoseInBodyFrame(), right.GetFixedPoseInBodyFrame()


# ----------------------------------------------------------------------------------- targets
def named_target_points() -> dict[str, tuple[np.ndarray, float]]:
    """Scene targets in the world frame: name -> (centre, radius of the surface around it).

    The visible surface point of a target is ``centre + radius·unit(camera − centre)``.
    """
    def rim(angle: float) -> np.ndarray:
        return np.array(g.wheel_point(angle))

    # The lowest rim point: the wheel frame's +x or -x, whichever the pitch turns down.
    bottom = 0.0 if math.sin(g.WHEEL_PITCH) > 0 else math.pi
    pelvis_z = g.SEAT_TOP_Z + g.PELVIS_ON_SEAT[2]
    thigh_x, thigh_y, thigh_z = g.THIGH_CENTER
    return {
        "shifter_handle": (np.asarray(g.shifter_handle_center()), g.SHIFTER_HANDLE_RADIUS),
        "steering_wheel": (rim(-math.pi / 2), g.WHEEL_TUBE_RADIUS),    # right side of the rim
        "steering_wheel_bottom": (rim(bottom), g.WHEEL_TUBE_RADIUS),
        "steering_wheel_right_low": (rim(-math.pi / 2 + 0.6), g.WHEEL_TUBE_RADIUS),
        # The hub's face towards the driver is half its length from the centre.
        "steering_wheel_hub": (np.asarray(g.WHEEL_CENTER, float), g.WHEEL_HUB_LENGTH / 2),
        # On the dashboard's face, half-way up, right of the wheel.
        "dashboard": (np.array([g.DASH_FACE_X, -0.30, (g.DASH_BOTTOM_Z + g.DASH_TOP_Z) / 2]),
                      0.0),
        # On the right thigh's top face, 3 cm behind its front end.
        "right_knee": (np.array([g.PELVIS_ON_SEAT[0] + thigh_x + g.THIGH_SIZE[0] / 2 - 0.03,
                                 g.PELVIS_ON_SEAT[1] - thigh_y,
                                 pelvis_z + thigh_z + g.THIGH_SIZE[2] / 2]), 0.0),
    }


def visible_surface_point(name: str, p_W_camera: np.ndarray) -> np.ndarray:
    targets = named_target_points()
    if name not in targets:
        raise ValueError(f"unknown target {name!r}; known: {sorted(targets)}")
    centre, radius = targets[name]
    d = np.asarray(p_W_camera, float) - centre
    return centre + radius * d / np.linalg.norm(d)


def project_to_pixel(X_WC: RigidTransform, p_W, intrinsics: CameraIntrinsics
                     ) -> tuple[float, float, float]:
    """(u, v, z) of a world point in a camera at X_WC (u column, v row, z depth)."""
    p_C = X_WC.inverse().multiply(np.asarray(p_W, float))
    k = intrinsics
    return k.fx * p_C[0] / p_C[2] + k.cx, k.fy * p_C[1] / p_C[2] + k.cy, float(p_C[2])


def ground_truth(scene_graph, context, stereo: StereoConfig, X_WC: RigidTransform
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Drake's depth (m, inf where nothing) and label images of a camera at world pose X_WC,
    with the stereo camera's intrinsics: the truth stereo is measured against."""
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    color, depth = render_cameras(stereo)
    world = scene_graph.world_frame_id()
    z = np.array(query.RenderDepthImage(depth, world, X_WC).data)[:, :, 0]
    labels = np.array(query.RenderLabelImage(color, world, X_WC).data)[:, :, 0]
    return z, labels


def pixel_points(z: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) points of a depth image in its optical frame."""
    k = intrinsics
    v, u = np.mgrid[0:k.height, 0:k.width]
    return np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=2)
