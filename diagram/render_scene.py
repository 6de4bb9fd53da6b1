"""The render scene: a SceneGraph of its own holding a copy of the plant's perception geometry
and the render engines, posed from the plant's body poses only when something renders.

Why not the plant's SceneGraph: a render engine registered there has every pose pushed to it
at each plant step (SceneGraph's pose update feeds the proximity engine and every render engine
at once), 500 times a simulated second, while the cameras render 10 times. In a reach without
cameras (benchmarks/reach_rig.py, py-spy --native) that pose update was 27% of
Simulator.AdvanceTo, most of it RenderEngineVtk's; with the engine here, 7%. Here the poses are
an output port that only a render (or a pose query of this scene) evaluates.

Geometry ids and frame ids are this scene's own: ``frame_id(body)`` gives a body's frame here.
Render labels are copied with the perception properties (Drake labels a body's geometry with
its BodyIndex), so label images read as before.
"""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    MakeRenderEngineVtk,
    PerceptionProperties,
    RenderEngineVtkParams,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import LeafSystem

RENDERER = "vtk"     # the engine every scene has (the ground-truth depth renders use it)


class RenderPoses(LeafSystem):
    """The plant's body poses as the render scene's frame poses (computed when asked)."""

    def __init__(self, frames: dict[BodyIndex, object]) -> None:
        super().__init__()
        self._frames = tuple((int(b), f) for b, f in frames.items())
        self._body_poses = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareAbstractOutputPort(
            "geometry_pose", lambda: AbstractValue.Make(FramePoseVector()), self._calc,
            prerequisites_of_calc={self._body_poses.ticket()})

    def body_poses_input_port(self):
        return self._body_poses

    def _calc(self, context, output) -> None:
        poses = self._body_poses.Eval(context)
        vector = output.get_mutable_value()
        vector.clear()
        for body, frame in self._frames:
            vector.set_value(frame, poses[body])


class RenderScene:
    """The render SceneGraph (``scene_graph``), its VTK engine, and the body -> frame map."""

    def __init__(self, builder, plant, plant_scene_graph) -> None:
        self.scene_graph = builder.AddNamedSystem("render_scene", SceneGraph())
        self.scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams()))
        source = self.scene_graph.RegisterSource("plant_perception")
        inspector = plant_scene_graph.model_inspector()
        world = inspector.world_frame_id()
        self._frames: dict[BodyIndex, object] = {}       # every body's but the world's
        for index in range(1, plant.num_bodies()):
            body = plant.get_body(BodyIndex(index))
            if plant.GetBodyFrameIdIfExists(body.index()) is not None:
                self._frames[body.index()] = self.scene_graph.RegisterFrame(
                    source, GeometryFrame(str(body.scoped_name())))
        for geometry in inspector.GetAllGeometryIds(Role.kPerception):
            instance = GeometryInstance(inspector.GetPoseInFrame(geometry),
                                        inspector.GetShape(geometry), inspector.GetName(geometry))
            instance.set_perception_properties(
                PerceptionProperties(inspector.GetPerceptionProperties(geometry)))
            frame = inspector.GetFrameId(geometry)
            if frame == world:
                self.scene_graph.RegisterAnchoredGeometry(source, instance)
                continue
            body = plant.GetBodyFromFrameId(frame).index()
            self.scene_graph.RegisterGeometry(source, self._frames[body], instance)
        poses = builder.AddNamedSystem("render_scene.poses", RenderPoses(self._frames))
        builder.Connect(plant.get_body_poses_output_port(), poses.body_poses_input_port())
        builder.Connect(poses.get_output_port(), self.scene_graph.get_source_pose_port(source))

    def frame_id(self, body_index: BodyIndex):
        """The frame of the plant's body ``body_index`` in this scene."""
        return self._frames[BodyIndex(int(body_index))]

