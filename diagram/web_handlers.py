"""The PickServer's transport: Tornado on its own IOLoop thread (diagram/pick_server.py holds
what is served). Tornado bounds slow clients (``idle_connection_timeout`` for the headers,
``body_timeout``, ``max_header_size``, ``max_body_size``); we add the checks of who may ask
(Host, token, Origin, JSON POSTs), a bound on open connections and the push: one WebSocket per
page, each frame encoded once (in one encoder thread) and offered to every viewer, which holds
at most its newest unsent frame and gets the next only after it said it showed the last."""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from tornado import httputil, locks
from tornado.httpserver import HTTPServer
from tornado.ioloop import IOLoop
from tornado.netutil import bind_sockets
from tornado.web import Application, HTTPError, RequestHandler, StaticFileHandler
from tornado.websocket import WebSocketClosedError, WebSocketHandler

from diagram.pick_server import (
    LONG_POLL_WAIT,
    MAX_CLICK_BODY_BYTES,
    TOKEN_HEADER,
    TOKEN_PARAMETER,
    WEB_DIR,
    ImageSlot,
    PickServer,
    RequestError,
    json_bytes,
    parse_click_body,
    parse_click_mode,
    parse_click_preview,
    parse_hand_body,
)

_log = logging.getLogger("diagram.pick_server")
MAX_HEADER_BYTES = 16384        # a request's start line and headers (Tornado: else closed)
MAX_BODY_BYTES = 65536          # Tornado's own limit (else 400, closed); ours is 4096 (413)
MAX_PROBES = 2                  # probes computed at once (beyond: 503)
STATUS_PUSH_PERIOD = 0.2        # s: the status goes to the viewers at most this often
WAITERS = 32                    # threads that wait on the simulation's answers to clicks
WHAT = {"cloud": "cloud image", "left": "left camera image"}


