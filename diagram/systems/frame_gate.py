"""Real-time mode: the wall clock a run is paced to, and the one door through which it enters
the diagram (``FrameGate``), so that every other system stays a function of its Context.

A loaded perception pipeline drops camera frames; it does not slow the world down. In
real-time mode (``build_diagram(..., wall_clock=WallClock(...))``, what ``hmi_reach`` does
unless ``--deterministic``) the stereo system reads FrameGate's ``frame_gate`` output and skips
a capture while the simulation is behind the wall clock by more than ``max_lag``. Without a
FrameGate (tests, ``scripted_reach``, ``hmi_reach --deterministic``) nothing in the diagram
reads the wall clock, no frame is dropped, and runs are bit-identical.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.config import RealtimeConfig


class WallClock:
    """The wall clock a real-time run is paced to: ``lag(t)`` is how far simulated time t is
    behind it, ``(wall − wall₀)·rate − (t − t₀)`` seconds (negative when ahead).

    ``attach(simulator)`` sets the Simulator's target realtime rate (it sleeps when ahead) and
    anchors both clocks at the Simulator's time; ``pace(simulator)`` (the loop, between chunks)
    gives up the time lost when the lag passes ``slip_lag``: both anchors restart at now, as a
    real robot's clock would not wait, so the world never fast-forwards to catch up. Reads are
    thread-safe (FrameGate's event reads ``lag`` on the simulation thread, the page's status
    reads ``stats`` from the loop).
    """

    def __init__(self, config: RealtimeConfig | None = None, *,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.config = config or RealtimeConfig()
        if not self.config.rate > 0:
            raise ValueError(f"rate={self.config.rate!r} must be positive")
        if not (self.config.max_lag >= 0 and self.config.slip_lag > self.config.max_lag):
            raise ValueError(f"max_lag={self.config.max_lag!r} must be >= 0 and "
                             f"slip_lag={self.config.slip_lag!r} above it")
        self._clock = clock
        self._lock = threading.Lock()
        self._anchor: tuple[float, float] | None = None       # (wall, sim)
        self._slips = 0
        self._lost = 0.0

    def start(self, sim_time: float) -> None:
        with self._lock:
            self._anchor = (self._clock(), float(sim_time))

    def attach(self, simulator) -> None:
        """Pace ``simulator`` at ``rate`` from its current time on."""
        simulator.set_target_realtime_rate(self.config.rate)
        simulator.ResetStatistics()          # the Simulator's own pacing anchor: now
        self.start(simulator.get_context().get_time())

    def lag(self, sim_time: float) -> float:
        with self._lock:
            anchor = self._anchor
        if anchor is None:
            return 0.0
        wall0, sim0 = anchor
        return (self._clock() - wall0) * self.config.rate - (float(sim_time) - sim0)

    def pace(self, simulator) -> float:
        """Gives up the lost time when the lag exceeds ``slip_lag``; returns the lag."""
        t = simulator.get_context().get_time()
        lag = self.lag(t)
        if lag > self.config.slip_lag:
            with self._lock:
                self._slips += 1
                self._lost += lag
            simulator.ResetStatistics()
            self.start(t)
        return lag

    @property
    def stats(self) -> dict:
        """``slips`` (times the lost time was given up) and ``lost_s`` (wall seconds given up,
        in simulated seconds)."""
        with self._lock:
            return {"slips": self._slips, "lost_s": self._lost}


class FrameGate(LeafSystem):
    """The simulation's lag behind the wall clock, read into the Context.

    .. pydrake_system::

        name: FrameGate
        output_ports:
        - frame_gate

    Every ``period`` a discrete update reads ``source(t)`` (``WallClock.lag``), the one value
    in the diagram that comes from outside the Context, and keeps ``[late, lag]`` in its
    discrete state: lag in seconds (negative when ahead), late 1.0 when lag > ``max_lag``.
    ``frame_gate`` is that state, so a capture at time t sees the lag read at the last gate
    update before t (the Simulator applies unrestricted updates, the stereo system's, before
    discrete ones at the same time).
    """

    def __init__(self, *, source: Callable[[float], float], max_lag: float,
                 period: float) -> None:
        super().__init__()
        if not (period > 0 and max_lag >= 0):
            raise ValueError(f"period={period!r} must be positive and max_lag={max_lag!r} "
                             f">= 0")
        self._source = source
        self._max_lag = float(max_lag)
        self._state = self.DeclareDiscreteState(2)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._read)
        self._out = self.DeclareStateOutputPort("frame_gate", self._state)

    @staticmethod
    def AddToBuilder(builder, *, clock: WallClock, name: str = "frame_gate") -> FrameGate:
        cfg = clock.config
        return builder.AddNamedSystem(name, FrameGate(source=clock.lag, max_lag=cfg.max_lag,
                                                      period=cfg.gate_period))

    def frame_gate_output_port(self):
        return self._out

    def _read(self, context, discrete_state) -> EventStatus:
        lag = float(self._source(context.get_time()))
        discrete_state.get_mutable_vector(self._state).SetFromVector(
            [1.0 if lag > self._max_lag else 0.0, lag])
        return EventStatus.Succeeded()

