"""Clearing the cameras' view before a scripted click, as an operator would do it.

When the named target the script is about to click is hidden from the cameras while the arm
holds an earlier goal (the forearm in front of the shifter after a dashboard point, say),
a click there lands on the arm and is refused. An operator who cannot see the target first
moves the arm out of the way. ViewClearer does the same through the operator's own commands:
"open" if the hand is closed on an object, then "undo" (back, in joint space, to the pose
the arm held before the last goal: after one goal, the start pose). It clicks once the undo
says it is there and a frame captured after that has come in. It tries once per target, and
gives up after CLEAR_TIMEOUT simulated seconds; the click then goes where the target was
projected, and its outcome says what happened.
"""

from __future__ import annotations

from collections.abc import Callable

from diagram.types import OperatorCommand

CLEAR_TIMEOUT = 12.0    # simulated s from the first command to the view cleared


class ViewClearer:
    """A small state machine, polled while a named target is due: ``ready`` is True when
    the click may go."""

    def __init__(self, queue, say: Callable[[float, str], None]) -> None:
        self._queue, self._say = queue, say
        self._step: str | None = None     # None, "open", "undo", "frame"
        self._since = 0.0
        self._there_at = 0.0
        self._tried: set[int] = set()
        self.notes: dict[int, str] = {}   # id(plan) -> what was done before its click

    def _send(self, kind: str, t: float, plan, why: str) -> None:
        self._queue.put(OperatorCommand(kind, source="script"))
        self.notes[id(plan)] = (self.notes.get(id(plan), "") + f"{kind} at {t:.2f} s; ")
        self._say(t, f"{plan.target}: {why}: {kind}")

    def ready(self, t: float, plan, hidden_now: Callable[[], str], reach_status,
              hand_status, frame_stamp: float) -> bool:
        if self._step is None:
            if id(plan) in self._tried or reach_status.active_seq <= 0:
                return True
            hidden = hidden_now()
            if not hidden or "outside the image" in hidden:
                return True
            self._tried.add(id(plan))
            self._since = t
            self._say(t, f"{plan.target} is {hidden}; clearing the view first, as an "
                         f"operator would")
            if hand_status is not None and hand_status.closed_on_object:
                self._step = "open"
                self._send("open", t, plan, "the hand holds an object")
            else:
                self._step = "undo"
                self._send("undo", t, plan, "back to the pose before the last goal")
            return False
        if t - self._since > CLEAR_TIMEOUT + 1e-9:
            self._say(t, f"{plan.target}: the view was not cleared within {CLEAR_TIMEOUT} s; "
                         f"clicking where it is")
            self.notes[id(plan)] += "not cleared in time"
            self._step = None
            return True
        if self._step == "open":
            if hand_status is not None and hand_status.state == "open" and \
                    reach_status.phase not in ("release", "depart"):
                self._step = "undo"
                self._send("undo", t, plan, "back to the pose before the last goal")
            return False
        if self._step == "undo":
            undo = reach_status.undo or ""
            if undo.endswith(": there") or undo.startswith("undo: nothing") or \
                    (reach_status.blocked and undo):
                self._step, self._there_at = "frame", t
                self.notes[id(plan)] += undo
            return False
        if frame_stamp > self._there_at:            # "frame": a view of the arm moved away
            self._step = None
            return True
        return False
