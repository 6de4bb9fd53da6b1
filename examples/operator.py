"""An operator, scripted: clicks and commands sent to a running OperatorSession through the
pick page's own HTTP API (with the run's token, as the page sends them), each click followed
until it ends in a named outcome, with the physical bounds of its goal measured on the way.

The scenario tests and ``benchmarks/bench_sequences.py`` drive the example with it, so that
they run what the user runs: Meshcat on, the page publisher, the same modes.

Outcomes of a click: ``rejected`` (by the selector, with its reason), ``refused`` (the reach
refused the goal before moving, with its reason), ``blocked`` (with its reason), ``holding``
(a palm-first touch held), ``arrived`` (position-only reach), ``grasped`` / ``missed`` (the
hand on a wheel or handle grasp), ``stopped`` (the operator stopped it), or ``timeout``
(none of these within the click's time limit: a failure).
"""

from __future__ import annotations

import concurrent.futures
import json
import urllib.error
import urllib.request
from dataclasses import dataclass, field

import numpy as np

from diagram.cameras import project_to_pixel
from diagram.ground_truth import visible_surface_point
from examples.page import goal_outcome
from examples.session import OperatorSession

ENDS = ("rejected", "refused", "blocked", "holding", "arrived", "grasped", "missed", "stopped")
RECEIVE_TIMEOUT = 10.0   # wall s the HTTP request may take to reach the click queue


@dataclass
class ClickOutcome:
    """What one click came to, and the bounds measured over its goal."""

    target: str
    mode: str
    pixel: tuple
    seq: int | None = None              # the pick's number (the goal's too)
    pick: dict | None = None            # the selector's answer (the HTTP response)
    outcome: str = "timeout"
    reason: str = ""
    phase: str = ""                     # the reach's phase at the end
    peak_force: float = 0.0             # N, the largest arm-cabin contact force over the goal
    peak_force_phase: str = ""
    peak_force_pair: tuple = ()
    penetration: float = 0.0            # m, the deepest arm-cabin penetration over the goal
    hand_error: float | None = None     # m, at the end
    seconds: float = 0.0                # simulated s from the click to its outcome
    lines: list = field(default_factory=list)   # the terminal's lines meanwhile

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "pick"} | {
            "pick_reason": (self.pick or {}).get("reason")}


