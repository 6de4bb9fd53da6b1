"""Robust pick (click_pick.robust_pick) versus the seed's single-pixel pick.

Run from the repository root as ``python -m benchmarks.bench_picking`` (or
``python benchmarks/bench_picking.py``); ``--quick`` uses 200 clicks instead of 1000.

For each image-noise level the diagram (plant + stereo, 1024x544) is built and initialized, so
its first cloud is captured at t = 0 with the robot still in that pose; ground truth is a Drake
depth and label render of the left camera at the cloud's capture pose ``frame.X_WC`` (as
tests/test_click_selector.py::true_points). The same random clicks, on textured surfaces
(dashboard and steering wheel, each label eroded 10 px), go to both pickers in every cloud.

Table 3 measures the picks' surface normals on the flat textured faces of the model: every
visible face of a box (or cap of a cylinder) among the scene's visual geometries, its plane
and normal taken from SceneGraph (shape and pose: the model itself), its pixels those of its
body in the label render whose true point lies on that plane. The robust pick's normal
(plane fit, or the camera ray where it has none) is set beside the trivial one, the reversed
camera ray, for the same clicks.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.geometry import Box, Cylinder  # noqa: E402
from pydrake.multibody.tree import BodyIndex  # noqa: E402

from benchmarks.bench_stereo import (  # noqa: E402
    TEXTURED_BODIES,
    CpuWatch,
    bench_config,
    body_masks,
    capture,
    true_points,
)
from benchmarks.report import print_header, print_table, progress  # noqa: E402
from diagram.config import SelectorConfig  # noqa: E402
from diagram.systems.click_pick import (  # noqa: E402
    NORMAL_WINDOW,
    PLANE_FIT,
    PickResult,
    robust_pick,
    single_pixel_pick,
)
from diagram.types import Click, OrganizedCloud  # noqa: E402

NOISES = (0.0, 1.5, 4.0, 8.0)       # grey levels of Gaussian image noise
WINDOWS = (5, 10, 15)               # px, window_radius rows (at WINDOW_NOISE)
WINDOW_NOISE = 1.5
ERODE_PX = 10                       # px kept away from every label border
SEED = 20240611                     # click sampling
GAUSSIAN_MEDIAN_ABS = 0.6745        # median |e|/σ of a Gaussian: a calibrated σ gives this
GROSS = 0.020                       # m, an error beyond this is "on the wrong surface"
FACE_TOLERANCE = 1e-3               # m, a true point this close to a face's plane lies on it
MIN_FACE_PIXELS = 100               # px left after erosion for a face to get a row
MIN_FACE_VALID = 0.3                # stereo-valid share below which a face is untextured
RAYLEIGH_MEDIAN = 0.83              # median |angle error| / RMS σθ for a square window
NORMAL_GOOD_DEG = 3.0


@dataclasses.dataclass
class Outcome:
    accepted: np.ndarray            # (n,) bool
    error: np.ndarray               # (n,) 3-D error (m), NaN where rejected
    error_z: np.ndarray             # (n,) signed z error (m), NaN where rejected
    sigma: np.ndarray               # (n,) reported σz (m), NaN where rejected
    seconds: list                   # per-call wall time


def run_picker(pick: Callable[[OrganizedCloud, Click], PickResult], cloud: OrganizedCloud,
               clicks: np.ndarray, xyz_true: np.ndarray) -> Outcome:
    n = len(clicks)
    out = Outcome(np.zeros(n, bool), np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan),
                  [])
    for i, (u, v) in enumerate(clicks):
        click = Click(float(u), float(v), cloud.header.stamp, "bench")
        t0 = time.perf_counter()
        result = pick(cloud, click)
        out.seconds.append(time.perf_counter() - t0)
        if not result.accepted:
            continue
        p_true = xyz_true[v, u]
        out.accepted[i] = True
        out.error[i] = np.linalg.norm(result.point.point - p_true)
        out.error_z[i] = result.point.point[2] - p_true[2]
        out.sigma[i] = result.uncertainty
    return out


def pct(mask: np.ndarray) -> str:
    return f"{mask.mean():.1%}" if mask.size else "-"


def mm(values: np.ndarray, q: float) -> str:
    values = values[np.isfinite(values)]
    return f"{np.percentile(values, q) * 1e3:.2f}" if values.size else "-"


def calibration(o: Outcome) -> str:
    ok = o.accepted & (o.sigma > 0)
    return f"{np.median(np.abs(o.error_z[ok]) / o.sigma[ok]):.2f}" if ok.any() else "-"


def gross(o: Outcome, mask: np.ndarray) -> str:
    sel = o.accepted & mask
    return f"{(o.error[sel] > GROSS).mean():.1%}" if sel.any() else "-"


def own_row(noise: float, window: int, robust: Outcome, single: Outcome,
            searchable: np.ndarray) -> list[str]:
    """Each picker on the clicks it accepted."""
    every = np.ones(len(robust.accepted), bool)
    return [
        f"{noise:g}", f"{window}", f"{len(robust.accepted)}",
        f"{pct(robust.accepted)} ({pct(robust.accepted[searchable])})",
        f"{pct(single.accepted)} ({pct(single.accepted[searchable])})",
        mm(robust.error, 50), mm(robust.error, 90), mm(single.error, 50), mm(single.error, 90),
        _ratio(single.error[single.accepted], robust.error[robust.accepted], 50),
        gross(robust, every), gross(single, every),
        calibration(robust), calibration(single),
    ]


def _ratio(a: np.ndarray, b: np.ndarray, q: float) -> str:
    if not (a.size and b.size):
        return "-"
    return f"{np.percentile(a, q) / np.percentile(b, q):.1f}x"


def paired_row(noise: float, window: int, robust: Outcome, single: Outcome) -> list[str]:
    """The clicks both accepted, and the ones only the robust pick accepted."""
    both = robust.accepted & single.accepted
    only = robust.accepted & ~single.accepted
    r_both, s_both = robust.error[both], single.error[both]
    return [
        f"{noise:g}", f"{window}", f"{int(both.sum())}",
        mm(r_both, 50), mm(r_both, 90), mm(s_both, 50), mm(s_both, 90),
        _ratio(s_both, r_both, 50), _ratio(s_both, r_both, 90),
        f"{int(only.sum())}", mm(robust.error[only], 50), mm(robust.error[only], 90),
        gross(robust, only),
        f"{np.median(robust.seconds) * 1e6:.0f}", f"{np.median(single.seconds) * 1e6:.0f}",
    ]


@dataclasses.dataclass
class Face:
    """A flat face of the model: world plane normal · p = offset, normal out of the solid."""

    name: str
    body_index: int
    normal_W: np.ndarray
    offset: float
    coplanar: int = 0               # more faces of the body in the same plane, merged

    @property
    def label(self) -> str:
        return self.name + (f" (+{self.coplanar} coplanar)" if self.coplanar else "")


def model_faces(built, context, camera_W: np.ndarray) -> list[Face]:
    """The box faces and cylinder caps of every body's visual geometry that face the camera,
    coplanar ones of a body merged (the steering wheel's three spokes)."""
    sg, plant = built.scene_graph, built.plant
    inspector = sg.model_inspector()
    query = sg.get_query_output_port().Eval(sg.GetMyContextFromRoot(context))
    faces: list[Face] = []
    for index in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(index))
        for gid in plant.GetVisualGeometriesForBody(body):
            shape = inspector.GetShape(gid)
            if isinstance(shape, Box):
                half = np.array([shape.width(), shape.depth(), shape.height()]) / 2
                axes = (0, 1, 2)
            elif isinstance(shape, Cylinder):
                half, axes = np.array([0.0, 0.0, shape.length() / 2]), (2,)
            else:
                continue
            X_WG = query.GetPoseInWorld(gid)
            R, p = X_WG.rotation().matrix(), X_WG.translation()
            for axis in axes:
                for sign in (1.0, -1.0):
                    n = sign * R[:, axis]
                    centre = p + n * half[axis]
                    if n @ (camera_W - centre) <= 0:
                        continue
                    offset = float(n @ centre)
                    same = [f for f in faces if f.body_index == int(body.index())
                            and f.normal_W @ n > 1 - 1e-9
                            and abs(f.offset - offset) < FACE_TOLERANCE]
                    if same:
                        same[0].coplanar += 1
                        continue
                    label = inspector.GetName(gid).split("::")[-1].removesuffix("_visual")
                    faces.append(Face(f"{label} {'+' if sign > 0 else '-'}{'xyz'[axis]}",
                                      int(body.index()), n, offset))
    return faces


