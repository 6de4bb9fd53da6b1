"""build_diagram(config): the whole pickreach diagram, wired as docs/architecture.md draws it."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from pydrake.geometry import (
    Meshcat,
    MeshcatParams,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Role,
)
from pydrake.lcm import DrakeLcm
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from diagram.cameras import (
    add_stereo_renderer,
    camera_intrinsics,
    camera_poses_in_head,
    render_cameras,
)
from diagram.click_queue import ClickQueue
from diagram.config import Config, MeshcatConfig
from diagram.page_publisher import PagePublisher
from diagram.reach.collision_terms import ARM_BODIES, HAND_PARTS
from diagram.reach.controller import ReachController
from diagram.reach.intake import TOUCH_RADIUS
from diagram.scene import (
    FRAME_TREE,
    Scene,
    add_scene,
    set_start_pose,
    start_positions,
    welded_edges,
)
from diagram.systems.click_selector import ClickToPointSelector
from diagram.systems.cloud_visualizer import CloudVisualizer, cloud_stride_for
from diagram.systems.command_router import CommandRouter
from diagram.systems.contact_monitor import ContactMonitor
from diagram.systems.feasibility import FeasibilityWorker, PregraspFeasibility
from diagram.systems.frame_gate import FrameGate, WallClock
from diagram.systems.gravity_feedforward import GravityFeedForward
from diagram.systems.hand_controller import HandController
from diagram.systems.joint_command import JointCommand
from diagram.systems.lcm_bridge import add_lcm
from diagram.systems.markers import MeshcatMarkers
from diagram.systems.path_planner import ArmPathPlanner
from diagram.systems.preview_check import PreviewCheck
from diagram.systems.recorder import add_recording
from diagram.systems.stereo_depth import StereoDepthRenderer
from diagram.systems.transform_store import StampedTransformStore
from diagram.types import OperatorCommand


@dataclass
class BuiltDiagram:
    """The diagram and named handles to its parts."""

    diagram: Diagram
    scene: Scene
    config: Config
    systems: dict = field(default_factory=dict)   # dotted name -> system
    meshcat: Meshcat | None = None
    click_queue: ClickQueue | None = None
    lcm: DrakeLcm | None = None             # config.lcm.enabled: the LCM the diagram uses

    @property
    def plant(self):
        return self.scene.plant

    @property
    def scene_graph(self):
        return self.scene.scene_graph

    @property
    def render_scene_graph(self):
        """The scene graph the cameras render (diagram/render_scene.py)."""
        return self.scene.render.scene_graph

    def create_context(self):
        """A root Context with the robot in its start pose."""
        context = self.diagram.CreateDefaultContext()
        set_start_pose(self.plant, self.plant.GetMyMutableContextFromRoot(context), self.config)
        return context

    def subcontext(self, name: str, root_context):
        return self.systems[name].GetMyContextFromRoot(root_context)

    def close(self) -> None:
        """Ends the worker threads and processes (the stereo matcher's, real-time mode's
        feasibility checker): the diagram cannot step after."""
        for name in ("stereo", "reach"):
            system = self.systems.get(name)
            if system is not None:
                system.close()


class _DropDiffuseMapNotice(logging.Filter):
    """Drake says once that illustration ignores ``drake:diffuse_map``: by design here, as the
    textures are for the cameras (Meshcat draws primitives untextured). Every other Drake
    message still gets through."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "diffuse_map" not in record.getMessage()


def _quiet_drake_texture_warning() -> None:
    logger = logging.getLogger("drake")
    if not any(isinstance(f, _DropDiffuseMapNotice) for f in logger.filters):
        logger.addFilter(_DropDiffuseMapNotice())


def start_meshcat(config: MeshcatConfig) -> Meshcat:
    """A Meshcat server listening on ``config.host`` (default 127.0.0.1 only, the address the
    pick page is printed with), on ``config.port`` (None: the first free port from 7000; 0:
    any free port)."""
    params = MeshcatParams()
    params.host = config.host
    if config.port is not None:
        params.port = config.port
    return Meshcat(params)


