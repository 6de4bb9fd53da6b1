"""Headless scripted reaches: pick pixels at given times or named scene targets one after
another, run as fast as the machine allows, write a JSON report and PNG pictures.

    python -m examples.scripted_reach --target shifter_handle --target steering_wheel \\
        --report out/report.json --plot-dir out/
    python -m examples.scripted_reach --pick 840 380 --at 0.5 --duration 6
    python -m examples.scripted_reach --grasp wheel --target steering_wheel
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydrake.systems.analysis import Simulator
from tqdm import tqdm

from diagram.build import BuiltDiagram, build_diagram
from diagram.cameras import pixel_points, project_to_pixel
from diagram.click_queue import ClickQueue
from diagram.config import STAMP_TOLERANCE
from diagram.ground_truth import ground_truth, named_target_points, visible_surface_point
from diagram.systems.recorder import close_all as close_recordings
from diagram.systems.shape_fit import angle_between_deg
from diagram.types import Click
from examples.clear_view import ViewClearer
from examples.common import (
    EventLog,
    StopSignals,
    add_config_flags,
    base_config,
    config_from_flags,
)
from models import geometry as model

CHUNK = 0.05          # s of simulated time between looks at the diagram
VISIBLE_TOLERANCE = 0.015   # m: a pixel shows a target whose visible surface point is this near
VISIBLE_SHARE = 0.6         # ... and a click there sees it when this share of its window does


@dataclass
class PickPlan:
    target: str | None            # a named scene target, or None for a pixel pick
    pixel: tuple | None = None    # (u, v) for a pixel pick
    at: float | None = None       # when to click (pixel picks; targets go when the last is done)


@dataclass
class PickRecord:
    plan: PickPlan
    at: float
    pixel: tuple
    image_stamp: float
    ticket: object
    image: np.ndarray | None = None   # the cloud image the click was made on (RGB)
    result: dict | None = None
    blocked_reason: str = ""
    normal: list | None = None          # approach normal in pelvis
    phase: str | None = None            # the integrator's phase when the pick ended
    pregrasp_time: float | None = None
    contact_time: float | None = None
    approach_error_deg: float | None = None
    penetration_max: float | None = None
    peak_force: float | None = None
    peak_force_phase: str = ""          # the reach's phase at the step of the peak force
    peak_force_pair: list | None = None  # (arm body, other body) of the peak force
    peak_force_time: float | None = None
    hidden: str = ""                    # a target hidden from the camera (what hides it)
    cleared_view: str = ""              # the commands sent to clear the view before the click
    final_palm_error: float | None = None
    pick_error: float | None = None
    goal_pelvis: list | None = None
    arrived_at: float | None = None
    final_hand_error: float | None = None
    done_at: float | None = None
    grasp: str = ""                     # "wheel" or "handle" for a grasp, "" for a pick
    fit: dict | None = None
    fit_error: dict | None = None
    grasp_pose: dict | None = None
    closed_on_object: bool | None = None
    time_to_grasp: float | None = None
    hand_state: str | None = None
    feasibility: dict | None = None     # the plan-before-execute check's verdict
    min_clearance: float | None = None  # m, least arm-obstacle distance the repulsion saw
    path: dict | None = None            # the way planned round a local minimum, if one was

    def report(self) -> dict:
        r = self.result or {}
        point = r.get("point")
        return {
            "target": self.plan.target,
            "pixel": [round(float(p), 2) for p in self.pixel],
            "at": round(self.at, 4),
            "image_stamp": self.image_stamp,
            "accepted": bool(r.get("accepted")),
            "reason": r.get("reason", "not handled"),
            "point": ({"frame": point["frame"], "stamp": point["stamp"], "xyz": point["xyz"]}
                      if point else None),
            "support": r.get("support"),
            "uncertainty": r.get("uncertainty"),
            "pick_error": self.pick_error,
            "goal_pelvis": self.goal_pelvis,
            "time_to_arrive": (round(self.arrived_at - self.at, 3)
                               if self.arrived_at is not None else None),
            "final_hand_error": self.final_hand_error,
            "blocked_reason": self.blocked_reason,
            "normal": self.normal,
            "phase": self.phase,
            "pregrasp_time": self.pregrasp_time,
            "contact_time": self.contact_time,
            "approach_error_deg": self.approach_error_deg,
            "penetration_max": self.penetration_max,
            "peak_force": self.peak_force,
            "peak_force_phase": self.peak_force_phase,
            "peak_force_pair": self.peak_force_pair,
            "peak_force_time": self.peak_force_time,
            "hidden": self.hidden,
            "cleared_view": self.cleared_view,
            "final_palm_error": self.final_palm_error,
            "feasible": ({"verdict": self.feasibility["feasible"],
                          "seconds": round(self.feasibility["seconds"], 4),
                          "reason": self.feasibility["reason"]}
                         if self.feasibility else None),
            "min_clearance": self.min_clearance,
            "path": ({"why": self.path["why"], "found": self.path["found"],
                      "waypoints": self.path["waypoints"],
                      "seconds": round(self.path["seconds"], 4)} if self.path else None),
            **({"grasp": self.grasp, "fit": self.fit, "fit_error": self.fit_error,
                "grasp_pose": self.grasp_pose, "closed_on_object": self.closed_on_object,
                "time_to_grasp": self.time_to_grasp, "hand_state": self.hand_state}
               if self.grasp else {}),
        }


def _parse(argv):
    parser = argparse.ArgumentParser(
        prog="python -m examples.scripted_reach",
        description="Headless scripted picks and reaches with a JSON report and PNG plots.")
    parser.add_argument("--pick", nargs=2, type=float, action="append", default=[],
                        metavar=("U", "V"), help="click pixel (U column, V row); repeatable")
    parser.add_argument("--at", type=float, action="append", default=[], metavar="T",
                        help="simulated time of the matching --pick (one per --pick)")
    names = sorted(named_target_points())
    parser.add_argument("--target", action="append", default=[], choices=names,
                        help="pick a named scene target (projected into the camera at the "
                             "time of the click); repeatable, picked one after another")
    parser.add_argument("--grasp", choices=("wheel", "handle"), default=None,
                        help="grasp instead of pick: each --target or --pick seeds a fit of "
                             "the wheel's torus or the shifter ball's sphere, and the hand "
                             "closes on it")
    parser.add_argument("--first-at", type=float, default=0.5, metavar="T",
                        help="when the first --target is clicked (default %(default)s s)")
    parser.add_argument("--timeout", type=float, default=8.0, metavar="S",
                        help="give up on a target's arrival after this long (default "
                             "%(default)s s)")
    parser.add_argument("--settle", type=float, default=1.0, metavar="S",
                        help="keep reaching this long after arrival before the next target "
                             "(default %(default)s s)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds (default: until every pick is done)")
    parser.add_argument("--report", metavar="FILE.json", default=None, help="write the report")
    parser.add_argument("--plot-dir", metavar="DIR", default=None,
                        help="write hand_error.png and clicks.png here")
    parser.add_argument("--meshcat", action="store_true", help="also draw in Meshcat")
    parser.add_argument("--record", metavar="FILE.html", default=None,
                        help="record the run with Meshcat into a standalone HTML file")
    parser.add_argument("--no-clear-view", dest="clear_view", action="store_false",
                        help="click a --target even when the arm hides it from the cameras "
                             "(default: open the hand if it holds an object and undo first, "
                             "as an operator would; examples/clear_view.py)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    base = base_config(argv)
    add_config_flags(parser, base)
    args = parser.parse_args(argv)
    args.base_config = base
    if args.report and args.record_mcap is None:     # every reported run leaves a recording
        args.record_mcap = str(Path(args.report).with_name("run.mcap"))
    if len(args.at) != len(args.pick):
        parser.error(f"give one --at per --pick: {len(args.pick)} --pick and {len(args.at)} "
                     f"--at")
    if not args.pick and not args.target:
        parser.error("nothing to do: give --target NAME or --pick U V --at T")
    for t in args.at:
        if t < 0:
            parser.error(f"--at {t} must be >= 0")
    if args.duration is not None and args.duration <= 0:
        parser.error(f"--duration {args.duration} must be positive")
    return args


def _latest_frame(built: BuiltDiagram, context):
    stereo = built.systems["stereo"]
    return stereo.frame(stereo.GetMyContextFromRoot(context))


def _truth_at_pixel(built: BuiltDiagram, context, frame, u: float, v: float):
    """The true surface point under pixel (u, v) of ``frame`` (its optical frame), from a Drake
    depth render at the frame's capture pose."""
    z, _ = ground_truth(built.render_scene_graph, context, built.config.stereo, frame.X_WC)
    iu, iv = math.floor(u + 0.5), math.floor(v + 0.5)
    k = frame.cloud.intrinsics
    if not (0 <= iu < k.width and 0 <= iv < k.height) or not np.isfinite(z[iv, iu]):
        return None
    return pixel_points(z, k)[iv, iu]


