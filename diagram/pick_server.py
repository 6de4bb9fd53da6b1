"""The browser picking page and its small HTTP API.

The simulation thread hands the server what the page shows through three cheap, thread-safe
calls, and the server never calls back into the simulation: ``publish_frame`` (the newest
cloud image, its stamp and the left image), ``publish_status`` (sim_time, goal, hand_error,
arm with mode and reason, camera intrinsics, cloud_path, ...) and ``publish_picks`` (every pick
resolved since the last call, oldest first, each with an int ``seq``; the only way a pick is
recorded). A click on the page becomes a ``Click`` in the ``ClickQueue``, the one door into the
diagram; the HTTP thread waits up to ``click_timeout`` for the selector's result and answers
with it (202 if it has not come by then; the pick still reaches the page through publish_picks).

Who may ask (each refusal is JSON ``{"error": "..."}`` and counted in ``refusals``):

- every request: its ``Host`` must be an address the server was bound to, ``PORT`` its port:
  ``127.0.0.1:PORT``, ``localhost:PORT``, ``[::1]:PORT``, and with another ``host`` that one
  (for 0.0.0.0 / :: also this machine's name and addresses); else 403, naming the Host and the
  allowed ones (a page of another site reached through DNS rebinding sends its own name);
- every ``/api/*`` call: the run's token, as the header ``X-Pickreach-Token`` or the query
  parameter ``token`` (``url`` carries it: ``http://127.0.0.1:7001/?token=...``; the page keeps
  it and sends the header); else 403. The page itself (``/``, ``/static/*``) needs no token;
- every POST: no ``Origin`` other than the page's own (``Origin: null`` included) and no
  ``Sec-Fetch-Site`` other than same-origin or none, else 403; ``Content-Type:
  application/json``, else 415 (a cross-site JSON POST needs a CORS preflight, never granted).

Routes (every error answer is JSON ``{"error": "..."}``, a 4xx, or 503 when busy):

====================  ======  ==========================================================
``/``                 GET     the page (``web/index.html``)
``/static/<name>``    GET     a file of ``web/`` (one path component, no traversal)
``/api/frame``        GET     latest cloud image (PNG), stamp in ``X-Stamp``; 503 before any;
                              ``?after=S``: waits up to LONG_POLL_WAIT s for a frame other
                              than the one stamped S (204 with the latest X-Stamp if none)
``/api/left``         GET     latest left camera image (JPEG), same headers
``/api/status``       GET     JSON: the published status, plus last_pick, last_pick_seq
                              (0 before any), picks (the last PICKS_SHOWN, oldest first), ...
``/api/config``       GET     JSON: the Meshcat URLs the page's 3-D view connects to
``/api/probe``        GET     ``?u=&v=&stamp=``: what a click there would pick, computed by the
                              selector's own ``robust_pick`` in the published cloud of that
                              stamp, with the point in ``pelvis`` through the published
                              X_pelvis_camera of that stamp (the page's hover readout)
``/api/click``        POST    JSON ``{"u": col, "v": row, "stamp": s}`` -> the pick's result;
                              optional ``"mode"``: "point" (default), "wheel" or "handle"
                              (seed a fit of that shape and grasp it; the result has the fit)
``/api/stop``         POST    the arm holds where it is now (until a new goal or undo)
``/api/undo``         POST    the arm goes back to the goal before the current one
``/api/hand``         POST    JSON ``{"command": "open" | "close"}``: the hand (open after a
                              grasp also backs the palm off to the pre-grasp pose)
====================  ======  ==========================================================

Pixel convention of a click (OpenCV's and Drake's): (u, v) are continuous image coordinates in
which integer values are pixel centres, so pixel (column k, row l) spans [k - 0.5, k + 0.5) x
[l - 0.5, l + 0.5), and the selector takes pixel (floor(u + 0.5), floor(v + 0.5)). The page
sends a click x CSS pixels from the left edge of an image of W pixels drawn w CSS pixels wide
as ``u = x / w * W - 0.5``, and a 3-D pick of a cloud point (x, y, z) in the left camera frame
as ``u = fx * x / z + cx``; both land on the pixel under the cursor.

Transport: http.server, one thread per connection, at most ``max_handlers`` at once (another
waits, in a list and not in a thread, up to BUSY_WAIT s for one to finish, else it gets 503);
a request must arrive within ``request_deadline`` s of its first byte (else 408, also for a
body shorter than its Content-Length); idle connections close after IDLE_TIMEOUT, and while
more than half the handlers are in use every answer closes its connection, so that keep-alive
viewers do not hold handlers that others wait for. A closed connection lingers (its late
input read and dropped, at most LINGER_TIME s, all in one thread) so that the answer is not
lost to a reset.
"""

from __future__ import annotations

import collections
import dataclasses
import hmac
import http.client
import io
import json
import logging
import math
import re
import secrets
import selectors
import socket
import sys
import threading
import time
import urllib.parse
import urllib.request
import uuid
from collections.abc import Iterable, Mapping
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np

from diagram.click_queue import ClickQueue
from diagram.config import SelectorConfig, ServerConfig
from diagram.systems.click_selector import STAMP_TOLERANCE, robust_pick
from diagram.systems.stereo_depth import cloud_from_disparity
from diagram.types import CLICK_MODES, Click, OperatorCommand, OrganizedCloud

_log = logging.getLogger(__name__)

