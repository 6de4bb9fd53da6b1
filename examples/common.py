"""What both examples share: the command-line flags that map onto Config, and the log lines
(one per pick, goal, rejection and arrival, as the 2013 notes' ROS_INFO lines)."""

from __future__ import annotations

import argparse
import signal
import sys

from diagram.cameras import RENDERERS, default_renderer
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


def base_config(argv: list[str] | None) -> Config:
    """The Config that ``--config FILE`` names in ``argv`` (the defaults without one); the
    other flags then default to its values. Exits with status 2 on a bad file."""
    pre = argparse.ArgumentParser(add_help=False, usage="%(prog)s --config FILE.yaml ...")
    pre.add_argument("--config")
    known, _ = pre.parse_known_args(argv)
    if known.config is None:
        return Config()
    try:
        return Config.from_file(known.config)
    except (OSError, ValueError, RuntimeError) as e:
        pre.error(f"--config: {e}")
    raise AssertionError("unreachable")


def add_config_flags(parser: argparse.ArgumentParser, d: Config | None = None) -> None:
    """The scene and control flags, defaulting to ``d`` (the --config file's values)."""
    d = d or Config()
    g = parser.add_argument_group("scene and control")
    g.add_argument("--config", metavar="FILE.yaml", default=None,
                   help="start from this config (YAML or JSON: sections of diagram/config.py, "
                        "or a scripted_reach report, whose run.config is used); the flags "
                        "below override it")
    g.add_argument("--resolution", type=_resolution, default=(d.stereo.width, d.stereo.height),
                   metavar="WxH", help="stereo camera resolution (default %(default)s)")
    g.add_argument("--stereo-rate", type=_positive, default=d.stereo.rate_hz, metavar="HZ",
                   help="stereo frames per simulated second (default %(default)s)")
    g.add_argument("--stereo-mode", choices=("sgbm", "sgbm3way", "hh", "hh4"),
                   default=d.stereo.mode, help="OpenCV StereoSGBM mode (default %(default)s)")
    g.add_argument("--renderer", choices=RENDERERS, default=None,
                   help="the stereo cameras' render engine: vtk (headless) or gl "
                        "(RenderEngineGl, faster; needs an X display, e.g. xvfb-run); default "
                        "gl when $DISPLAY is set, else vtk")
    g.add_argument("--noise", type=float, default=d.stereo.noise_std, metavar="STD",
                   help="camera image noise, grey levels (default %(default)s)")
    g.add_argument("--mode", choices=("commanded", "actual"), default=d.reach.mode,
                   help="integrate onto the commanded angles (the 2013 notes' way: converges "
                        "despite droop) or the measured ones (gentle, keeps the droop); default "
                        "%(default)s")
    g.add_argument("--approach", choices=("normal", "ray", "none"), default=d.reach.approach,
                   help="how the hand meets a pick: palm first along the surface normal, along "
                        "the camera ray, or none (r_hand onto the point, position only, as the "
                        "2013 notes did); default %(default)s")
    g.add_argument("--no-anti-windup", action="store_false", dest="anti_windup",
                   default=d.reach.anti_windup,
                   help="let the joint command integrate without bound (as the 2013 notes' "
                        "node did)")
    g.add_argument("--max-step", type=_positive, default=d.reach.max_step, metavar="RAD",
                   help="max joint change per Jacobian-transpose step (default %(default)s)")
    g.add_argument("--reach-rate", type=_positive, default=1.0 / d.reach.period, metavar="HZ",
                   help="Jacobian-transpose steps per second (default %(default)s)")
    g.add_argument("--neck-scan", action="store_true", default=d.neck_scan.enabled,
                   help="sweep the neck slowly so that the cameras move")
    g.add_argument("--gravity-ff", action="store_true", default=d.plant.gravity_feedforward,
                   help="add gravity feed-forward to the arm's PD (no droop)")
    g.add_argument("--time-step", type=_positive, default=d.plant.time_step, metavar="S",
                   help="plant time step (default %(default)s)")
    add_lcm_flags(parser, d)
    add_recording_flags(parser, d)


def add_lcm_flags(parser: argparse.ArgumentParser, d: Config | None = None) -> None:
    """--lcm, --lcm-url, --lcm-commands (diagram/systems/lcm_bridge.py), defaulting to ``d``."""
    d = d or Config()
    g = parser.add_argument_group("LCM (picks, goals and status for other processes)")
    g.add_argument("--lcm", action="store_true", default=d.lcm.enabled,
                   help="publish every pick, the goal, the status, the stereo cloud and the "
                        "scene on LCM (meldis draws them)")
    g.add_argument("--lcm-url", default=d.lcm.url, metavar="URL",
                   help="the LCM URL (default %(default)s: stays on this machine; a ttl above "
                        "0 reaches others)")
    g.add_argument("--lcm-commands", action="store_true", default=d.lcm.commands,
                   help="with --lcm, also take clicks, commands and goals from LCM: any "
                        "process that can reach the URL can move the arm")


