"""What the operator runs, as one object: the diagram built as ``hmi_reach`` builds it (Meshcat,
the pick page and its publisher, the selector, the reach, the hand), the simulator, and the
loop's one chunk. ``hmi_reach`` runs it until Ctrl-C; the scenario tests drive the same object
through the page's HTTP API, so that what they test is what the user runs.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import traceback

from pydrake.systems.analysis import Simulator

from diagram.build import BuiltDiagram, build_diagram
from diagram.click_queue import ClickQueue
from diagram.config import Config
from diagram.pick_server import PickServer
from diagram.systems.frame_gate import WallClock
from examples.common import EventLog
from examples.page import CAMERA_FRAME, PagePublisher, statuses

CHUNK = 0.05   # s of simulated time between looks at the diagram


class OperatorSession:
    """The running example: build, start, ``advance`` one chunk at a time, ``close``.

    ``deterministic``: no stereo frame is dropped and the simulation does not keep to the wall
    clock (tests, scripts); otherwise real-time mode at ``realtime_rate``. An exception in any
    event of the diagram does not escape ``advance``: the traceback is printed, ``error``
    holds it, the page is told "the simulation stopped: <error>", and ``advance`` returns
    False from then on.
    """

    def __init__(self, cfg: Config, *, deterministic: bool = False, realtime_rate: float = 1.0,
                 synchronous_stereo: bool = False, host: str | None = None,
                 port: int | None = None, token: str | None = None, meshcat=None,
                 stream=None, err_stream=None) -> None:
        self.cfg = cfg
        self._out = stream or sys.stdout
        self._err = err_stream or sys.stderr
        realtime = not deterministic and realtime_rate > 0
        self.realtime_rate = realtime_rate
        self.clock = (WallClock(dataclasses.replace(cfg.realtime, rate=realtime_rate))
                      if realtime else None)
        host = cfg.server.host if host is None else host
        port = cfg.server.port if port is None else port
        # The page's server first: the diagram's PagePublisher ("page") publishes to it.
        queue = ClickQueue()
        self.server = PickServer(
            click_queue=queue, host=host, port=port, click_timeout=cfg.server.click_timeout,
            max_connections=cfg.server.max_connections,
            header_timeout=cfg.server.header_timeout, body_timeout=cfg.server.body_timeout,
            cloud_path=cfg.meshcat.cloud_path, token=token, selector_config=cfg.selector,
            block_size=cfg.stereo.block_size, standoff=cfg.reach.standoff)
        self.built: BuiltDiagram = build_diagram(cfg, meshcat=meshcat, click_queue=queue,
                                                 pipelined_stereo=not synchronous_stereo,
                                                 wall_clock=self.clock, page=self.server)
        self.meshcat = self.built.meshcat
        if self.meshcat is not None:
            self.server.set_meshcat_url(self.meshcat.web_url())
        self.context = None
        self.simulator: Simulator | None = None
        self.log: EventLog | None = None
        self.publisher: PagePublisher = self.built.systems["page"]
        self.error: str | None = None       # the traceback of the exception that stopped it
        self.wall0 = None

    def start(self) -> OperatorSession:
        """Serves the page (OSError if its port is taken) and initializes the simulation."""
        self.server.start()
        try:
            self.context = self.built.create_context()
            self.simulator = Simulator(self.built.diagram, self.context)
            self.simulator.set_target_realtime_rate(
                self.realtime_rate if self.clock is not None else 0.0)
            self.simulator.Initialize()
            if self.clock is not None:
                self.clock.attach(self.simulator)
            if self.meshcat is not None:
                look_from_the_head_camera(self.built, self.context)
            self.log = EventLog(self._out)
            self.wall0 = time.perf_counter()
            self.publisher.ForcedPublish(self.publisher.GetMyContextFromRoot(self.context))
        except Exception as e:
            self._failed(e)
        return self

    @property
    def time(self) -> float:
        return self.context.get_time() if self.context is not None else 0.0

    @property
    def running(self) -> bool:
        return self.error is None and self.simulator is not None

    def advance(self, until: float | None = None) -> bool:
        """One chunk of simulated time (to ``until`` if that is sooner), then the log and the
        page. False if the simulation has stopped (now or before)."""
        if not self.running:
            return False
        try:
            t_next = self.context.get_time() + CHUNK
            if until is not None:
                t_next = min(t_next, until)
            self.simulator.AdvanceTo(t_next)
            if self.clock is not None:
                self.clock.pace(self.simulator)
            self.log.update(self.context.get_time(), *statuses(self.built, self.context),
                            hand_status=self.hand_status())   # the page: the "page" system
        except Exception as e:  # noqa: BLE001 - any event's exception: say so, stop cleanly
            self._failed(e)
            return False
        return True

    def run_until(self, t: float) -> bool:
        while self.running and self.context.get_time() < t - 1e-9:
            self.advance(t)
        return self.running

    def hand_status(self):
        hand = self.built.systems.get("hand")
        return (hand.status_output_port().Eval(hand.GetMyContextFromRoot(self.context))
                if hand is not None and self.context is not None else None)

    def _failed(self, error: BaseException) -> None:
        text = "".join(traceback.format_exception(error))
        self.error = text
        print(text, file=self._err, end="", flush=True)
        summary = f"{type(error).__name__}: {error}"
        print(f"the simulation stopped at t={self.time:.2f} s: {summary}", file=self._err,
              flush=True)
        self.server.publish_stopped(f"the simulation stopped at t={self.time:.2f} s: "
                                    f"{summary}")

    def close(self) -> None:
        """Stops the page server and the diagram's workers (idempotent)."""
        self.server.stop()
        self.built.close()


def look_from_the_head_camera(built: BuiltDiagram, context) -> None:
    """Meshcat's view from just in front of the left camera, along its optical axis, so that a
    shift-click on what the cameras see lands where the operator looks."""
    plant = built.plant
    X_WC = plant.GetFrameByName(CAMERA_FRAME).CalcPoseInWorld(plant.GetMyContextFromRoot(context))
    p, z_axis = X_WC.translation(), X_WC.rotation().matrix()[:, 2]
    built.meshcat.SetCameraPose(camera_in_world=p + 0.05 * z_axis, target_in_world=p + z_axis)