class WebServer:
    """The IOLoop thread, the HTTP server and the viewers of one PickServer."""

    def __init__(self, pick: PickServer) -> None:
        self.pick = pick
        self._sockets = bind_sockets(pick._port, pick._host or None)
        self.port = int(self._sockets[0].getsockname()[1])
        self.loop: IOLoop | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self.viewers: set[StreamHandler] = set()
        self.encoder = ThreadPoolExecutor(1, "PickServer:encode")
        self.waiters = ThreadPoolExecutor(WAITERS, "PickServer:wait")
        self.probes = 0
        self.long_polls = 0                     # GET /api/frame?after=S waiting now
        self.new_frame: locks.Condition | None = None
        self._frames: dict[str, bytes] = {}     # kind -> the newest frame message
        self._pushed: dict[str, int] = {}       # kind -> the version it holds
        self._encoding = False
        self._status_sent = (0.0, -1)           # (when, version) of the last status push
        self._status_timer = None
        self._http: HTTPServer | None = None

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"PickServer:{self.port}",
                                        daemon=True)
        self._thread.start()
        self._started.wait(10.0)

    def _run(self) -> None:
        asyncio.set_event_loop(asyncio.new_event_loop())
        self.loop = IOLoop.current()
        self.new_frame = locks.Condition()
        pick = self.pick
        # "/+": a client that joins "http://host:port/" and "/api/click" sends "//api/click"
        # (examples/operator.py does); http.server took it for "/api/click", so does this.
        app = Application([(r"/+" + path, *rest) for path, *rest in (
            (r"", PageHandler), (r"index\.html", PageHandler),
            (r"static/([A-Za-z0-9_-][A-Za-z0-9_.-]{0,99})", StaticHandler, {"path": WEB_DIR}),
            (r"api/stream", StreamHandler), (r"api/frame", ImageHandler, {"slot": pick.cloud}),
            (r"api/left", ImageHandler, {"slot": pick.left}), (r"api/status", StatusHandler),
            (r"api/config", ConfigHandler), (r"api/probe", ProbeHandler),
            (r"api/click", ClickHandler), (r"api/(stop|undo)", CommandHandler),
            (r"api/hand", HandHandler))],
            default_handler_class=NotFoundHandler, web=self, pick=pick,
            log_function=self._log_request, websocket_max_message_size=4096,
            websocket_ping_interval=10.0, compress_response=False)
        self._http = _BoundedHTTPServer(
            app, idle_connection_timeout=pick.header_timeout, body_timeout=pick.body_timeout,
            max_header_size=MAX_HEADER_BYTES, max_body_size=MAX_BODY_BYTES,
            max_buffer_size=4 * MAX_BODY_BYTES)
        self._http.max_connections = pick.max_connections
        self._http.add_sockets(self._sockets)
        self._started.set()
        self.loop.start()
        self.loop.close(all_fds=True)

    def stop(self) -> None:
        if self.loop is not None and self.alive:
            self.loop.add_callback(self._shutdown)
            self._thread.join(timeout=5.0)
        self.encoder.shutdown(wait=False, cancel_futures=True)
        self.waiters.shutdown(wait=False, cancel_futures=True)

    async def _shutdown(self) -> None:
        self._http.stop()
        for viewer in list(self.viewers):
            viewer.close(1001, "the server stopped")
        try:
            await asyncio.wait_for(self._http.close_all_connections(), 2.0)
        except asyncio.TimeoutError:
            pass
        self.loop.stop()

    def counts(self) -> dict[str, int]:
        http = self._http
        return {"http": len(http._connections) if http else 0, "viewers": len(self.viewers)}

    def _log_request(self, handler: RequestHandler) -> None:
        if self.pick.log_requests:
            _log.info("%d %s %.1f ms", handler.get_status(), handler._request_summary(),
                      1000.0 * handler.request.request_time())

    # ---- the push (IOLoop thread) ----------------------------------------------------------

    def wake(self, what: str) -> None:
        """From any thread: a new frame or status was published."""
        loop = self.loop
        if loop is not None:
            loop.add_callback(self._push_frames if what == "frame" else self._push_status)

    async def _push_frames(self) -> None:
        self.new_frame.notify_all()
        if self._encoding:
            return                   # the running push takes the newest when it is done
        self._encoding = True
        try:
            while True:
                pushed = False
                for slot in (self.pick.cloud, self.pick.left):
                    if (slot.version == self._pushed.get(slot.kind)
                            or not any(v.wants(slot.kind) for v in self.viewers)):
                        continue
                    encoded = await self.loop.run_in_executor(self.encoder, slot.encoded)
                    self._pushed[slot.kind] = encoded[0]
                    self._frames[slot.kind] = frame_message(slot, encoded)
                    for viewer in list(self.viewers):
                        viewer.offer_frame(slot.kind, self._frames[slot.kind])
                    pushed = True
                if not pushed:
                    return
        except RuntimeError:        # the encoder was shut down: the server is stopping
            return
        finally:
            self._encoding = False

    def newest_frame(self, kind: str) -> bytes | None:
        return self._frames.get(kind)

    def _push_status(self) -> None:
        if self._status_timer is not None:
            return
        wait = self._status_sent[0] + STATUS_PUSH_PERIOD - time.monotonic()
        if wait > 0:
            self._status_timer = self.loop.call_later(wait, self._send_status)
        else:
            self._send_status()

    def _send_status(self) -> None:
        self._status_timer = None
        version, snapshot = self.pick.status_snapshot()
        if version == self._status_sent[1] or not self.viewers:
            return
        self._status_sent = (time.monotonic(), version)
        message = status_message(snapshot)
        for viewer in list(self.viewers):
            viewer.offer_status(message)


def frame_message(slot: ImageSlot, encoded: tuple) -> bytes:
    """One binary WebSocket message: a 4-byte big-endian length, a JSON header, the image."""
    version, stamp, data, meta = encoded
    header = json_bytes({"type": "frame", "kind": slot.kind, "stamp": stamp, "version": version,
                         "pose": meta["pose"], "published": meta["published"],
                         "content_type": slot.content_type})
    return struct.pack(">I", len(header)) + header + data


def status_message(snapshot: dict) -> str:
    return json_bytes({"type": "status", "status": snapshot}).decode("utf-8")


class _BoundedHTTPServer(HTTPServer):
    """Tornado's HTTPServer with a bound on open connections: one more gets a 503 and is
    closed at once, before anything of it is read."""

    max_connections = 64

    def handle_stream(self, stream, address) -> None:
        if len(self._connections) >= self.max_connections:
            body = json_bytes({"error": f"the server is busy: {self.max_connections} "
                                        f"connections are open; retry shortly"})
            head = (f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                    f"Content-Length: {len(body)}\r\nRetry-After: 1\r\nConnection: close\r\n\r\n")
            stream.write(head.encode("ascii") + body).add_done_callback(lambda _: stream.close())
            return
        super().handle_stream(stream, address)