class Operator:
    """Sends what the page sends to ``session``'s server and steps the session meanwhile."""

    def __init__(self, session: OperatorSession) -> None:
        self.session = session
        self.server = session.server
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="operator")

    def close(self) -> None:
        self._pool.shutdown(wait=True)

    # ---- the HTTP API ----------------------------------------------------------------------

    def request(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.server.base_url.rstrip("/") + path, data=data,
                                     method=method,
                                     headers={"X-Pickreach-Token": self.server.token,
                                              "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=30) as response:
                return response.status, json.loads(response.read())
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read() or b"{}")

    def status(self) -> dict:
        code, body = self.request("GET", "/api/status")
        assert code == 200, body
        return body

    def post(self, path: str, body: dict) -> tuple[int, dict]:
        """POST through the page's API while the simulation goes on: the request waits for
        the simulation's answer, so it is sent from a thread, and the session is stepped only
        once the click is in the queue (the click's simulated time does not depend on how
        fast the HTTP thread was)."""
        queue = self.session.built.click_queue
        received = queue.received
        future = self._pool.submit(self.request, "POST", path, body)
        while not queue.wait_received(received, 0.05):
            if future.done():           # answered before the queue (400, 403, ...)
                return future.result()
        while not future.done():
            if not self.session.advance():
                break
        return future.result(timeout=RECEIVE_TIMEOUT)

    def command(self, kind: str) -> dict:
        """stop, undo (their own endpoints) or open, close (POST /api/hand)."""
        path, body = (("/api/hand", {"command": kind}) if kind in ("open", "close")
                      else (f"/api/{kind}", {}))
        code, answer = self.post(path, body)
        assert code == 200, (kind, code, answer)
        return answer

    # ---- clicks ----------------------------------------------------------------------------

    def pixel_of(self, target: str | np.ndarray) -> tuple[float, float, float]:
        """(u, v, stamp): where a named target (or a world point) is in the newest frame."""
        stereo = self.session.built.systems["stereo"]
        frame = stereo.frame(stereo.GetMyContextFromRoot(self.session.context))
        p_W = (visible_surface_point(target, frame.X_WC.translation())
               if isinstance(target, str) else np.asarray(target, float))
        u, v, _ = project_to_pixel(frame.X_WC, p_W, frame.cloud.intrinsics)
        return float(u), float(v), float(frame.cloud.header.stamp)

    def click(self, target: str | np.ndarray, mode: str = "point", *, preview: bool = False,
              name: str | None = None, at: tuple | None = None) -> dict:
        """Click ``target`` in the newest frame (or at ``at`` = (u, v, stamp): the same pixel
        of the same frame as an earlier preview, as the page's Execute sends it)."""
        u, v, stamp = at if at is not None else self.pixel_of(target)
        code, answer = self.post("/api/click", {"u": u, "v": v, "stamp": stamp, "mode": mode,
                                                "preview": preview})
        assert code == 200, (name or target, code, answer)
        return answer

    def click_and_follow(self, target: str | np.ndarray, mode: str = "point", *,
                         timeout: float = 10.0, name: str | None = None,
                         at: tuple | None = None) -> ClickOutcome:
        """Click ``target`` and step until its outcome, measuring the goal's bounds."""
        session = self.session
        label = name or (target if isinstance(target, str) else "point")
        lines0 = len(session.log.lines)
        t0 = session.time
        u, v, _ = at if at is not None else self.pixel_of(target)
        pick = self.click(target, mode, name=label, at=at)
        out = ClickOutcome(label, mode, (u, v), pick.get("seq"), pick)
        if not pick.get("accepted"):
            out.outcome, out.reason = "rejected", pick.get("reason", "")
        else:
            self._follow(out, t0 + timeout)
        out.seconds = session.time - t0
        out.lines = session.log.lines[lines0:]
        return out

    def _follow(self, out: ClickOutcome, deadline: float) -> None:
        session = self.session
        systems = session.built.systems
        reach, monitor = systems["reach"], systems["contact_monitor"]
        settled_since = None
        while session.time < deadline - 1e-9:
            if not session.advance():
                out.outcome, out.reason = "crashed", session.error or ""
                return
            rs = reach.status_output_port().Eval(reach.GetMyContextFromRoot(session.context))
            stats = monitor.stats_output_port().Eval(monitor.GetMyContextFromRoot(
                session.context))
            if stats.goal_seq == out.seq and rs.goal_seq == out.seq:
                if stats.goal_max_force >= out.peak_force:
                    out.peak_force = stats.goal_max_force
                    out.peak_force_phase = getattr(stats, "goal_force_phase", "")
                    out.peak_force_pair = tuple(getattr(stats, "goal_force_pair", ()))
                out.penetration = max(out.penetration, stats.goal_max_depth)
            out.phase, out.hand_error = rs.phase, rs.palm_error
            end = self._end(out.seq, rs, session.hand_status())
            if end is None:
                settled_since = None
                continue
            # Hold on a little after the end (a grasp settles, a touch presses) so that the
            # bounds cover what follows it too.
            settled_since = session.time if settled_since is None else settled_since
            if session.time - settled_since >= 0.5 - 1e-9 or end[0] in ("refused", "stopped"):
                out.outcome, out.reason = end
                return

    @staticmethod
    def _end(seq: int, rs, hand) -> tuple[str, str] | None:
        outcome = goal_outcome(rs, seq)
        if outcome is None or outcome["outcome"] == "checking":
            return None
        if outcome["outcome"] == "refused":
            return "refused", outcome["reason"]
        if rs.goal_seq != seq:
            return None
        if rs.phase == "stopped" or rs.mode == "stopped":
            return "stopped", rs.reason
        if rs.blocked:
            return "blocked", rs.reason
        if rs.grasp:
            if hand is not None and hand.goal_seq == seq and hand.state in ("grasped", "missed"):
                return hand.state, hand.reason
            return None
        if rs.approach != "none" and rs.phase == "holding":
            return "holding", ""
        if rs.approach == "none" and rs.mode == "arrived":
            return "arrived", ""
        return None
