"""Grasp resolution: a wheel or handle click's shape fit and the grasp it gives
(``resolve_grasp``), and a goal given as a point and a normal in a named frame (``goal_result``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from diagram.config import STAMP_TOLERANCE, GraspConfig
from diagram.systems import shape_fit
from diagram.systems.click_pick import PickResult, rejected
from diagram.systems.transform_buffer import TransformBuffer, TransformError
from diagram.types import ApproachTarget, Click, Header, OrganizedCloud, PointStamped
from models import geometry as model

PELVIS = "pelvis"
# The shifter ball's approach directions (GraspConfig.handle_from), in pelvis: the palm comes
# down onto its top, or from the driver's side (behind it).
HANDLE_DIRECTIONS = {"above": np.array([0.0, 0.0, 1.0]), "driver": np.array([-1.0, 0.0, 0.0])}


def goal_result(click: Click, buffer: TransformBuffer | None, now: float) -> PickResult:
    """A goal given as a point and a normal in a named frame at a stamp (``click.extra["goal"]``:
    frame, stamp or None for the latest transforms, point, normal), checked as a pick's point
    is: finite, a non-zero normal, the frame known to the transforms at that stamp (what the
    reach looks up; None: their latest common time, ``now`` for a static chain). Accepted, it
    becomes the goal as a pick does; mode "goal"."""
    goal = click.extra["goal"]

    def reject(reason: str) -> PickResult:
        return dataclasses.replace(rejected(f"goal rejected: {reason}", click), mode="goal")

    p = np.asarray(goal.get("point", ()), dtype=float).reshape(-1)
    n = np.asarray(goal.get("normal", ()), dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return reject(f"point={p.tolist()} must be 3 finite coordinates (m)")
    if n.shape != (3,) or not np.all(np.isfinite(n)) or not float(np.linalg.norm(n)) > 1e-9:
        return reject(f"normal={n.tolist()} must be a finite non-zero 3-vector")
    frame, stamp = goal.get("frame"), goal.get("stamp")
    if buffer is None:
        return reject("no transforms to resolve it with")
    try:
        if stamp is None:
            stamp = buffer.latest_common_time(PELVIS, str(frame))
            stamp = now if stamp is None else stamp
        buffer.lookup(PELVIS, str(frame), stamp)
    except TransformError as e:
        return reject(str(e))
    return PickResult(True, "", (click.u, click.v), stamp, PointStamped(
        Header(float(stamp), str(frame)), p), 0, None, click.source,
        normal=n / float(np.linalg.norm(n)), normal_source="given", mode="goal")



def resolve_grasp(cloud: OrganizedCloud, click: Click, result: PickResult, seeds: tuple,
                  buffer: TransformBuffer | None, now: float, gc: GraspConfig, standoff: float
                  ) -> tuple[PickResult, tuple]:
    """A wheel or handle click: the shape fitted around its robust pick (and, for the wheel,
    the seeds pooled from earlier wheel clicks within gc.pool_window), and the grasp it gives
    (its ApproachTarget with ``standoff``), or the pick rejected with the fit's reason.
    Returns (result, seeds to keep)."""
    header = cloud.header
    seed = result.point.point
    if click.mode == "wheel":
        pooled = [sd for sd in seeds if now - sd[0] <= gc.pool_window + 1e-9]
        pooled = pooled[-(gc.max_seeds - 1):] if gc.max_seeds > 1 else []
        moved = []
        for _, stamp, frame, xyz in pooled:
            if frame == header.frame_id and abs(stamp - header.stamp) <= STAMP_TOLERANCE:
                moved.append(xyz)
                continue
            if buffer is None:
                continue
            try:
                X = buffer.lookup(header.frame_id, PELVIS, header.stamp) @ buffer.lookup(
                    PELVIS, frame, stamp)
            except TransformError:
                continue
            moved.append(X @ xyz)
        all_seeds = np.array([seed, *moved])
        R, r = model.WHEEL_RIM_RADIUS, model.WHEEL_TUBE_RADIUS
        radius = 2 * (R + r) + gc.roi_margin
    else:
        all_seeds = seed[None]
        R = r = model.SHIFTER_HANDLE_RADIUS
        radius = 2 * R + gc.roi_margin
    pts, normals = shape_fit.region_of_interest(cloud, all_seeds, radius, gc.pixel_stride,
                                                gc.normal_radius)
    common = dict(iterations=gc.ransac_iterations, inlier_distance=gc.inlier_distance,
                  seed_distance=gc.seed_distance, min_inliers=gc.min_inliers,
                  max_residual=gc.max_residual, radius_tolerance=gc.radius_tolerance,
                  max_clutter=gc.max_clutter, rng_seed=gc.seed)
    if click.mode == "wheel":
        fit = shape_fit.fit_torus(pts, normals, all_seeds, R, r, **common)
    else:
        fit = shape_fit.fit_sphere(pts, normals, seed, R, **common)
    if not fit.accepted:
        return dataclasses.replace(result, accepted=False, mode=click.mode,
                                   fit=fit.to_dict(),
                                   reason=f"{click.mode} fit rejected: {fit.reason}"), seeds
    if click.mode == "wheel":
        point, normal, palm_x = shape_fit.torus_grasp(fit, seed)
        seeds = tuple(sd for sd in seeds if now - sd[0] <= gc.pool_window + 1e-9)[
            -(gc.max_seeds - 1):] + ((now, header.stamp, header.frame_id, seed),)
        if gc.max_seeds <= 1:
            seeds = ()
    else:
        direction = -fit.center / np.linalg.norm(fit.center)     # towards the camera
        if buffer is not None:
            try:
                R_CP = buffer.lookup(header.frame_id, PELVIS, header.stamp).rotation()
                direction = R_CP @ HANDLE_DIRECTIONS[gc.handle_from]
            except TransformError:
                pass
        point, normal = shape_fit.sphere_grasp(fit, direction)
        palm_x, seeds = None, ()
    grasp = ApproachTarget(header, point, normal, f"{fit.shape} fit", None, standoff,
                           0, grasp=click.mode, palm_x=palm_x, fit=fit.to_dict())
    return dataclasses.replace(result, mode=click.mode, fit=fit.to_dict(), grasp=grasp,
                               point=PointStamped(header, point), normal=grasp.normal,
                               normal_source=grasp.normal_source,
                               normal_sigma_deg=None), seeds