# ---- who may ask ---------------------------------------------------------------------------

class _Checked:
    """The checks every handler makes in ``prepare``, and every error as JSON."""

    api = True          # needs the token
    allow = ("GET", "HEAD")   # the methods answered (the Allow of a 405)
    request: httputil.HTTPServerRequest

    @property
    def pick(self) -> PickServer:
        return self.application.settings["pick"]

    @property
    def web(self) -> WebServer:
        return self.application.settings["web"]

    def prepare(self) -> None:
        host = self.check_host()
        if self.api:
            self.check_token()
        if self.request.method == "POST" and "POST" in self.allow:
            self.check_post(host)

    def check_host(self) -> str:
        """The request's Host (lower case) if it is one of the server's own addresses."""
        allowed = self.pick.allowed_hosts
        values = self.request.headers.get_list("Host")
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

    def check_token(self) -> None:
        given = self.request.headers.get_list(TOKEN_HEADER) + [
            v.decode("utf-8", "replace") for v in
            self.request.query_arguments.get(TOKEN_PARAMETER, [])]
        where = (f"send it as the header {TOKEN_HEADER} or the query parameter "
                 f"{TOKEN_PARAMETER}; it is in the page's URL that the server printed")
        if not given:
            raise RequestError(403, f"this API call needs the run's token: {where}",
                               refusal="token")
        expected = self.pick.token.encode()
        if not all(hmac.compare_digest(value.strip().encode("utf-8", "replace"), expected)
                   for value in given):
            raise RequestError(403, f"wrong token: {where}", refusal="token")

    def check_post(self, host: str) -> None:
        """A state-changing request must come from the page itself (or not from a page), as
        JSON (a cross-site JSON POST needs a CORS preflight, never granted), and be small."""
        own = f"http://{host}"
        origins = self.request.headers.get_list("Origin")
        if origins and (len(origins) != 1 or origins[0].strip().lower() != own):
            shown = ", ".join(repr(v[:80]) for v in origins)
            raise RequestError(403, f"Origin {shown} is not this page's origin {own}: another "
                                    f"web page may not move the arm", refusal="origin",
                               origin=origins[0][:200])
        site = (self.request.headers.get("Sec-Fetch-Site") or "").strip().lower()
        if site not in ("", "same-origin", "none"):
            raise RequestError(403, f"Sec-Fetch-Site {site[:40]!r}: the browser says this "
                                    f"request comes from another site; only the page itself "
                                    f"may move the arm", refusal="origin")
        content_type = self.request.headers.get("Content-Type")
        if content_type is None or content_type.split(";", 1)[0].strip().lower() != (
                "application/json"):
            got = "none" if content_type is None else repr(content_type[:80])
            raise RequestError(415, f"Content-Type must be application/json, got {got}",
                               refusal="content-type")
        if "Content-Length" not in self.request.headers:
            raise RequestError(411, "a Content-Length header is required")
        if len(self.request.body) > MAX_CLICK_BODY_BYTES:
            raise RequestError(413, f"body of {len(self.request.body)} bytes is larger than the "
                                    f"{MAX_CLICK_BODY_BYTES}-byte limit")

    def set_default_headers(self) -> None:
        self.set_header("Cache-Control", "no-store")
        self.set_header("X-Content-Type-Options", "nosniff")

    def send_json(self, code: int, payload: object) -> None:
        self.set_status(code)
        self.set_header("Content-Type", "application/json")
        self.finish(json_bytes(payload))

    def log_exception(self, typ, value, tb) -> None:
        if isinstance(value, RequestError):
            if value.refusal is not None:
                self.pick.note_refusal(value.refusal)
                _log.info("PickServer: refused %s %r from %s: %s", self.request.method,
                          self.request.uri[:200], self.request.remote_ip, value.message)
        elif not isinstance(value, HTTPError):
            self.pick.note_internal_error()
            _log.error("PickServer: internal error answering %s %r", self.request.method,
                       self.request.uri[:200], exc_info=(typ, value, tb))

    def write_error(self, status_code: int, **kwargs) -> None:
        error = kwargs.get("exc_info", (None, None))[1]
        self.clear_header("Etag")
        if isinstance(error, RequestError):
            for key, value in error.headers.items():
                self.set_header(key, value)
            payload = {**error.details, "error": error.message}
        else:
            message = httputil.responses.get(status_code, "error")
            if status_code == 405:
                allowed = self.allow
                self.set_header("Allow", ", ".join(allowed))
                message = (f"method {self.request.method[:40]} is not allowed on "
                           f"{self.request.path[:80]}; use {' or '.join(allowed)}")
            elif status_code == 404:
                message = f"no resource at {self.request.path[:80]!r}"
            payload = {"error": message}
        self.set_header("Content-Type", "application/json")
        self.finish(json_bytes(payload))


