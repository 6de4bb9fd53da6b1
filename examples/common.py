"""What both examples share: the command-line flags that map onto Config, and the log lines
(one per pick, goal, rejection and arrival, as the seed's ROS_INFO lines)."""

from __future__ import annotations

import argparse
import sys

from diagram.config import Config


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution {text!r} must look like 1024x544") from None
    if not (64 <= w <= 4096 and 64 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"resolution {text!r}: each side must be 64..4096 px")
    return w, h


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return value


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    d = Config()
    g = parser.add_argument_group("scene and control")
    g.add_argument("--resolution", type=_resolution, default=(d.stereo.width, d.stereo.height),
                   metavar="WxH", help="stereo camera resolution (default %(default)s)")
    g.add_argument("--stereo-rate", type=_positive, default=d.stereo.rate_hz, metavar="HZ",
                   help="stereo frames per simulated second (default %(default)s)")
    g.add_argument("--stereo-mode", choices=("sgbm", "sgbm3way", "hh", "hh4"),
                   default=d.stereo.mode, help="OpenCV StereoSGBM mode (default %(default)s)")
    g.add_argument("--noise", type=float, default=d.stereo.noise_std, metavar="STD",
                   help="camera image noise, grey levels (default %(default)s)")
    g.add_argument("--mode", choices=("commanded", "actual"), default=d.reach.mode,
                   help="integrate onto the commanded angles (the seed, converges despite droop)"
                        " or the measured ones (gentle, keeps the droop); default %(default)s")
    g.add_argument("--no-anti-windup", action="store_true",
                   help="let the joint command integrate without bound (the seed's behaviour)")
    g.add_argument("--max-step", type=_positive, default=d.reach.max_step, metavar="RAD",
                   help="max joint change per Jacobian-transpose step (default %(default)s)")
    g.add_argument("--reach-rate", type=_positive, default=1.0 / d.reach.period, metavar="HZ",
                   help="Jacobian-transpose steps per second (default %(default)s)")
    g.add_argument("--neck-scan", action="store_true",
                   help="sweep the neck slowly so that the cameras move")
    g.add_argument("--gravity-ff", action="store_true",
                   help="add gravity feed-forward to the arm's PD (no droop)")
    g.add_argument("--time-step", type=_positive, default=d.plant.time_step, metavar="S",
                   help="plant time step (default %(default)s)")


def config_from_flags(args: argparse.Namespace, **overrides) -> Config:
    w, h = args.resolution
    cfg = Config().with_overrides(
        stereo={"width": w, "height": h, "rate_hz": args.stereo_rate, "mode": args.stereo_mode,
                "noise_std": args.noise},
        reach={"mode": args.mode, "anti_windup": not args.no_anti_windup,
               "max_step": args.max_step, "period": 1.0 / args.reach_rate},
        neck_scan={"enabled": args.neck_scan},
        plant={"gravity_feedforward": args.gravity_ff, "time_step": args.time_step},
    )
    return cfg.with_overrides(**overrides) if overrides else cfg


def _xyz(v) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"


class EventLog:
    """Prints one line for each new pick, goal, rejection and arrival."""

    def __init__(self, stream=None) -> None:
        self._out = stream or sys.stdout
        self._pick_count = 0
        self._goal_seq = 0
        self._rejected = 0
        self._arrived = False
        self._goal_time = None
        self._paused = False
        self.lines: list[str] = []

    def _say(self, t: float, text: str) -> None:
        line = f"[t={t:7.2f}] {text}"
        self.lines.append(line)
        print(line, file=self._out, flush=True)

    def update(self, t: float, selector_status: dict | None, reach_status: dict | None) -> None:
        if selector_status is not None:
            count = selector_status["accepted"] + selector_status["rejected"]
            if count != self._pick_count:
                self._pick_count = count
                pick = selector_status["last_pick"]
                if pick and pick["accepted"]:
                    p = pick["point"]
                    sigma = pick["uncertainty"] or 0.0
                    self._say(t, f"pick accepted: {_xyz(p['xyz'])} m in {p['frame']} at stamp "
                                 f"{p['stamp']:.2f} s, {pick['support']} points, "
                                 f"±{sigma * 1000:.1f} mm")
                elif pick:
                    self._say(t, f"pick rejected: {pick['reason']}")
        if reach_status is not None:
            if reach_status["num_rejected"] != self._rejected:
                self._rejected = reach_status["num_rejected"]
                self._say(t, f"goal rejected: {reach_status['reason']}")
            if reach_status["goal_seq"] != self._goal_seq and not reach_status["rejected"]:
                self._goal_seq = reach_status["goal_seq"]
                self._arrived = False
                self._goal_time = t
                self._say(t, f"new goal in pelvis: {_xyz(reach_status['goal_pelvis'])} m")
            if reach_status["arrived"] and not self._arrived and self._goal_time is not None:
                self._arrived = True
                self._say(t, f"arrived: hand error {reach_status['hand_error_norm'] * 1000:.1f}"
                             f" mm, {t - self._goal_time:.1f} s after the goal")
            if reach_status["paused"] and not self._paused:
                self._say(t, "hand blocked: integration paused (anti-windup), pressing with "
                             "bounded force")
            self._paused = reach_status["paused"]
