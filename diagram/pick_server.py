"""The browser picking page and its small HTTP API.

The simulation thread hands the server its latest pictures and status through three cheap,
thread-safe calls (``publish_frame``, ``publish_status``, ``publish_pick``); the server never
calls back into the simulation. A click on the page becomes a ``Click`` in the ``ClickQueue``,
the one door into the diagram (see DESIGN.md); the HTTP thread then waits a bounded time for the
ClickToPointSelector to resolve the ticket and answers with its result.

Routes (every error answer is JSON ``{"error": "..."}``):

====================  ======  ==========================================================
``/``                 GET     the page (``web/index.html``)
``/static/<name>``    GET     a file of ``web/`` (one path component, no traversal)
``/api/frame``        GET     latest cloud image (PNG), stamp in ``X-Stamp``; 503 before any
``/api/left``         GET     latest left camera image (JPEG), same headers
``/api/status``       GET     JSON: sim_time, goal, hand_error, last_pick, ... (publish_status)
``/api/config``       GET     JSON: the Meshcat URLs the page's 3-D view connects to
``/api/click``        POST    JSON ``{"u": col, "v": row, "stamp": s}`` -> the pick's result
====================  ======  ==========================================================

Pixel convention of a click (OpenCV's and Drake's, and the ClickToPointSelector's ``round``):
(u, v) are continuous image coordinates in which integer values are pixel centres, so pixel
(column k, row l) spans [k - 0.5, k + 0.5) x [l - 0.5, l + 0.5). The page sends a click on the
image as ``offsetX / clientWidth * naturalWidth - 0.5`` and a 3-D pick as ``fx * x / z + cx``;
both land on the pixel under the cursor.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import logging
import math
import re
import socket
import threading
import time
import urllib.parse
import urllib.request
from collections.abc import Mapping
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np

from diagram.click_queue import ClickQueue, ClickTicket
from diagram.types import Click

_log = logging.getLogger(__name__)

WEB_DIR = Path(__file__).resolve().parent / "web"
"""The only folder the server reads files from."""

MAX_CLICK_BODY_BYTES = 4096
"""Largest accepted POST /api/click body."""

DEFAULT_CLOUD_PATH = "/drake/stereo_cloud"
"""Meshcat path of the stereo cloud, unless publish_status says otherwise (``cloud_path``)."""

CLICK_FIELDS = ("u", "v", "stamp")

_STATIC_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".svg": "image/svg+xml",
    ".ico": "image/x-icon",
    ".txt": "text/plain; charset=utf-8",
}
_STATIC_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,99}")
_METHOD_TOKEN = re.compile(r"[!#$%&'*+.^_`|~0-9A-Za-z-]{1,32}")
_CONTENT_LENGTH = re.compile(r"[0-9]{1,18}")
_DISCARD_LIMIT = 1 << 20  # an unwanted body up to this size is read and dropped, not left unread


class RequestError(Exception):
    """A request the server refuses: the HTTP status and a message naming what was wrong."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None):
        super().__init__(message)
        self.status = int(status)
        self.message = message
        self.headers = dict(headers or {})


