"""The stereo head's cameras: pinhole intrinsics, Drake render cameras, the optical frames'
poses in the head, and projection between the world and pixels."""

from __future__ import annotations

import math
import os

import numpy as np
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineGl,
    RenderCameraCore,
    RenderEngineGlParams,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.sensors import CameraInfo

from diagram.config import StereoConfig
from diagram.render_scene import RENDERER
from diagram.types import CameraIntrinsics


def camera_intrinsics(stereo: StereoConfig) -> CameraIntrinsics:
    fx = (stereo.width / 2.0) / math.tan(math.radians(stereo.horizontal_fov_deg) / 2.0)
    return CameraIntrinsics(width=stereo.width, height=stereo.height, fx=fx, fy=fx,
                            cx=(stereo.width - 1) / 2.0, cy=(stereo.height - 1) / 2.0)


RENDERERS = ("vtk", "gl")
"""The stereo cameras' render engines: "vtk" (RenderEngineVtk, the scene's own, headless) or
"gl" (RenderEngineGl: it needs an X display, e.g. Xvfb; on this machine's software GL it is
faster for depth images only, benchmarks/bench_stereo.py table 2b)."""


def default_renderer() -> str:
    """"gl" where there is an X display ($DISPLAY set), else "vtk"."""
    return "gl" if os.environ.get("DISPLAY") else "vtk"


def add_stereo_renderer(scene_graph, stereo: StereoConfig) -> str:
    """Adds the render engine ``stereo.renderer`` names to ``scene_graph`` unless the scene has
    it already (VTK, which the ground-truth depth renders use); returns its name. The engine
    takes every perception geometry registered so far."""
    name = stereo.renderer
    if name not in RENDERERS:
        raise ValueError(f"renderer={name!r} must be one of {RENDERERS}")
    if name == "gl" and not scene_graph.HasRenderer(name):
        if not os.environ.get("DISPLAY"):
            raise ValueError("renderer='gl' needs an X display and $DISPLAY is not set: run "
                             "under Xvfb (e.g. `xvfb-run -a python -m examples.hmi_reach "
                             "--renderer gl`) or use renderer='vtk'")
        scene_graph.AddRenderer(name, MakeRenderEngineGl(RenderEngineGlParams()))
    return name


def render_cameras(stereo: StereoConfig) -> tuple[ColorRenderCamera, DepthRenderCamera]:
    """The colour and depth (ground truth) cameras, both on ``stereo.renderer``'s engine: in a
    process where RenderEngineGl has rendered, VTK's depth images come out upside down (seen
    with Drake 1.51 under Xvfb), while GL's own depth agrees with VTK's elsewhere to 1e-7 m."""
    k = camera_intrinsics(stereo)
    info = CameraInfo(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
    core = RenderCameraCore(stereo.renderer or RENDERER, info,
                            ClippingRange(stereo.near, stereo.far), RigidTransform())
    return (ColorRenderCamera(core, False),
            DepthRenderCamera(core, DepthRange(stereo.near * 1.01, stereo.far * 0.99)))


def camera_poses_in_head(plant: MultibodyPlant) -> tuple[RigidTransform, RigidTransform]:
    """X_HeadLeft, X_HeadRight: the optical frames in the head body's frame (fixed offsets)."""
    left = plant.GetFrameByName("left_camera_optical_frame")
    right = plant.GetFrameByName("right_camera_optical_frame")
    return left.GetFixedPoseInBodyFrame(), right.GetFixedPoseInBodyFrame()


def project_to_pixel(X_WC: RigidTransform, p_W, intrinsics: CameraIntrinsics
                     ) -> tuple[float, float, float]:
    """(u, v, z) of a world point in a camera at X_WC (u column, v row, z depth)."""
    p_C = X_WC.inverse().multiply(np.asarray(p_W, float))
    k = intrinsics
    return k.fx * p_C[0] / p_C[2] + k.cx, k.fy * p_C[1] / p_C[2] + k.cy, float(p_C[2])


def pixel_points(z: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) points of a depth image in its optical frame."""
    k = intrinsics
    v, u = np.mgrid[0:k.height, 0:k.width]
    return np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=2)
