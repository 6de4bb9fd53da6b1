"""The browser picking page and its API: what the server holds and answers.

The simulation thread hands the server what the page shows through cheap, thread-safe calls
(``PagePublisher``, diagram/page_publisher.py, makes them from a periodic publish), and the server
never calls back into the simulation: ``publish_frame`` (the newest cloud image, its stamp, the
left image, the camera's poses and the selector's kept clouds), ``publish_status`` and
``publish_picks`` (every pick resolved since the last call, each with an int ``seq``). A click
becomes a ``Click`` in the ``ClickQueue``, the one door into the diagram; the answer waits up
to ``click_timeout`` for the selector's result (202 if it has not come by then; the pick still
reaches the page through publish_picks).

The transport is Tornado's (diagram/web_handlers.py), on its own IOLoop thread: one WebSocket
per page pushes frames and status, HTTP carries the commands and serves scripts. Who may ask
(each refusal is JSON ``{"error": "..."}`` and counted in ``refusals``):

- every request: its ``Host`` must be an address the server was bound to, ``PORT`` its port:
  ``127.0.0.1:PORT``, ``localhost:PORT``, ``[::1]:PORT``, and with another ``host`` that one
  (for 0.0.0.0 / :: also this machine's name and addresses); else 403 (DNS rebinding);
- every ``/api/*`` call and the WebSocket: the run's token, as the header ``X-Pickreach-Token``
  or the query parameter ``token``; else 403. The page itself (``/``, ``/static/*``) needs none;
- every POST: no ``Origin`` other than the page's own (``Origin: null`` included) and no
  ``Sec-Fetch-Site`` other than same-origin or none, else 403; ``Content-Type:
  application/json``, else 415. The WebSocket's ``check_origin`` takes only the page's origin.

Routes:

====================  ======  ==========================================================
``/``                 GET     the page (``web/index.html``)
``/static/<name>``    GET     a file of ``web/`` (Tornado's StaticFileHandler)
``/api/stream``       WS      pushes ``frame`` (binary: a 4-byte length, a JSON header with
                              kind, stamp, pose, then the PNG/JPEG) and ``status`` (JSON)
                              messages; the page answers ``{"ack": kind}`` per frame shown and
                              ``{"left": bool}`` to have the left camera too
``/api/frame``        GET     latest cloud image (PNG), stamp in ``X-Stamp``; 503 before any;
                              ``?after=S``: waits up to LONG_POLL_WAIT s for another frame
``/api/left``         GET     latest left camera image (JPEG), same headers
``/api/status``       GET     JSON: the published status, last_pick, picks (the last
                              PICKS_SHOWN), frame_stamp, stopped, ...
``/api/config``       GET     JSON: the Meshcat URLs the page's 3-D view connects to
``/api/probe``        GET     ``?u=&v=&stamp=``: what a click there would pick: the selector's
                              own ``robust_pick`` in the selector's kept cloud of that stamp
``/api/click``        POST    JSON ``{"u", "v", "stamp", "mode"?, "preview"?}`` -> the result
``/api/stop``, ``/api/undo``  POST  the arm holds / goes back
``/api/hand``         POST    JSON ``{"command": "open" | "close"}``
====================  ======  ==========================================================

Pixel convention of a click (OpenCV's and Drake's): integer (u, v) are pixel centres; the
selector takes pixel (floor(u + 0.5), floor(v + 0.5)).
"""

from __future__ import annotations

import collections
import http.client
import json
import math
import re
import secrets
import socket
import threading
import time
import urllib.parse
import urllib.request
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path

import cv2
import numpy as np
from tornado.web import HTTPError

from diagram.click_queue import ClickQueue
from diagram.config import SelectorConfig, ServerConfig
from diagram.systems.click_selector import STAMP_TOLERANCE, robust_pick
from diagram.types import CLICK_MODES, Click, OperatorCommand