def add_recording_flags(parser: argparse.ArgumentParser, d: Config | None = None) -> None:
    """--record-mcap FILE.mcap, --foxglove (diagram/systems/recorder.py). The file is the
    flag's alone, never a --config file's, so a reproduced run keeps the recording it came
    from."""
    d = d or Config()
    g = parser.add_argument_group("recording (Foxglove: MCAP files and the live view)")
    g.add_argument("--record-mcap", metavar="FILE.mcap", default=None,
                   help="record the run's images, clouds, transforms, picks, goals and status "
                        "into this MCAP file (open it in Foxglove with "
                        "docs/foxglove_layout.json)")
    g.add_argument("--foxglove", action="store_true", default=d.recording.live,
                   help=f"the same channels live to Foxglove over WebSocket, on "
                        f"{d.recording.host}:{d.recording.port} (recording.host/port)")


def config_from_flags(args: argparse.Namespace, base: Config | None = None,
                      **overrides) -> Config:
    w, h = args.resolution
    cfg = (base or Config()).with_overrides(
        stereo={"width": w, "height": h, "rate_hz": args.stereo_rate, "mode": args.stereo_mode,
                "noise_std": args.noise,
                "renderer": args.renderer if args.renderer is not None else default_renderer()},
        reach={"mode": args.mode, "anti_windup": args.anti_windup, "approach": args.approach,
               "max_step": args.max_step, "period": 1.0 / args.reach_rate},
        neck_scan={"enabled": args.neck_scan},
        plant={"gravity_feedforward": args.gravity_ff, "time_step": args.time_step},
    )
    if hasattr(args, "lcm"):
        cfg = cfg.with_overrides(lcm={"enabled": args.lcm or args.lcm_commands,
                                      "url": args.lcm_url, "commands": args.lcm_commands})
        from diagram.systems.lcm_bridge import lcm_notices

        for line in lcm_notices(cfg.lcm):      # at start-up, before the diagram is built
            print(line, file=sys.stderr if line.startswith("WARNING") else sys.stdout,
                  flush=True)
    if hasattr(args, "record_mcap"):
        cfg = cfg.with_overrides(recording={"path": args.record_mcap, "live": args.foxglove})
        from diagram.systems.recorder import recording_notices

        for line in recording_notices(cfg.recording):
            print(line, file=sys.stderr if line.startswith("WARNING") else sys.stdout,
                  flush=True)
    return cfg.with_overrides(**overrides) if overrides else cfg


def _xyz(v) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"


def describe_pick(pick: dict) -> str:
    """One log line for one pick result (PickResult.to_dict()); a wheel or handle click says
    what the fit gave."""
    u, v = pick["pixel"]
    mode = pick.get("mode", "point")
    if mode == "goal":      # a goal given as a point (PICKREACH_GOAL_IN), not a pixel
        head = f"pick #{pick['seq']}, a goal from {pick.get('source', 'another process')}"
    else:
        head = f"pick #{pick['seq']} at pixel ({u:.1f}, {v:.1f})" + (
            f" ({mode} mode)" if mode != "point" else "")
    fit = pick.get("fit") or {}
    if pick["accepted"]:
        p = pick["point"]
        sigma = pick["uncertainty"] or 0.0
        line = (f"{head} accepted: {_xyz(p['xyz'])} m in {p['frame']} at stamp "
                f"{p['stamp']:.4f} s, {pick['support']} points, ±{sigma * 1000:.1f} mm")
        if fit.get("accepted"):
            line += (f"; {fit.get('shape', mode)} fit accepted ({fit.get('inliers', '?')} "
                     f"inliers, residual {1000 * (fit.get('residual') or 0.0):.1f} mm): the "
                     f"grasp point")
        return line
    return f"{head} rejected: {pick['reason']}"