def parse_click_body(body: bytes) -> tuple[float, float, float]:
    """(u, v, stamp) from a POST /api/click body, or RequestError(400) naming the bad field."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as error:
        raise RequestError(400, f"body is not UTF-8 text ({error.reason} at byte "
                                f"{error.start})") from None
    try:
        data = json.loads(text)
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
    unknown = sorted(set(data) - set(CLICK_FIELDS))
    if unknown:
        raise RequestError(400, f"unknown field {unknown[0]!r}; allowed fields are u, v, stamp")
    missing = [name for name in CLICK_FIELDS if name not in data]
    if missing:
        raise RequestError(400, f"missing field {missing[0]!r}: expected a finite number "
                                f"(u = column, v = row in image pixels, stamp = image stamp in s)")
    return tuple(_finite_number(name, data[name]) for name in CLICK_FIELDS)  # type: ignore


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
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"boolean ({json.dumps(value)})"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "object"
    return "number"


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
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return jsonable(value.item(), _depth + 1)
    if isinstance(value, np.ndarray):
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


def _to_bgr(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_RGBA2BGR)
    return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)


class _ImageSlot:
    """The latest image of one kind, and its encoding made on demand once per version."""

    def __init__(self, extension: str, params: list[int], content_type: str) -> None:
        self.extension = extension
        self.params = params
        self.content_type = content_type
        self._lock = threading.Lock()
        self._encode_lock = threading.Lock()
        self._image: np.ndarray | None = None
        self._stamp: float | None = None
        self._version = 0
        self._encoded: tuple[int, bytes] | None = None

    def publish(self, image: np.ndarray, stamp: float) -> None:
        with self._lock:
            if stamp != self._stamp:
                self._version += 1  # the same stamp is the same capture: keep its encoding
            self._image = image
            self._stamp = stamp

    @property
    def stamp(self) -> float | None:
        with self._lock:
            return self._stamp

    def encoded(self) -> tuple[bytes, float, int] | None:
        """(encoded bytes, stamp, version) of the latest image, or None before the first."""
        with self._lock:
            image, stamp, version = self._image, self._stamp, self._version
        if image is None or stamp is None:
            return None
        with self._encode_lock:
            if self._encoded is None or self._encoded[0] != version:
                ok, buffer = cv2.imencode(self.extension, _to_bgr(image), self.params)
                if not ok:
                    raise RuntimeError(f"cv2.imencode({self.extension!r}) failed for an image "
                                       f"of shape {image.shape}")
                self._encoded = (version, buffer.tobytes())
            return self._encoded[1], stamp, version


class PickServer:
    """Serves the picking page and its API; feeds clicks into ``click_queue``.

    ``start()`` binds ``host:port`` (port 0 picks a free port) and serves in a daemon thread;
    ``stop()`` shuts it down and joins. The ``publish_*`` methods are for the simulation thread:
    each takes a lock for a few microseconds (plus a copy of the images) and never waits on a
    client. Images are encoded lazily, in the HTTP thread that asks for them.
    """

    def __init__(self, *, click_queue: ClickQueue, host: str = "127.0.0.1", port: int = 7001,
                 meshcat_url: str | None = None, click_timeout: float = 2.0,
                 log_requests: bool = False) -> None:
        if not isinstance(click_queue, ClickQueue):
            raise TypeError(f"click_queue must be a ClickQueue, got {type(click_queue).__name__}")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"port={port!r} must be an integer in [0, 65535]")
        if not (math.isfinite(click_timeout) and click_timeout >= 0):
            raise ValueError(f"click_timeout={click_timeout!r} must be a finite number >= 0")
        self._queue = click_queue
        self._host = host
        self._port = port
        self._meshcat_url = _check_meshcat_url(meshcat_url)
        self._meshcat_script: str | None = None
        self.click_timeout = float(click_timeout)
        self.log_requests = log_requests
        self._lock = threading.Lock()
        self._cloud = _ImageSlot(".png", [cv2.IMWRITE_PNG_COMPRESSION, 1], "image/png")
        self._left = _ImageSlot(".jpg", [cv2.IMWRITE_JPEG_QUALITY, 85], "image/jpeg")
        self._status: dict = {}
        self._last_pick: dict | None = None
        self._pick_seq = 0
        self._waiting: list[ClickTicket] = []  # answered 202, still to be recorded when resolved
        self._internal_errors = 0
        self._instance = hashlib.sha1(f"{id(self)}-{time.time_ns()}".encode()).hexdigest()[:8]
        self._httpd: _PickHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # ---- lifecycle -------------------------------------------------------------------------

    def start(self) -> PickServer:
        if self._httpd is not None:
            raise RuntimeError(f"PickServer is already serving at {self.url}")
        self._httpd = _PickHTTPServer(self, self._host, self._port)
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
        self._httpd = None
        self._thread = None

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
    def url(self) -> str:
        host = self._host
        if host in ("", "0.0.0.0"):
            host = "127.0.0.1"
        elif host == "::":
            host = "::1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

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
                      left_image_rgb: np.ndarray | None = None) -> None:
        """Store the latest cloud image (RGBA or RGB uint8), its capture stamp (simulation
        seconds) and optionally the left camera image (RGB, RGBA or gray uint8) of that stamp.
        The arrays are copied; encoding happens later in the HTTP thread."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"stamp={stamp!r} must be a finite number of seconds")
        cloud = _as_image("cloud_image_rgba", cloud_image_rgba, (4, 3))
        left = None if left_image_rgb is None else _as_image(
            "left_image_rgb", left_image_rgb, (3, 4, 1))
        self._cloud.publish(cloud, stamp)
        if left is not None:
            self._left.publish(left, stamp)

    def publish_status(self, status: Mapping) -> None:
        """Store the latest status (sim_time, goal, hand_error, arm, camera, cloud_path, ...)."""
        if not isinstance(status, Mapping):
            raise TypeError(f"status must be a dict, got {type(status).__name__}")
        snapshot = jsonable(status)
        with self._lock:
            self._status = snapshot  # type: ignore[assignment]

    def publish_pick(self, result: Mapping) -> None:
        """Store the result of the last pick (from whoever made it) for /api/status."""
        if not isinstance(result, Mapping):
            raise TypeError(f"result must be a dict, got {type(result).__name__}")
        self._record_pick(result)

    # ---- used by the HTTP threads ----------------------------------------------------------

    def _record_pick(self, result: Mapping) -> int:
        snapshot = jsonable(result)
        with self._lock:
            self._last_pick = snapshot  # type: ignore[assignment]
            self._pick_seq += 1
            return self._pick_seq

    def _collect_waiting(self) -> None:
        with self._lock:
            done = [t for t in self._waiting if t.done()]
            self._waiting = [t for t in self._waiting if not t.done()]
        for ticket in done:
            result = ticket.wait(0)
            if result is not None:
                self._record_pick(result)

    def _submit_click(self, u: float, v: float, stamp: float) -> tuple[int, dict, int | None]:
        ticket = self._queue.put(Click(u, v, image_stamp=stamp, source="page"))
        result = ticket.wait(self.click_timeout)
        if result is None:
            with self._lock:
                self._waiting = [*self._waiting[-63:], ticket]
            return 202, {"accepted": None,
                         "reason": "queued; the simulation has not handled it yet"}, None
        snapshot = jsonable(result)
        if not isinstance(snapshot, dict):
            snapshot = {"accepted": None, "reason": f"the selector answered {snapshot!r}"}
        return 200, snapshot, self._record_pick(snapshot)

    def _status_snapshot(self) -> dict:
        self._collect_waiting()
        with self._lock:
            status = dict(self._status)
            last_pick, pick_seq = self._last_pick, self._pick_seq
        out: dict = {"sim_time": None, "goal": None, "hand_error": None, "camera": None,
                     "cloud_path": DEFAULT_CLOUD_PATH}
        out.update(status)
        out["last_pick"] = last_pick if last_pick is not None else status.get("last_pick")
        out["last_pick_seq"] = pick_seq
        out["frame_stamp"] = self._cloud.stamp
        out["left_stamp"] = self._left.stamp
        out["clicks_waiting"] = len(self._queue)
        return out

    def _config(self) -> dict:
        scripts: list[str] = []
        ws_url = None
        if self._meshcat_url is not None:
            script = self._meshcat_script or _discover_meshcat_script(self._meshcat_url)
            if script is not None:
                self._meshcat_script = script
                scripts.append(script)
            fallback = self._meshcat_url + "/meshcat.js"
            if fallback not in scripts:
                scripts.append(fallback)
            parts = urllib.parse.urlsplit(self._meshcat_url)
            ws_url = f"{'wss' if parts.scheme == 'https' else 'ws'}://{parts.netloc}"
        return {"meshcat_url": self._meshcat_url, "meshcat_ws_url": ws_url,
                "meshcat_script_urls": scripts, "cloud_path": DEFAULT_CLOUD_PATH,
                "max_click_body_bytes": MAX_CLICK_BODY_BYTES}

    def _note_internal_error(self) -> None:
        with self._lock:
            self._internal_errors += 1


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
    for src in sources:
        if "meshcat" in src or src.startswith("cas-"):
            return urllib.parse.urljoin(meshcat_url + "/", src)
    return urllib.parse.urljoin(meshcat_url + "/", sources[0]) if sources else None