WEB_DIR = Path(__file__).resolve().parent / "web"  # the only folder files are served from
MAX_CLICK_BODY_BYTES = 4096     # largest accepted POST body
PICKS_KEPT = 100                # picks remembered
PICKS_SHOWN = 20                # picks in /api/status "picks"
CLICK_FIELDS = ("u", "v", "stamp")
HAND_COMMANDS = ("open", "close")
TOKEN_HEADER = "X-Pickreach-Token"
TOKEN_PARAMETER = "token"
LONG_POLL_WAIT = 2.0            # s a GET /api/frame?after=S waits for a newer frame
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
POSES_KEPT = 200                # camera poses of recent frames, by stamp (for the probe)
_TOKEN = re.compile(r"[A-Za-z0-9._~-]{1,256}")  # needs no escaping in a URL or a header


class RequestError(HTTPError):
    """A request the server refuses: the HTTP status and a message naming what was wrong
    (Tornado's HTTPError, so that a handler's raise becomes this JSON answer)."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None,
                 refusal: str | None = None, **details: object):
        super().__init__(int(status), reason=None)
        self.status = int(status)
        self.message = message
        self.headers = dict(headers or {})
        self.refusal = refusal  # "host", "token", "origin", "content-type": counted, logged
        self.details = details  # more fields of the JSON answer


def parse_click_body(body: bytes) -> tuple[float, float, float]:
    """(u, v, stamp) from a POST /api/click body, or RequestError(400) naming the bad field."""
    data = _json_object(body)
    unknown = sorted(set(data) - set(CLICK_FIELDS) - {"mode", "preview"})
    if unknown:
        raise RequestError(400, f"unknown field {unknown[0]!r}; allowed fields are u, v, stamp, "
                                f"mode and preview")
    missing = [name for name in CLICK_FIELDS if name not in data]
    if missing:
        raise RequestError(400, f"missing field {missing[0]!r}: expected a finite number "
                                f"(u = column, v = row in image pixels, stamp = image stamp in s)")
    return tuple(_finite_number(name, data[name]) for name in CLICK_FIELDS)  # type: ignore


def parse_click_mode(body: bytes) -> str:
    """The click's "mode" (default "point"), or RequestError(400) naming it and the modes."""
    mode = _json_object(body).get("mode", "point")
    if not isinstance(mode, str) or mode not in CLICK_MODES:
        raise RequestError(400, f"field 'mode' must be one of {', '.join(CLICK_MODES)}; got "
                                f"{mode!r}"[:200])
    return mode


def parse_click_preview(body: bytes) -> bool:
    """The click's "preview" (default false): resolved as executing it would be, nothing moves."""
    preview = _json_object(body).get("preview", False)
    if not isinstance(preview, bool):
        raise RequestError(400, f"field 'preview' must be true or false; got {preview!r}"[:200])
    return preview


def parse_hand_body(body: bytes) -> str:
    """The "command" of a POST /api/hand body ("open" or "close"), or RequestError(400)."""
    data = _json_object(body)
    unknown = sorted(set(data) - {"command"})
    if unknown:
        raise RequestError(400, f"unknown field {unknown[0]!r}; the only field is command")
    command = data.get("command")
    if not isinstance(command, str) or command not in HAND_COMMANDS:
        raise RequestError(400, f"field 'command' must be one of {', '.join(HAND_COMMANDS)}; "
                                f"got {command!r}"[:200])
    return command


def _json_object(body: bytes) -> dict:
    try:
        data = json.loads(body.decode("utf-8"))
    except UnicodeDecodeError as error:
        raise RequestError(400, f"body is not UTF-8 text ({error.reason} at byte "
                                f"{error.start})") from None
    except json.JSONDecodeError as error:
        raise RequestError(400, f"body is not valid JSON: {error.msg} at line {error.lineno} "
                                f"column {error.colno}; expected {{\"u\": number, \"v\": number, "
                                f"\"stamp\": number}}") from None
    except RecursionError:
        raise RequestError(400, "body JSON is nested too deeply; expected a flat JSON "
                                "object") from None
    if not isinstance(data, dict):
        raise RequestError(400, f"body must be a JSON object with fields u, v, stamp; "
                                f"got a JSON {_json_kind(data)}")
    return data


