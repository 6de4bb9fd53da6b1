"""Ground truth for tests, benchmarks and the scripted report: the scene's named targets and
their visible surface points, and Drake's depth and label renders of a camera pose."""

from __future__ import annotations

import math

import numpy as np
from pydrake.math import RigidTransform

from diagram.cameras import render_cameras
from diagram.config import StereoConfig
from models import geometry as g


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
        # On the dashboard's face, right of the wheel and of the shifter, where the camera sees
        # it past the arm's start pose.
        "dashboard": (np.array([g.DASH_FACE_X, -0.28, 0.86]),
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


def visible_surface_normal(name: str, p_W_camera: np.ndarray) -> np.ndarray:
    """The true unit surface normal (world frame, towards the camera side) at the visible
    surface point of a named target: the flat faces' normals, the hub's face along the
    wheel's axis, and for the round ones (ball, rim tube) the direction from the centre to the
    camera, which is the normal at the visible point."""
    if name == "dashboard":
        return np.array([-1.0, 0.0, 0.0])
    if name == "right_knee":
        return np.array([0.0, 0.0, 1.0])
    centre, _ = named_target_points()[name]
    d = np.asarray(p_W_camera, float) - centre
    if name == "steering_wheel_hub":
        axis = np.array(g.wheel_axis())
        return axis if axis @ d > 0 else -axis
    if name.startswith("steering_wheel"):
        # On the rim's tube the normal is perpendicular to the rim's tangent there.
        axis = np.array(g.wheel_axis())
        radial = centre - np.asarray(g.WHEEL_CENTER, float)
        tangent = np.cross(axis, radial)
        tangent /= np.linalg.norm(tangent)
        d = d - (d @ tangent) * tangent
    return d / np.linalg.norm(d)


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