def _visible_pixel(built: BuiltDiagram, context, frame, target: str
                   ) -> tuple[float, float, str]:
    """Where to click ``target`` in ``frame``, as an operator clicks what is in view: the
    projected pixel of its visible surface point if stereo has a point there and most of the
    stereo points in the selector's window around it are on the target (a Drake depth render
    at the frame's pose: a pixel shows the target when its true surface point is within
    VISIBLE_TOLERANCE of the target's), else the pixel
    nearest it whose window does; (u, v, "") or, when none does (an arm in front, say), the
    projected pixel and "hidden: ..."."""
    p_W = visible_surface_point(target, frame.X_WC.translation())
    k = frame.cloud.intrinsics
    u, v, _ = project_to_pixel(frame.X_WC, p_W, k)
    p_C = frame.X_WC.inverse().multiply(p_W)
    iu, iv = math.floor(u + 0.5), math.floor(v + 0.5)
    if not (0 <= iu < k.width and 0 <= iv < k.height):
        return u, v, "hidden: outside the image"
    z, _ = ground_truth(built.render_scene_graph, context, built.config.stereo, frame.X_WC)
    gap = np.linalg.norm(pixel_points(z, k) - p_C, axis=2)
    # Of the stereo points in the selector's window (what its robust pick sees), the share on
    # the target; and stereo at the pixel itself (an operator clicks a non-red pixel).
    valid = np.isfinite(frame.cloud.xyz[:, :, 2])
    on = valid & np.isfinite(gap) & (gap <= VISIBLE_TOLERANCE)
    w = built.config.selector.window_radius
    box = (2 * w + 1, 2 * w + 1)
    count = cv2.boxFilter(valid.astype(np.float32), -1, box, normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    share = cv2.boxFilter(on.astype(np.float32), -1, box, normalize=False,
                          borderType=cv2.BORDER_CONSTANT) / np.maximum(count, 1.0)
    good = (share >= VISIBLE_SHARE) & on
    if good[iv, iu]:
        return u, v, ""
    radius = max(4, int(0.05 * k.fx / max(p_C[2], 0.1)))    # 5 cm around it, in pixels
    rows, cols = np.nonzero(good[max(0, iv - radius):iv + radius + 1,
                                 max(0, iu - radius):iu + radius + 1])
    if len(rows) == 0:
        return u, v, (f"hidden: no pixel within {radius} px of {target}'s has stereo whose "
                      f"window's points are {VISIBLE_SHARE:.0%} on it (at its own pixel "
                      f"{share[iv, iu]:.0%}: something is in front)")
    rows, cols = rows + max(0, iv - radius), cols + max(0, iu - radius)
    best = int(np.argmin((cols - u) ** 2 + (rows - v) ** 2))
    return float(cols[best]), float(rows[best]), ""


def run(args, stop: StopSignals | None = None) -> dict:
    cfg = config_from_flags(args, args.base_config,
                            meshcat={"enabled": bool(args.meshcat or args.record)})
    queue = ClickQueue()
    # Pipelined: frame k is matched in a worker while physics runs and published one period
    # later with its capture stamp; as deterministic as the synchronous path, 11 % faster here
    # (realtime factor 0.515 -> 0.57 for the wheel bottom then the shifter).
    built = build_diagram(cfg, click_queue=queue, pipelined_stereo=True)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.set_target_realtime_rate(0.0)
    visualizer = built.systems.get("meshcat_visualizer")
    if args.record and visualizer is not None:
        visualizer.StartRecording()
    sim.Initialize()
    if stop is not None:
        stop.running()
    if built.meshcat is not None:
        print(f"Meshcat: {built.meshcat.web_url()}", flush=True)

    plans = [PickPlan(None, (u, v), t) for (u, v), t in zip(args.pick, args.at, strict=True)]
    plans.sort(key=lambda p: p.at)
    targets = [PickPlan(name) for name in args.target]
    reach = built.systems["reach"]
    reach_ctx = reach.GetMyContextFromRoot(context)
    hand = built.systems["hand"]
    hand_ctx = hand.GetMyContextFromRoot(context)
    selector = built.systems["selector"]
    monitor = built.systems["contact_monitor"]
    tol = cfg.reach.arrive_tolerance
    records: list[PickRecord] = []
    active: PickRecord | None = None
    log = EventLog()
    clearer = ViewClearer(queue, log.say)
    errors_t: list[tuple[float, float]] = []
    wall0 = time.perf_counter()
    duration = args.duration
    bar = ("{l_bar}{bar}| {n:.2f}/{total:.2f} sim s [{elapsed}{postfix}]" if duration
           else "{n:.2f} sim s [{elapsed}{postfix}]")
    # A line every 5 s of wall time when stderr is a file or a pipe, not a stream of \r.
    progress = tqdm(total=duration, disable=args.no_progress, file=sys.stderr, bar_format=bar,
                    mininterval=0.25 if sys.stderr.isatty() else 5.0)
    next_target_time = args.first_at

    def submit(plan: PickPlan, t: float) -> PickRecord:
        frame = _latest_frame(built, context)
        hidden = ""
        if plan.target is not None:
            u, v, hidden = _visible_pixel(built, context, frame, plan.target)
        else:
            u, v = plan.pixel
        ticket = queue.put(Click(float(u), float(v), frame.cloud.header.stamp, "script",
                                 mode=args.grasp or "point"))
        return PickRecord(plan, t, (u, v), frame.cloud.header.stamp, ticket,
                          image=np.ascontiguousarray(frame.cloud_rgba[:, :, :3]),
                          grasp=args.grasp or "", hidden=hidden)

    while stop is None or not stop.requested:
        t = context.get_time()
        if duration is not None and t >= duration - 1e-9:
            break
        # Start the next pick when it is due.
        if active is None or active.done_at is not None:
            if plans and plans[0].at <= t + 1e-9:
                active = submit(plans.pop(0), t)
                records.append(active)
            elif targets and not plans and t >= next_target_time - 1e-9 and (
                    not args.clear_view or clearer.ready(
                        t, targets[0], lambda: _visible_pixel(
                            built, context, _latest_frame(built, context), targets[0].target)[2],
                        reach.status_output_port().Eval(reach_ctx),
                        hand.status_output_port().Eval(hand_ctx),
                        _latest_frame(built, context).cloud.header.stamp)):
                active = submit(targets.pop(0), t)
                active.cleared_view = clearer.notes.get(id(active.plan), "")
                records.append(active)
            elif not plans and not targets and duration is None:
                break
        sim.AdvanceTo(t + CHUNK if duration is None else min(t + CHUNK, duration))
        t = context.get_time()
        status = reach.status_output_port().Eval(reach_ctx)
        progress.set_postfix_str(f"pick {len(records)}, arm {status.mode}", refresh=False)
        progress.update(t - progress.n)
        log.update(t, selector.status_output_port().Eval(selector.GetMyContextFromRoot(
            context)), status)
        if status.hand_error_norm is not None:
            errors_t.append((t, status.hand_error_norm))
        rec = active
        if rec is None or rec.done_at is not None:
            continue
        if rec.result is None and rec.ticket.done():
            rec.result = rec.ticket.wait(0)
            frame = _frame_with_stamp(built, context, rec.image_stamp)
            if rec.result.get("fit") and frame is not None:
                rec.fit = rec.result["fit"]
                rec.fit_error = _fit_error(rec.fit, frame.X_WC)
            if rec.result.get("accepted") and frame is not None and not rec.grasp:
                truth = _truth_at_pixel(built, context, frame, *rec.pixel)
                if truth is not None:
                    rec.pick_error = float(np.linalg.norm(np.array(
                        rec.result["point"]["xyz"]) - truth))
            if not rec.result.get("accepted"):
                rec.done_at = t
                next_target_time = t
        # The pick's point, once the selector accepted it (a rejected grasp keeps its seed).
        point = ((rec.result or {}).get("point") or {}) if (rec.result or {}).get("accepted") \
            else {}
        if point and status.refused_seq == point.get("seq"):
            # Refused by the reach (before moving: no collision-free pre-grasp; a stamp too
            # old; a point on the robot): the arm kept its goal. Its own reason.
            rec.feasibility = status.feasibility
            rec.blocked_reason = status.refused_reason
            rec.phase = "rejected"
            rec.done_at = t
            next_target_time = t
        elif point and status.active_seq == point.get("seq"):   # the reach pursues this pick
            rec.goal_pelvis = list(status.goal_pelvis)
            rec.final_hand_error = status.hand_error_norm
            rec.feasibility = status.feasibility
            rec.min_clearance = status.goal_min_clearance
            rec.path = status.path
            if rec.arrived_at is None and status.mode == "arrived":
                rec.arrived_at = t
            rec.blocked_reason = (status.blocked_reason if status.blocked
                                  and status.blocked_seq == point.get("seq") else "")
            rec.normal = list(status.normal_pelvis) if status.normal_pelvis else None
            rec.phase = status.phase
            rec.pregrasp_time = status.pregrasp_time
            rec.contact_time = status.contact_time
            rec.approach_error_deg = status.contact_angle_deg
            rec.final_palm_error = status.palm_error
            if rec.grasp:
                hand_status = hand.status_output_port().Eval(hand_ctx)
                rec.hand_state = hand_status.state
                rec.grasp_pose = {"frame": "pelvis", "point": rec.goal_pelvis,
                                  "normal": rec.normal,
                                  "palm_x": list(status.palm_x_pelvis)
                                  if status.palm_x_pelvis else None}
                if hand_status.goal_seq == status.goal_seq:
                    rec.closed_on_object = hand_status.closed_on_object
                    if hand_status.state == "grasped" and rec.time_to_grasp is None:
                        rec.time_to_grasp = round(t - rec.at, 3)
                    if hand_status.state == "missed":
                        rec.blocked_reason = f"missed: {hand_status.reason}"
                # A grasp has arrived when the hand holds the object, not at the touch.
                rec.arrived_at = (rec.at + rec.time_to_grasp if rec.time_to_grasp is not None
                                  else None)
            stats = monitor.stats_output_port().Eval(monitor.GetMyContextFromRoot(context))
            if stats.goal_seq == point.get("seq"):
                rec.penetration_max = stats.goal_max_depth
                rec.peak_force = stats.goal_max_force
                rec.peak_force_phase = stats.goal_force_phase
                rec.peak_force_pair = list(stats.goal_force_pair)
                rec.peak_force_time = stats.goal_force_time
        settled = rec.arrived_at is not None and t - rec.arrived_at >= args.settle - 1e-9
        timed_out = t - rec.at >= args.timeout - 1e-9
        if rec.result is not None and (settled or timed_out or rec.blocked_reason) and (
                plans or targets or duration is None):
            rec.done_at = t
            next_target_time = t
    progress.close()
    wall = time.perf_counter() - wall0
    sim_t = context.get_time()
    report = {
        "run": {"sim_seconds": round(sim_t, 4), "wall_seconds": round(wall, 3),
                "realtime_factor": round(sim_t / wall, 3) if wall > 0 else None,
                "config": cfg.to_dict()},
        "picks": [r.report() for r in records],
    }
    if args.record and visualizer is not None:
        visualizer.StopRecording()
        visualizer.PublishRecording()
        Path(args.record).write_text(built.meshcat.StaticHtml())
        print(f"recording written to {args.record}")
    if args.plot_dir:
        _plots(Path(args.plot_dir), built, context, records, errors_t, tol)
    return report


def _fit_error(fit: dict, X_WC) -> dict | None:
    """The fit against the model's true shape, in the cloud's frame: centre (mm) and, for the
    wheel, axis (degrees)."""
    if not fit.get("accepted") or fit.get("center") is None:
        return None
    X_CW = X_WC.inverse()
    if fit["shape"] == "torus":
        centre = X_CW @ np.array(model.WHEEL_CENTER)
        axis = X_CW.rotation() @ np.array(model.wheel_axis())
        angle = angle_between_deg(np.array(fit["axis"]), axis)
        return {"centre_mm": round(float(np.linalg.norm(np.array(fit["center"]) - centre))
                                   * 1000, 3), "axis_deg": round(min(angle, 180 - angle), 3)}
    centre = X_CW @ np.array(model.shifter_handle_center())
    return {"centre_mm": round(float(np.linalg.norm(np.array(fit["center"]) - centre)) * 1000,
                               3)}


def _frame_with_stamp(built, context, stamp):
    frame = _latest_frame(built, context)
    if abs(frame.cloud.header.stamp - stamp) <= STAMP_TOLERANCE:
        return frame
    # The selector keeps recent clouds; for the truth we only need the capture pose, which the
    # transform store has: rebuild X_WC from it.
    store = built.systems["transforms"]
    buffer = store.transforms_output_port().Eval(store.GetMyContextFromRoot(context))
    try:
        X_WC = buffer.lookup("world", "left_camera_optical_frame", stamp)
    except LookupError:
        return None
    return type(frame)(frame.index, frame.cloud, frame.cloud_rgba, frame.left_rgba, X_WC, {})


def _plots(out: Path, built, context, records, errors_t, tol) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 4), dpi=110)
    if errors_t:
        t, e = np.array(errors_t).T
        ax.semilogy(t, np.maximum(e, 1e-4) * 1000, lw=1.5, label="hand error")
    ax.axhline(tol * 1000, color="tab:green", ls="--", lw=1, label=f"{tol * 1000:.0f} mm")
    for r in records:
        ax.axvline(r.at, color="tab:orange", lw=0.8)
        ax.annotate(r.plan.target or f"({r.pixel[0]:.0f},{r.pixel[1]:.0f})", (r.at, 0.98),
                    xycoords=("data", "axes fraction"), rotation=90, va="top", fontsize=8)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("|p_goal - p_hand| (mm)")
    ax.set_title("right hand error, goals in pelvis")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "hand_error.png")
    plt.close(fig)
    _click_panels(out / "clicks.png", records)


