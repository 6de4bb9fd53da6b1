"""Clicks, operator commands and goals from other processes over LCM, into the ClickQueue.

``LcmInbox`` subscribes to the raw bytes of the three channels on a DrakeLcm (its handlers run
when LcmInterfaceSystem handles the subscriptions, on the simulation thread) and decodes each
message itself, so that bad bytes are counted and answered instead of thrown inside the
simulator; a message it can take enters the ClickQueue as the page's clicks do, through the
same door, and is answered by the selector on PICKREACH_PICK. ``LcmCommandReceiver`` is the
diagram's view of it: its counters, copied into the Context periodically.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.click_queue import ClickQueue
from diagram.systems.lcm_messages import (
    MessageError,
    click_from_bytes,
    command_from_bytes,
    goal_from_bytes,
)


@dataclass(frozen=True)
class LcmInputStats:
    """The input channels' counters: received, handed to the click queue, not decodable (or
    an unknown command), dropped as a flood; the last such answer."""

    received: int = 0
    forwarded: int = 0
    malformed: int = 0
    dropped: int = 0
    last_error: str = ""


class LcmInbox:
    """Subscribes ``channels`` (name -> "click", "command" or "goal") on ``lcm`` and hands what
    it can decode to ``click_queue``, at most ``max_queued`` of its own waiting there at once
    (beyond that a message is dropped and counted: a flood cannot push the page's clicks out
    of the queue nor stall the loop). Thread-safe; a handler never raises."""

    _DECODERS: dict[str, Callable] = {"click": click_from_bytes, "command": command_from_bytes,
                                      "goal": goal_from_bytes}

    def __init__(self, *, lcm, channels: dict[str, str], click_queue: ClickQueue,
                 max_queued: int) -> None:
        if max_queued < 1:
            raise ValueError(f"max_queued={max_queued!r} must be >= 1")
        unknown = sorted(set(channels.values()) - set(self._DECODERS))
        if unknown:
            raise ValueError(f"channel kinds {unknown} unknown; known: {sorted(self._DECODERS)}")
        self._queue = click_queue
        self._max_queued = int(max_queued)
        self._lock = threading.Lock()
        self._stats = LcmInputStats()
        self._tickets: list = []
        for channel, kind in channels.items():
            lcm.Subscribe(channel, self._handler(channel, self._DECODERS[kind]))

    def _handler(self, channel: str, decode: Callable):
        def handle(data: bytes) -> None:
            try:
                self._take(channel, decode, data)
            except Exception as e:  # noqa: BLE001 - a handler called from C must not raise
                self._count(malformed=1, error=f"{channel}: {type(e).__name__}: {e}")
        return handle

    def _take(self, channel: str, decode: Callable, data: bytes) -> None:
        self._count(received=1)
        try:
            item = decode(bytes(data))
        except MessageError as e:
            self._count(malformed=1, error=f"{channel}: {e}")
            return
        with self._lock:
            self._tickets = [t for t in self._tickets if not t.done()]
            waiting = len(self._tickets)
        if waiting >= self._max_queued:
            self._count(dropped=1, error=f"{channel}: dropped: {waiting} LCM messages already "
                                         f"wait for the simulation (max_queued="
                                         f"{self._max_queued})")
            return
        ticket = self._queue.put(item)
        with self._lock:
            self._tickets.append(ticket)
        self._count(forwarded=1)

    def _count(self, *, received: int = 0, forwarded: int = 0, malformed: int = 0,
               dropped: int = 0, error: str | None = None) -> None:
        with self._lock:
            s = self._stats
            self._stats = LcmInputStats(s.received + received, s.forwarded + forwarded,
                                        s.malformed + malformed, s.dropped + dropped,
                                        s.last_error if error is None else error)

    def stats(self) -> LcmInputStats:
        with self._lock:
            return self._stats


class LcmCommandReceiver(LeafSystem):
    """The LCM input's counters in the Context.

    .. pydrake_system::

        name: LcmCommandReceiver
        output_ports:
        - stats

    The inbox's handlers run when LcmInterfaceSystem handles the subscriptions (every step);
    every ``period`` an unrestricted update copies its counters (LcmInputStats) into the
    abstract state, as a Meshcat button's count is polled into the Context.
    """

    def __init__(self, *, inbox: LcmInbox, period: float) -> None:
        super().__init__()
        if not period > 0:
            raise ValueError(f"period={period!r} must be positive")
        self._inbox = inbox
        self._state = self.DeclareAbstractState(AbstractValue.Make(LcmInputStats()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._poll)
        self._stats_port = self.DeclareAbstractOutputPort(
            "stats", lambda: AbstractValue.Make(LcmInputStats()),
            lambda ctx, out: out.set_value(ctx.get_abstract_state(self._state).get_value()),
            {self.abstract_state_ticket(self._state)})

    @property
    def inbox(self) -> LcmInbox:
        return self._inbox

    def stats_output_port(self):
        return self._stats_port

    def _poll(self, context, state):
        now = self._inbox.stats()
        if now == context.get_abstract_state(self._state).get_value():
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._state).set_value(now)
        return EventStatus.Succeeded()
