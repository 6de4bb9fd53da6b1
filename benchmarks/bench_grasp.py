"""Grasp in context: the shape fits seeded by clicks (diagram/systems/shape_fit.py) against the
model's true wheel and shifter, and against the best the pick does without the shape.

Run from the repository root as ``python -m benchmarks.bench_grasp``; ``--quick`` uses 2
frames and 10 clicks per frame instead of 4 and 25 (100 rim clicks, 40 ball clicks at defaults:
more than the issue's 50).

Each frame is the first stereo cloud of a diagram built at the default 1024x544 (one image-noise
seed per frame), robot in its start pose. Clicks land on the camera-facing surface point of the
rim (angles spread around the wheel) or the ball, where Drake's depth render says that point is
visible; the clicked pixel's cloud point seeds the fit, as the selector does. Truth comes from
models/geometry.py (the model's own constants), moved into the camera frame.

Table 1, the wheel: centre and axis error of the torus fit from one click, and from three
clicks (the click and two others around the rim, pooled as the page pools them); beside it
the shape-free estimates of the grasp: the robust pick's point (a plane fit through the points
near the click) for the grasp point, its surface normal for the approach axis, and the plain
centroid of the points within 10 px of the click.
Table 2, the shifter's ball: centre error of the sphere fit, and of the shape-free estimate
(the robust pick pushed back by the known radius along its normal; the centroid likewise).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402

from benchmarks.report import print_header, print_table, progress  # noqa: E402
from diagram.build import build_diagram  # noqa: E402
from diagram.cameras import camera_intrinsics, project_to_pixel  # noqa: E402
from diagram.config import Config  # noqa: E402
from diagram.ground_truth import ground_truth  # noqa: E402
from diagram.systems import shape_fit  # noqa: E402
from diagram.systems.click_pick import robust_pick  # noqa: E402
from diagram.types import Click  # noqa: E402
from models import geometry as g  # noqa: E402


@dataclasses.dataclass
class Frame:
    cloud: object
    X_WC: object
    depth: np.ndarray
    config: Config


def capture(seed: int) -> Frame:
    cfg = Config().with_overrides(meshcat={"enabled": False}, stereo={"seed": seed},
                                  with_reach=False)
    built = build_diagram(cfg)
    context = built.create_context()
    Simulator(built.diagram, context).Initialize()
    stereo = built.systems["stereo"]
    cloud = stereo.point_cloud_output_port().Eval(stereo.GetMyContextFromRoot(context))
    pc = built.plant.GetMyContextFromRoot(context)
    X_WC = built.plant.GetFrameByName("left_camera_optical_frame").CalcPoseInWorld(pc)
    depth, _ = ground_truth(built.render_scene_graph, context, cfg.stereo, X_WC)
    return Frame(cloud, X_WC, depth, cfg)


def visible_pixel(frame: Frame, centre: np.ndarray, radius: float,
                  tangent: np.ndarray | None = None):
    """The pixel of the camera-facing point of a round surface (a sphere, or with
    ``tangent`` the tube around that line), if the render sees it there (within 5 mm) and the
    cloud has a point there; else None."""
    d = frame.X_WC.translation() - centre
    if tangent is not None:
        d = d - (d @ tangent) * tangent
    p = centre + radius * d / np.linalg.norm(d)
    u, v, z = project_to_pixel(frame.X_WC, p, camera_intrinsics(frame.config.stereo))
    iu, iv = round(u), round(v)
    h, w = frame.depth.shape
    if not (0 <= iu < w and 0 <= iv < h) or abs(frame.depth[iv, iu] - z) > 0.005:
        return None
    if not np.isfinite(frame.cloud.xyz[iv, iu, 2]):
        return None
    return u, v


def centroid_near(cloud, u, v, radius: int = 10) -> np.ndarray:
    iu, iv = round(u), round(v)
    patch = cloud.xyz[max(iv - radius, 0):iv + radius + 1,
                      max(iu - radius, 0):iu + radius + 1].reshape(-1, 3)
    patch = patch[np.isfinite(patch[:, 2])]
    return patch.mean(axis=0)


def median(values) -> str:
    values = [v for v in values if v is not None]
    return f"{np.median(values):.2f}" if values else "-"


def p90(values) -> str:
    values = [v for v in values if v is not None]
    return f"{np.percentile(values, 90):.2f}" if values else "-"


def wheel_rows(frames: list[Frame], clicks: int) -> list[list]:
    R, r = g.WHEEL_RIM_RADIUS, g.WHEEL_TUBE_RADIUS
    gc = Config().grasp
    radius = 2 * (R + r) + gc.roi_margin
    stats = {k: [] for k in ("c1", "a1", "c3", "a3", "t1", "acc1", "acc3", "gp_fit", "gp_pick",
                             "gp_centroid", "ax_fit", "ax_pick")}
    rng = np.random.default_rng(12)
    for fi, frame in enumerate(frames):
        X_CW = frame.X_WC.inverse()
        c_true = X_CW @ np.array(g.WHEEL_CENTER)
        a_true = X_CW.rotation() @ np.array(g.wheel_axis())
        if a_true @ -c_true < 0:
            a_true = -a_true
        visible = []
        axis_W = np.array(g.wheel_axis())
        for angle in np.linspace(0, 2 * math.pi, 180, endpoint=False):
            q = np.array(g.wheel_point(angle))
            tangent = np.cross(axis_W, q - np.array(g.WHEEL_CENTER))
            px = visible_pixel(frame, q, r, tangent / np.linalg.norm(tangent))
            if px is not None:
                visible.append((angle, px))
        chosen = [visible[i] for i in np.linspace(0, len(visible) - 1, clicks).astype(int)]
        progress(f"wheel, frame {fi + 1}/{len(frames)}: {len(visible)} of 180 rim angles "
                 f"visible, {len(chosen)} clicks")
        for angle, (u, v) in chosen:
            cloud = frame.cloud
            pick = robust_pick(cloud, Click(u, v), frame.config.selector)
            if not pick.accepted:
                continue
            seed = pick.point.point
            q_true = X_CW @ np.array(g.wheel_point(angle))
            grasp_true = q_true + r * a_true          # the tube's face towards the driver
            t0 = time.perf_counter()
            pts, normals = shape_fit.region_of_interest(cloud, seed[None], radius,
                                                        gc.pixel_stride, gc.normal_radius)
            fit = shape_fit.fit_torus(pts, normals, seed[None], R, r)
            stats["t1"].append(1000 * (time.perf_counter() - t0))
            stats["acc1"].append(fit.accepted)
            if fit.accepted:
                stats["c1"].append(1000 * np.linalg.norm(fit.center - c_true))
                stats["a1"].append(shape_fit.angle_between_deg(fit.axis, a_true))
                point, normal, _ = shape_fit.torus_grasp(fit, seed)
                stats["gp_fit"].append(1000 * np.linalg.norm(point - grasp_true))
                stats["ax_fit"].append(shape_fit.angle_between_deg(normal, a_true))
            stats["gp_pick"].append(1000 * np.linalg.norm(seed - grasp_true))
            stats["ax_pick"].append(shape_fit.angle_between_deg(pick.normal, a_true))
            stats["gp_centroid"].append(1000 * np.linalg.norm(centroid_near(cloud, u, v)
                                                              - grasp_true))
            # Three clicks: this one and two others, a third of the way round either side.
            others = [visible[(visible.index((angle, (u, v))) + k * len(visible) // 3)
                              % len(visible)] for k in (1, 2)]
            seeds = [seed]
            for _, (ou, ov) in others:
                other = robust_pick(cloud, Click(ou, ov), frame.config.selector)
                if other.accepted:
                    seeds.append(other.point.point)
            seeds = np.array(seeds)
            pts, normals = shape_fit.region_of_interest(cloud, seeds, radius, gc.pixel_stride,
                                                        gc.normal_radius)
            fit3 = shape_fit.fit_torus(pts, normals, seeds, R, r,
                                       rng_seed=int(rng.integers(1 << 30)))
            stats["acc3"].append(fit3.accepted)
            if fit3.accepted:
                stats["c3"].append(1000 * np.linalg.norm(fit3.center - c_true))
                stats["a3"].append(shape_fit.angle_between_deg(fit3.axis, a_true))
    n = len(stats["acc1"])
    return [
        ["torus fit, 1 click", f"{sum(stats['acc1'])}/{n}", median(stats["c1"]),
         p90(stats["c1"]), median(stats["a1"]), p90(stats["a1"]), median(stats["gp_fit"]),
         median(stats["ax_fit"]), median(stats["t1"])],
        ["torus fit, 3 clicks", f"{sum(stats['acc3'])}/{len(stats['acc3'])}",
         median(stats["c3"]), p90(stats["c3"]), median(stats["a3"]), p90(stats["a3"]),
         "-", "-", "-"],
        ["no shape: robust pick (plane fit)", f"{n}/{n}", "-", "-", "-", "-",
         median(stats["gp_pick"]), median(stats["ax_pick"]), "-"],
        ["no shape: centroid within 10 px", f"{n}/{n}", "-", "-", "-", "-",
         median(stats["gp_centroid"]), "-", "-"],
    ]


def ball_rows(frames: list[Frame], clicks: int) -> list[list]:
    r = g.SHIFTER_HANDLE_RADIUS
    gc = Config().grasp
    stats = {k: [] for k in ("fit", "pick", "centroid", "acc", "t")}
    for fi, frame in enumerate(frames):
        X_CW = frame.X_WC.inverse()
        c_true = X_CW @ np.array(g.shifter_handle_center())
        # Click points spread over the visible cap: directions within 50° of the camera's.
        to_cam = frame.X_WC.translation() - np.array(g.shifter_handle_center())
        to_cam /= np.linalg.norm(to_cam)
        e1 = np.cross(to_cam, [0.0, 0.0, 1.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(to_cam, e1)
        rng = np.random.default_rng(fi)
        done = 0
        progress(f"ball, frame {fi + 1}/{len(frames)}")
        for _ in range(clicks * 4):
            if done >= clicks:
                break
            tilt, spin = math.radians(50) * math.sqrt(rng.random()), rng.random() * 2 * math.pi
            d = (math.cos(tilt) * to_cam
                 + math.sin(tilt) * (math.cos(spin) * e1 + math.sin(spin) * e2))
            p_W = np.array(g.shifter_handle_center()) + r * d
            u, v, z = project_to_pixel(frame.X_WC, p_W, camera_intrinsics(frame.config.stereo))
            iu, iv = round(u), round(v)
            if abs(frame.depth[iv, iu] - z) > 0.005 or not np.isfinite(
                    frame.cloud.xyz[iv, iu, 2]):
                continue
            pick = robust_pick(frame.cloud, Click(u, v), frame.config.selector)
            if not pick.accepted:
                continue
            done += 1
            seed = pick.point.point
            t0 = time.perf_counter()
            pts, normals = shape_fit.region_of_interest(frame.cloud, seed[None],
                                                        2 * r + gc.roi_margin,
                                                        gc.pixel_stride, gc.normal_radius)
            fit = shape_fit.fit_sphere(pts, normals, seed, r)
            stats["t"].append(1000 * (time.perf_counter() - t0))
            stats["acc"].append(fit.accepted)
            if fit.accepted:
                stats["fit"].append(1000 * np.linalg.norm(fit.center - c_true))
            stats["pick"].append(1000 * np.linalg.norm(seed - r * pick.normal - c_true))
            centroid = centroid_near(frame.cloud, u, v)
            stats["centroid"].append(1000 * np.linalg.norm(
                centroid + r * centroid / np.linalg.norm(centroid) - c_true))
    n = len(stats["acc"])
    return [
        ["sphere fit, 1 click", f"{sum(stats['acc'])}/{n}", median(stats["fit"]),
         p90(stats["fit"]), median(stats["t"])],
        ["no shape: robust pick − r·normal", f"{n}/{n}", median(stats["pick"]),
         p90(stats["pick"]), "-"],
        ["no shape: centroid + r along the ray", f"{n}/{n}", median(stats["centroid"]),
         p90(stats["centroid"]), "-"],
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 frames, 10 clicks per frame")
    args = parser.parse_args(argv)
    n_frames, clicks = (2, 10) if args.quick else (4, 25)
    print_header("bench_grasp: shape fits seeded by clicks, against the model's true wheel "
                 "and ball (1024x544, default noise)")
    frames = []
    for seed in range(n_frames):
        progress(f"capturing frame {seed + 1}/{n_frames} (noise seed {seed})")
        frames.append(capture(seed))
    print_table(
        f"Table 1: the steering wheel ({n_frames} frames x {clicks} rim clicks)",
        ["estimate", "accepted", "centre mm (median)", "p90", "axis ° (median)", "p90",
         "grasp point mm", "approach axis °", "fit ms"],
        wheel_rows(frames, clicks),
        notes=["grasp point: the tube's face towards the driver at the click's angle, "
               "approach axis: the wheel's axis (the fit's, or the pick's surface normal)",
               "targets (issue 12): centre <= 5 mm and axis <= 2° median from one click"])
    print_table(
        f"Table 2: the shifter's ball ({n_frames} frames x {clicks} clicks)",
        ["estimate", "accepted", "centre mm (median)", "p90", "fit ms"],
        ball_rows(frames, clicks), notes=["target (issue 12): centre <= 3 mm median"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