def build_diagram(config: Config | None = None, *, meshcat: Meshcat | None = None,
                  click_queue: ClickQueue | None = None, pipelined_stereo: bool = False,
                  scheduled_clicks=(), wall_clock: WallClock | None = None,
                  lcm: DrakeLcm | None = None, page=None) -> BuiltDiagram:
    """Builds the plant, the stereo renderer, the transform store, the click selector and the
    Jacobian-transpose integrator (each as ``config`` enables), wired together.

    ``meshcat``: draw into this Meshcat (None with config.meshcat.enabled starts one).
    ``click_queue``: where the pick page's clicks arrive (None makes one).
    ``scheduled_clicks``: (time, Click) pairs the selector resolves when due (tests, scripts).
    ``wall_clock``: real-time mode (diagram/systems/frame_gate.py): a FrameGate reads this
    clock and the stereo system drops captures while the simulation is behind it or still
    matching. None (the default) is deterministic: no frame is dropped.
    ``lcm``: with config.lcm.enabled, the DrakeLcm to publish and subscribe on (None makes one
    on config.lcm.url; diagram/systems/lcm_bridge.py).
    ``page``: the pick page's server (a PickServer): a PagePublisher ("page") hands it the
    frames, picks and status (diagram/page_publisher.py).
    """
    config = config or Config()
    _quiet_drake_texture_warning()
    builder = DiagramBuilder()
    scene = add_scene(builder, config)
    systems: dict = {"plant": scene.plant, "scene_graph": scene.scene_graph}
    _add_joint_commands(builder, config, scene, systems)
    _add_transforms(builder, config, scene, systems)
    if config.with_stereo:
        _add_stereo(builder, config, scene, systems, pipelined_stereo, wall_clock)
    if click_queue is None:
        click_queue = ClickQueue()
    if "stereo" in systems and config.with_selector:
        _add_selector(builder, config, systems, click_queue, scheduled_clicks)
    if config.with_reach:
        add_reach(builder, config, scene, systems, wall_clock)
        _add_hand_and_monitor(builder, config, scene, systems)

    if meshcat is None and config.meshcat.enabled:
        meshcat = start_meshcat(config.meshcat)
    if meshcat is not None:
        _add_meshcat(builder, config, scene, systems, meshcat)
    if config.lcm.enabled:
        lcm = add_lcm(builder, config, scene, systems, click_queue=click_queue, lcm=lcm)
    if page is not None:
        systems["page"] = PagePublisher.AddToBuilder(builder, sink=page, systems=systems,
                                                     config=config)

    add_recording(builder, config, systems)      # config.recording: MCAP, live Foxglove
    diagram = builder.Build()
    diagram.set_name("pickreach")
    return BuiltDiagram(diagram=diagram, scene=scene, config=config, systems=systems,
                        meshcat=meshcat, click_queue=click_queue,
                        lcm=lcm if config.lcm.enabled else None)


def _add_joint_commands(builder, config: Config, scene: Scene, systems: dict) -> None:
    """Joint commands: start pose, neck scan, and the arm and hand controllers' commands (Drake
    primitives; the inputs exist, and are connected below, exactly when with_reach); the
    actuation: gravity feed-forward or zero."""
    plant = scene.plant
    mux = builder.AddNamedSystem("joint_command", JointCommand(
        joint_names=scene.actuated_joints, q_start=start_positions(scene, config),
        arm_joints=config.reach.joints if config.with_reach else (),
        hand_joints=(config.hand.joint,) if config.with_reach else (),
        neck_scan=config.neck_scan))
    builder.Connect(mux.desired_state_output_port(), plant.get_desired_state_input_port(
        scene.robot))
    systems["joint_command"] = mux
    if config.plant.gravity_feedforward:
        gff = builder.AddNamedSystem("gravity_feedforward",
                                     GravityFeedForward(plant=plant, robot=scene.robot))
        builder.Connect(plant.get_state_output_port(), gff.get_input_port(0))
        builder.Connect(gff.get_output_port(0), plant.get_actuation_input_port(scene.robot))
        systems["gravity_feedforward"] = gff
    else:
        zero = builder.AddNamedSystem("zero_actuation", ConstantVectorSource(
            [0.0] * plant.num_actuated_dofs(scene.robot)))
        builder.Connect(zero.get_output_port(), plant.get_actuation_input_port(scene.robot))


def _add_transforms(builder, config: Config, scene: Scene, systems: dict) -> None:
    """Stamped transforms of the named frames."""
    plant = scene.plant
    store = builder.AddNamedSystem("transforms", StampedTransformStore(
        plant=plant, tree=FRAME_TREE, period=config.transforms.period,
        cache_duration=config.transforms.cache_duration, static=welded_edges(plant)))
    builder.Connect(plant.get_state_output_port(), store.robot_state_input_port())
    systems["transforms"] = store