WEB_DIR = Path(__file__).resolve().parent / "web"  # the only folder files are served from
MAX_CLICK_BODY_BYTES = 4096     # largest accepted POST /api/click body
PICKS_KEPT = 100                # picks remembered
PICKS_SHOWN = 20                # picks in /api/status "picks"
MAX_HANDLERS = ServerConfig.max_handlers          # connections served at once
REQUEST_DEADLINE = ServerConfig.request_deadline  # s from a request's first byte to its last
IDLE_TIMEOUT = 10.0             # s a connection may wait for a request or for a read of its answer
BUSY_WAIT = 0.25                # s a new connection waits for a free handler before a 503
MAX_WAITING = 256               # connections waiting for a handler (beyond: 503 at once)
CLICK_FIELDS = ("u", "v", "stamp")
HAND_COMMANDS = ("open", "close")
TOKEN_HEADER = "X-Pickreach-Token"
TOKEN_PARAMETER = "token"
LONG_POLL_WAIT = 2.0            # s a GET /api/frame?after=S waits for a newer frame
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
PROBE_FRAMES = 200              # frames kept for GET /api/probe at most (and selector.history s)
MAX_PROBES = 2                  # probes computed at once (beyond: 503)

_STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".json": "application/json",
                 ".png": "image/png", ".jpg": "image/jpeg", ".svg": "image/svg+xml",
                 ".ico": "image/x-icon", ".txt": "text/plain; charset=utf-8"}
_STATIC_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,99}")
_METHOD_TOKEN = re.compile(r"[!#$%&'*+.^_`|~0-9A-Za-z-]{1,32}")
_CONTENT_LENGTH = re.compile(r"[0-9]{1,18}")
_TOKEN = re.compile(r"[A-Za-z0-9._~-]{1,256}")  # needs no escaping in a URL or a header
LINGER_TIME = 2.0               # s a closed connection's late input is read and dropped
MAX_LINGERING = 256             # connections lingering at once (beyond: closed at once)


class RequestError(Exception):
    """A request the server refuses: the HTTP status and a message naming what was wrong."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None,
                 refusal: str | None = None, **details: object):
        super().__init__(message)
        self.status = int(status)
        self.message = message
        self.headers = dict(headers or {})
        self.refusal = refusal  # "host", "token", "origin", "content-type": counted, logged
        self.details = details  # more fields of the JSON answer


def parse_click_body(body: bytes) -> tuple[float, float, float]:
    """(u, v, stamp) from a POST /api/click body, or RequestError(400) naming the bad field
    (an optional "mode" is read by ``parse_click_mode``)."""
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
    """The click's "preview" (default false): true resolves it as executing it would, and the
    reach's check says whether it would be taken, but nothing moves."""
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


