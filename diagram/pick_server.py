"""The browser picking page and its API: what the server holds and answers.

The simulation thread hands the server what the page shows through cheap, thread-safe calls
(``PagePublisher``, diagram/page_publisher.py, makes them from a periodic publish), and the server
never calls back into the simulation: ``publish_frame`` (the newest cloud image, its stamp, the
left image, the camera's poses and the selector's kept clouds for the hover probe),
``publish_status`` and ``publish_picks`` (every pick resolved since the last call, each with an
int ``seq``). A click becomes a ``Click`` in the ``ClickQueue``, the one door into the diagram;
the answer waits up to ``click_timeout`` for the selector's result (202 if it has not come).
Tornado serves it (diagram/web_handlers.py); what a request means is diagram/page_requests.py.
Pixel convention of a click (OpenCV's and Drake's): integer (u, v) are pixel centres.
"""

from __future__ import annotations

import collections
import http.client
import math
import re
import secrets
import socket
import threading
import urllib.parse
import urllib.request
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from diagram.click_queue import ClickQueue
from diagram.config import BLOCK_SIZE, STANDOFF, SelectorConfig, ServerConfig
from diagram.page_frames import PNG, ImageSlot
from diagram.page_publisher import HoverProbe, jsonable
from diagram.page_requests import RequestError, parse_click_body  # noqa: F401 (the API's)
from diagram.types import OperatorCommand

WEB_DIR = Path(__file__).resolve().parent / "web"  # the only folder files are served from
MAX_CLICK_BODY_BYTES = 4096     # largest accepted POST body
PICKS_KEPT, PICKS_SHOWN = 100, 20   # picks remembered, and in /api/status "picks"
TOKEN_HEADER, TOKEN_PARAMETER = "X-Pickreach-Token", "token"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