def _add_stereo(builder, config: Config, scene: Scene, systems: dict, pipelined: bool,
                wall_clock: WallClock | None) -> None:
    """The stereo renderer (and, in real-time mode, its frame gate)."""
    plant = scene.plant
    add_stereo_renderer(scene.render.scene_graph, config.stereo)
    color_camera, _ = render_cameras(config.stereo)
    X_HL, X_HR = camera_poses_in_head(plant)
    stereo = builder.AddNamedSystem("stereo", StereoDepthRenderer(
        plant=plant, config=config.stereo, intrinsics=camera_intrinsics(config.stereo),
        color_camera=color_camera, X_HeadLeft=X_HL, X_HeadRight=X_HR,
        cloud_stride=_cloud_stride(config), pipelined=pipelined,
        frame_id=scene.render.frame_id))
    builder.Connect(scene.render.scene_graph.get_query_output_port(),
                    stereo.query_object_input_port())
    systems["stereo"] = stereo
    if wall_clock is not None:
        gate = FrameGate.AddToBuilder(builder, clock=wall_clock, name="stereo.frame_gate")
        builder.Connect(gate.frame_gate_output_port(), stereo.frame_gate_input_port())
        systems["stereo.frame_gate"] = gate


def _add_selector(builder, config: Config, systems: dict, click_queue: ClickQueue,
                  scheduled_clicks) -> None:
    # Operator commands take the clicks' door; the router passes them on to the reach and
    # the hand.
    systems["commands"] = builder.AddNamedSystem("commands", CommandRouter(
        period=config.selector.period, click_queue=click_queue,
        scheduled_commands=[tc for tc in scheduled_clicks
                            if isinstance(tc[1], OperatorCommand)]))
    selector = builder.AddNamedSystem("selector", ClickToPointSelector(
        config=config.selector, click_queue=click_queue,
        scheduled_clicks=[tc for tc in scheduled_clicks
                          if not isinstance(tc[1], OperatorCommand)],
        block_size=config.stereo.block_size, standoff=config.reach.standoff,
        grasp=config.grasp))
    builder.Connect(systems["stereo"].point_cloud_output_port(),
                    selector.point_cloud_input_port())
    builder.Connect(systems["transforms"].transforms_output_port(),
                    selector.transforms_input_port())
    systems["selector"] = selector


def add_reach(builder, config: Config, scene: Scene, systems: dict,
              wall_clock: WallClock | None) -> None:
    """The reach (its plan-before-execute check, path planner and, in real-time mode with
    check_in_worker, the check's worker process) and the preview's check, wired to the plant,
    the transform store, the arm's joint command and the selector."""
    plant, store, query = scene.plant, systems["transforms"], scene.scene_graph
    feasibility = (PregraspFeasibility(config=config, arm_joints=config.reach.joints,
                                       hand_parts=HAND_PARTS)
                   if config.reach.feasibility_check else None)
    planner = (ArmPathPlanner(arm_joints=config.reach.joints, arm_bodies=ARM_BODIES,
                              hand_parts=HAND_PARTS, clearance=config.reach.path_clearance,
                              max_checks=config.reach.path_max_checks)
               if config.reach.path_planning and feasibility is not None else None)
    # Real-time mode, check_in_worker: the checks run in a process of their own (the
    # simulation goes on meanwhile).
    worker = (FeasibilityWorker(config=config, arm_joints=config.reach.joints,
                                hand_parts=HAND_PARTS)
              if feasibility is not None and wall_clock is not None
              and config.reach.check_in_worker else None)
    reach = builder.AddNamedSystem("reach", ReachController(
        plant=plant, config=config.reach, feasibility=feasibility, planner=planner,
        worker=worker))
    builder.Connect(store.transforms_output_port(), reach.transforms_input_port())
    builder.Connect(plant.get_state_output_port(), reach.robot_state_input_port())
    builder.Connect(plant.get_contact_results_output_port(), reach.contact_results_input_port())
    builder.Connect(query.get_query_output_port(), reach.query_object_input_port())
    builder.Connect(reach.desired_state_output_port(),
                    systems["joint_command"].arm_desired_state_input_port())
    systems["reach"] = reach
    systems["reach.intake"], systems["reach.integrator"] = reach.intake, reach.integrator
    selector = systems.get("selector")
    if selector is None:
        return
    builder.Connect(selector.approach_target_output_port(), reach.goal_input_port())
    builder.Connect(systems["commands"].operator_command_output_port(),
                    reach.operator_command_input_port())
    # The preview's verdict: the reach's intake and the same feasibility check.
    preview = builder.AddNamedSystem("preview_check", PreviewCheck(
        plant=plant, config=config.reach, feasibility=feasibility,
        period=config.selector.period, touch_radius=TOUCH_RADIUS,
        robot_bodies=plant.GetBodyIndices(scene.robot)))
    builder.Connect(selector.preview_target_output_port(), preview.preview_target_input_port())
    builder.Connect(store.transforms_output_port(), preview.transforms_input_port())
    builder.Connect(plant.get_state_output_port(), preview.robot_state_input_port())
    builder.Connect(query.get_query_output_port(), preview.query_object_input_port())
    systems["preview_check"] = preview