# Colour-blind-safe marker colours (Okabe & Ito, 2008), BGR: blue for an accepted pick,
# orange for a rejected one; shapes differ too (circle / cross).
_ACCEPTED_BGR = (178, 114, 0)
_REJECTED_BGR = (0, 159, 230)


def _click_panels(path: Path, records, panel_width: int = 480) -> None:
    """One panel per pick: the cloud image the click was made on, the click marked, and the
    pick's outcome and error written under it."""
    panels = []
    for i, r in enumerate(records):
        if r.image is None:
            continue
        img = cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR)
        scale = panel_width / img.shape[1]
        img = cv2.resize(img, (panel_width, round(img.shape[0] * scale)),
                         interpolation=cv2.INTER_AREA)
        u, v = (round(c * scale) for c in r.pixel)
        res = r.result or {}
        ok = bool(res.get("accepted"))
        color = _ACCEPTED_BGR if ok else _REJECTED_BGR
        cv2.circle(img, (u, v), 10, (255, 255, 255), 4, cv2.LINE_AA)
        if ok:
            cv2.circle(img, (u, v), 10, color, 2, cv2.LINE_AA)
        else:
            for d in (-1, 1):
                cv2.line(img, (u - 8, v - 8 * d), (u + 8, v + 8 * d), color, 2, cv2.LINE_AA)
        if ok:
            err = (f", pick error {r.pick_error * 1000:.1f} mm" if r.pick_error is not None
                   else "")
            text = f"#{i + 1} {r.plan.target or ''} accepted{err}"
        else:
            text = f"#{i + 1} rejected: {res.get('reason', 'not handled')}"
        caption = np.full((44, panel_width, 3), 255, np.uint8)
        cv2.putText(caption, text[:70], (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        cv2.putText(caption, f"clicked at t={r.at:.2f} s on the image stamped "
                             f"{r.image_stamp:.2f} s", (6, 36), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (60, 60, 60), 1, cv2.LINE_AA)
        panels.append(np.vstack([img, caption]))
    if not panels:
        return
    cols = min(2, len(panels))
    blank = np.full_like(panels[0], 255)
    rows = [np.hstack(panels[k:k + cols] + [blank] * (cols - len(panels[k:k + cols])))
            for k in range(0, len(panels), cols)]
    cv2.imwrite(str(path), np.vstack(rows))


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    stop = StopSignals()
    try:
        report = run(args, stop)
    except KeyboardInterrupt:           # a signal while the diagram was being built
        return stop.exit_status or 130
    finally:
        close_recordings()              # the MCAP file finalized, whatever happened
        stop.restore()
    for p in report["picks"]:
        if p.get("grasp"):
            fit, fe = p.get("fit") or {}, p.get("fit_error") or {}
            print(f"{p['grasp']} grasp from {p['target'] or p['pixel']}: "
                  + (f"fit {fit.get('inliers')} inliers, residual "
                     f"{(fit.get('residual') or 0) * 1000:.2f} mm, error {fe}; " if fe else
                     f"rejected: {p['reason']}; ")
                  + (f"grasped in {p['time_to_grasp']:.2f} s, peak force "
                     f"{p['peak_force']:.1f} N" if p.get("time_to_grasp") else
                     f"hand {p.get('hand_state')}, {p.get('blocked_reason') or 'not grasped'}"))
            continue
        err = p["final_hand_error"]
        print(f"{p['target'] or 'pixel'} at {p['pixel']}: "
              f"{'accepted' if p['accepted'] else 'rejected: ' + p['reason']}"
              + (f", pick error {p['pick_error'] * 1000:.1f} mm" if p["pick_error"] else "")
              + (f", arrived in {p['time_to_arrive']:.2f} s" if p["time_to_arrive"] else "")
              + (f", final hand error {err * 1000:.1f} mm" if err is not None else ""))
    run_info = report["run"]
    print(f"simulated {run_info['sim_seconds']:.2f} s in {run_info['wall_seconds']:.1f} s "
          f"(realtime factor {run_info['realtime_factor']})")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2))
        print(f"report written to {args.report}")
    return stop.exit_status


if __name__ == "__main__":
    sys.exit(main())