class PickServer:
    """Serves the picking page and its API; feeds clicks into ``click_queue``.

    ``start()`` binds ``host:port`` (port 0 picks a free port; OSError if taken) and serves on
    a Tornado IOLoop in a daemon thread; ``stop()`` ends it. The ``publish_*`` methods are for
    the simulation thread: each copies its input, swaps a reference and wakes the IOLoop.
    Limits (ServerConfig): ``header_timeout`` s for a request's headers (and an idle keep-alive
    connection), ``body_timeout`` s for its body, ``max_connections`` HTTP connections (beyond:
    503) and as many WebSocket viewers."""

    def __init__(self, *, click_queue: ClickQueue, host: str = ServerConfig.host,
                 port: int = ServerConfig.port, meshcat_url: str | None = None,
                 cloud_path: str | None = None, click_timeout: float = ServerConfig.click_timeout,
                 max_connections: int = ServerConfig.max_connections,
                 header_timeout: float = ServerConfig.header_timeout,
                 body_timeout: float = ServerConfig.body_timeout, token: str | None = None,
                 selector_config: SelectorConfig | None = None, block_size: int = BLOCK_SIZE,
                 standoff: float = STANDOFF) -> None:
        if not isinstance(click_queue, ClickQueue):
            raise TypeError(f"click_queue must be a ClickQueue, got {type(click_queue).__name__}")
        if token is not None and not (isinstance(token, str) and re.fullmatch(
                r"[A-Za-z0-9._~-]{1,256}", token)):  # nothing to escape in a URL or a header
            raise ValueError(f"token must be 1 to 256 of the characters A-Z a-z 0-9 . _ ~ -, "
                             f"got {token!r:.80}")
        self.token = token if token is not None else secrets.token_urlsafe(24)
        self._queue, self.host, self._port, self._cloud_path = click_queue, host, port, cloud_path
        self.set_meshcat_url(meshcat_url)
        self.click_timeout, self.max_connections = float(click_timeout), int(max_connections)
        self.header_timeout, self.body_timeout = float(header_timeout), float(body_timeout)
        self.hover = HoverProbe(selector_config or SelectorConfig(), block_size, standoff)
        self.cloud = ImageSlot("cloud", (4, 3), script_format=PNG)
        self.left = ImageSlot("left", (3, 4, 1))
        self._lock = threading.Lock()
        self._status: dict = {}
        self._status_version = self.urgent_version = 0  # urgent: the last pick, stop, preview
        self._stopped: str | None = None
        self._picks: collections.deque[dict] = collections.deque(maxlen=PICKS_KEPT)
        self.refusals: collections.Counter[str] = collections.Counter()  # host, token, origin, ...
        self.internal_errors = 0               # requests that hit a bug here (answered 500)
        self._instance = uuid.uuid4().hex[:8]  # a restarted server's differs
        self._web = None                       # web_handlers.WebServer while serving

    def set_meshcat_url(self, meshcat_url: str | None) -> None:
        """The Meshcat the page's 3-D view connects to (its server may start after this one)."""
        if meshcat_url is not None:
            parts = urllib.parse.urlsplit(str(meshcat_url))
            if parts.scheme not in ("http", "https") or not parts.netloc:
                raise ValueError(f"meshcat_url={meshcat_url!r} must look like "
                                 f"'http://localhost:7000'")
            meshcat_url = f"{parts.scheme}://{parts.netloc}{parts.path.rstrip('/')}"
        self._meshcat_url, self._meshcat_script = meshcat_url, None

    def start(self) -> PickServer:
        from diagram.web_handlers import WebServer

        if self._web is not None:
            raise RuntimeError(f"PickServer is already serving at {self.url}")
        self._web = WebServer(self)   # binds and serves: OSError here if the port is taken
        return self

    def stop(self) -> None:
        web, self._web = self._web, None
        if web is not None:
            web.stop()

    def __enter__(self) -> PickServer:
        return self if self._web is not None else self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        if self._web is None and self._port == 0:
            raise RuntimeError("PickServer(port=0) has no port until start()")
        return self._port if self._web is None else self._web.port

    @property
    def base_url(self) -> str:
        """The page's address without the token."""
        host = {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(self.host, self.host)
        return f"http://{f'[{host}]' if ':' in host else host}:{self.port}/"

    @property
    def url(self) -> str:
        """The page's address with the run's token, ``http://127.0.0.1:PORT/?token=...``."""
        return f"{self.base_url}?{TOKEN_PARAMETER}={self.token}"

    @property
    def loopback_only(self) -> bool:
        """Whether only this machine can reach the server (it is bound to a loopback address)."""
        return self.host in LOOPBACK_HOSTS or self.host.startswith("127.")

    @property
    def serving(self) -> bool:
        return self._web is not None and self._web.thread.is_alive()

    @property
    def connections(self) -> dict[str, int]:
        """Open HTTP connections and WebSocket viewers now."""
        web = self._web
        return {"http": len(web.http._connections) if web else 0,
                "viewers": len(web.viewers) if web else 0}

    # ---- called from the simulation thread -------------------------------------------------

    def publish_frame(self, cloud_image_rgba: np.ndarray, stamp: float,
                      left_image_rgb: np.ndarray | None = None, *, clouds: object = None,
                      X_WC: object = None, X_pelvis_camera: object = None) -> None:
        """The newest cloud image (RGBA or RGB uint8), its capture stamp and optionally the left
        image of that stamp (copied; encoded later, once, off this thread); ``clouds``, ``X_WC``
        and ``X_pelvis_camera`` go to the hover probe (HoverProbe.add)."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"stamp={stamp!r} must be a finite number of seconds")
        pose = self.hover.add(stamp, clouds, X_WC, X_pelvis_camera)
        self.cloud.publish(cloud_image_rgba, stamp, pose)
        if left_image_rgb is not None:
            self.left.publish(left_image_rgb, stamp, pose)
        self._wake("frame")

    def publish_kept_clouds(self, clouds: object) -> None:
        """The selector's kept clouds as they are now (it files a frame's cloud in its own
        update, so they are handed after each update, not only with a new frame)."""
        self.hover.set_clouds(clouds)

    def publish_status(self, status: Mapping) -> None:
        """The latest status (sim_time, goal, hand_error, arm, camera, cloud_path, ...)."""
        if not isinstance(status, Mapping):
            raise TypeError(f"status must be a dict, got {type(status).__name__}")
        snapshot = jsonable(status)
        with self._lock:
            urgent = any(snapshot.get(k) != self._status.get(k) for k in (
                "preview", "preview_verdict", "goal_outcomes"))
            self._status = snapshot  # type: ignore[assignment]
            self._bump(urgent)

    def publish_stopped(self, message: str) -> None:
        """The simulation has stopped (an exception in one of its events): /api/status says
        so in ``stopped`` from now on, and the page shows it."""
        with self._lock:
            self._stopped = str(message)[:2000]
            self._bump(True)

    def publish_picks(self, results: Iterable[Mapping]) -> None:
        """Record the picks resolved since the last call, oldest first; each a dict with an int
        ``seq``. One whose seq is not above the newest recorded is skipped (already there)."""
        snapshots = []
        for result in results:
            seq = result.get("seq") if isinstance(result, Mapping) else None
            if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)):
                raise TypeError(f"each pick must be a dict with an int 'seq', got {result!r:.200}")
            snapshots.append(jsonable(result))
        with self._lock:
            for snapshot in snapshots:
                if not self._picks or snapshot["seq"] > self._picks[-1]["seq"]:
                    self._picks.append(snapshot)
                    self._bump(True)

    def _bump(self, urgent: bool) -> None:  # with the lock held
        self._status_version += 1
        self.urgent_version = self._status_version if urgent else self.urgent_version
        self._wake("status")

    def _wake(self, what: str) -> None:
        if self._web is not None:
            self._web.wake(what)

    # ---- answers (the server's threads) ----------------------------------------------------

    def submit(self, item) -> tuple[int, dict]:
        """A Click or an OperatorCommand (stop, undo, open, close) through the one door, in
        order; blocks up to click_timeout for the answer (run it off the IOLoop)."""
        ticket = self._queue.put(item)
        result = ticket.wait(self.click_timeout)
        if result is None:  # click_index: the page finds a preview's resolution in the status
            what = {"command": item.kind} if isinstance(item, OperatorCommand) else {"seq": None}
            return 202, {"accepted": None, **what, "click_index": ticket.index, "reason": (
                f"queued; the simulation has not answered within {self.click_timeout:g} s; "
                f"the outcome will appear in the log when it does")}
        snapshot = jsonable(result)
        return 200, snapshot if isinstance(snapshot, dict) else {
            "accepted": None, "reason": f"the simulation answered {snapshot!r}"}

    def status_snapshot(self) -> tuple[int, dict]:
        """(version, what /api/status answers); the version grows with every change."""
        with self._lock:
            status, version, stopped = self._status, self._status_version, self._stopped
            picks = list(self._picks)[-PICKS_SHOWN:]
        return version, {
            "sim_time": None, "goal": None, "hand_error": None, "camera": None, "arm": None,
            "cloud_path": self._cloud_path, **status, "picks": picks,
            "last_pick": picks[-1] if picks else None,
            "last_pick_seq": picks[-1]["seq"] if picks else 0, "frame_stamp": self.cloud.stamp,
            "left_stamp": self.left.stamp, "clicks_waiting": len(self._queue),
            "server_instance": self._instance, "stopped": stopped}

    def config(self) -> dict:
        """What /api/config answers: the Meshcat the 3-D view connects to and the script its
        page loads (asked of Meshcat once, a content-addressed name: blocks up to 1 s)."""
        url = self._meshcat_url
        if url is not None and self._meshcat_script is None:
            try:
                with urllib.request.urlopen(url + "/", timeout=1.0) as response:
                    html = response.read(1 << 20).decode("utf-8", "replace")
            except (OSError, ValueError, http.client.HTTPException):
                html = ""
            self._meshcat_script = next((urllib.parse.urljoin(url + "/", src) for src in re.findall(
                r"<script[^>]*\bsrc=[\"']([^\"']+)", html) if "meshcat" in src
                or src.startswith("cas-")), None)
        return {"meshcat_url": url, "meshcat_ws_url": url and re.sub(r"^http", "ws", url, count=1),
                "meshcat_script_urls": [self._meshcat_script] if url and self._meshcat_script
                else [], "cloud_path": self._status.get("cloud_path", self._cloud_path),
                "max_click_body_bytes": MAX_CLICK_BODY_BYTES}


def allowed_hosts(host: str, port: int) -> tuple[str, ...]:
    """The Host header values (lower case) of requests to a server bound to ``host:port``: the
    loopback names, and the bound address itself; for a wildcard bind (0.0.0.0, ::, "") also
    this machine's name and its addresses."""
    names, host = list(LOOPBACK_HOSTS), host.strip().lower()
    if host in ("", "0.0.0.0", "::"):
        try:
            hostname = socket.gethostname()
            names += [hostname, socket.getfqdn(hostname)]
            names += [info[4][0] for info in socket.getaddrinfo(hostname, None)]
        except OSError:
            pass
    names.append(host)
    out = [f"[{n}]:{port}" if ":" in n else f"{n}:{port}"   # no IPv6 zone in a Host header
           for n in (name.lower().split("%", 1)[0] for name in names) if n and n != "::"
           and n != "0.0.0.0"]
    return tuple(dict.fromkeys(out))