def face_mask(face: Face, labels: np.ndarray, p_W: np.ndarray, erode_px: int) -> np.ndarray:
    mask = (labels == face.body_index) & (np.abs(p_W @ face.normal_W - face.offset)
                                          < FACE_TOLERANCE)
    if erode_px > 0:
        kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
        mask = cv2.erode(mask.astype(np.uint8), kernel) > 0
    return mask


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def deg(values: np.ndarray, q: float) -> str:
    values = values[np.isfinite(values)]
    return f"{np.percentile(values, q):.2f}" if values.size else "-"


def normal_rows(built, context, frame, xyz_true: np.ndarray, labels: np.ndarray,
                noise: float, count: int, sel: SelectorConfig, block: int, band: int,
                rng: np.random.Generator) -> list[list[str]]:
    """Table 3's rows for one cloud: each textured face facing the camera, at two distances
    from its edges (the point's window and the normal's), ``count`` random clicks each."""
    X_WC = frame.X_WC
    R_CW = X_WC.rotation().inverse().matrix()
    p_W = xyz_true @ X_WC.rotation().matrix().T + X_WC.translation()
    valid = np.isfinite(frame.cloud.xyz[..., 2])
    searchable = np.arange(labels.shape[1])[None, :] >= band
    normal_radius = round(NORMAL_WINDOW * sel.window_radius)
    rows = []
    for face in model_faces(built, context, X_WC.translation()):
        n_C = R_CW @ face.normal_W
        for erode in (sel.window_radius, normal_radius):
            mask = face_mask(face, labels, p_W, erode) & searchable
            if mask.sum() < MIN_FACE_PIXELS or valid[mask].mean() < MIN_FACE_VALID:
                continue
            vs, us = np.nonzero(mask)
            pick = rng.choice(len(us), size=min(count, len(us)), replace=False)
            err, ray, sigma, fitted = [], [], [], 0
            for i in pick:
                r = robust_pick(frame.cloud, Click(float(us[i]), float(vs[i]),
                                                   frame.cloud.header.stamp, "bench"), sel, block)
                if not r.accepted:
                    continue
                err.append(angle_deg(r.normal, n_C))
                ray.append(angle_deg(-r.point.point, n_C))
                if r.normal_source == PLANE_FIT:
                    fitted += 1
                    sigma.append(r.normal_sigma_deg)
                else:
                    sigma.append(math.nan)
            err, ray, sigma = np.array(err), np.array(ray), np.array(sigma)
            fit = np.isfinite(sigma)
            rows.append([
                f"{noise:g}", face.label, f"{erode}", f"{len(pick)}",
                f"{len(err) / len(pick):.0%}", f"{fitted / max(len(err), 1):.0%}",
                deg(err, 50), deg(err, 95), f"{(err <= NORMAL_GOOD_DEG).mean():.0%}"
                if err.size else "-",
                deg(sigma, 50),
                f"{np.median(err[fit] / sigma[fit]):.2f}" if fit.any() else "-",
                deg(ray, 50), deg(ray, 95),
            ])
    return rows