class NotFoundHandler(_Checked, RequestHandler):
    api = False

    def prepare(self) -> None:
        super().prepare()
        raise RequestError(404, f"no resource at {self.request.path[:80]!r}; the API is /, "
                                f"/static/<name>, /api/stream, /api/frame, /api/left, "
                                f"/api/status, /api/config, /api/probe, /api/click, /api/stop, "
                                f"/api/undo, /api/hand")


class PageHandler(_Checked, RequestHandler):
    api = False

    def get(self) -> None:
        # The page's URL carries the token: no Referer with it to Meshcat's or other servers.
        self.set_header("Referrer-Policy", "no-referrer")
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.finish((WEB_DIR / "index.html").read_bytes())

    head = get


class StaticHandler(_Checked, StaticFileHandler):
    api = False

    def set_extra_headers(self, path: str) -> None:
        self.set_header("Cache-Control", "no-cache")

    def set_default_headers(self) -> None:
        self.set_header("X-Content-Type-Options", "nosniff")


class ImageHandler(_Checked, RequestHandler):
    def initialize(self, slot: ImageSlot) -> None:
        self.slot = slot

    async def get(self) -> None:
        slot = self.slot
        after = self.request.query_arguments.get("after")
        if after is not None:
            try:
                stamp = float(after[-1])
            except ValueError:
                stamp = math.nan
            if len(after) != 1 or not math.isfinite(stamp):
                raise RequestError(400, f"after={after[-1][:40]!r} must be one finite stamp in "
                                        f"s (the X-Stamp of the frame the client has)")
            deadline = self.web.loop.time() + LONG_POLL_WAIT
            self.web.long_polls += 1   # a coroutine waits, not a thread
            try:
                while slot.stamp in (None, stamp) and self.web.loop.time() < deadline:
                    await self.web.new_frame.wait(timeout=deadline)
            finally:
                self.web.long_polls -= 1
            if slot.stamp == stamp:
                self.set_status(204)
                self.set_header("X-Stamp", repr(stamp))
                self.finish()
                return
        encoded = await self.web.loop.run_in_executor(self.web.encoder, slot.encoded)
        if encoded is None:
            raise RequestError(503, f"no {WHAT[slot.kind]} has been published yet",
                               {"Retry-After": "1"})
        version, stamp, body, meta = encoded
        self.set_header("Content-Type", slot.content_type)
        self.set_header("X-Stamp", repr(stamp))
        etag = f'"{self.pick._instance}-{slot.kind}-{version}"'
        self.set_header("Etag", etag)
        if meta["pose"] is not None:  # the view: X_WC, row-major 3x4
            self.set_header("X-Camera-Pose", ",".join(f"{x:.6g}" for x in meta["pose"]))
        if etag in (self.request.headers.get("If-None-Match") or ""):
            self.set_status(304)
            self.finish()
            return
        self.finish(body)

    head = get


class StatusHandler(_Checked, RequestHandler):
    def get(self) -> None:
        self.send_json(200, self.pick.status_snapshot()[1])

    head = get


class ConfigHandler(_Checked, RequestHandler):
    async def get(self) -> None:  # may ask Meshcat for its page: off the IOLoop
        self.send_json(200, await self.web.loop.run_in_executor(self.web.waiters,
                                                                self.pick.config))


class ProbeHandler(_Checked, RequestHandler):
    async def get(self) -> None:
        values = []
        for name, what in (("u", "column"), ("v", "row"), ("stamp", "the image's X-Stamp, s")):
            given = self.request.query_arguments.get(name)
            try:
                value = float(given[-1]) if given and len(given) == 1 else math.nan
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                shown = "missing" if not given else repr(given[-1][:40].decode("utf-8", "replace"))
                raise RequestError(400, f"{name}={shown}: /api/probe needs ?u=&v=&stamp=, each one "
                                        f"finite number ({name} = {what})")
            values.append(value)
        web = self.web
        if web.probes >= MAX_PROBES:
            raise RequestError(503, f"{MAX_PROBES} probes are being computed; ask again after "
                                    f"the answer to the last one", {"Retry-After": "1"})
        web.probes += 1
        try:
            answer = await web.loop.run_in_executor(web.waiters, self.pick.probe, *values)
        finally:
            web.probes -= 1
        self.send_json(200, answer)


