"""Accuracy and cost of the simulated stereo head (StereoDepthRenderer).

Run from the repository root as ``python -m benchmarks.bench_stereo`` (or
``python benchmarks/bench_stereo.py``); ``--quick`` runs fewer repeats and skips 2048x1088.

Table 1 compares the first stereo cloud of the diagram with ground truth: a Drake depth and
label render of the left camera at the cloud's capture pose (``frame.X_WC``). The diagram is
only initialized (``Simulator.Initialize``: the frame captured at t = 0), so the robot is still
in the pose the cloud was captured in when the truth is rendered.
Table 2 times one stereo frame (render both cameras, image noise, SGBM, triangulation) at
three image sizes and two SGBM modes, beside one Drake depth render and one colour render of
the same camera; table 2b times the renders on VTK and on GL (each in its own process, GL
under $DISPLAY or an Xvfb started for it). Table 3 scores the matcher on the Middlebury
motorcycle against stock SGBM; table 4 sets the coarse-to-fine option beside the default.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.math import RigidTransform  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402

from benchmarks.report import print_header, print_table, progress  # noqa: E402
from diagram.build import BuiltDiagram, build_diagram  # noqa: E402
from diagram.cameras import camera_intrinsics, pixel_points, render_cameras  # noqa: E402
from diagram.config import Config, StereoConfig  # noqa: E402
from diagram.ground_truth import ground_truth  # noqa: E402
from diagram.systems.stereo_frame import NoiseBank, StereoFrame, compute_frame  # noqa: E402
from diagram.systems.stereo_match import match_stereo  # noqa: E402
from diagram.systems.stereo_triangulate import depth_sigma  # noqa: E402
from models.geometry import SEAT_TOP_Z, shifter_handle_center  # noqa: E402

TEXTURED_BODIES = ("dashboard", "steering_wheel")   # with the cabin's floor mat and seat
TEXTURELESS_BODIES = ("cabin",)                     # less its floor mat and seat: the dash top,
                                                    # firewall, roof and pillars (uniform)
SHIFTER_BODY = "shifter"
SHIFTER_HANDLE_RADIUS = 0.035      # m, the textured sphere on top of the untextured lever
ERODE_PX = 5                       # px dropped along every label border (table 1)
RANGE_BINS = ((0.5, 0.75), (0.75, 1.0), (1.0, 1.5))  # m, true depth
EXTRA_BINS = ((0.4, 0.5),)         # m, nearer than the bins above (most of the steering wheel)
DISPARITY_ERROR = 0.25             # px, Δd of the stereo limit Δz ≈ z²·Δd/(f·B)
TARGET_VALID_TEXTURED = 0.85       # where the right camera sees the point within the search range
TARGET_VALID_TEXTURELESS = 0.10
TARGET_MEDIAN_REL = 0.005          # median |Δz| / z
TARGET_FRAME_S = 0.100             # whole stereo frame at 1024x544
CONTENDED = 0.10                   # share of the cores taken by others that spoils a timing
SIZES = ((640, 360), (1024, 544), (2048, 1088))
MODES = ("sgbm3way", "sgbm")


# ------------------------------------------------------------------------------ shared helpers
def bench_config(**stereo) -> Config:
    """The benchmark diagram: plant and stereo only, no selector, reach, Meshcat or page."""
    return Config(with_selector=False, with_reach=False).with_overrides(
        meshcat={"enabled": False}, stereo=stereo)


def capture(cfg: Config) -> tuple[BuiltDiagram, object, StereoFrame]:
    """Builds the diagram and initializes it: the frame captured at t = 0 (the robot still in
    its capture pose)."""
    built = build_diagram(cfg)
    context = built.create_context()
    Simulator(built.diagram, context).Initialize()
    stereo = built.systems["stereo"]
    return built, context, stereo.frame(stereo.GetMyContextFromRoot(context))


def query_object(built: BuiltDiagram, context):
    """The render scene's query object (what the stereo system renders with)."""
    sg = built.render_scene_graph
    return sg.get_query_output_port().Eval(sg.GetMyContextFromRoot(context))


def true_points(built: BuiltDiagram, context, X_WC) -> tuple[np.ndarray, np.ndarray]:
    """Every left pixel's true point (left optical frame, NaN where the depth render has none)
    and the label image (body index), rendered by Drake at the capture pose X_WC."""
    z, labels = ground_truth(built.render_scene_graph, context, built.config.stereo, X_WC)
    z = z.astype(np.float64)
    z[~(np.isfinite(z) & (z > 0))] = np.nan
    return pixel_points(z, camera_intrinsics(built.config.stereo)), labels.astype(np.int64)


def body_masks(built: BuiltDiagram, labels: np.ndarray, names: Sequence[str],
               erode_px: int) -> np.ndarray:
    """Pixels of the named bodies, each body's mask eroded by ``erode_px`` on its own (so that
    the border between two of them is dropped too)."""
    out = np.zeros(labels.shape, bool)
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
    for name in names:
        mask = labels == int(built.plant.GetBodyByName(name).index())
        if erode_px > 0:
            mask = cv2.erode(mask.astype(np.uint8), kernel) > 0
        out |= mask
    return out