def _add_hand_and_monitor(builder, config: Config, scene: Scene, systems: dict) -> None:
    """The hand (it closes once a grasp's palm touches, and opens on command or for a new
    goal) and the contact monitor, both reading the reach's status."""
    plant, reach = scene.plant, systems["reach"]
    hand = builder.AddNamedSystem("hand", HandController(plant=plant, config=config.hand))
    builder.Connect(plant.get_state_output_port(), hand.robot_state_input_port())
    builder.Connect(plant.get_contact_results_output_port(), hand.contact_results_input_port())
    builder.Connect(reach.status_output_port(), hand.reach_status_input_port())
    builder.Connect(hand.desired_state_output_port(),
                    systems["joint_command"].hand_desired_state_input_port())
    builder.Connect(hand.status_output_port(), reach.hand_status_input_port())
    if "selector" in systems:
        builder.Connect(systems["commands"].operator_command_output_port(),
                        hand.operator_command_input_port())
    systems["hand"] = hand
    monitor = builder.AddNamedSystem("contact_monitor", ContactMonitor(
        plant=plant, arm_bodies=ARM_BODIES, robot=scene.robot))
    builder.Connect(plant.get_contact_results_output_port(),
                    monitor.contact_results_input_port())
    builder.Connect(reach.status_output_port(), monitor.reach_status_input_port())
    systems["contact_monitor"] = monitor


def _cloud_stride(config: Config) -> int:
    """The Meshcat cloud's stride for the stereo resolution (MeshcatConfig)."""
    return cloud_stride_for(config.stereo.width, config.stereo.height,
                            config.meshcat.cloud_stride, config.meshcat.cloud_max_points)


def _add_meshcat(builder, config: Config, scene: Scene, systems: dict, meshcat: Meshcat) -> None:
    params = MeshcatVisualizerParams(role=Role.kIllustration,
                                     publish_period=config.meshcat.publish_period)
    systems["meshcat_visualizer"] = MeshcatVisualizer.AddToBuilder(
        builder, scene.scene_graph, meshcat, params)
    stereo = systems.get("stereo")
    if stereo is not None:
        cloud_viz = builder.AddNamedSystem("stereo.cloud_visualizer", CloudVisualizer(
            meshcat=meshcat, path=config.meshcat.cloud_path, period=config.meshcat.cloud_period,
            point_size=0.004, stride=_cloud_stride(config)))
        builder.Connect(stereo.point_cloud_output_port(), cloud_viz.point_cloud_input_port())
        builder.Connect(stereo.camera_pose_output_port(), cloud_viz.camera_pose_input_port())
        systems["stereo.cloud_visualizer"] = cloud_viz
    markers = builder.AddNamedSystem("markers", MeshcatMarkers(
        meshcat=meshcat, plant=scene.plant, publish_period=config.meshcat.publish_period,
        scene_graph=scene.scene_graph))
    builder.Connect(scene.plant.get_state_output_port(), markers.robot_state_input_port())
    builder.Connect(systems["transforms"].transforms_output_port(),
                    markers.transforms_input_port())
    if "selector" in systems:
        builder.Connect(systems["selector"].picked_point_output_port(),
                        markers.picked_point_input_port())
        builder.Connect(systems["selector"].approach_target_output_port(),
                        markers.approach_target_input_port())
    if "reach" in systems:
        builder.Connect(systems["reach"].status_output_port(), markers.reach_status_input_port())
    systems["markers"] = markers