class ClickHandler(_Checked, RequestHandler):
    allow = ("POST",)

    async def post(self) -> None:
        body = self.request.body
        u, v, stamp = parse_click_body(body)
        mode, preview = parse_click_mode(body), parse_click_preview(body)
        self.send_json(*await self.web.loop.run_in_executor(
            self.web.waiters, self.pick.submit_click, u, v, stamp, mode, preview))


class CommandHandler(_Checked, RequestHandler):
    allow = ("POST",)

    async def post(self, kind: str) -> None:
        self.send_json(*await self.web.loop.run_in_executor(
            self.web.waiters, self.pick.submit_command, kind))


class HandHandler(_Checked, RequestHandler):
    allow = ("POST",)

    async def post(self) -> None:
        command = parse_hand_body(self.request.body)
        self.send_json(*await self.web.loop.run_in_executor(
            self.web.waiters, self.pick.submit_command, command))


class StreamHandler(_Checked, WebSocketHandler):
    allow = ("GET",)

    """One page's push: frames (binary) and status (JSON text). A frame of a kind goes only
    after the page acknowledged the last one of that kind ({"ack": kind}); meanwhile only the
    newest waits, so a slow page skips frames and never queues them."""

    def check_origin(self, origin: str) -> bool:
        own = f"http://{self.check_host()}"
        if origin.strip().lower() == own:
            return True
        self.pick.note_refusal("origin")
        _log.info("PickServer: refused a WebSocket from Origin %r (not %s)", origin[:80], own)
        return False

    def open(self) -> None:
        web = self.web
        if len(web.viewers) >= self.pick.max_connections:
            self.close(1013, f"{self.pick.max_connections} viewers already; retry shortly")
            return
        self.set_nodelay(True)
        self.kinds = {"cloud"}
        self.pending: dict[str, bytes] = {}
        self.in_flight: set[str] = set()
        self.status_busy = False
        self.status_pending: str | None = None
        web.viewers.add(self)
        self.offer_status(status_message(self.pick.status_snapshot()[1]))
        self._offer_newest("cloud")

    def wants(self, kind: str) -> bool:
        return kind in self.kinds

    def _offer_newest(self, kind: str) -> None:
        message = self.web.newest_frame(kind)
        if message is not None:
            self.offer_frame(kind, message)
        self.web.wake("frame")

    def on_message(self, message) -> None:
        try:
            data = json.loads(message)
        except (ValueError, TypeError):
            return
        if not isinstance(data, dict):
            return
        if data.get("ack") in ("cloud", "left"):
            self.in_flight.discard(data["ack"])
            self._send_frames()
        if isinstance(data.get("left"), bool):
            if data["left"]:
                self.kinds.add("left")
                self._offer_newest("left")
            else:
                self.kinds.discard("left")
                self.pending.pop("left", None)

    def offer_frame(self, kind: str, message: bytes) -> None:
        if kind in self.kinds:
            self.pending[kind] = message      # replaces an unsent older one
            self._send_frames()

    def _send_frames(self) -> None:
        for kind in [k for k in self.pending if k not in self.in_flight]:
            self.in_flight.add(kind)
            self._write(self.pending.pop(kind), binary=True)

    def offer_status(self, message: str) -> None:
        if self.status_busy:
            self.status_pending = message
            return
        self.status_busy = True
        future = self._write(message, binary=False)
        if future is None:
            return
        future.add_done_callback(lambda _: self._status_written())

    def _status_written(self) -> None:
        self.status_busy = False
        message, self.status_pending = self.status_pending, None
        if message is not None:
            self.offer_status(message)

    def _write(self, message, binary: bool):
        try:
            future = self.write_message(message, binary=binary)
        except WebSocketClosedError:
            return None
        future.add_done_callback(lambda f: f.exception())  # a closed socket: on_close follows
        return future

    def on_close(self) -> None:
        self.web.viewers.discard(self)