def cabin_textured(built: BuiltDiagram, xyz_true: np.ndarray, X_WC, labels: np.ndarray
                   ) -> np.ndarray:
    """Cabin pixels on its textured parts, told by the true point in the vehicle frame (the
    world here): the floor mat (the floor's top face, z = 0) and the seat."""
    cabin = labels == int(built.plant.GetBodyByName("cabin").index())
    R, t = X_WC.rotation().matrix(), X_WC.translation()
    p = xyz_true @ R.T + t
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    with np.errstate(invalid="ignore"):
        floor = np.abs(z) < 0.005
        seat = (x < 0.21) & (np.abs(y) < 0.26) & (z < SEAT_TOP_Z + 0.61) & ~floor
    return cabin & (floor | seat)


def surface_masks(built: BuiltDiagram, xyz_true: np.ndarray, X_WC, labels: np.ndarray,
                  erode_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(textured, uniform) pixels, each part eroded by ``erode_px`` on its own."""
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)

    def erode(mask: np.ndarray) -> np.ndarray:
        return cv2.erode(mask.astype(np.uint8), kernel) > 0 if erode_px > 0 else mask

    mat = cabin_textured(built, xyz_true, X_WC, labels)
    cabin = body_masks(built, labels, TEXTURELESS_BODIES, 0)
    textured = body_masks(built, labels, TEXTURED_BODIES, erode_px) | erode(mat)
    return textured, erode(cabin & ~mat)


def seen_by_right(z_true: np.ndarray, focal: float, baseline: float, min_disparity: int,
                  num_disparities: int) -> np.ndarray:
    """Left pixels whose true point the right camera sees (not hidden behind a nearer surface:
    no pixel further right in the row lands on or left of its right-image column) with a true
    disparity inside the search range."""
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(np.isfinite(z_true) & (z_true > 0), focal * baseline / z_true, 0.0)
    u = np.arange(z_true.shape[1], dtype=np.float64)[None, :]
    right_u = u - d
    # The least right-image column of the pixels to the right of each pixel.
    after = np.minimum.accumulate(right_u[:, ::-1], axis=1)[:, ::-1]
    nearest_after = np.concatenate([after[:, 1:], np.full((d.shape[0], 1), np.inf)], axis=1)
    in_range = (d >= min_disparity) & (d < min_disparity + num_disparities) & (right_u >= 0)
    return in_range & (right_u < nearest_after)


class CpuWatch:
    """CPU time that other processes (and the hypervisor: steal) took while this run went on,
    from /proc/stat minus this process's own CPU time: the contention behind the timings."""

    def __init__(self) -> None:
        self._start = self._sample()

    @staticmethod
    def _sample() -> tuple[float, float, float] | None:
        try:
            with open("/proc/stat", encoding="ascii") as f:
                values = [int(x) for x in f.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        busy = sum(values[:8]) - values[3] - values[4]   # all but idle and iowait (guest is
        t = os.times()                                   # counted inside user already)
        return (time.perf_counter(), busy / os.sysconf("SC_CLK_TCK"),
                t.user + t.system + t.children_user + t.children_system)

    def other(self) -> tuple[float, float] | None:
        """(core-seconds used by others since the start, their share of all cores)."""
        end = self._sample()
        if self._start is None or end is None:
            return None
        wall = end[0] - self._start[0]
        other = max(end[1] - self._start[1] - (end[2] - self._start[2]), 0.0)
        return other, other / max(wall * (os.cpu_count() or 1), 1e-9)

    def note(self) -> str:
        result = self.other()
        if result is None:
            return "CPU used by other processes: unknown"
        other, share = result
        return (f"other processes used {other:.1f} core-s during the run ({share:.0%} of "
                f"{os.cpu_count()} cores)" + (": timings inflated" if share > 0.1 else ""))


def median_s(samples: Sequence[float]) -> float:
    return statistics.median(samples) if samples else math.nan


# ------------------------------------------------------------------------------ table 1
def shifter_parts(built: BuiltDiagram, xyz_true: np.ndarray, X_WC, shifter: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Splits shifter pixels into the textured handle (true point on the handle sphere) and the
    untextured lever (the rest)."""
    p_C = X_WC.inverse().multiply(np.asarray(shifter_handle_center(), float))
    dist = np.linalg.norm(xyz_true - p_C[None, None, :], axis=2)
    handle = shifter & (dist <= SHIFTER_HANDLE_RADIUS * 1.05)
    return handle, shifter & ~handle


def coverage_rows(built: BuiltDiagram, frame: StereoFrame, xyz_true, labels, noise: float
                  ) -> list[list[str]]:
    cfg = built.config.stereo
    valid = np.isfinite(frame.cloud.xyz[..., 2])
    searchable = np.zeros(valid.shape, bool)
    searchable[:, cfg.min_disparity + cfg.num_disparities:] = True
    k = camera_intrinsics(cfg)
    seen = seen_by_right(xyz_true[..., 2], k.fx, cfg.baseline, cfg.min_disparity,
                         cfg.num_disparities)
    raw_shifter = body_masks(built, labels, (SHIFTER_BODY,), 0)
    eroded_shifter = body_masks(built, labels, (SHIFTER_BODY,), ERODE_PX)
    raw_handle, raw_lever = shifter_parts(built, xyz_true, frame.X_WC, raw_shifter)
    er_handle, er_lever = shifter_parts(built, xyz_true, frame.X_WC, eroded_shifter)
    raw_tex, raw_uni = surface_masks(built, xyz_true, frame.X_WC, labels, 0)
    er_tex, er_uni = surface_masks(built, xyz_true, frame.X_WC, labels, ERODE_PX)
    surfaces = [
        ("textured (dash, wheel, mat)", raw_tex, er_tex, "≥", TARGET_VALID_TEXTURED),
        ("uniform (cabin panels)", raw_uni, er_uni, "≤", TARGET_VALID_TEXTURELESS),
        ("shifter (all)", raw_shifter, eroded_shifter, "", None),
        ("  shifter handle (textured)", raw_handle, er_handle, "", None),
        ("  shifter lever (untextured)", raw_lever, er_lever, "", None),
    ]
    rows = []
    for name, raw, eroded, sense, target in surfaces:
        inner = eroded & searchable
        visible = eroded & seen
        f_all = valid[raw].mean() if raw.any() else math.nan
        f_inner = valid[inner].mean() if inner.any() else math.nan
        f_seen = valid[visible].mean() if visible.any() else math.nan
        if target is None:
            tgt, ok = "-", "-"
        else:
            tgt = f"{sense} {target:.0%}"
            passed = [(f >= target) if sense == "≥" else (f <= target)
                      for f in (f_all, f_inner, f_seen)]
            ok = "/".join("yes" if p else "NO" for p in passed)
        rows.append([f"{noise:g}", name, f"{int(raw.sum())}", f"{f_all:.1%}", f"{int(inner.sum())}",
                     f"{f_inner:.1%}", f"{int(visible.sum())}", f"{f_seen:.1%}", tgt, ok])
    return rows


def error_rows(built: BuiltDiagram, frame: StereoFrame, xyz_true, labels, noise: float
               ) -> list[list[str]]:
    cfg = built.config.stereo
    k = camera_intrinsics(cfg)
    z_st = frame.cloud.xyz[..., 2].astype(np.float64)
    z_tr = xyz_true[..., 2]
    textured = surface_masks(built, xyz_true, frame.X_WC, labels, ERODE_PX)[0] & np.isfinite(z_tr)
    use = textured & np.isfinite(z_st)
    rows = []
    everything = (EXTRA_BINS[0][0], RANGE_BINS[-1][1])
    for lo, hi in (*EXTRA_BINS, *RANGE_BINS, everything):
        in_bin = (z_tr >= lo) & (z_tr < hi)
        sel = use & in_bin
        n = int(sel.sum())
        label = f"{lo:g}-{hi:g}" + {EXTRA_BINS[0]: " (extra)", everything: " (all)"}.get(
            (lo, hi), "")
        counts = [f"{int((textured & in_bin).sum())}", f"{n}"]
        if n == 0:
            rows.append([f"{noise:g}", label, *counts] + ["-"] * 10)
            continue
        dz = z_st[sel] - z_tr[sel]
        adz = np.abs(dz)
        rel = adz / z_tr[sel]
        z_med = float(np.median(z_tr[sel]))
        limit = float(depth_sigma(z_med, k.fx, cfg.baseline, DISPARITY_ERROR))
        med_rel = float(np.median(rel))
        rows.append([
            f"{noise:g}", label, *counts, f"{z_med:.3f}",
            f"{np.median(adz) * 1e3:.2f}", f"{med_rel:.3%}",
            f"{np.percentile(adz, 95) * 1e3:.2f}", f"{np.percentile(rel, 95):.3%}",
            f"{np.median(dz) * 1e3:+.2f}",
            f"{limit * 1e3:.2f}", f"{limit / z_med:.3%}",
            f"≤ {TARGET_MEDIAN_REL:.1%}", "yes" if med_rel <= TARGET_MEDIAN_REL else "NO",
        ])
    return rows


def accuracy_tables(noises: Sequence[float]) -> None:
    coverage, errors = [], []
    cfg = None
    for noise in noises:
        progress(f"table 1: capture at 1024x544, noise {noise:g}")
        built, context, frame = capture(bench_config(noise_std=float(noise)))
        cfg = built.config.stereo
        xyz_true, labels = true_points(built, context, frame.X_WC)
        coverage += coverage_rows(built, frame, xyz_true, labels, noise)
        errors += error_rows(built, frame, xyz_true, labels, noise)
    band = cfg.min_disparity + cfg.num_disparities
    k = camera_intrinsics(cfg)
    print_table(
        f"Table 1a. Valid stereo pixels per surface, {cfg.width}x{cfg.height}, "
        f"{cfg.mode}, block {cfg.block_size}, disparities {cfg.min_disparity}.."
        f"{band - 1}, texture threshold {cfg.texture_threshold:g}",
        ["noise", "surface", "px all", "valid all", "px inner", "valid inner", "px seen",
         "valid seen", "target", "ok"],
        coverage, left=2, notes=[
            "'all': every pixel of the surface; 'inner': the surface eroded "
            f"{ERODE_PX} px (11x11 square, per part)",
            f"and u >= {band} (SGBM cannot search the left {band} columns, so they are never "
            "valid); 'seen': eroded, and the right camera",
            "sees the true point (not hidden by a nearer surface) at a true disparity inside "
            "the search range. ok = all/inner/seen.",
            "Textured: dashboard body (face, console, pedals), wheel, the cabin's floor mat and "
            "seat; uniform: the rest of the cabin.",
            "Shifter handle/lever split by the true point's distance to the handle sphere "
            "(no target).",
        ])
    print_table(
        f"Table 1b. |Δz| = |z_stereo - z_true| on valid textured pixels (dashboard, wheel, "
        f"floor mat, each eroded {ERODE_PX} px), by true depth",
        ["noise", "z bin (m)", "px textured", "px valid", "median z", "med |Δz| mm", "med rel",
         "p95 |Δz| mm", "p95 rel", "bias mm", "limit mm", "limit rel", "target", "ok"],
        errors, left=2, notes=[
            f"limit = z²·Δd/(f·B) at the bin's median z, Δd = {DISPARITY_ERROR:g} px, "
            f"f = {k.fx:.1f} px, B = {cfg.baseline * 1e3:g} mm; rel = |Δz|/z per pixel; "
            "bias = median signed Δz",
            "px textured = eroded textured pixels with true z in the bin; px valid = those "
            "with a stereo point (the statistics' sample).",
        ])


# ------------------------------------------------------------------------------ table 2
def time_size(width: int, height: int, repeats: int) -> dict[str, dict[str, list[float]]]:
    """Per repeat: the stereo pair render, then each SGBM mode's noise/match/triangulate on that
    pair, a depth render and a colour render of the left camera (order rotated per repeat)."""
    cfg = bench_config(width=width, height=height)
    built, context, frame = capture(cfg)
    stereo = built.systems["stereo"]
    query = query_object(built, context)
    color_cam, depth_cam = render_cameras(cfg.stereo)
    world = built.render_scene_graph.world_frame_id()
    X_WC = frame.X_WC
    k = stereo.intrinsics
    mode_cfgs = {m: dataclasses.replace(cfg.stereo, mode=m) for m in MODES}
    # The camera noise exactly as the system adds it (a bank drawn once, offset per frame).
    noise = NoiseBank(k.height, k.width, 3, cfg.stereo.noise_std, cfg.stereo.seed)
    samples: dict[str, dict[str, list[float]]] = {
        name: {"render": [], "noise": [], "match": [], "triangulate": [], "total": []}
        for name in (*MODES, "depth", "color")}
    pair: list = []

    def stereo_pair() -> None:
        t0 = time.perf_counter()
        left, right, X, _ = stereo.render_pair(query)
        pair[:] = [left, right, X, time.perf_counter() - t0]

    def match(mode: str) -> Callable[[], None]:
        def run() -> None:
            left, right, X, render_s = pair
            t0 = time.perf_counter()
            f = compute_frame(0, 0.0, left, right, X, k, mode_cfgs[mode], render_s, noise)
            wall = time.perf_counter() - t0
            s = samples[mode]
            s["render"].append(render_s)
            s["match"].append(f.timing["match"])
            s["triangulate"].append(f.timing["triangulate"])
            s["noise"].append(wall - f.timing["match"] - f.timing["triangulate"])
            s["total"].append(render_s + wall)
        return run

    def drake_render(kind: str) -> Callable[[], None]:
        def run() -> None:
            t0 = time.perf_counter()
            if kind == "depth":
                np.array(query.RenderDepthImage(depth_cam, world, X_WC).data)
            else:
                np.array(query.RenderColorImage(color_cam, world, X_WC).data)
            dt = time.perf_counter() - t0
            samples[kind]["render"].append(dt)
            samples[kind]["total"].append(dt)
        return run

    others = [match(m) for m in MODES] + [drake_render("depth"), drake_render("color")]
    # Warm-up: the first VTK renders of each kind and the first SGBM calls are slow.
    for _ in range(2):
        stereo_pair()
        for fn in others:
            fn()
    for values in samples.values():
        for v in values.values():
            v.clear()
    for r in range(repeats):
        stereo_pair()
        shift = r % len(others)
        for fn in others[shift:] + others[:shift]:
            fn()
    return samples


def measure_size(width: int, height: int, repeats: int, retries: int
                 ) -> tuple[dict[str, dict[str, list[float]]], float | None, int]:
    """time_size, measured again (up to ``retries`` times) while other processes took more
    than CONTENDED of the cores; returns the least disturbed attempt, its contention and the
    number of attempts."""
    best = None
    for attempt in range(1, retries + 2):
        progress(f"table 2: {width}x{height}, {repeats} repeats (attempt {attempt})")
        watch = CpuWatch()
        samples = time_size(width, height, repeats)
        contention = watch.other()
        share = contention[1] if contention else None
        if best is None or (share is not None and (best[1] is None or share < best[1])):
            best = (samples, share)
        if share is None or share <= CONTENDED:
            break
        progress(f"  other processes took {share:.0%} of the cores: measuring again")
    return best[0], best[1], attempt


def cost_table(sizes: Sequence[tuple[int, int]], repeats: int, retries: int
               ) -> dict[str, float]:
    """Prints table 2; returns the default pipeline's frame less its render (ms) per size."""
    rows, rest = [], {}
    for width, height in sizes:
        samples, share, attempts = measure_size(width, height, repeats, retries)
        others = "?" if share is None else f"{share:.0%}"
        depth_ms = median_s(samples["depth"]["render"]) * 1e3
        d = samples[MODES[0]]
        rest[f"{width}x{height}"] = 1e3 * median_s(
            [t - r for t, r in zip(d["total"], d["render"], strict=True)])
        for name in (*MODES, "depth", "color"):
            s = samples[name]
            total_ms = median_s(s["total"]) * 1e3
            if name in MODES:
                what = f"stereo frame, {name}" + (" (default)" if name == "sgbm3way" else "")
                parts = [f"{median_s(s[p]) * 1e3:.1f}"
                         for p in ("render", "noise", "match", "triangulate")]
            else:
                what = ("Drake RenderDepthImage (1 camera)" if name == "depth"
                        else "Drake RenderColorImage (1 camera)")
                parts = [f"{median_s(s['render']) * 1e3:.1f}", "-", "-", "-"]
            target = "-"
            if name in MODES and (width, height) == (1024, 544):
                target = ("yes" if total_ms <= TARGET_FRAME_S * 1e3 else "NO") + \
                    f" (≤ {TARGET_FRAME_S * 1e3:.0f})"
            rows.append([f"{width}x{height}", what, *parts, f"{total_ms:.1f}",
                         f"{min(s['total']) * 1e3:.1f}", f"{1e3 / total_ms:.1f}",
                         f"{total_ms / depth_ms:.1f}", target, others, f"{attempts}"])
    cfg = StereoConfig()
    print_table(
        f"Table 2. Cost per stereo frame (ms, median of {repeats} repeats after 2 warm-up "
        f"rounds; {cfg.num_disparities} disparities, block {cfg.block_size}, noise "
        f"{cfg.noise_std:g})",
        ["size", "pipeline", "render", "noise", "match", "triang.", "total", "min total", "Hz",
         "x depth", "target", "others", "tries"],
        rows, left=2, notes=[
            "render = both cameras (StereoDepthRenderer.render_pair); noise = image noise and "
            "the rest of compute_frame outside",
            "match/triangulate; match = SGBM + texture mask + sub-pixel refinement; "
            "triangulate = xyz + cloud image;",
            "total = median of per-frame sums (min total: the least disturbed frame); Hz = 1 / "
            "total; x depth = total / one",
            "Drake depth render (the price of real stereo);",
            "others = share of the cores other processes took while this size was measured "
            f"(above {CONTENDED:.0%}: timings inflated;",
            f"then the size is measured again, at most {retries} extra attempt(s), and the "
            "least disturbed attempt is shown; tries = attempts made).",
        ])
    return rest


# ------------------------------------------------------------------------------ table 2b
def render_times(renderer: str, sizes: Sequence[tuple[int, int]], repeats: int
                 ) -> dict[str, dict[str, float]]:
    """Median wall seconds of the stereo pair render, one colour and one depth render of the
    left camera on ``renderer`` (this process: run one process per renderer), per size."""
    return {f"{w}x{h}": _render_times_at(renderer, w, h, repeats) for w, h in sizes}


def _render_times_at(renderer: str, width: int, height: int, repeats: int) -> dict[str, float]:
    cfg = bench_config(width=width, height=height, renderer=renderer)
    built, context, frame = capture(cfg)
    stereo = built.systems["stereo"]
    query = query_object(built, context)
    color_cam, depth_cam = render_cameras(cfg.stereo)
    world = built.render_scene_graph.world_frame_id()
    # A camera 100 m above the cabin looking up sees nothing: the render's fixed cost (clear,
    # passes, read-back) without a fragment of the scene.
    X_empty = RigidTransform([0.0, 0.0, 100.0])
    runs = {"pair": lambda: stereo.render_pair(query),
            "color": lambda: np.array(query.RenderColorImage(color_cam, world, frame.X_WC).data),
            "depth": lambda: np.array(query.RenderDepthImage(depth_cam, world, frame.X_WC).data),
            "color_empty": lambda: np.array(
                query.RenderColorImage(color_cam, world, X_empty).data)}
    times: dict[str, list[float]] = {name: [] for name in runs}
    for r in range(repeats + 2):                        # two warm-up rounds
        for name, run in runs.items():
            t0 = time.perf_counter()
            run()
            if r >= 2:
                times[name].append(time.perf_counter() - t0)
    return {name: median_s(v) for name, v in times.items()}


def renderer_table(sizes: Sequence[tuple[int, int]], repeats: int,
                   match_ms: dict[str, float]) -> None:
    """Table 2b: VTK against GL (under $DISPLAY or an Xvfb started here), each renderer in its
    own process (GL and VTK do not share one well: diagram/cameras.py)."""
    import json
    import subprocess

    from benchmarks.bench_realtime import _Xvfb

    xvfb = _Xvfb()
    results = {}
    try:
        for renderer in ("vtk", "gl"):
            env = dict(os.environ)
            env.pop("DISPLAY", None)
            if renderer == "gl":
                if xvfb.display is None:
                    progress("table 2b: no $DISPLAY and Xvfb did not start: gl skipped")
                    continue
                env["DISPLAY"] = xvfb.display
            progress(f"table 2b: {renderer} renders, {repeats} repeats")
            spec = json.dumps({"renderer": renderer, "sizes": [list(x) for x in sizes],
                               "repeats": repeats})
            run = subprocess.run([sys.executable, "-m", "benchmarks.bench_stereo",
                                  "--render-times", spec], env=env, capture_output=True,
                                 text=True, timeout=600)
            if run.returncode != 0:
                progress(f"table 2b: {renderer} failed: {run.stderr[-500:]}")
                continue
            results[renderer] = json.loads(run.stdout.strip().splitlines()[-1])
    finally:
        xvfb.close()
    rows = []
    for width, height in sizes:
        size = f"{width}x{height}"
        vtk_depth = results.get("vtk", {}).get(size, {}).get("depth", math.nan)
        for renderer, by_size in results.items():
            t = by_size[size]
            frame = t["pair"] * 1e3 + match_ms.get(size, math.nan)
            rows.append([size, renderer, f"{t['pair'] * 1e3:.1f}", f"{t['color'] * 1e3:.1f}",
                         f"{t['color_empty'] * 1e3:.1f}", f"{t['depth'] * 1e3:.1f}",
                         f"{match_ms.get(size, math.nan):.1f}",
                         f"{frame:.1f}", f"{frame / (vtk_depth * 1e3):.1f}"])
    print_table(
        f"Table 2b. Renderers: the stereo pair, one colour and one depth render (ms, median of "
        f"{repeats} after 2 warm-up rounds), each renderer in its own process",
        ["size", "renderer", "pair", "colour", "colour, empty view", "depth", "rest of frame",
         "frame", "x vtk depth"],
        rows, left=2, notes=[
            "rest of frame = noise + match + triangulate of the default (sgbm3way) row of table "
            "2; frame = pair + rest; x vtk depth = frame / one VTK depth render.",
            "colour, empty view = the same camera 100 m above the cabin, looking up at nothing: "
            "the fixed cost of a colour render (VTK: its FXAA and depth-peeling passes);",
            "the rest of a colour render is Drake's colour shading per covered pixel in "
            "software.",
            "gl runs under $DISPLAY or an Xvfb started for it (RenderEngineGl on Mesa's "
            "llvmpipe here); both renderers' clouds have the same accuracy "
            "(docs/architecture.md, Renderers).",
        ])


# ------------------------------------------------------------------------------ table 3
# The real pair: Middlebury 2014 "motorcycle" (Scharstein et al., GCPR 2014), quarter size as
# scikit-image ships it with its ground truth (disparity px; +inf where there is none).
REAL_NUM_DISPARITIES = 64          # the ground truth spans 7.2-59.9 px
REAL_BLOCK = 3
REAL_BAD = (0.5, 1.0, 2.0)         # px, bad-x thresholds
REAL_TARGET_DENSITY = 0.85


def stock_sgbm(left_rgb: np.ndarray, right_rgb: np.ndarray, num_disparities: int,
               block_size: int = REAL_BLOCK) -> np.ndarray:
    """Stock OpenCV StereoSGBM, 3-way, as its documentation sets it up (P1 = 8·b², P2 = 32·b²,
    uniqueness 10, speckles 100 px / 2, left-right check 1 px), from disparity 0, on the grey
    images: its whole-pixel/16 output, NaN where it has none. Nothing of ours."""
    left = cv2.cvtColor(left_rgb, cv2.COLOR_RGB2GRAY)
    right = cv2.cvtColor(right_rgb, cv2.COLOR_RGB2GRAY)
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
        P1=8 * block_size ** 2, P2=32 * block_size ** 2, disp12MaxDiff=1, uniquenessRatio=10,
        speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    raw = matcher.compute(left, right)
    out = raw.astype(np.float32) / 16.0
    out[raw <= 0] = np.nan
    return out


def disparity_scores(disparity: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """density = share of the pixels with ground truth that have a disparity; bad-x = share of
    those with |d - d_true| > x px; median |error| (px) over them."""
    has_truth = np.isfinite(truth)
    both = has_truth & np.isfinite(disparity)
    err = np.abs(disparity[both] - truth[both])
    scores = {"density": float(both.sum() / has_truth.sum()),
              "median": float(np.median(err)) if err.size else math.nan}
    for x in REAL_BAD:
        scores[f"bad-{x:g}"] = float(np.mean(err > x)) if err.size else math.nan
    return scores


def real_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left RGB, right RGB, ground-truth disparity with NaN where none) of the motorcycle."""
    from skimage.data import stereo_motorcycle

    left, right, truth = stereo_motorcycle()
    truth = np.asarray(truth, np.float32).copy()
    truth[~np.isfinite(truth)] = np.nan      # the file marks "no ground truth" with +inf
    return left, right, truth


def real_pair_scores(repeats: int = 3) -> dict[str, dict[str, float]]:
    """Ours (match_stereo: the config's defaults with the pair's search range and block 3) and
    stock SGBM, both in this run on the motorcycle pair: scores and median time (s)."""
    left, right, truth = real_pair()
    runs = {
        "stock SGBM 3-way": lambda: stock_sgbm(left, right, REAL_NUM_DISPARITIES),
        "match_stereo (ours)": lambda: match_stereo(
            left, right, REAL_NUM_DISPARITIES, min_disparity=0, block_size=REAL_BLOCK),
        "ours, SGBM stage only": lambda: match_stereo(
            left, right, REAL_NUM_DISPARITIES, min_disparity=0, block_size=REAL_BLOCK,
            texture_threshold=0, refine_iterations=0),
    }
    out = {}
    for name, run in runs.items():
        times = []
        for _ in range(max(repeats, 1)):
            t0 = time.perf_counter()
            disparity = run()
            times.append(time.perf_counter() - t0)
        out[name] = {**disparity_scores(disparity, truth), "time": median_s(times)}
    return out


def real_pair_table(repeats: int) -> None:
    progress("table 3: Middlebury 2014 motorcycle, ours against stock SGBM")
    scores = real_pair_scores(repeats)
    stock = scores["stock SGBM 3-way"]
    rows = []
    for name, s in scores.items():
        ok = "-"
        if name == "match_stereo (ours)":
            passed = [s["density"] >= REAL_TARGET_DENSITY, s["bad-1"] <= stock["bad-1"],
                      s["bad-2"] <= stock["bad-2"], s["median"] <= stock["median"]]
            ok = "/".join("yes" if p else "NO" for p in passed)
        rows.append([name, f"{s['density']:.3f}", *(f"{s[f'bad-{x:g}']:.2%}" for x in REAL_BAD),
                     f"{s['median']:.3f}", f"{s['time'] * 1e3:.0f}", ok])
    print_table(
        f"Table 3. Real pair: Middlebury 2014 motorcycle (741x500, skimage.data), "
        f"{REAL_NUM_DISPARITIES} disparities from 0, block {REAL_BLOCK}, both in this run",
        ["matcher", "density", *(f"bad-{x:g}" for x in REAL_BAD), "med |err| px", "ms", "ok"],
        rows, left=1, notes=[
            "density = share of ground-truth pixels with a disparity; bad-x = share of those off "
            "by more than x px;",
            f"ok = density ≥ {REAL_TARGET_DENSITY:g} / bad-1, bad-2, median ≤ stock's. Stock: "
            "OpenCV's documented set-up (P1 8b², P2 32b², uniqueness 10,",
            "speckle 100/2, LR 1 px), whole pixels/16. Ours: the config's defaults, "
            "min_disparity 0 and block 3 (the pair's).",
        ])


# ------------------------------------------------------------------------------ table 4
def coarse_to_fine_table(repeats: int) -> None:
    """The coarse-to-fine option beside the full-resolution default, all in this run: match time
    on one rendered 1024x544 pair (the two interleaved per repeat), the first frame's Table 1
    columns, and the Middlebury motorcycle's scores against its ground truth."""
    progress("table 4: coarse-to-fine against the full-resolution default")
    noise = StereoConfig().noise_std
    variants = {False: "full resolution (default)", True: "coarse-to-fine"}
    results = {}
    for c2f in variants:
        built, context, frame = capture(bench_config(coarse_to_fine=c2f))
        xyz_true, labels = true_points(built, context, frame.X_WC)
        results[c2f] = {"built": built, "context": context,
                        "coverage": coverage_rows(built, frame, xyz_true, labels, noise),
                        "errors": error_rows(built, frame, xyz_true, labels, noise)}
    built, context = results[False]["built"], results[False]["context"]
    stereo = built.systems["stereo"]
    left, right, X, _ = stereo.render_pair(query_object(built, context))
    k = stereo.intrinsics
    bank = NoiseBank(k.height, k.width, 3, noise, StereoConfig().seed)
    cfgs = {c2f: dataclasses.replace(built.config.stereo, coarse_to_fine=c2f) for c2f in variants}
    times: dict[bool, list[float]] = {c2f: [] for c2f in variants}
    for r in range(repeats + 1):                         # the first round warms up
        for c2f in (variants if r % 2 else tuple(reversed(tuple(variants)))):
            f = compute_frame(r, 0.0, left, right, X, k, cfgs[c2f], 0.0, bank)
            if r:
                times[c2f].append(f.timing["match"] + f.timing["triangulate"])
    real_left, real_right, truth = real_pair()
    stock = disparity_scores(stock_sgbm(real_left, real_right, REAL_NUM_DISPARITIES), truth)
    rows = []
    for c2f, name in variants.items():
        res = results[c2f]
        tex, uni = res["coverage"][0], res["coverage"][1]
        every = res["errors"][-1]                        # the 0.4-1.5 m (all) row
        bins_ok = all(row[-1] == "yes" for row in res["errors"])
        cov_ok = tex[-1].split("/")[2] == "yes" and uni[-1].split("/")[2] == "yes"
        real = disparity_scores(match_stereo(
            real_left, real_right, REAL_NUM_DISPARITIES, min_disparity=0,
            block_size=REAL_BLOCK, coarse_to_fine=c2f), truth)
        real_ok = (real["density"] >= REAL_TARGET_DENSITY and real["bad-1"] <= stock["bad-1"]
                   and real["bad-2"] <= stock["bad-2"] and real["median"] <= stock["median"])
        rows.append([name, f"{median_s(times[c2f]) * 1e3:.1f}", tex[7], uni[7], every[5],
                     every[7], "yes" if bins_ok and cov_ok else "NO",
                     f"{real['density']:.3f}", *(f"{real[f'bad-{x:g}']:.2%}" for x in REAL_BAD),
                     f"{real['median']:.3f}", "yes" if real_ok else "NO"])
    rows.append(["stock SGBM 3-way (real pair only)", "-", "-", "-", "-", "-", "-",
                 f"{stock['density']:.3f}", *(f"{stock[f'bad-{x:g}']:.2%}" for x in REAL_BAD),
                 f"{stock['median']:.3f}", "-"])
    print_table(
        f"Table 4. Coarse-to-fine (StereoConfig.coarse_to_fine) against the full-resolution "
        f"default, 1024x544, noise {noise:g}, both in this run",
        ["matcher", "match+tri ms", "valid tex seen", "valid uniform seen", "med |Δz| mm",
         "p95 |Δz| mm", "cabin ok", "real density", *(f"real bad-{x:g}" for x in REAL_BAD),
         "real med px", "real ok"], rows, left=1, notes=[
            f"match+tri = match_stereo + triangulation on one rendered pair (median of {repeats}, "
            "the two interleaved); valid/|Δz| = table 1a's 'seen' and table 1b's '0.4-1.5 (all)' "
            "row of each one's first frame;",
            "cabin ok = every table 1b bin's median target and both table 1a 'seen' targets; "
            "real = the Middlebury motorcycle (table 3's set-up), real ok = table 3's targets "
            "against stock SGBM.",
        ])


# ------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="3 repeats, no 2048x1088 (about a quarter of the full run)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timing repeats per size (default 15, --quick 3)")
    parser.add_argument("--render-times", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--retries", type=int, default=None,
                        help="re-measure a size this many times at most while other processes "
                        f"take more than {CONTENDED * 100:.0f}%% of the cores (default 2, "
                        "--quick 0)")
    args = parser.parse_args(argv)
    if args.render_times is not None:                # table 2b's child: one renderer
        import json

        spec = json.loads(args.render_times)
        with contextlib.redirect_stdout(sys.stderr):
            result = render_times(spec["renderer"], [tuple(x) for x in spec["sizes"]],
                                  spec["repeats"])
        print(json.dumps(result))
        return 0
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 15)
    if repeats < 1:
        parser.error(f"--repeats={repeats} must be >= 1")
    retries = args.retries if args.retries is not None else (0 if args.quick else 2)
    if retries < 0:
        parser.error(f"--retries={retries} must be >= 0")
    sizes = SIZES[:2] if args.quick else SIZES

    start = time.perf_counter()
    watch = CpuWatch()
    print_header("Stereo head benchmark: StereoDepthRenderer accuracy and cost"
                 + (" (--quick)" if args.quick else ""))
    real_pair_table(repeats)
    accuracy_tables((StereoConfig().noise_std, 0.0))
    coarse_to_fine_table(max(repeats, 5))
    rest = cost_table(sizes, repeats, retries)
    renderer_table(sizes, max(repeats, 5), rest)
    print(f"wall time {time.perf_counter() - start:.0f} s; {watch.note()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