def sample_clicks(built, labels: np.ndarray, count: int) -> np.ndarray:
    textured = body_masks(built, labels, TEXTURED_BODIES, ERODE_PX)
    vs, us = np.nonzero(textured)
    rng = np.random.default_rng(SEED)
    idx = rng.choice(len(us), size=min(count, len(us)), replace=False)
    return np.stack([us[idx], vs[idx]], axis=1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="200 clicks instead of 1000")
    parser.add_argument("--clicks", type=int, default=None,
                        help="number of random clicks (default 1000, --quick 200)")
    args = parser.parse_args(argv)
    n_clicks = args.clicks if args.clicks is not None else (200 if args.quick else 1000)
    if n_clicks < 1:
        parser.error(f"--clicks={n_clicks} must be >= 1")

    start = time.perf_counter()
    watch = CpuWatch()
    print_header("Picking benchmark: robust_pick vs single_pixel_pick on the stereo cloud"
                 + (" (--quick)" if args.quick else ""))

    own_rows: list[list[str]] = []
    paired_rows: list[list[str]] = []
    normal_table: list[list[str]] = []
    face_clicks = n_clicks
    clicks = searchable = None
    default_sel: SelectorConfig | None = None
    for noise in NOISES:
        progress(f"noise {noise:g}: capture and ground truth")
        built, context, frame = capture(bench_config(noise_std=float(noise)))
        xyz_true, labels = true_points(built, context, frame.X_WC)
        stereo_cfg = built.config.stereo
        default_sel = built.config.selector
        block = stereo_cfg.block_size
        if clicks is None:
            clicks = sample_clicks(built, labels, n_clicks)
            searchable = clicks[:, 0] >= stereo_cfg.min_disparity + stereo_cfg.num_disparities
            band = stereo_cfg.min_disparity + stereo_cfg.num_disparities
        windows = WINDOWS if noise == WINDOW_NOISE else (default_sel.window_radius,)
        progress(f"noise {noise:g}: {len(clicks)} clicks x {1 + len(windows)} pickers")
        single = run_picker(single_pixel_pick, frame.cloud, clicks, xyz_true)
        for window in windows:
            sel = dataclasses.replace(default_sel, window_radius=window)
            robust = run_picker(lambda c, k, s=sel, b=block: robust_pick(c, k, s, b),
                                frame.cloud, clicks, xyz_true)
            own_rows.append(own_row(noise, window, robust, single, searchable))
            paired_rows.append(paired_row(noise, window, robust, single))
        progress(f"noise {noise:g}: normals on the model's flat faces")
        normal_table += normal_rows(built, context, frame, xyz_true, labels, noise, face_clicks,
                                    default_sel, block, band, np.random.default_rng(SEED))

    sel = default_sel
    print(f"Robust vs single-pixel pick, 1024x544, {len(clicks)} random clicks (seed {SEED}) on "
          f"textured surfaces (dashboard+wheel, each label eroded {ERODE_PX} px,")
    print(f"  21x21 square); {int((~searchable).sum())} of them lie in the left {band} columns "
          "where SGBM has no disparity. Same clicks in every row.")
    print(f"  robust_pick: min_support {sel.min_support}, depth_gate "
          f"{sel.depth_gate * 1e3:g} mm, mad_k {sel.mad_k:g}; window = window_radius (px), "
          f"{sel.window_radius} is the default.")
    print("  error = |p - p_true| (mm), p_true = the clicked pixel's point in the Drake depth "
          "render at the capture pose.")
    print()
    print_table(
        "Table 1. Each picker on the clicks it accepted",
        ["noise", "window", "clicks", "acc robust", "acc single", "robust med", "robust p90",
         "single med", "single p90", "ratio", "gross robust", "gross single", "calib robust",
         "calib single"], own_rows, notes=[
            f"acc = accepted, of all clicks (of clicks with u >= {band}); ratio = single median "
            f"/ robust median; gross = error > {GROSS * 1e3:g} mm;",
            f"calib = median |error_z| / reported σz: {GAUSSIAN_MEDIAN_ABS:.2f} if σz is "
            "right, larger = σz too optimistic, smaller = too pessimistic.",
        ])
    print_table(
        "Table 2. Paired: the clicks both accepted; and the clicks only robust_pick accepted "
        "(single pixel NaN)",
        ["noise", "window", "both", "robust med", "robust p90", "single med", "single p90",
         "ratio med", "ratio p90", "robust only", "only med", "only p90", "only gross",
         "µs robust", "µs single"], paired_rows, notes=[
            "ratio = single / robust at the median and at p90; µs = median wall time per pick.",
        ])
    print_table(
        "Table 3. Surface normals on the model's flat textured faces: the robust pick's normal "
        "against the reversed camera ray (the same clicks)",
        ["noise", "face", "edge px", "clicks", "accepted", "plane fit", "normal med",
         "normal p95", f"<= {NORMAL_GOOD_DEG:g}°", "σ med", "calib", "ray med", "ray p95"],
        normal_table, left=2, notes=[
            "face: a box face (or cylinder cap) of the visual geometry facing the camera, "
            "its plane from SceneGraph (the model); its pixels: its body in the label render "
            f"with the true point within {FACE_TOLERANCE * 1e3:g} mm of that plane,",
            f"eroded by edge px (the point's window, {sel.window_radius} px, and the normal's, "
            f"{round(NORMAL_WINDOW * sel.window_radius)} px), u >= {band}; up to "
            f"{face_clicks} random clicks each (seed {SEED}); faces with < {MIN_FACE_VALID:.0%} "
            "stereo-valid pixels (untextured) left out.",
            "normal / ray: angle (°) between the true normal and the pick's normal / the "
            "reversed camera ray -p/|p| at the picked point; plane fit = share of accepted "
            "picks with a plane (the rest use the ray);",
            f"σ = the reported 1-σ (RMS) angle; calib = median angle / σ: {RAYLEIGH_MEDIAN:.2f} "
            "if σ is right (square window, Rayleigh), larger = σ too optimistic.",
        ])
    print(f"wall time {time.perf_counter() - start:.0f} s; {watch.note()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
