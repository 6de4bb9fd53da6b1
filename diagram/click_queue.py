"""The one thread-safe door from outside the diagram (browser, scripts) into it.

A producer (the PickServer's HTTP thread) calls ``put`` and may wait on the returned ticket;
the ClickToPointSelector drains the queue inside a declared event on the simulation thread and
resolves each ticket with the pick's result (a plain JSON-able dict).
"""

from __future__ import annotations

import collections
import threading

from diagram.types import Click


class ClickTicket:
    """A one-shot result slot that the simulation thread fills and an HTTP thread waits on."""

    def __init__(self, click: Click) -> None:
        self.click = click
        self._done = threading.Event()
        self._result: dict | None = None

    def resolve(self, result: dict) -> None:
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
    """A bounded, thread-safe FIFO of clicks; the oldest is dropped (and told so) when full."""

    def __init__(self, maxlen: int = 64) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen={maxlen!r} must be >= 1")
        self._lock = threading.Lock()
        self._items: collections.deque[ClickTicket] = collections.deque()
        self._maxlen = maxlen

    def put(self, click: Click) -> ClickTicket:
        ticket = ClickTicket(click)
        dropped = None
        with self._lock:
            if len(self._items) >= self._maxlen:
                dropped = self._items.popleft()
            self._items.append(ticket)
        if dropped is not None:
            dropped.resolve({"accepted": False,
                             "reason": f"dropped: more than {self._maxlen} clicks waiting"})
        return ticket

    def drain(self) -> list[ClickTicket]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
        return items

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
