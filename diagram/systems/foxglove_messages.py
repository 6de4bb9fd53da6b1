"""The diagram's data as Foxglove messages (``foxglove.messages``, the SDK's protobuf types) and
JSON documents: pure functions, no Drake system, so each conversion is testable alone.

Stamps are simulated seconds; a Foxglove ``Timestamp`` and an MCAP log time carry them as
nanoseconds (``nanoseconds``), so a recording's timeline is the simulation's.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from foxglove import messages as fm
from pydrake.math import RigidTransform, RotationMatrix

from diagram.systems.cloud_visualizer import cloud_stride_for
from diagram.types import CameraIntrinsics, OrganizedCloud

IMAGE_FORMATS = ("jpeg", "png")
# /stereo/points: x, y, z float32 then red, green, blue, alpha uint8 (Foxglove's "rgba-fields"
# colour mode reads those four fields by name).
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                        ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
# Okabe and Ito's colour-blind-safe set, as the Meshcat markers use it.
BLUISH_GREEN = (0.0, 0.62, 0.45)
VERMILLION = (0.84, 0.37, 0.0)
SKY_BLUE = (0.34, 0.71, 0.91)


def nanoseconds(t: float) -> int:
    """Simulated seconds as integer nanoseconds (the MCAP log time)."""
    return int(round(float(t) * 1e9))


def timestamp(t: float) -> fm.Timestamp:
    ns = nanoseconds(t)
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _vector_quaternion(X: RigidTransform) -> tuple[fm.Vector3, fm.Quaternion]:
    p = X.translation()
    q = X.rotation().ToQuaternion()
    return (fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            fm.Quaternion(x=float(q.x()), y=float(q.y()), z=float(q.z()), w=float(q.w())))


def pose(X: RigidTransform) -> fm.Pose:
    position, orientation = _vector_quaternion(X)
    return fm.Pose(position=position, orientation=orientation)


def compressed_image(rgba: np.ndarray, stamp: float, frame_id: str, fmt: str = "jpeg",
                     jpeg_quality: int = 90) -> fm.CompressedImage:
    """An RGBA image as a CompressedImage (JPEG, or lossless PNG)."""
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"image format {fmt!r} must be one of {', '.join(IMAGE_FORMATS)}")
    bgr = cv2.cvtColor(np.ascontiguousarray(rgba), cv2.COLOR_RGBA2BGR)
    if fmt == "jpeg":
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        ok, data = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {bgr.shape} image as {fmt}")
    return fm.CompressedImage(timestamp=timestamp(stamp), frame_id=frame_id,
                              data=data.tobytes(), format=fmt)


def camera_calibration(k: CameraIntrinsics, stamp: float, frame_id: str
                       ) -> fm.CameraCalibration:
    """The rectified left camera's pinhole model (no distortion), as ROS CameraInfo has it."""
    return fm.CameraCalibration(
        timestamp=timestamp(stamp), frame_id=frame_id, width=k.width, height=k.height,
        distortion_model="plumb_bob", D=[0.0] * 5,
        K=[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0])


