"""Draws the stereo cloud in Meshcat at its capture pose, and tells the viewer its stamp."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat
from pydrake.math import RigidTransform
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.systems.stereo_frame import LEFT_FRAME
from diagram.types import CameraIntrinsics, Header, OrganizedCloud

STAMP_PROPERTY = "userData"
"""The three.js property (of the drawn ``THREE.Points``, Meshcat path ``<path>/<object>``) that
holds the drawn cloud's capture stamp; three.js keeps ``userData`` for applications' data."""


def cloud_stride_for(width: int, height: int, min_stride: int, max_points: int) -> int:
    """The smallest stride >= ``min_stride`` that draws at most ``max_points`` pixels of a
    width x height cloud (MeshcatConfig.cloud_stride, cloud_max_points): 3 at 640x360, 5 at
    1024x544, 9 at 2048x1088 with the defaults."""
    if not (min_stride >= 1 and max_points >= 1):
        raise ValueError(f"min_stride={min_stride!r} and max_points={max_points!r} must be >= 1")
    stride = int(min_stride)
    while -(-width // stride) * -(-height // stride) > max_points:
        stride += 1
    return stride


def draw_cloud(meshcat: Meshcat, path: str, cloud: OrganizedCloud, X_WC: RigidTransform, *,
               point_size: float, stride: int) -> int:
    """Draws every ``stride``-th pixel's valid point of ``cloud`` (in its camera frame) at
    ``path``, placed at the camera pose ``X_WC``, and sets the drawn points' STAMP_PROPERTY to
    the cloud's stamp. Returns the number of points drawn.

    Meshcat sends the three commands in order on each viewer's websocket (and replays them in
    that order to a viewer that connects later), so a viewer never holds the new points with
    the old stamp: until the stamp arrives, the new points have none.
    """
    xyz = cloud.xyz[::stride, ::stride].reshape(-1, 3)
    rgb = cloud.rgb[::stride, ::stride].reshape(-1, 3)
    keep = np.isfinite(xyz[:, 2])
    points = PointCloud(int(keep.sum()), Fields(BaseField.kXYZs | BaseField.kRGBs))
    points.mutable_xyzs()[:] = xyz[keep].T
    points.mutable_rgbs()[:] = rgb[keep].T
    meshcat.SetTransform(path, X_WC)
    meshcat.SetObject(path, points, point_size=point_size)
    meshcat.SetProperty(f"{path}/<object>", STAMP_PROPERTY, float(cloud.header.stamp))
    return points.size()


class CloudVisualizer(LeafSystem):
    """Draws the newest stereo cloud in Meshcat, at the camera pose of its capture, with its
    capture stamp on the drawn object, so that a 3-D pick can name the cloud it was made in.

    .. pydrake_system::

        name: CloudVisualizer
        input_ports:
        - point_cloud
        - camera_pose

    ``point_cloud`` is the stereo system's OrganizedCloud (points in its camera frame, NaN where
    stereo failed) and ``camera_pose`` that camera's world pose at the capture (the stereo
    system's ``X_WC``). Every ``period`` seconds a discrete update looks at the input's stamp;
    if it differs from the stamp recorded (the Context's one discrete state element, NaN
    before the first) it records the new one: that cloud is to be drawn. Discrete updates see
    the stereo system's unrestricted update of the same time, so a new frame is recorded at
    once. A per-step publish event draws (``draw_cloud``) when the recorded stamp is not the
    one Meshcat holds and the input still carries that very cloud (at one time Drake publishes
    before it updates: the publish at the end of the next step sees the input the update saw);
    it does nothing otherwise. Clouds with a negative stamp (no capture yet) are not drawn.
    """

    def __init__(self, *, meshcat: Meshcat, path: str, period: float, point_size: float,
                 stride: int) -> None:
        super().__init__()
        if not (period > 0 and point_size > 0):
            raise ValueError(f"period={period!r} and point_size={point_size!r} must be positive")
        if not (isinstance(stride, int) and stride >= 1):
            raise ValueError(f"stride={stride!r} must be an integer >= 1")
        if not path.startswith("/"):
            raise ValueError(f"path={path!r} must be an absolute Meshcat path like "
                             f"'/drake/stereo_cloud'")
        self._meshcat = meshcat
        self._path = path
        self._point_size = float(point_size)
        self._stride = stride
        empty = CameraIntrinsics(width=1, height=1, fx=1.0, fy=1.0, cx=0.0, cy=0.0)
        self._cloud_port = self.DeclareAbstractInputPort("point_cloud", AbstractValue.Make(
            OrganizedCloud(Header(-1.0, LEFT_FRAME), np.full((1, 1, 3), np.nan, np.float32),
                           np.zeros((1, 1, 3), np.uint8), empty)))
        self._pose_port = self.DeclareAbstractInputPort("camera_pose",
                                                        AbstractValue.Make(RigidTransform()))
        self._drawn = self.DeclareDiscreteState([math.nan])
        # The stamp of the cloud Meshcat holds from this system: Meshcat's state, not the
        # Context's (changed only by the draw that sends it).
        self._in_meshcat = math.nan
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._note_if_new)
        self.DeclarePerStepPublishEvent(self._draw_if_noted)

    def point_cloud_input_port(self):
        return self._cloud_port

    def camera_pose_input_port(self):
        return self._pose_port

    @property
    def path(self) -> str:
        return self._path

    def drawn_stamp(self, context) -> float:
        """The stamp of the newest cloud recorded to draw (NaN before the first); the publish at
        the end of the step that recorded it draws it."""
        return float(context.get_discrete_state(self._drawn).GetAtIndex(0))

    def _note_if_new(self, context, discrete_state) -> EventStatus:
        stamp = float(self._cloud_port.Eval(context).header.stamp)
        if stamp < 0 or stamp == self.drawn_stamp(context):
            return EventStatus.DidNothing()
        discrete_state.get_mutable_vector(self._drawn).SetAtIndex(0, stamp)
        return EventStatus.Succeeded()

    def _draw_if_noted(self, context) -> EventStatus:
        stamp = self.drawn_stamp(context)
        if math.isnan(stamp) or stamp == self._in_meshcat:
            return EventStatus.DidNothing()
        cloud: OrganizedCloud = self._cloud_port.Eval(context)
        if float(cloud.header.stamp) != stamp:      # the input moved on: the next update
            return EventStatus.DidNothing()          # records the newer cloud
        draw_cloud(self._meshcat, self._path, cloud, self._pose_port.Eval(context),
                   point_size=self._point_size, stride=self._stride)
        self._in_meshcat = stamp
        return EventStatus.Succeeded()