def request_path(target: str) -> str:
    """The decoded path of a request target, or RequestError(400) for anything that could
    climb out of a folder: '.'/'..' segments (also percent-encoded), backslashes, NUL and other
    control characters, double percent-encoding, or a target that is not an absolute path."""
    if not target.startswith("/"):
        raise RequestError(400, f"request target {target[:80]!r} must be a path starting with '/'")
    raw = target.split("?", 1)[0].split("#", 1)[0]
    try:
        path = urllib.parse.unquote(raw, encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise RequestError(400, f"path {raw[:80]!r} is not percent-encoded UTF-8") from None
    if "\\" in path or any(ord(c) < 32 or ord(c) == 127 for c in path):
        raise RequestError(400, f"path {raw[:80]!r} must not contain backslashes, NUL or other "
                                f"control characters")
    if "%" in path:
        raise RequestError(400, f"path {raw[:80]!r} must not be percent-encoded twice")
    if any(segment in (".", "..") for segment in path.split("/")):
        raise RequestError(400, f"path {raw[:80]!r} must not contain '.' or '..' segments")
    return path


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


class _ImageSlot:
    """The latest image of one kind, encoded at most once per version, in the first HTTP
    thread that asks; the others wait for that encoding. ``publish`` (the simulation thread)
    replaces one tuple and never waits."""

    def __init__(self, extension: str, params: list[int], content_type: str) -> None:
        self.extension, self.params, self.content_type = extension, params, content_type
        self._latest: tuple[int, float, np.ndarray] | None = None  # (version, stamp, image)
        self._encoded: tuple[int, float, bytes] | None = None
        self._lock = threading.Lock()
        self._changed = threading.Condition()  # held for microseconds: long-polls wait on it

    def publish(self, image: np.ndarray, stamp: float) -> None:
        with self._changed:
            latest = self._latest
            version = 1 if latest is None else latest[0] + (stamp != latest[1])
            self._latest = (version, stamp, image)  # the same stamp is the same capture
            self._changed.notify_all()

    def wait_for_other(self, stamp: float, timeout: float) -> bool:
        """Wait up to ``timeout`` s until the latest image is not the one stamped ``stamp``;
        whether it is not."""
        with self._changed:
            return self._changed.wait_for(
                lambda: self._latest is not None and self._latest[1] != stamp, timeout)

    @property
    def stamp(self) -> float | None:
        latest = self._latest
        return None if latest is None else latest[1]

    def encoded(self) -> tuple[int, float, bytes] | None:
        """(version, stamp, encoded bytes) of the latest image, or None before the first."""
        latest = self._latest
        if latest is None:
            return None
        with self._lock:
            if self._encoded is None or self._encoded[0] < latest[0]:
                version, stamp, image = latest
                if image.ndim == 3:
                    code = cv2.COLOR_RGBA2BGR if image.shape[2] == 4 else cv2.COLOR_RGB2BGR
                    image = cv2.cvtColor(image, code)
                ok, buffer = cv2.imencode(self.extension, image, self.params)
                if not ok:
                    raise RuntimeError(f"cv2.imencode({self.extension!r}) failed for an image "
                                       f"of shape {image.shape}")
                self._encoded = (version, stamp, buffer.tobytes())
            return self._encoded


class PickServer:
    """Serves the picking page and its API; feeds clicks into ``click_queue``.

    ``start()`` binds ``host:port`` (port 0 picks a free port) and serves in a daemon thread;
    ``stop()`` shuts it down. The ``publish_*`` methods are for the simulation thread: each
    copies its input and takes a lock for microseconds, never waiting on a client. Images are
    encoded in the HTTP threads, once per new stamp.

    ``cloud_path`` is the Meshcat path of the drawn stereo cloud (config.meshcat.cloud_path);
    a ``cloud_path`` in publish_status overrides it. The defaults of host, port and
    click_timeout are ServerConfig's.
    """

    def __init__(self, *, click_queue: ClickQueue, host: str = ServerConfig.host,
                 port: int = ServerConfig.port, meshcat_url: str | None = None,
                 cloud_path: str | None = None, click_timeout: float = ServerConfig.click_timeout,
                 max_handlers: int = MAX_HANDLERS, request_deadline: float = REQUEST_DEADLINE,
                 token: str | None = None, log_requests: bool = False,
                 selector_config: SelectorConfig | None = None, block_size: int = 5,
                 standoff: float = 0.08) -> None:
        if not isinstance(click_queue, ClickQueue):
            raise TypeError(f"click_queue must be a ClickQueue, got {type(click_queue).__name__}")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"port={port!r} must be an integer in [0, 65535]")
        for name, value in (("click_timeout", click_timeout),
                            ("request_deadline", request_deadline)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} must be a finite number >= 0")
        if not (isinstance(max_handlers, int) and max_handlers >= 1):
            raise ValueError(f"max_handlers={max_handlers!r} must be an integer >= 1")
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
        self.max_handlers = max_handlers
        self.request_deadline = float(request_deadline)
        self.log_requests = log_requests
        # The probe picks exactly as the selector does: its config, the stereo block size.
        self._selector_config = selector_config or SelectorConfig()
        self._block_size = int(block_size)
        self._standoff = float(standoff)
        self._frames: collections.deque[_FrameRecord] = collections.deque(maxlen=PROBE_FRAMES)
        self._probes = threading.BoundedSemaphore(MAX_PROBES)
        self._restored: tuple[float, OrganizedCloud] | None = None  # the last probed cloud
        self._lock = threading.Lock()
        self._cloud = _ImageSlot(".png", [cv2.IMWRITE_PNG_COMPRESSION, 1], "image/png")
        self._left = _ImageSlot(".jpg", [cv2.IMWRITE_JPEG_QUALITY, 85], "image/jpeg")
        self._status: dict = {}
        self._stopped: str | None = None
        self._picks: collections.deque[dict] = collections.deque(maxlen=PICKS_KEPT)
        self._internal_errors = 0
        self._refusals: collections.Counter[str] = collections.Counter()
        self._long_polls = threading.BoundedSemaphore(max(1, max_handlers // 4))
        self._long_polls_waiting = 0
        self._allowed_hosts: tuple[str, ...] = ()
        self._instance = uuid.uuid4().hex[:8]  # in ETags: a restarted server's differ
        self._httpd: _Server | None = None
        self._thread: threading.Thread | None = None

    # ---- lifecycle -------------------------------------------------------------------------

    def start(self) -> PickServer:
        if self._httpd is not None:
            raise RuntimeError(f"PickServer is already serving at {self.url}")
        self._httpd = _Server(self)
        self._allowed_hosts = allowed_hosts(self._host, self.port)
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={
            "poll_interval": 0.1}, name=f"PickServer:{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        httpd, thread = self._httpd, self._thread
        if httpd is None:
            return
        httpd.shutdown()
        httpd.close_connections()
        httpd.server_close()
        if thread is not None:
            thread.join(timeout=5.0)
        self._httpd = self._thread = None

    def __enter__(self) -> PickServer:
        if self._httpd is None:
            self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        if self._httpd is None:
            if self._port == 0:
                raise RuntimeError("PickServer(port=0) has no port until start()")
            return self._port
        return int(self._httpd.server_address[1])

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
    def long_polls_waiting(self) -> int:
        """How many GET /api/frame?after=S are waiting for a new frame now."""
        with self._lock:
            return self._long_polls_waiting

    @property
    def refusals(self) -> dict[str, int]:
        """How many requests were refused, by reason: host, token, origin, content-type."""
        with self._lock:
            return dict(self._refusals)

    @property
    def serving(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def internal_errors(self) -> int:
        """How many requests hit a bug in this server (answered 500); tests expect 0."""
        with self._lock:
            return self._internal_errors

    # ---- called from the simulation thread -------------------------------------------------

    def publish_frame(self, cloud_image_rgba: np.ndarray, stamp: float,
                      left_image_rgb: np.ndarray | None = None, *,
                      cloud: OrganizedCloud | None = None, X_WC: object = None,
                      X_pelvis_camera: object = None) -> None:
        """Store the latest cloud image (RGBA or RGB uint8), its capture stamp (simulation
        seconds) and optionally the left camera image (RGB, RGBA or gray uint8) of that stamp.
        The arrays are copied; encoding happens later in the HTTP threads.

        ``cloud`` (the OrganizedCloud the image shows, not modified afterwards), ``X_WC`` and
        ``X_pelvis_camera`` (the camera's pose in world and in pelvis at ``stamp``, as a
        RigidTransform or 4x4 array) let GET /api/probe answer what a click would pick. They are
        kept as long as the selector keeps its clouds (``selector_config.history``), as it
        keeps them: the disparity instead of the xyz (sharing the selector's arrays),
        triangulated again, exactly, when probed."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"stamp={stamp!r} must be a finite number of seconds")
        cloud_image = _as_image("cloud_image_rgba", cloud_image_rgba, (4, 3))
        left = None if left_image_rgb is None else _as_image(
            "left_image_rgb", left_image_rgb, (3, 4, 1))
        if cloud is not None:
            if not isinstance(cloud, OrganizedCloud):
                raise TypeError(f"cloud must be an OrganizedCloud, got {type(cloud).__name__}")
            if abs(cloud.header.stamp - stamp) > STAMP_TOLERANCE:
                raise ValueError(f"cloud is stamped {cloud.header.stamp!r}, the frame {stamp!r}")
            kept = cloud if cloud.disparity is None else dataclasses.replace(
                cloud, xyz=_NO_XYZ)
            record = _FrameRecord(stamp, kept, _pose_matrix("X_WC", X_WC),
                                  _pose_matrix("X_pelvis_camera", X_pelvis_camera))
            horizon = stamp - self._selector_config.history - STAMP_TOLERANCE
            with self._lock:
                if not self._frames or abs(self._frames[-1].stamp - stamp) > STAMP_TOLERANCE:
                    self._frames.append(record)
                while self._frames and self._frames[0].stamp < horizon:
                    self._frames.popleft()
        self._cloud.publish(cloud_image, stamp)
        if left is not None:
            self._left.publish(left, stamp)

    def publish_status(self, status: Mapping) -> None:
        """Store the latest status (sim_time, goal, hand_error, arm, camera, cloud_path, ...)."""
        if not isinstance(status, Mapping):
            raise TypeError(f"status must be a dict, got {type(status).__name__}")
        snapshot = jsonable(status)
        with self._lock:
            self._status = snapshot  # type: ignore[assignment]

    def publish_stopped(self, message: str) -> None:
        """The simulation has stopped (an exception in one of its events): /api/status says
        so in ``stopped`` from now on, and the page shows it."""
        with self._lock:
            self._stopped = str(message)[:2000]

    def publish_picks(self, results: Iterable[Mapping]) -> None:
        """Record the picks resolved since the last call, oldest first; each is a dict with an
        int ``seq`` (the selector's count of resolved clicks). A pick whose seq is not above the
        newest recorded one is already recorded and is skipped, so overlapping calls are
        harmless."""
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

    # ---- used by the HTTP threads ----------------------------------------------------------

    def _submit_click(self, u: float, v: float, stamp: float, mode: str = "point",
                      preview: bool = False) -> tuple[int, dict]:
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

    def _submit_command(self, kind: str) -> tuple[int, dict]:
        """Stop, undo, open or close, through the same door (and order) as the clicks."""
        ticket = self._queue.put(OperatorCommand(kind, source="page"))
        result = ticket.wait(self.click_timeout)
        if result is None:
            return 202, {"accepted": None, "command": kind, "reason": (
                f"queued; the simulation has not answered within {self.click_timeout:g} s")}
        return 200, jsonable(result)

    def _frame_record(self, stamp: float) -> _FrameRecord | None:
        with self._lock:
            frames = list(self._frames)
        best = min(frames, key=lambda f: abs(f.stamp - stamp), default=None)
        return best if best is not None and abs(best.stamp - stamp) <= STAMP_TOLERANCE else None

    def probe(self, u: float, v: float, stamp: float) -> dict:
        """What a click at (u, v) on the image stamped ``stamp`` would pick: ``robust_pick`` in
        that published cloud (the selector's function and settings), the point and normal also
        in pelvis; ``available`` False (with a reason) for a stamp not kept. RequestError(400)
        for a pixel outside the image."""
        record = self._frame_record(stamp)
        if record is None:  # an answer, not an error: the page may ask about any frame it shows
            with self._lock:
                kept = [f.stamp for f in self._frames]
            reason = ("no stereo cloud has been published for probing yet" if not kept else
                      f"no cloud stamped {stamp!r} is kept for probing: the {len(kept)} kept "
                      f"cover [{kept[0]!r}, {kept[-1]!r}] s")
            return {"u": u, "v": v, "stamp": stamp, "available": False, "accepted": False,
                    "reason": reason}
        cloud = self._restore(record)
        w, h = cloud.width, cloud.height
        if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            raise RequestError(400, f"pixel (u={u!r}, v={v!r}) is outside the {w}x{h} image: u "
                                    f"must be in [-0.5, {w - 0.5}), v in [-0.5, {h - 0.5})")
        result = robust_pick(cloud, Click(u, v, image_stamp=stamp, source="probe"),
                             self._selector_config, self._block_size)
        iu, iv = math.floor(u + 0.5), math.floor(v + 0.5)
        out: dict = {"u": u, "v": v, "stamp": record.stamp, "available": True, "pixel": [iu, iv],
                     "stereo_here": bool(np.isfinite(cloud.xyz[iv, iu, 2])),
                     "accepted": result.accepted, "reason": result.reason,
                     "frame": cloud.header.frame_id, "point": None, "depth": None,
                     "uncertainty": result.uncertainty, "support": result.support,
                     "normal": None, "normal_source": result.normal_source,
                     "normal_sigma_deg": result.normal_sigma_deg, "standoff": self._standoff,
                     "pelvis_frame": "pelvis", "point_pelvis": None, "normal_pelvis": None,
                     "X_WC": record.X_WC, "X_pelvis_camera": record.X_pelvis_camera}
        if result.accepted:
            p = np.asarray(result.point.point, dtype=float)
            n = np.asarray(result.normal, dtype=float)
            out.update(point=p, depth=float(p[2]), normal=n / np.linalg.norm(n))
            if record.X_pelvis_camera is not None:
                X = record.X_pelvis_camera
                out["point_pelvis"] = X[:3, :3] @ p + X[:3, 3]
                out["normal_pelvis"] = X[:3, :3] @ out["normal"]
        return jsonable(out)  # type: ignore[return-value]

    def _restore(self, record: _FrameRecord) -> OrganizedCloud:
        """The record's cloud with its xyz (the selector's triangulation, bit for bit)."""
        c = record.cloud
        if c.disparity is None:
            return c
        restored = self._restored
        if restored is not None and restored[0] == record.stamp:
            return restored[1]
        cloud = cloud_from_disparity(c.header, c.disparity, c.rgb, c.intrinsics, c.baseline,
                                     c.disparity_sigma)
        self._restored = (record.stamp, cloud)
        return cloud

    def _status_snapshot(self) -> dict:
        with self._lock:
            status = dict(self._status)
            picks = list(self._picks)[-PICKS_SHOWN:]
            stopped = self._stopped
        out: dict = {"sim_time": None, "goal": None, "hand_error": None, "camera": None,
                     "arm": None, "cloud_path": self._cloud_path}
        out.update(status)
        out["last_pick"] = picks[-1] if picks else None
        out["last_pick_seq"] = picks[-1]["seq"] if picks else 0
        out["picks"] = picks
        out["frame_stamp"] = self._cloud.stamp
        out["left_stamp"] = self._left.stamp
        out["clicks_waiting"] = len(self._queue)
        out["server_instance"] = self._instance
        out["stopped"] = stopped
        return out

    def _config(self) -> dict:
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

    def _note_refusal(self, kind: str) -> None:
        with self._lock:
            self._refusals[kind] += 1

    def _note_internal_error(self) -> None:
        with self._lock:
            self._internal_errors += 1


_NO_XYZ = np.empty((0, 0, 3), np.float32)


class _FrameRecord(collections.namedtuple("_FrameRecord", "stamp cloud X_WC X_pelvis_camera")):
    """A published frame's cloud and camera poses (4x4 or None), for probing."""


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


def _json_bytes(payload: object) -> bytes:
    return json.dumps(payload, allow_nan=False, separators=(",", ":")).encode("utf-8")


class _Server(ThreadingHTTPServer):
    """One daemon thread per connection, at most ``pick.max_handlers`` at once. A connection
    that finds them all busy waits (in a list, not in a thread: the accepting thread never
    blocks) up to BUSY_WAIT s for a handler to finish and take it, else it gets 503."""

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def __init__(self, pick: PickServer) -> None:
        if ":" in pick._host:
            self.address_family = socket.AF_INET6
        self.pick = pick
        self._active = 0  # handler threads running
        self._waiting: collections.deque[tuple[float, socket.socket, object]] = (
            collections.deque())
        self._connections: set[socket.socket] = set()
        self._connections_lock = threading.Lock()
        self.closer = _LingeringCloser()
        super().__init__((pick._host, pick._port), _Handler)

    @property
    def handlers_active(self) -> int:
        with self._connections_lock:
            return self._active

    def process_request(self, request, client_address) -> None:
        with self._connections_lock:
            start = self._active < self.pick.max_handlers
            if start:
                self._active += 1
                self._connections.add(request)
            elif len(self._waiting) < MAX_WAITING:
                self._waiting.append((time.monotonic() + BUSY_WAIT, request, client_address))
                return
        if start:
            super().process_request(request, client_address)
        else:
            self._refuse(request)

    def process_request_thread(self, request, client_address) -> None:
        """Serves the connection, then the oldest waiting one, ... until none waits."""
        while True:
            try:
                super().process_request_thread(request, client_address)
            finally:
                with self._connections_lock:
                    self._connections.discard(request)
                    nxt = self._waiting.popleft() if self._waiting else None
                    if nxt is None:
                        self._active -= 1
                    else:
                        self._connections.add(nxt[1])
            if nxt is None:
                return
            _, request, client_address = nxt

    def service_actions(self) -> None:
        """On the accepting thread, every poll: 503 for the connections that waited too long."""
        now = time.monotonic()
        expired = []
        with self._connections_lock:
            while self._waiting and self._waiting[0][0] <= now:
                expired.append(self._waiting.popleft()[1])
        for request in expired:
            self._refuse(request)

    def _refuse(self, request) -> None:
        _answer_busy(request, self.pick.max_handlers)
        self.shutdown_request(request)

    def shutdown_request(self, request) -> None:
        # Closing with unread input resets the connection, which can destroy the answer before
        # the client reads it: the closer half-closes it and drops what still comes, for at
        # most LINGER_TIME s, in its one thread (no handler waits for a slow client to go).
        self.closer.close(request)

    def server_close(self) -> None:
        super().server_close()
        self.closer.stop()

    def crowded(self) -> bool:
        """More than half the handlers in use: answers close their (keep-alive) connection."""
        with self._connections_lock:
            return len(self._connections) > self.pick.max_handlers // 2

    def close_connections(self) -> None:
        """End open (keep-alive) connections so their threads finish after stop()."""
        with self._connections_lock:
            connections = list(self._connections)
            waiting = [request for _, request, _ in self._waiting]
            self._waiting.clear()
        for request in waiting:
            self._refuse(request)
        for connection in connections:
            try:
                connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def handle_error(self, request, client_address) -> None:
        if isinstance(sys.exc_info()[1], OSError):  # the client went away
            _log.debug("PickServer: connection from %s failed", client_address, exc_info=True)
        else:
            self.pick._note_internal_error()
            _log.exception("PickServer: internal error on a connection from %s", client_address)


def _answer_busy(sock: socket.socket, limit: int) -> None:
    """503 on the accepting thread, without waiting: the closer then drains the connection."""
    body = _json_bytes({"error": f"the server is busy: {limit} connections are being served; "
                                 f"retry shortly"})
    head = (f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\nRetry-After: 1\r\nConnection: close\r\n\r\n")
    try:
        sock.setblocking(False)
        sock.send(head.encode("ascii") + body)  # a few hundred bytes: fits a new socket's buffer
    except OSError:
        pass


class _LingeringCloser:
    """Closes finished connections gracefully in one thread: shuts down their sending side,
    reads and drops whatever the client still sends until it closes too or LINGER_TIME
    passes, then closes. At most MAX_LINGERING at once; beyond that the oldest is closed."""

    def __init__(self) -> None:
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector.register(self._wake_r, selectors.EVENT_READ)
        self._lock = threading.Lock()
        self._incoming: list[socket.socket] = []
        self._deadlines: dict[socket.socket, float] = {}  # insertion order: oldest first
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="PickServer:closer", daemon=True)
        self._thread.start()

    @property
    def lingering(self) -> int:
        with self._lock:
            return len(self._deadlines) + len(self._incoming)

    def close(self, sock: socket.socket) -> None:
        try:
            sock.shutdown(socket.SHUT_WR)
            sock.setblocking(False)
        except OSError:
            sock.close()
            return
        with self._lock:
            if self._stopped:
                sock.close()
                return
            self._incoming.append(sock)
        try:
            self._wake_w.send(b"x")
        except OSError:  # the wake-up pipe is full: the loop is awake anyway
            pass

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self._thread.join(timeout=LINGER_TIME + 1.0)

    def _drop(self, sock: socket.socket) -> None:
        self._deadlines.pop(sock, None)
        try:
            self._selector.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()

    def _run(self) -> None:
        while True:
            with self._lock:
                incoming, self._incoming = self._incoming, []
                stopped = self._stopped
            now = time.monotonic()
            for sock in incoming:
                try:
                    self._selector.register(sock, selectors.EVENT_READ)
                except (OSError, ValueError):  # closed meanwhile
                    sock.close()
                    continue
                self._deadlines[sock] = now + LINGER_TIME
            while len(self._deadlines) > MAX_LINGERING:
                self._drop(next(iter(self._deadlines)))
            for sock, deadline in list(self._deadlines.items()):
                if stopped or deadline <= now:
                    self._drop(sock)
            if stopped:
                break
            timeout = min(self._deadlines.values(), default=now + 1.0) - now
            for key, _ in self._selector.select(max(timeout, 0.0)):
                sock = key.fileobj
                if sock is self._wake_r:
                    try:
                        while self._wake_r.recv(4096):
                            pass
                    except OSError:
                        pass
                    continue
                try:
                    if not sock.recv(65536):
                        self._drop(sock)  # the client closed too
                except BlockingIOError:
                    pass
                except OSError:
                    self._drop(sock)
        self._selector.close()
        self._wake_r.close()
        self._wake_w.close()


class _RequestTimeout(Exception):
    """The request was not complete within the server's request deadline."""


class _DeadlineReader(io.RawIOBase):
    """A connection's input: waiting for a request is bounded by IDLE_TIMEOUT; from the
    request's first byte on (``deadline`` is None until then), the whole request by ``limit``."""

    def __init__(self, sock: socket.socket, limit: float) -> None:
        self.sock, self.limit, self.deadline = sock, limit, None

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        if self.deadline is not None:
            if (remaining := self.deadline - time.monotonic()) <= 0:
                raise _RequestTimeout
            self.sock.settimeout(remaining)
        try:
            n = self.sock.recv_into(buffer)
        except TimeoutError:
            if self.deadline is None:
                raise
            raise _RequestTimeout from None
        finally:
            self.sock.settimeout(IDLE_TIMEOUT)  # for waiting, and for the answer's writes
        if n and self.deadline is None:
            self.deadline = time.monotonic() + self.limit
        return n


class _Handler(BaseHTTPRequestHandler):
    """BaseHTTPRequestHandler with every answer, errors included, as JSON 4xx (or 503/500)."""

    server: _Server
    protocol_version = "HTTP/1.1"
    default_request_version = "HTTP/1.0"  # never answer without a status line (HTTP/0.9)
    server_version = "PickServer/1"
    timeout = IDLE_TIMEOUT
    disable_nagle_algorithm = True  # headers and body are two writes

    def setup(self) -> None:
        super().setup()
        self.rfile.close()  # StreamRequestHandler's reader: replaced by one with a deadline
        self._reader = _DeadlineReader(self.connection, self.server.pick.request_deadline)
        self.rfile = io.BufferedReader(self._reader)

    def __getattr__(self, name: str):
        # Every method, also unknown ones, reaches _dispatch, which answers 405 or 400.
        if name.startswith("do_"):
            return self._dispatch
        raise AttributeError(name)

    def handle_one_request(self) -> None:
        self._reader.deadline = None
        self._answered = False
        # For an answer before the request line is read:
        self.command, self.requestline, self.request_version = "", "", "HTTP/1.0"
        try:
            super().handle_one_request()
        except _RequestTimeout:
            if not self._answered:
                self.send_error(408, f"the request was not complete within "
                                     f"{self.server.pick.request_deadline:g} s of its first byte")
            self.close_connection = True

    def parse_request(self) -> bool:
        if not super().parse_request():
            if self.command is None and not self.requestline.strip():  # a blank line
                self.send_error(400, "empty request line")
            return False
        if len(self.requestline.split()) != 3:  # the parser takes "GET /path" as HTTP/0.9
            self.send_error(400, "request line must be 'METHOD /path HTTP/1.x'")
            return False
        return True

    def finish(self) -> None:
        try:
            super().finish()
        except OSError:
            pass

    def version_string(self) -> str:
        return self.server_version

    def log_message(self, format: str, *args: object) -> None:
        if self.server.pick.log_requests:
            _log.info("%s %s", self.address_string(), format % args)

    # ---- answers ---------------------------------------------------------------------------

    def send_error(self, code: int, message: str | None = None,
                   explain: str | None = None) -> None:
        """Every error, also those found by BaseHTTPRequestHandler, is JSON; the connection is
        closed after it. The parser's 505 (HTTP/2 and up) is a 400 here."""
        code = int(code)
        if code == HTTPStatus.HTTP_VERSION_NOT_SUPPORTED:
            code, message = 400, f"{message}; this server speaks HTTP/1.0 and HTTP/1.1"
        text = message or HTTPStatus(code).phrase
        if explain and explain not in text:
            text = f"{text}: {explain}"
        self.close_connection = True
        self._send(code, _json_bytes({"error": text}), "application/json")

    def _send(self, code: int, body: bytes, content_type: str,
              headers: Mapping[str, str] | None = None) -> None:
        if not self.close_connection and self.server.crowded():
            self.close_connection = True  # free this handler for a connection that waits
        self.send_response(code)
        for key, value in {"Content-Type": content_type, "Content-Length": str(len(body)),
                           "Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
                           **(headers or {})}.items():
            self.send_header(key, value)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD" and code not in (204, 304):
            self.wfile.write(body)
        self._answered = True

    def _send_json(self, code: int, payload: object,
                   headers: Mapping[str, str] | None = None) -> None:
        self._send(code, _json_bytes(payload), "application/json", headers)

    def _read_body(self) -> bytes:
        """The request's body (b"" if none is announced), or RequestError for one that can't
        be framed or is over MAX_CLICK_BODY_BYTES; the connection is closed after those."""
        lengths = self.headers.get_all("Content-Length") or []
        values = {value.strip() for value in lengths}
        try:
            if "Transfer-Encoding" in self.headers:
                raise RequestError(411, "Transfer-Encoding is not supported; send the body with "
                                        "a Content-Length header")
            if not values:
                self.close_connection |= self.command not in ("GET", "HEAD")  # a body may follow
                return b""
            if len(values) != 1 or not _CONTENT_LENGTH.fullmatch(value := values.pop()):
                raise RequestError(400, f"Content-Length must be one non-negative integer, got "
                                        f"{', '.join(lengths)[:80]!r}")
            if int(value) > MAX_CLICK_BODY_BYTES:
                raise RequestError(413, f"body of {value} bytes is larger than the "
                                        f"{MAX_CLICK_BODY_BYTES}-byte limit")
            body = self.rfile.read(int(value))
            if len(body) < int(value):
                raise RequestError(400, f"body ended after {len(body)} of the {value} bytes that "
                                        f"Content-Length announced")
            return body
        except RequestError:
            self.close_connection = True
            raise

    # ---- routing ---------------------------------------------------------------------------

    def _dispatch(self) -> None:
        pick = self.server.pick
        try:
            body = self._read_body()
            if not _METHOD_TOKEN.fullmatch(self.command):
                raise RequestError(400, f"malformed method {self.command[:40]!r}")
            path = request_path(self.path)
            query = self._query()
            host = self._check_host()
            gets = {"/": self._get_page, "/index.html": self._get_page,
                    "/api/frame": lambda: self._get_image(pick._cloud, "cloud image", query),
                    "/api/left": lambda: self._get_image(pick._left, "left camera image", query),
                    "/api/status": lambda: self._send_json(200, pick._status_snapshot()),
                    "/api/config": lambda: self._send_json(200, pick._config()),
                    "/api/probe": lambda: self._get_probe(query)}
            if path in gets or path.startswith("/static/"):
                allowed, answer = ("GET", "HEAD"), gets.get(path, lambda: self._get_static(path))
            elif path == "/api/click":
                allowed, answer = ("POST",), lambda: self._post_click(body)
            elif path in ("/api/stop", "/api/undo"):
                kind = path.rsplit("/", 1)[1]
                allowed, answer = ("POST",), lambda: self._send_json(
                    *pick._submit_command(kind))
            elif path == "/api/hand":
                allowed, answer = ("POST",), lambda: self._send_json(
                    *pick._submit_command(parse_hand_body(body)))
            else:
                raise RequestError(404, f"no resource at {path[:80]!r}; the API is /, "
                                        f"/static/<name>, /api/frame, /api/left, /api/status, "
                                        f"/api/config, /api/probe, /api/click, /api/stop, "
                                        f"/api/undo, /api/hand")
            if self.command not in allowed:
                raise RequestError(405, f"method {self.command} is not allowed on {path}; use "
                                        f"{' or '.join(allowed)}", {"Allow": ", ".join(allowed)})
            if path.startswith("/api/"):
                self._check_token(query)
            if self.command == "POST":
                self._check_origin(host)
            answer()
        except RequestError as error:
            if error.refusal is not None:
                pick._note_refusal(error.refusal)
                _log.info("PickServer: refused %r from %s: %s", self.requestline[:200],
                          self.client_address[0], error.message)
            self._send_json(error.status, {**error.details, "error": error.message},
                            error.headers)
        except (_RequestTimeout, OSError):
            raise
        except Exception:  # a bug here; the serve loop must go on
            pick._note_internal_error()
            _log.exception("PickServer: internal error answering %r", self.requestline)
            self.close_connection = True
            if not self._answered:
                self._send_json(500, {"error": "internal server error"})

    # ---- who may ask -----------------------------------------------------------------------

    def _query(self) -> dict[str, list[str]]:
        query = self.path.split("#", 1)[0].partition("?")[2]
        try:
            return urllib.parse.parse_qs(query, keep_blank_values=True, strict_parsing=False,
                                         encoding="utf-8", errors="strict", max_num_fields=20)
        except (UnicodeDecodeError, ValueError) as error:
            raise RequestError(400, f"query {query[:80]!r} can't be read: {error}") from None

    def _check_host(self) -> str:
        """The request's Host (lower case) if it is one of the server's own addresses."""
        allowed = self.server.pick.allowed_hosts
        values = self.headers.get_all("Host") or []
        host = values[0].strip().lower() if len(values) == 1 else None
        if host is not None and ":" not in host.rsplit("]", 1)[-1]:
            host += ":80"  # a Host without a port names the default one
        if host not in allowed:
            shown = ", ".join(repr(v[:80]) for v in values) or "none"
            raise RequestError(403, f"Host {shown} is not an address of this server; allowed: "
                                    f"{', '.join(allowed)} (a page reached under another name, "
                                    f"e.g. by DNS rebinding, may not use it)",
                               refusal="host", host=values[0][:200] if values else None,
                               allowed_hosts=list(allowed))
        return host

    def _check_token(self, query: Mapping[str, list[str]]) -> None:
        given = (self.headers.get_all(TOKEN_HEADER) or []) + query.get(TOKEN_PARAMETER, [])
        where = (f"send it as the header {TOKEN_HEADER} or the query parameter "
                 f"{TOKEN_PARAMETER}; it is in the page's URL that the server printed")
        if not given:
            raise RequestError(403, f"this API call needs the run's token: {where}",
                               refusal="token")
        expected = self.server.pick.token.encode()
        if not all(hmac.compare_digest(value.strip().encode("utf-8", "replace"), expected)
                   for value in given):
            raise RequestError(403, f"wrong token: {where}", refusal="token")

    def _check_origin(self, host: str) -> None:
        """A state-changing request must come from the page itself (or not from a page)."""
        own = f"http://{host}"
        origins = self.headers.get_all("Origin") or []
        if origins and (len(origins) != 1 or origins[0].strip().lower() != own):
            shown = ", ".join(repr(v[:80]) for v in origins)
            raise RequestError(403, f"Origin {shown} is not this page's origin {own}: another "
                                    f"web page may not move the arm", refusal="origin",
                               origin=origins[0][:200])
        site = (self.headers.get("Sec-Fetch-Site") or "").strip().lower()
        if site not in ("", "same-origin", "none"):
            raise RequestError(403, f"Sec-Fetch-Site {site[:40]!r}: the browser says this "
                                    f"request comes from another site; only the page itself "
                                    f"may move the arm", refusal="origin")
        content_type = self.headers.get("Content-Type")
        if content_type is None or content_type.split(";", 1)[0].strip().lower() != (
                "application/json"):
            got = "none" if content_type is None else repr(content_type[:80])
            raise RequestError(415, f"Content-Type must be application/json, got {got}",
                               refusal="content-type")

    def _get_page(self) -> None:
        # The page's URL carries the token: no Referer with it to Meshcat's or other servers.
        self._send(200, (WEB_DIR / "index.html").read_bytes(), _STATIC_TYPES[".html"],
                   {"Referrer-Policy": "no-referrer"})

    def _get_static(self, path: str) -> None:
        name = path[len("/static/"):]
        suffix = Path(name).suffix.lower()
        web = WEB_DIR.resolve()
        file = (web / name).resolve()
        if (not _STATIC_NAME.fullmatch(name) or suffix not in _STATIC_TYPES
                or file.parent != web or not file.is_file()):
            raise RequestError(404, f"no static asset named {name[:80]!r}")
        self._send(200, file.read_bytes(), _STATIC_TYPES[suffix])

    def _get_image(self, slot: _ImageSlot, what: str,
                   query: Mapping[str, list[str]]) -> None:
        after = query.get("after")
        if after is not None:
            try:
                stamp = float(after[-1])
            except ValueError:
                stamp = math.nan
            if len(after) != 1 or not math.isfinite(stamp):
                raise RequestError(400, f"after={after[-1][:40]!r} must be one finite stamp in "
                                        f"s (the X-Stamp of the frame the client has)")
            if slot.stamp in (None, stamp) and self.server.pick._long_polls.acquire(
                    blocking=False):
                pick = self.server.pick
                with pick._lock:
                    pick._long_polls_waiting += 1
                try:  # a bounded share of the handlers may wait
                    slot.wait_for_other(stamp, LONG_POLL_WAIT)
                finally:
                    with pick._lock:
                        pick._long_polls_waiting -= 1
                    pick._long_polls.release()
            if slot.stamp == stamp:
                self._send(204, b"", slot.content_type, {"X-Stamp": repr(stamp)})
                return
        encoded = slot.encoded()
        if encoded is None:
            raise RequestError(503, f"no {what} has been published yet", {"Retry-After": "1"})
        version, stamp, body = encoded
        etag = f'"{self.server.pick._instance}-{version}"'
        headers = {"X-Stamp": repr(stamp), "ETag": etag}
        record = self.server.pick._frame_record(stamp) if slot is self.server.pick._cloud else None
        if record is not None and record.X_WC is not None:  # the view: X_WC, row-major 3x4
            headers["X-Camera-Pose"] = ",".join(f"{x:.6g}" for x in record.X_WC[:3].ravel())
        fresh = etag in (self.headers.get("If-None-Match") or "")
        self._send(304 if fresh else 200, b"" if fresh else body, slot.content_type, headers)

    def _get_probe(self, query: Mapping[str, list[str]]) -> None:
        values = []
        for name, what in (("u", "column"), ("v", "row"), ("stamp", "the image's X-Stamp, s")):
            given = query.get(name)
            try:
                value = float(given[-1]) if given and len(given) == 1 else math.nan
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                shown = "missing" if not given else repr(given[-1][:40])
                raise RequestError(400, f"{name}={shown}: /api/probe needs ?u=&v=&stamp=, each one "
                                        f"finite number ({name} = {what})")
            values.append(value)
        pick = self.server.pick
        if not pick._probes.acquire(blocking=False):
            raise RequestError(503, f"{MAX_PROBES} probes are being computed; ask again after "
                                    f"the answer to the last one", {"Retry-After": "1"})
        try:
            answer = pick.probe(*values)
        finally:
            pick._probes.release()
        self._send_json(200, answer)

    def _post_click(self, body: bytes) -> None:
        if "Content-Length" not in self.headers:
            raise RequestError(411, "a Content-Length header is required")
        u, v, stamp = parse_click_body(body)
        self._send_json(*self.server.pick._submit_click(u, v, stamp, parse_click_mode(body),
                                                        parse_click_preview(body)))