class _PickHTTPServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def __init__(self, pick: PickServer, host: str, port: int) -> None:
        if ":" in host:
            self.address_family = socket.AF_INET6
        self.pick = pick
        self._connections: set[socket.socket] = set()
        self._connections_lock = threading.Lock()
        super().__init__((host, port), _Handler)

    def process_request(self, request, client_address) -> None:
        with self._connections_lock:
            self._connections.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request) -> None:
        with self._connections_lock:
            self._connections.discard(request)
        super().shutdown_request(request)

    def close_connections(self) -> None:
        """End open (keep-alive) connections so their threads finish after stop()."""
        with self._connections_lock:
            connections = list(self._connections)
        for connection in connections:
            try:
                connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def handle_error(self, request, client_address) -> None:
        _log.debug("PickServer: connection from %s ended with an error", client_address,
                   exc_info=True)


_GET_ROUTES = {
    "/": "_get_page",
    "/index.html": "_get_page",
    "/api/frame": "_get_frame",
    "/api/left": "_get_left",
    "/api/status": "_get_status",
    "/api/config": "_get_config",
}
_POST_ROUTES = {"/api/click": "_post_click"}


class _Handler(BaseHTTPRequestHandler):
    server: _PickHTTPServer
    protocol_version = "HTTP/1.1"
    default_request_version = "HTTP/1.0"  # never answer without a status line (HTTP/0.9)
    server_version = "PickServer/1"
    timeout = 10.0  # seconds a connection may sit idle or stall mid-request

    # ---- request loop ----------------------------------------------------------------------

    def setup(self) -> None:
        super().setup()
        self._linger = False

    def handle_one_request(self) -> None:
        self._responded = False
        self._body_read = False
        self.command = ""
        self.headers = None  # type: ignore[assignment]  # not the previous request's
        self.request_version = self.default_request_version
        try:
            line = self.rfile.readline(65537)
            for _ in range(4):  # tolerate stray blank lines before a request (RFC 9112 2.2)
                if line not in (b"\r\n", b"\n"):
                    break
                line = self.rfile.readline(65537)
            if not line:
                self.close_connection = True
                return
            self.raw_requestline = line
            if len(line) > 65536:
                self.requestline = ""
                self.send_error(HTTPStatus.REQUEST_URI_TOO_LONG, "request line is longer than "
                                                                 "65536 bytes")
                return
            if not line.strip():
                self.requestline = ""
                self.send_error(HTTPStatus.BAD_REQUEST, "empty request line")
                return
            if not self.parse_request():
                return  # parse_request has answered through send_error
            if len(self.requestline.split()) != 3:
                self.send_error(HTTPStatus.BAD_REQUEST, "request line must be "
                                                        "'METHOD /path HTTP/1.x'")
                return
            self._dispatch()
            self.wfile.flush()
        except (ConnectionError, TimeoutError):  # the client is gone or stalled
            self.close_connection = True
        except Exception:  # a bug here; the serve loop must go on
            self.server.pick._note_internal_error()
            _log.exception("PickServer: internal error answering %r", self.requestline)
            self.close_connection = True
            if not self._responded:
                try:
                    self._send_json(500, {"error": "internal server error"})
                    self.wfile.flush()
                except Exception:
                    pass

    def finish(self) -> None:
        try:
            super().finish()
        except OSError:
            pass
        if self._linger:
            self._drain_after_close()

    def _drain_after_close(self) -> None:
        # Closing a socket with unread input resets the connection, which can destroy the
        # answer before the client reads it. Half-close and read what the client still sends.
        try:
            self.connection.shutdown(socket.SHUT_WR)
            self.connection.settimeout(1.0)
            received = 0
            while received < _DISCARD_LIMIT:
                chunk = self.connection.recv(65536)
                if not chunk:
                    break
                received += len(chunk)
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
        """Every error, including those found by BaseHTTPRequestHandler.parse_request, is a 4xx
        with a JSON body; the connection is closed after it."""
        code = int(code)
        if code == HTTPStatus.HTTP_VERSION_NOT_SUPPORTED:
            code, message = 400, f"{message}; this server speaks HTTP/1.0 and HTTP/1.1"
        elif code >= 500 and code != 503:
            code = 400
        text = message or HTTPStatus(code).phrase
        if explain and explain not in text:
            text = f"{text}: {explain}"
        self.close_connection = True
        self._send_json(code, {"error": text})

    def _send(self, code: int, body: bytes, content_type: str,
              headers: Mapping[str, str] | None = None) -> None:
        self._settle_unread_body()
        if self.close_connection and code >= 400:
            self._linger = True
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD" and code not in (204, 304):
            self.wfile.write(body)
        self._responded = True

    def _send_json(self, code: int, payload: object,
                   headers: Mapping[str, str] | None = None) -> None:
        body = json.dumps(payload, allow_nan=False, separators=(",", ":")).encode("utf-8")
        self._send(code, body, "application/json", headers)

    def _settle_unread_body(self) -> None:
        """Read and drop a request body nobody asked for, or close the connection after the
        answer when it is too large or its length unknown."""
        if self._body_read or self.headers is None:
            return
        self._body_read = True
        if self.headers.get("Transfer-Encoding") is not None:
            self.close_connection = True
            return
        lengths = self.headers.get_all("Content-Length") or []
        if not lengths:
            return
        values = {value.strip() for value in lengths}
        value = values.pop() if len(values) == 1 else ""
        if not _CONTENT_LENGTH.fullmatch(value) or int(value) > _DISCARD_LIMIT:
            self.close_connection = True
            return
        remaining = int(value)
        while remaining > 0:
            chunk = self.rfile.read(min(remaining, 65536))
            if not chunk:
                self.close_connection = True
                return
            remaining -= len(chunk)

    # ---- routing ---------------------------------------------------------------------------

    def _dispatch(self) -> None:
        try:
            if not _METHOD_TOKEN.fullmatch(self.command):
                raise RequestError(400, f"malformed method {self.command[:40]!r}")
            path = request_path(self.path)
            if path in _GET_ROUTES:
                allowed, name = ("GET", "HEAD"), _GET_ROUTES[path]
            elif path in _POST_ROUTES:
                allowed, name = ("POST",), _POST_ROUTES[path]
            elif path.startswith("/static/"):
                allowed, name = ("GET", "HEAD"), "_get_static"
            else:
                raise RequestError(404, f"no resource at {path[:80]!r}; the API is /, "
                                        f"/static/<name>, /api/frame, /api/left, /api/status, "
                                        f"/api/config, /api/click")
            if self.command not in allowed:
                raise RequestError(405, f"method {self.command} is not allowed on {path}; use "
                                        f"{' or '.join(allowed)}", {"Allow": ", ".join(allowed)})
            getattr(self, name)(path)
        except RequestError as error:
            self._send_json(error.status, {"error": error.message}, error.headers)

    def _get_page(self, path: str) -> None:
        body = (WEB_DIR / "index.html").read_bytes()
        self._send(200, body, _STATIC_TYPES[".html"])

    def _get_static(self, path: str) -> None:
        name = path[len("/static/"):]
        suffix = Path(name).suffix.lower()
        if not _STATIC_NAME.fullmatch(name) or suffix not in _STATIC_TYPES:
            raise RequestError(404, f"no static asset named {name[:80]!r}")
        web = WEB_DIR.resolve()
        file = (web / name).resolve()
        if file.parent != web or not file.is_file():
            raise RequestError(404, f"no static asset named {name[:80]!r}")
        self._send(200, file.read_bytes(), _STATIC_TYPES[suffix])

    def _get_image(self, slot: _ImageSlot, what: str) -> None:
        encoded = slot.encoded()
        if encoded is None:
            raise RequestError(503, f"no {what} has been published yet",
                               {"Retry-After": "1"})
        body, stamp, version = encoded
        etag = f'"{self.server.pick._instance}-{version}"'
        headers = {"X-Stamp": repr(stamp), "ETag": etag}
        if etag in (self.headers.get("If-None-Match") or ""):
            self._send(304, b"", slot.content_type, headers)
        else:
            self._send(200, body, slot.content_type, headers)

    def _get_frame(self, path: str) -> None:
        self._get_image(self.server.pick._cloud, "cloud image")

    def _get_left(self, path: str) -> None:
        self._get_image(self.server.pick._left, "left camera image")

    def _get_status(self, path: str) -> None:
        self._send_json(200, self.server.pick._status_snapshot())

    def _get_config(self, path: str) -> None:
        self._send_json(200, self.server.pick._config())

    def _post_click(self, path: str) -> None:
        content_type = self.headers.get("Content-Type")
        if content_type is not None:
            media_type = content_type.split(";", 1)[0].strip().lower()
            if media_type != "application/json":
                raise RequestError(415, f"Content-Type must be application/json (or absent), "
                                        f"got {content_type[:80]!r}")
        body = self._read_body(MAX_CLICK_BODY_BYTES)
        u, v, stamp = parse_click_body(body)
        code, result, seq = self.server.pick._submit_click(u, v, stamp)
        self._send_json(code, result, {"X-Pick-Seq": str(seq)} if seq is not None else None)

    def _read_body(self, limit: int) -> bytes:
        if self.headers.get("Transfer-Encoding") is not None:
            raise RequestError(411, "Transfer-Encoding is not supported; send the body with a "
                                    "Content-Length header")
        lengths = self.headers.get_all("Content-Length") or []
        if not lengths:
            raise RequestError(411, "a Content-Length header is required")
        values = {value.strip() for value in lengths}
        value = values.pop() if len(values) == 1 else ""
        if not _CONTENT_LENGTH.fullmatch(value):
            raise RequestError(400, f"Content-Length must be one non-negative integer, got "
                                    f"{', '.join(lengths)[:80]!r}")
        length = int(value)
        if length > limit:
            raise RequestError(413, f"body of {length} bytes is larger than the {limit}-byte "
                                    f"limit")
        self._body_read = True
        body = self.rfile.read(length)
        if len(body) < length:
            self.close_connection = True
            raise RequestError(400, f"body ended after {len(body)} of the {length} bytes that "
                                    f"Content-Length announced")
        return body
