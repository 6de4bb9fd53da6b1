"""The one thread-safe door from outside the diagram (browser, scripts) into it.

A producer (the PickServer's HTTP thread) calls ``put`` and may wait on the returned ticket.
Every click gets a number (1, 2, 3, ... in arrival order), as ``LcmSubscriberSystem`` counts
received messages. The ClickToPointSelector reads the clicks after the number it has in its
Context (``pending``), without removing them, so that an update that is computed but not
committed (a test calling ``CalcUnrestrictedUpdate``, a cloned Context) loses nothing; once the
simulator has committed the update, a publish event hands the results back (``commit``), which
resolves the tickets and lets the clicks leave the queue. Operator commands take the same door
and are numbered with the clicks; the CommandRouter consumes them as the selector consumes the
clicks, each reading and committing only its own ``kind`` ("command" or "click").
"""

from __future__ import annotations

import threading
from collections.abc import Mapping

from diagram.types import Click, OperatorCommand

KINDS = ("click", "command")
"""What a consumer takes from the queue: "command" an OperatorCommand, "click" anything else."""


def _check_kind(kind: str | None) -> None:
    if kind is not None and kind not in KINDS:
        raise ValueError(f"kind={kind!r} must be one of {', '.join(KINDS)} (or None: all)")


def _of_kind(ticket: ClickTicket, kind: str | None) -> bool:
    return kind is None or isinstance(ticket.click, OperatorCommand) == (kind == "command")


class ClickTicket:
    """A one-shot result slot that the simulation thread fills and an HTTP thread waits on."""

    def __init__(self, click: Click | OperatorCommand, index: int) -> None:
        self.click = click
        self.index = index
        self._done = threading.Event()
        self._result: dict | None = None

    def resolve(self, result: dict) -> None:
        if not self._done.is_set():
            self._result = result
            self._done.set()

    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> dict | None:
        """The result, or None if the simulation has not handled the click within ``timeout`` s."""
        if self._done.wait(timeout):
            return self._result
        return None


class ClickQueue:
    """A bounded, thread-safe FIFO of numbered clicks; when it is full the oldest waiting click
    is dropped, and its ticket says so."""

    def __init__(self, maxlen: int = 64) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen={maxlen!r} must be >= 1")
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._items: list[ClickTicket] = []
        self._received = 0
        self._maxlen = maxlen
        self._snapshot: tuple[float, tuple] | None = None    # (time, items) of pending(at=)

    @property
    def maxlen(self) -> int:
        return self._maxlen

    def put(self, click: Click | OperatorCommand) -> ClickTicket:
        """Queue a click (or an operator's stop/undo, which takes the same door in order)."""
        with self._lock:
            self._received += 1
            ticket = ClickTicket(click, self._received)
            dropped = self._items.pop(0) if len(self._items) >= self._maxlen else None
            self._items.append(ticket)
            self._arrived.notify_all()
        if dropped is not None:
            dropped.resolve({"accepted": False, "seq": None,
                             "reason": f"dropped: more than maxlen={self._maxlen} clicks "
                                       f"waiting for the simulation"})
        return ticket

    def pending(self, after: int, kind: str | None = None, at: float | None = None
                ) -> list[tuple[int, Click | OperatorCommand]]:
        """(number, click) of the clicks numbered above ``after`` that are still queued, oldest
        first; of one ``kind`` only when given (KINDS). Reading removes nothing.

        ``at``: the simulated time of the reading. Readers that pass the same time see the
        same arrivals (those queued at the first such reading), so the selector and the
        CommandRouter split one arrival order between them: a command sent after a click is
        never taken before it."""
        _check_kind(kind)
        with self._lock:
            items = self._items
            if at is not None:
                if self._snapshot is None or self._snapshot[0] != at:
                    self._snapshot = (at, tuple(self._items))
                items = self._snapshot[1]
            return [(t.index, t.click) for t in items if t.index > after and _of_kind(t, kind)]

    def commit(self, upto: int, results: Mapping[int, dict], kind: str | None = None) -> None:
        """The clicks numbered up to ``upto`` (of ``kind`` only, when given) are handled: resolve
        their tickets with ``results`` (by number) and take them out of the queue."""
        _check_kind(kind)
        with self._lock:
            done = [t for t in self._items if t.index <= upto and _of_kind(t, kind)]
            self._items = [t for t in self._items
                           if not (t.index <= upto and _of_kind(t, kind))]
        for ticket in done:
            ticket.resolve(results.get(ticket.index, {
                "accepted": False, "seq": None,
                "reason": "the selector's result for this click is no longer kept"}))

    def first_index(self, kind: str | None = None) -> int | None:
        """The number of the oldest queued click (of ``kind``, when given), None when there is
        none."""
        _check_kind(kind)
        with self._lock:
            return next((t.index for t in self._items if _of_kind(t, kind)), None)

    def wait_received(self, count: int, timeout: float) -> bool:
        """Blocks until more than ``count`` clicks have been received in all, or for
        ``timeout`` s; whether they have (a consumer with nothing to do waits here for the
        next click instead of polling)."""
        with self._arrived:
            return self._arrived.wait_for(lambda: self._received > count, timeout)

    @property
    def received(self) -> int:
        with self._lock:
            return self._received

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