def _finite_number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RequestError(400, f"field {name!r} must be a finite number, got a JSON "
                                f"{_json_kind(value)}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise RequestError(400, f"field {name!r} must be a finite number, got {value!r}")
    return number


def _json_kind(value: object) -> str:
    if isinstance(value, bool):
        return f"boolean ({json.dumps(value)})"
    kinds = {type(None): "null", str: "string", list: "array", dict: "object"}
    return kinds.get(type(value), "number")


def jsonable(value: object, _depth: int = 0) -> object:
    """A JSON-safe deep copy: numpy scalars and arrays become numbers and lists, non-finite
    floats become null, objects with ``to_dict`` are expanded, anything else becomes its str."""
    if _depth > 32:
        return str(value)
    if value is None or isinstance(value, (bool, str, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (np.generic, np.ndarray)):
        return jsonable(value.tolist(), _depth + 1)
    if isinstance(value, Mapping):
        return {str(k): jsonable(v, _depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, _depth + 1) for v in value]
    to_dict = getattr(value, "to_dict", None)
    if callable(to_dict):
        return jsonable(to_dict(), _depth + 1)
    return str(value)


def json_bytes(payload: object) -> bytes:
    return json.dumps(payload, allow_nan=False, separators=(",", ":")).encode("utf-8")


def _as_image(name: str, image: np.ndarray, channels: tuple[int, ...]) -> np.ndarray:
    """A private C-contiguous uint8 copy of ``image``, so the caller may reuse its buffer."""
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ValueError(f"{name} must have dtype uint8, got {array.dtype}")
    ok_shape = (array.ndim == 3 and array.shape[2] in channels) or (
        array.ndim == 2 and 1 in channels)
    if not ok_shape or array.shape[0] == 0 or array.shape[1] == 0:
        allowed = " or ".join(f"(H, W, {c})" if c != 1 else "(H, W)" for c in channels)
        raise ValueError(f"{name} must have shape {allowed}, got {array.shape}")
    return np.array(array, dtype=np.uint8, copy=True, order="C")


class ImageSlot:
    """The newest image of one kind, encoded at most once per version by whoever asks first
    (the push's encoder thread or a script's GET); ``publish`` replaces one tuple."""

    def __init__(self, kind: str, extension: str, params: list[int], content_type: str) -> None:
        self.kind, self.extension, self.params = kind, extension, params
        self.content_type = content_type
        self._latest: tuple[int, float, np.ndarray, dict] | None = None
        self._encoded: tuple[int, float, bytes, dict] | None = None
        self._lock = threading.Lock()
        self.encodings = 0  # how many times an image was encoded (tests: once per frame)

    def publish(self, image: np.ndarray, stamp: float, pose: list | None) -> None:
        latest = self._latest
        version = 1 if latest is None else latest[0] + (stamp != latest[1])
        # The same stamp is the same capture. "published": when (time.monotonic()), for ages.
        self._latest = (version, stamp, image, {"pose": pose, "published": time.monotonic()})

    @property
    def version(self) -> int:
        latest = self._latest
        return 0 if latest is None else latest[0]

    @property
    def stamp(self) -> float | None:
        latest = self._latest
        return None if latest is None else latest[1]

    def encoded(self) -> tuple[int, float, bytes, dict] | None:
        """(version, stamp, encoded bytes, {"pose": X_WC row-major 3x4 or None, "published"}),
        None before any."""
        latest = self._latest
        if latest is None:
            return None
        with self._lock:
            if self._encoded is None or self._encoded[0] < latest[0]:
                version, stamp, image, meta = latest
                if image.ndim == 3:
                    code = cv2.COLOR_RGBA2BGR if image.shape[2] == 4 else cv2.COLOR_RGB2BGR
                    image = cv2.cvtColor(image, code)
                ok, buffer = cv2.imencode(self.extension, image, self.params)
                if not ok:
                    raise RuntimeError(f"cv2.imencode({self.extension!r}) failed for an image "
                                       f"of shape {image.shape}")
                self._encoded = (version, stamp, buffer.tobytes(), meta)
                self.encodings += 1
            return self._encoded


class PickServer:
    """Serves the picking page and its API; feeds clicks into ``click_queue``.

    ``start()`` binds ``host:port`` (port 0 picks a free port; OSError if taken) and serves on
    a Tornado IOLoop in a daemon thread; ``stop()`` ends it. The ``publish_*`` methods are for
    the simulation thread: each copies its input, swaps a reference and wakes the IOLoop, never
    waiting on a client. Limits (ServerConfig): ``header_timeout`` s for a request's headers
    (also an idle keep-alive connection's wait), ``body_timeout`` s for its body,
    ``max_connections`` HTTP connections (beyond: 503) and as many WebSocket viewers.
    """

    def __init__(self, *, click_queue: ClickQueue, host: str = ServerConfig.host,
                 port: int = ServerConfig.port, meshcat_url: str | None = None,
                 cloud_path: str | None = None, click_timeout: float = ServerConfig.click_timeout,
                 max_connections: int = ServerConfig.max_connections,
                 header_timeout: float = ServerConfig.header_timeout,
                 body_timeout: float = ServerConfig.body_timeout,
                 token: str | None = None, log_requests: bool = False,
                 selector_config: SelectorConfig | None = None, block_size: int = 5,
                 standoff: float = 0.08) -> None:
        if not isinstance(click_queue, ClickQueue):
            raise TypeError(f"click_queue must be a ClickQueue, got {type(click_queue).__name__}")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"port={port!r} must be an integer in [0, 65535]")
        for name, value in (("click_timeout", click_timeout), ("header_timeout", header_timeout),
                            ("body_timeout", body_timeout)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} must be a finite number >= 0")
        if not (isinstance(max_connections, int) and max_connections >= 1):
            raise ValueError(f"max_connections={max_connections!r} must be an integer >= 1")
        if token is not None and not (isinstance(token, str) and _TOKEN.fullmatch(token)):
            raise ValueError(f"token must be 1 to 256 of the characters A-Z a-z 0-9 . _ ~ -, "
                             f"got {token!r:.80}")
        self.token = token if token is not None else secrets.token_urlsafe(24)
        self._queue = click_queue
        self._host, self._port = host, port
        self._meshcat_url = _check_meshcat_url(meshcat_url)
        self._meshcat_script: str | None = None
        self._cloud_path = cloud_path
        self.click_timeout = float(click_timeout)
        self.max_connections = max_connections
        self.header_timeout, self.body_timeout = float(header_timeout), float(body_timeout)
        self.log_requests = log_requests
        # The probe picks exactly as the selector does: its config, the stereo block size.
        self._selector_config = selector_config or SelectorConfig()
        self._block_size = int(block_size)
        self._standoff = float(standoff)
        # Shared read-only with the simulation thread, each replaced whole (never mutated):
        self._clouds = None                       # the selector's kept clouds (immutable)
        self._poses: tuple = ()                   # ((stamp, X_WC, X_pelvis_camera), ...)
        self._restored: tuple | None = None       # (stamp, OrganizedCloud): the last probed
        self._lock = threading.Lock()
        self.cloud = ImageSlot("cloud", ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1], "image/png")
        self.left = ImageSlot("left", ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 85], "image/jpeg")
        self._status: dict = {}
        self._status_version = 0
        self._stopped: str | None = None
        self._picks: collections.deque[dict] = collections.deque(maxlen=PICKS_KEPT)
        self._internal_errors = 0
        self._refusals: collections.Counter[str] = collections.Counter()
        self._allowed_hosts: tuple[str, ...] = ()
        self._instance = uuid.uuid4().hex[:8]  # a restarted server's differs
        self._web = None                       # web_handlers.WebServer while serving

    def set_meshcat_url(self, meshcat_url: str | None) -> None:
        """The Meshcat the page's 3-D view connects to (its server may start after this one)."""
        self._meshcat_url = _check_meshcat_url(meshcat_url)
        self._meshcat_script = None

    # ---- lifecycle -------------------------------------------------------------------------

    def start(self) -> PickServer:
        from diagram.web_handlers import WebServer

        if self._web is not None:
            raise RuntimeError(f"PickServer is already serving at {self.url}")
        web = WebServer(self)   # binds now: OSError here if the port is taken
        self._web = web
        self._allowed_hosts = allowed_hosts(self._host, self.port)
        web.start()
        return self

    def stop(self) -> None:
        web, self._web = self._web, None
        if web is not None:
            web.stop()

    def __enter__(self) -> PickServer:
        if self._web is None:
            self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        if self._web is None:
            if self._port == 0:
                raise RuntimeError("PickServer(port=0) has no port until start()")
            return self._port
        return self._web.port

    @property
    def base_url(self) -> str:
        """The page's address without the token."""
        host = {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(self._host, self._host)
        return f"http://{f'[{host}]' if ':' in host else host}:{self.port}/"

    @property
    def url(self) -> str:
        """The page's address with the run's token, ``http://127.0.0.1:PORT/?token=...``."""
        return f"{self.base_url}?{TOKEN_PARAMETER}={self.token}"

    @property
    def host(self) -> str:
        return self._host

    @property
    def loopback_only(self) -> bool:
        """Whether only this machine can reach the server (it is bound to a loopback address)."""
        return self._host in LOOPBACK_HOSTS or self._host.startswith("127.")

    @property
    def allowed_hosts(self) -> tuple[str, ...]:
        """The Host headers answered (lower case, with the port); others get 403."""
        return self._allowed_hosts or allowed_hosts(self._host, self.port)

    @property
    def refusals(self) -> dict[str, int]:
        """How many requests were refused, by reason: host, token, origin, content-type."""
        with self._lock:
            return dict(self._refusals)

    @property
    def serving(self) -> bool:
        return self._web is not None and self._web.alive

    @property
    def internal_errors(self) -> int:
        """How many requests hit a bug in this server (answered 500); tests expect 0."""
        with self._lock:
            return self._internal_errors

    @property
    def long_polls_waiting(self) -> int:
        """How many GET /api/frame?after=S are waiting for a new frame now."""
        return self._web.long_polls if self._web is not None else 0

    @property
    def connections(self) -> dict[str, int]:
        """Open HTTP connections and WebSocket viewers now."""
        return self._web.counts() if self._web is not None else {"http": 0, "viewers": 0}

    # ---- called from the simulation thread -------------------------------------------------

    def publish_frame(self, cloud_image_rgba: np.ndarray, stamp: float,
                      left_image_rgb: np.ndarray | None = None, *, clouds: object = None,
                      X_WC: object = None, X_pelvis_camera: object = None) -> None:
        """The newest cloud image (RGBA or RGB uint8), its capture stamp and optionally the left
        image of that stamp; the arrays are copied, and encoded later, once, off this thread.

        ``clouds``: the selector's kept clouds as they are now (an immutable snapshot with
        ``find(stamp)`` and ``clouds``, each with a ``stamp``: the selector's own history,
        shared, not copied), which GET /api/probe picks in. ``X_WC``, ``X_pelvis_camera``: the
        camera's pose in world and in pelvis at ``stamp`` (RigidTransform or 4x4)."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"stamp={stamp!r} must be a finite number of seconds")
        cloud_image = _as_image("cloud_image_rgba", cloud_image_rgba, (4, 3))
        left = None if left_image_rgb is None else _as_image(
            "left_image_rgb", left_image_rgb, (3, 4, 1))
        if clouds is not None and not (hasattr(clouds, "find") and hasattr(clouds, "clouds")):
            raise TypeError(f"clouds must be the selector's kept clouds (find, clouds), got "
                            f"{type(clouds).__name__}")
        X_W, X_P = _pose_matrix("X_WC", X_WC), _pose_matrix("X_pelvis_camera", X_pelvis_camera)
        pose = None if X_W is None else [float(f"{x:.6g}") for x in X_W[:3].ravel()]
        horizon = stamp - self._selector_config.history - STAMP_TOLERANCE
        poses = tuple(p for p in self._poses[-POSES_KEPT:] if p[0] >= horizon
                      and abs(p[0] - stamp) > STAMP_TOLERANCE)
        self._poses = poses + ((stamp, X_W, X_P),)
        if clouds is not None:
            self._clouds = clouds
        self.cloud.publish(cloud_image, stamp, pose)
        if left is not None:
            self.left.publish(left, stamp, pose)
        self._wake("frame")

    def publish_kept_clouds(self, clouds: object) -> None:
        """The selector's kept clouds as they are now (see publish_frame): the selector files
        a frame's cloud in its own update, so they are handed after each update, not only
        with a new frame."""
        if not (hasattr(clouds, "find") and hasattr(clouds, "clouds")):
            raise TypeError(f"clouds must be the selector's kept clouds (find, clouds), got "
                            f"{type(clouds).__name__}")
        self._clouds = clouds

    def publish_status(self, status: Mapping) -> None:
        """The latest status (sim_time, goal, hand_error, arm, camera, cloud_path, ...)."""
        if not isinstance(status, Mapping):
            raise TypeError(f"status must be a dict, got {type(status).__name__}")
        snapshot = jsonable(status)
        with self._lock:
            self._status = snapshot  # type: ignore[assignment]
            self._status_version += 1
        self._wake("status")

    def publish_stopped(self, message: str) -> None:
        """The simulation has stopped (an exception in one of its events): /api/status says
        so in ``stopped`` from now on, and the page shows it."""
        with self._lock:
            self._stopped = str(message)[:2000]
            self._status_version += 1
        self._wake("status")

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
                    self._status_version += 1
        if snapshots:
            self._wake("status")

    def _wake(self, what: str) -> None:
        web = self._web
        if web is not None:
            web.wake(what)

    # ---- answers (the server's threads) ----------------------------------------------------

    def submit_click(self, u: float, v: float, stamp: float, mode: str = "point",
                     preview: bool = False) -> tuple[int, dict]:
        """Blocks up to click_timeout (run it off the IOLoop)."""
        ticket = self._queue.put(Click(u, v, image_stamp=stamp, source="page", mode=mode,
                                       preview=preview))
        result = ticket.wait(self.click_timeout)
        if result is None:
            return 202, {"accepted": None, "seq": None, "reason": (
                f"queued; the simulation has not answered within {self.click_timeout:g} s, the "
                f"pick will appear in the log when it does")}
        snapshot = jsonable(result)
        if not isinstance(snapshot, dict):
            snapshot = {"accepted": None, "reason": f"the selector answered {snapshot!r}"}
        return 200, snapshot

    def submit_command(self, kind: str) -> tuple[int, dict]:
        """Stop, undo, open or close, through the same door (and order) as the clicks."""
        ticket = self._queue.put(OperatorCommand(kind, source="page"))
        result = ticket.wait(self.click_timeout)
        if result is None:
            return 202, {"accepted": None, "command": kind, "reason": (
                f"queued; the simulation has not answered within {self.click_timeout:g} s")}
        return 200, jsonable(result)

    def pose_record(self, stamp: float) -> tuple | None:
        best = min(self._poses, key=lambda p: abs(p[0] - stamp), default=None)
        return best if best is not None and abs(best[0] - stamp) <= STAMP_TOLERANCE else None

    def probe(self, u: float, v: float, stamp: float) -> dict:
        """What a click at (u, v) on the image stamped ``stamp`` would pick: ``robust_pick``
        (the selector's function and settings) in the selector's kept cloud of that stamp, the
        point and normal also in pelvis; ``available`` False (with a reason) for a stamp not
        kept. RequestError(400) for a pixel outside the image. Thread-safe: it reads immutable
        snapshots only."""
        kept = self._clouds
        stamps = [c.stamp for c in kept.clouds] if kept is not None else []
        restored = self._restored
        if restored is not None and abs(restored[0] - stamp) <= STAMP_TOLERANCE:
            cloud = restored[1]
        else:
            cloud = kept.find(stamp) if kept is not None else None
            if cloud is not None:
                self._restored = (cloud.header.stamp, cloud)
        if cloud is None:  # an answer, not an error: the page may ask about any frame it shows
            reason = ("no stereo cloud is kept for probing yet" if not stamps else
                      f"no cloud stamped {stamp!r} is kept by the selector: the {len(stamps)} "
                      f"kept cover [{stamps[0]!r}, {stamps[-1]!r}] s")
            return {"u": u, "v": v, "stamp": stamp, "available": False, "accepted": False,
                    "reason": reason}
        w, h = cloud.width, cloud.height
        if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            raise RequestError(400, f"pixel (u={u!r}, v={v!r}) is outside the {w}x{h} image: u "
                                    f"must be in [-0.5, {w - 0.5}), v in [-0.5, {h - 0.5})")
        result = robust_pick(cloud, Click(u, v, image_stamp=stamp, source="probe"),
                             self._selector_config, self._block_size)
        record = self.pose_record(cloud.header.stamp) or (stamp, None, None)
        X_WC, X_pelvis_camera = record[1], record[2]
        iu, iv = math.floor(u + 0.5), math.floor(v + 0.5)
        out: dict = {"u": u, "v": v, "stamp": cloud.header.stamp, "available": True,
                     "pixel": [iu, iv], "stereo_here": bool(np.isfinite(cloud.xyz[iv, iu, 2])),
                     "accepted": result.accepted, "reason": result.reason,
                     "frame": cloud.header.frame_id, "point": None, "depth": None,
                     "uncertainty": result.uncertainty, "support": result.support,
                     "normal": None, "normal_source": result.normal_source,
                     "normal_sigma_deg": result.normal_sigma_deg, "standoff": self._standoff,
                     "pelvis_frame": "pelvis", "point_pelvis": None, "normal_pelvis": None,
                     "X_WC": X_WC, "X_pelvis_camera": X_pelvis_camera}
        if result.accepted:
            p = np.asarray(result.point.point, dtype=float)
            n = np.asarray(result.normal, dtype=float)
            out.update(point=p, depth=float(p[2]), normal=n / np.linalg.norm(n))
            if X_pelvis_camera is not None:
                out["point_pelvis"] = X_pelvis_camera[:3, :3] @ p + X_pelvis_camera[:3, 3]
                out["normal_pelvis"] = X_pelvis_camera[:3, :3] @ out["normal"]
        return jsonable(out)  # type: ignore[return-value]

    def status_snapshot(self) -> tuple[int, dict]:
        """(version, what /api/status answers); the version grows with every change."""
        with self._lock:
            status, version = dict(self._status), self._status_version
            picks = list(self._picks)[-PICKS_SHOWN:]
            stopped = self._stopped
        out: dict = {"sim_time": None, "goal": None, "hand_error": None, "camera": None,
                     "arm": None, "cloud_path": self._cloud_path}
        out.update(status)
        out.update(last_pick=picks[-1] if picks else None,
                   last_pick_seq=picks[-1]["seq"] if picks else 0, picks=picks,
                   frame_stamp=self.cloud.stamp, left_stamp=self.left.stamp,
                   clicks_waiting=len(self._queue), server_instance=self._instance,
                   stopped=stopped)
        return version, out

    def config(self) -> dict:
        scripts: list[str] = []
        ws_url = None
        if self._meshcat_url is not None:
            script = self._meshcat_script or _discover_meshcat_script(self._meshcat_url)
            if script is not None:
                self._meshcat_script = script
                scripts.append(script)
            parts = urllib.parse.urlsplit(self._meshcat_url)
            ws_url = f"{'wss' if parts.scheme == 'https' else 'ws'}://{parts.netloc}"
        with self._lock:
            cloud_path = self._status.get("cloud_path", self._cloud_path)
        return {"meshcat_url": self._meshcat_url, "meshcat_ws_url": ws_url,
                "meshcat_script_urls": scripts, "cloud_path": cloud_path,
                "max_click_body_bytes": MAX_CLICK_BODY_BYTES}

    def note_refusal(self, kind: str) -> None:
        with self._lock:
            self._refusals[kind] += 1

    def note_internal_error(self) -> None:
        with self._lock:
            self._internal_errors += 1


def _pose_matrix(name: str, X: object) -> np.ndarray | None:
    """A 4x4 float copy of a RigidTransform (or 4x4 array), or None."""
    if X is None:
        return None
    as_matrix = getattr(X, "GetAsMatrix4", None)
    matrix = np.array(as_matrix() if callable(as_matrix) else X, dtype=float)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name} must be a RigidTransform or a finite 4x4 array, got shape "
                         f"{matrix.shape}")
    return matrix


def allowed_hosts(host: str, port: int) -> tuple[str, ...]:
    """The Host header values (lower case) of requests to a server bound to ``host:port``: the
    loopback names, and the bound address itself; for a wildcard bind (0.0.0.0, ::, "") also
    this machine's name and its addresses."""
    names = list(LOOPBACK_HOSTS)
    host = host.strip().lower()
    if host in ("", "0.0.0.0", "::"):
        try:
            hostname = socket.gethostname()
            names += [hostname, socket.getfqdn(hostname)]
            names += [info[4][0] for info in socket.getaddrinfo(hostname, None)]
        except OSError:
            pass
    elif host not in names:
        names.append(host)
    out: list[str] = []
    for name in names:
        name = name.lower().split("%", 1)[0]  # no IPv6 zone in a Host header
        entry = f"[{name}]:{port}" if ":" in name else f"{name}:{port}"
        if name and entry not in out:
            out.append(entry)
    return tuple(out)


def _check_meshcat_url(url: str | None) -> str | None:
    if url is None:
        return None
    parts = urllib.parse.urlsplit(str(url))
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ValueError(f"meshcat_url={url!r} must look like 'http://localhost:7000'")
    return f"{parts.scheme}://{parts.netloc}{parts.path.rstrip('/')}"


def _discover_meshcat_script(meshcat_url: str, timeout: float = 1.0) -> str | None:
    """The viewer script that the Meshcat page itself loads (Drake serves it under a
    content-addressed name such as ``cas-v1/<sha256>``), or None if the page can't be read."""
    try:
        with urllib.request.urlopen(meshcat_url + "/", timeout=timeout) as response:
            html = response.read(1 << 20).decode("utf-8", "replace")
    except (OSError, ValueError, http.client.HTTPException):
        return None
    sources = re.findall(r"<script[^>]*\bsrc=[\"']([^\"']+)[\"']", html)
    return next((urllib.parse.urljoin(meshcat_url + "/", src) for src in sources
                 if "meshcat" in src or src.startswith("cas-")), None)