def cloud_points(cloud: OrganizedCloud, max_points: int) -> tuple[np.ndarray, int]:
    """The valid points of every n-th pixel in both directions (n the smallest stride that keeps
    the grid within ``max_points``), row by row, as POINT_DTYPE records; and n."""
    stride = cloud_stride_for(cloud.width, cloud.height, 1, max_points)
    xyz = cloud.xyz[::stride, ::stride].reshape(-1, 3)
    keep = np.isfinite(xyz[:, 2])
    rgb = cloud.rgb[::stride, ::stride].reshape(-1, 3)[keep]
    out = np.empty(int(keep.sum()), POINT_DTYPE)
    kept = xyz[keep]
    out["x"], out["y"], out["z"] = kept[:, 0], kept[:, 1], kept[:, 2]
    out["red"], out["green"], out["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    out["alpha"] = 255
    return out, stride


def point_cloud(cloud: OrganizedCloud, max_points: int) -> fm.PointCloud:
    """The cloud in its own frame (left_camera_optical_frame), within the point budget."""
    points, _ = cloud_points(cloud, max_points)
    f32, u8 = fm.PackedElementFieldNumericType.Float32, fm.PackedElementFieldNumericType.Uint8
    fields = [fm.PackedElementField(name=name, offset=POINT_DTYPE.fields[name][1],
                                    type=f32 if POINT_DTYPE.fields[name][0].kind == "f" else u8)
              for name in POINT_DTYPE.names]
    return fm.PointCloud(timestamp=timestamp(cloud.header.stamp), frame_id=cloud.header.frame_id,
                         pose=pose(RigidTransform()), point_stride=POINT_DTYPE.itemsize,
                         fields=fields, data=points.tobytes())


def disparity_image(cloud: OrganizedCloud) -> fm.RawImage:
    """The disparity map the cloud was triangulated from (px, NaN where stereo failed) as a
    32FC1 RawImage: the whole cloud, losslessly (``examples.repick`` triangulates it again)."""
    d = np.ascontiguousarray(cloud.disparity, dtype="<f4")
    h, w = d.shape
    return fm.RawImage(timestamp=timestamp(cloud.header.stamp), frame_id=cloud.header.frame_id,
                       width=w, height=h, encoding="32FC1", step=4 * w, data=d.tobytes())


def frame_transforms(buffer, t: float, edges: list[tuple[str, str]]) -> fm.FrameTransforms:
    """Each (parent, child) edge of the TransformBuffer at time ``t`` (the newest sample when
    ``t`` is past it)."""
    out = []
    for parent, child in edges:
        lo, hi = buffer.time_range(parent, child)
        X = buffer.lookup(parent, child, min(max(t, lo), hi))
        translation, rotation = _vector_quaternion(X)
        out.append(fm.FrameTransform(timestamp=timestamp(t), parent_frame_id=parent,
                                     child_frame_id=child, translation=translation,
                                     rotation=rotation))
    return fm.FrameTransforms(transforms=out)


def point_in_frame(xyz, stamp: float, frame_id: str) -> fm.Point3InFrame:
    x, y, z = (float(v) for v in xyz)
    return fm.Point3InFrame(timestamp=timestamp(stamp), frame_id=frame_id,
                            point=fm.Point3(x=x, y=y, z=z))


def palm_rotation(normal, palm_x=None) -> RotationMatrix:
    """The palm's frame at a target: +z along -normal (the palm faces the surface), x along
    ``palm_x`` where the grasp sets it, else any perpendicular."""
    z = -np.asarray(normal, float)
    z = z / np.linalg.norm(z)
    if palm_x is not None:
        x = np.asarray(palm_x, float)
    else:
        x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.9 else np.cross([0.0, 1.0, 0.0], z)
    x = x - (x @ z) * z
    x = x / np.linalg.norm(x)
    return RotationMatrix(np.column_stack([x, np.cross(z, x), z]))


def pose_in_frame(xyz, normal, palm_x, t: float, frame_id: str) -> fm.PoseInFrame:
    R = (palm_rotation(normal, palm_x) if normal is not None else RotationMatrix())
    return fm.PoseInFrame(timestamp=timestamp(t), frame_id=frame_id,
                          pose=pose(RigidTransform(R, np.asarray(xyz, float))))


def _color(rgb, a: float = 1.0) -> fm.Color:
    return fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _points(xyz) -> list[fm.Point3]:
    return [fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in xyz]


def fit_entity(fit: dict, stamp: float, frame_id: str, segments: int = 72
               ) -> fm.SceneEntity | None:
    """A shape fit (ShapeFit.to_dict(), in the cloud's frame) as a scene entity: a torus as its
    tube's centre circle drawn as thick as the tube, a sphere as itself; bluish green when the
    fit was accepted, vermillion when rejected. None without a centre."""
    if not fit or fit.get("center") is None or fit.get("radius") is None:
        return None
    c = np.asarray(fit["center"], float)
    color = _color(BLUISH_GREEN if fit.get("accepted") else VERMILLION, 0.6)
    entity = dict(timestamp=timestamp(stamp), frame_id=frame_id, id="fit",
                  metadata=[fm.KeyValuePair(key=k, value=str(fit.get(k)))
                            for k in ("shape", "accepted", "reason", "residual", "inliers")])
    if fit.get("shape") == "torus" and fit.get("axis") is not None:
        a = np.asarray(fit["axis"], float)
        a = a / np.linalg.norm(a)
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(a, u)
        angles = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
        ring = c + fit["radius"] * (np.outer(np.cos(angles), u) + np.outer(np.sin(angles), v))
        tube = 2 * float(fit.get("tube_radius") or 0.01)
        return fm.SceneEntity(**entity, lines=[fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineLoop, pose=pose(RigidTransform()), thickness=tube,
            scale_invariant=False, points=_points(ring), color=color)])
    d = 2 * float(fit["radius"])
    return fm.SceneEntity(**entity, spheres=[fm.SpherePrimitive(
        pose=pose(RigidTransform(c)), size=fm.Vector3(x=d, y=d, z=d), color=color)])


def path_entity(path: dict | None, t: float, frame_id: str = "pelvis") -> fm.SceneEntity | None:
    """The reach's planned way round a local minimum (ReachStatus.path: the palm's points in
    pelvis along the waypoints) as a sky-blue line strip; None without one."""
    points = (path or {}).get("palm_pelvis")
    if not points:
        return None
    return fm.SceneEntity(timestamp=timestamp(t), frame_id=frame_id, id="planned_path",
                          lines=[fm.LinePrimitive(
                              type=fm.LinePrimitiveLineType.LineStrip,
                              pose=pose(RigidTransform()), thickness=4.0, scale_invariant=True,
                              points=_points(points), color=_color(SKY_BLUE))])


def scene_update(entities: list, t: float, deleted: list[str] = ()) -> fm.SceneUpdate:
    """The entities to show, and the ids of those that no longer exist."""
    return fm.SceneUpdate(
        entities=[e for e in entities if e is not None],
        deletions=[fm.SceneEntityDeletion(timestamp=timestamp(t), id=i,
                                          type=fm.SceneEntityDeletionType.MatchingId)
                   for i in deleted])


def _plain(value):
    """A JSON-ready copy: tuples and arrays as lists, non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def reach_status_json(rs) -> dict:
    """ReachStatus for /reach/status (the plot reads hand_error_norm and contact_force)."""
    return _plain(rs.to_dict())


def hand_status_json(hs) -> dict:
    return _plain(hs.to_dict())


def contact_json(stats, reach_status=None) -> dict:
    """ArmContactStats for /contact, with the hand's contact force now."""
    out = _plain(stats.to_dict())
    out["hand_force"] = float(reach_status.contact_force) if reach_status is not None else None
    return out


def pick_json(result) -> dict:
    """One selector outcome (PickResult.to_dict()) for /picks."""
    return _plain(result.to_dict())