class EventLog:
    """Prints one line for every pick (in order, none skipped), goal, rejection, arrival and
    block, like the ROS_INFO lines of the 2013 notes' nodes."""

    def __init__(self, stream=None) -> None:
        self._out = stream or sys.stdout
        self._pick_seq = 0
        self._goal_seq = 0
        self._mode = "idle"
        self._refused_seq = 0
        self._undo = ""
        self._hand = ("open", 0)
        self.lines: list[str] = []

    def say(self, t: float, text: str) -> None:
        """A line of the script's own (e.g. examples/clear_view.py's commands)."""
        self._say(t, text)

    def _say(self, t: float, text: str) -> None:
        line = f"[t={t:7.2f}] {text}"
        self.lines.append(line)
        print(line, file=self._out, flush=True)

    def new_picks(self, selector_status) -> list[dict]:
        """The pick results (dicts) not yet logged, oldest first; marks them logged."""
        if selector_status is None:
            return []
        picks = [r.to_dict() for r in selector_status.since(self._pick_seq)]
        if picks:
            self._pick_seq = picks[-1]["seq"]
        return picks

    def update(self, t: float, selector_status, reach_status, hand_status=None) -> list[dict]:
        """Logs what changed; returns the new pick results (for the page)."""
        picks = self.new_picks(selector_status)
        for pick in picks:
            self._say(t, describe_pick(pick))
        r = reach_status
        if r is None:
            return picks
        if r.refused_seq != self._refused_seq and r.refused_seq > 0:
            # The reach's own outcome of a pick's goal, with its own reason (the pick itself
            # was accepted: two outcomes of one click).
            self._refused_seq = r.refused_seq
            self._say(t, f"goal #{r.refused_seq} refused: {r.refused_reason}")
        if r.active_seq != self._goal_seq and r.active_seq > 0 and r.goal_time is not None \
                and r.goal_pelvis is not None and r.phase != "undo":
            self._goal_seq = r.active_seq
            self._mode = "reaching"
            what = f"{r.grasp} grasp" if r.grasp else "goal"
            self._say(t, f"goal #{r.active_seq} taken ({what}) in pelvis: "
                         f"{_xyz(r.goal_pelvis)} m, hand error {r.hand_error_norm * 1000:.1f} mm")
        if r.undo != self._undo:
            self._undo = r.undo
            if r.undo:
                self._say(t, r.undo)
        state = r.phase if r.approach != "none" else r.mode
        if state != self._mode and r.goal_time is not None:
            self._say(t, _phase_line(r, t - r.goal_time, hand_status))
            self._mode = state
        if hand_status is not None:
            self._hand_line(t, hand_status)
        return picks

    def _hand_line(self, t: float, h) -> None:
        """A line when the hand's state changes (closing, grasped, missed, opening, open)."""
        key = (h.state, h.goal_seq)
        if key == self._hand:
            return
        first = self._hand == ("open", 0)
        self._hand = key
        if first and h.state == "open":
            return
        fa, fb = h.finger_forces
        if h.state == "grasped":
            self._say(t, f"hand: grasped goal #{h.goal_seq}, both fingers on it "
                         f"({fa:.1f} N, {fb:.1f} N)")
        elif h.state == "missed":
            self._say(t, f"hand: missed goal #{h.goal_seq}: {h.reason}")
        else:
            self._say(t, f"hand: {h.state}" + (f" ({h.reason})" if h.reason else ""))


def _phase_line(r, since: float, hand=None) -> str:
    """One line for a phase change of the reach (ReachStatus; HandStatus for a grasp)."""
    if r.phase == "stopped":
        return "stopped by the operator: the arm holds where it is (a new pick or undo goes on)"
    if r.phase == "blocked" or r.mode == "blocked":
        return f"goal #{r.blocked_seq} blocked {since:.1f} s after the goal: {r.blocked_reason}"
    if r.phase == "undo":
        return "undo: going back in joint space to the pose held before the last goal"
    if r.approach == "none" or r.phase in ("reaching", "arrived"):
        if r.mode == "arrived":
            return (f"arrived: hand error {r.hand_error_norm * 1000:.1f} mm, {since:.1f} s "
                    f"after the goal")
        return f"reaching, hand error {r.hand_error_norm * 1000:.1f} mm"
    angle = f"{r.approach_angle_deg:.1f}°" if r.approach_angle_deg is not None else "?"
    if r.phase == "depart":
        return "depart: backing the palm out of the last contact along its normal"
    if r.phase == "pregrasp":
        return f"pre-grasp: palm to {r.pregrasp_pelvis and _xyz(r.pregrasp_pelvis)} m, axis " \
               f"along -normal"
    if r.phase == "approach":
        return (f"approach: pre-grasp reached in {r.pregrasp_time:.1f} s, palm {angle} off "
                f"the normal; moving in along it")
    fingers = ""
    if r.grasp and hand is not None:
        fingers = f", fingers {hand.finger_forces[0]:.1f} N and {hand.finger_forces[1]:.1f} N"
    if r.phase == "contact":
        return (f"contact {r.contact_time:.1f} s after the goal: palm {r.contact_force:.1f} N"
                f"{fingers}, palm {r.contact_angle_deg:.1f}° off the normal, "
                f"{r.palm_error * 1000:.1f} mm from the picked point")
    if r.phase == "holding":
        return f"holding: {r.contact_force:.1f} N on the palm{fingers}"
    return f"{r.phase}"


class StopSignals:
    """SIGINT (Ctrl-C) and SIGTERM stop a run cleanly, with its summary and exit status
    128 + signal number (130 for Ctrl-C).

    Before ``running()`` (while the diagram is built) the first signal raises
    KeyboardInterrupt at once; after it the signal only sets ``requested``, which the run loop
    checks between chunks. Any later signal is ignored with a note, so a second Ctrl-C never
    interrupts the clean-up.
    """

    def __init__(self, stream=None) -> None:
        self._out = stream or sys.stderr
        self.signum: int | None = None
        self._raise = True
        self._previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def exit_status(self) -> int:
        return 128 + int(self.signum) if self.signum is not None else 0

    def running(self) -> None:
        self._raise = False

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            print(f"\n{signal.Signals(signum).name}: already stopping", file=self._out,
                  flush=True)
            return
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: stopping", file=self._out, flush=True)
        if self._raise:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
