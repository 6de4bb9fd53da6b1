"""The PickServer's routes on Tornado, on its own IOLoop thread (diagram/pick_server.py holds
what is served). Tornado bounds slow clients (``idle_connection_timeout`` for the headers,
``body_timeout``, ``max_header_size``, ``max_body_size``, WebSocket pings) and serves the files;
here are the checks of who may ask (``_Checked``), a bound on connections, and the push.

Routes: ``/``, ``/static/<name>``; ``/api/stream`` (WebSocket) pushes ``frame`` (binary: a 4-byte
length, a JSON header (kind, stamp, pose, content_type), the JPEG) and ``status`` (JSON) messages,
and takes ``{"ack": kind}`` per frame shown and ``{"left": bool}``; GET ``/api/frame`` (PNG,
``X-Stamp``, ``Etag``: ``If-None-Match`` gives 304), ``/api/left`` (JPEG), ``/api/status``,
``/api/config``, ``/api/probe?u=&v=&stamp=``; POST ``/api/click`` ``{"u", "v", "stamp", "mode"?,
"preview"?}``, ``/api/stop``, ``/api/undo``, ``/api/hand`` ``{"command": "open" | "close"}``.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import math
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from tornado import httputil
from tornado.escape import json_decode, json_encode
from tornado.httpserver import HTTPServer
from tornado.ioloop import IOLoop
from tornado.netutil import bind_sockets
from tornado.web import Application, HTTPError, RequestHandler, StaticFileHandler
from tornado.websocket import WebSocketClosedError, WebSocketHandler

from diagram import page_requests as rq
from diagram import pick_server as ps
from diagram.page_requests import RequestError
from diagram.types import Click, OperatorCommand

_log = logging.getLogger("diagram.pick_server")
MAX_HEADER_BYTES = 16384        # a request's start line and headers (Tornado: else closed)
MAX_BODY_BYTES = 65536          # Tornado's own limit (else 400, closed); ours is 4096 (413)
MAX_PROBES = 2                  # probes computed at once (beyond: 503)
# The status goes to the viewers at most twice a wall second and, while the simulation runs,
# twice a simulated second (what a real-time page gets); a pick, a stop, a verdict or a change
# with the simulated time standing still at once; nothing is held over STATUS_HELD wall s.
STATUS_PUSH_PERIOD, STATUS_SIM_PERIOD, STATUS_HELD = 0.5, 0.5, 5.0


class WebServer(Application):
    """The routes, the IOLoop thread, the HTTP server and the viewers of one PickServer; it
    binds ``pick.host:pick._port`` (OSError if taken) and serves from then on."""

    def __init__(self, pick: ps.PickServer) -> None:
        self.pick, self._sockets = pick, bind_sockets(pick._port, pick.host or None)
        self.port = int(self._sockets[0].getsockname()[1])
        self.allowed_hosts = ps.allowed_hosts(pick.host, self.port)  # Host headers answered
        self.loop = IOLoop(make_current=False)   # runs on the thread; callbacks from any
        self.viewers: set[StreamHandler] = set()
        self.pool = ThreadPoolExecutor(32, "PickServer")  # encodes, probes, waits on answers
        self.probes = asyncio.Semaphore(MAX_PROBES)       # one held per probe being computed
        # The newest message of each kind ("cloud", "left", "status"): (version, message).
        self.messages: dict[str, tuple[int, bytes | str]] = {}
        self._encoding, self._status_at, self._status_timer = False, -math.inf, None
        self._status_sim = None                           # its sim_time
        files = {"path": ps.WEB_DIR, "default_filename": "index.html"}
        # "/+": a client that joins "http://host:port/" and "/api/click" sends "//api/click".
        super().__init__([(r"/+" + path, *rest) for path, *rest in (
            (r"()", StaticHandler, files), (r"(index\.html)", StaticHandler, files),
            (r"static/([A-Za-z0-9_-][A-Za-z0-9_.-]{0,99})", StaticHandler, files),
            (r"api/stream", StreamHandler), (r"api/(frame|left|status|config|probe)", GetHandler),
            (r"api/(click|stop|undo|hand)", PostHandler))],
            default_handler_class=NotFoundHandler, websocket_max_message_size=4096,
            websocket_ping_interval=10.0, log_function=lambda handler: None)
        self.thread = threading.Thread(target=self._run, name=f"PickServer:{self.port}",
                                       daemon=True)
        self.thread.start()   # the sockets listen already: clients wait in their backlog

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop.asyncio_loop)
        self.http = _BoundedHTTPServer(
            self, idle_connection_timeout=self.pick.header_timeout,
            body_timeout=self.pick.body_timeout, max_header_size=MAX_HEADER_BYTES,
            max_body_size=MAX_BODY_BYTES, max_buffer_size=4 * MAX_BODY_BYTES)
        self.http.max_connections = self.pick.max_connections
        self.http.add_sockets(self._sockets)
        self.loop.start()
        self.loop.close(all_fds=True)

    def stop(self) -> None:
        if self.thread.is_alive():
            self.loop.add_callback(self._shutdown)
            self.thread.join(timeout=5.0)
        self.pool.shutdown(wait=False, cancel_futures=True)

    def _shutdown(self) -> None:
        self.http.stop()
        for viewer in list(self.viewers):
            viewer.close(1001, "the server stopped")
        self.loop.add_callback(self.loop.stop)   # then close(all_fds) closes the connections

    def run(self, function, *args):
        """``function(*args)`` on a worker thread, awaited on the IOLoop."""
        return self.loop.run_in_executor(self.pool, function, *args)

    # ---- the push (IOLoop thread) ----------------------------------------------------------

    def wake(self, what: str) -> None:
        """From any thread: a new frame or status was published."""
        self.loop.add_callback(self._push_frames if what == "frame" else self._push_status)

    def version(self, kind: str) -> int:
        return self.messages.get(kind, (0,))[0]

    def offer(self, kind: str) -> None:
        for viewer in list(self.viewers):
            viewer.send(kind)   # to those that want it and have not got this version

    async def _push_frames(self) -> None:
        """Encodes the newest image of each kind a viewer wants, once, and offers it to all."""
        if self._encoding:
            return                   # the running push takes the newest when it is done
        self._encoding = True
        try:
            while slots := [s for s in (self.pick.cloud, self.pick.left)
                            if s.version > self.version(s.kind)
                            and any(s.kind in v.kinds for v in self.viewers)]:
                for slot in slots:
                    version, stamp, data, content_type, pose, published = await self.run(
                        slot.encoded)
                    header = json_encode({"type": "frame", "kind": slot.kind, "stamp": stamp,
                                          "version": version, "pose": pose,
                                          "published": published,
                                          "content_type": content_type}).encode()
                    self.messages[slot.kind] = (version, struct.pack(">I", len(header)) + header
                                                + data)
                    self.offer(slot.kind)
        except RuntimeError:        # the pool was shut down: the server is stopping
            pass
        finally:
            self._encoding = False

    def _push_status(self) -> None:
        urgent = self.pick.urgent_version > self.version("status")  # a pick, a stop, a verdict
        sim, shown = self.pick._status.get("sim_time"), self._status_sim
        held = (isinstance(sim, float) and isinstance(shown, float)
                and 0 < sim - shown < STATUS_SIM_PERIOD)
        if self._status_timer is not None and held and not urgent:
            return
        if self._status_timer is not None:
            self.loop.remove_timeout(self._status_timer)
        wait = self._status_at + (STATUS_HELD if held else STATUS_PUSH_PERIOD) - time.monotonic()
        self._status_timer = self.loop.call_later(0.0 if urgent else max(0.0, wait),
                                                  self._send_status)

    def _send_status(self) -> None:
        self._status_timer = None
        if self.viewers:
            self._status_at, self._status_sim = time.monotonic(), self.pick._status.get(
                "sim_time")
            self.refresh_status()
            self.offer("status")

    def refresh_status(self) -> None:
        version, snapshot = self.pick.status_snapshot()
        if self.messages.get("status", (None,))[0] != version:
            self.messages["status"] = (version, json_encode({"type": "status",
                                                             "status": snapshot}))


class _BoundedHTTPServer(HTTPServer):
    """Tornado's HTTPServer with a bound on open connections: one more gets a 503 and is
    closed at once, before anything of it is read."""

    max_connections = 64

    def handle_stream(self, stream, address) -> None:
        if len(self._connections) < self.max_connections:
            return super().handle_stream(stream, address)
        body = json_encode({"error": f"the server is busy: {self.max_connections} connections "
                                     f"are open; retry shortly"}).encode()
        stream.write(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                     b"Content-Length: %d\r\nRetry-After: 1\r\nConnection: close\r\n\r\n%s"
                     % (len(body), body)).add_done_callback(lambda _: stream.close())


class _Checked:
    """The checks every handler makes in ``prepare``, and every error as JSON."""

    api = True                # needs the token
    allow = ("GET", "HEAD")   # the methods answered (the Allow of a 405)
    cache = "no-store"        # the Cache-Control of every answer

    web = property(lambda self: self.application)         # the WebServer
    pick = property(lambda self: self.application.pick)   # its PickServer

    def prepare(self) -> None:
        self.host = self.check_host()
        if self.api:
            self.check_token()
        if self.request.method == "POST" and "POST" in self.allow:
            self.check_post()

    def check_host(self) -> str:
        """The request's Host (lower case) if it is one of the server's own addresses."""
        allowed, values = self.web.allowed_hosts, self.request.headers.get_list("Host")
        host = values[0].strip().lower() if len(values) == 1 else None
        if host is not None and ":" not in host.rsplit("]", 1)[-1]:
            host += ":80"  # a Host without a port names the default one
        if host not in allowed:
            raise RequestError(403, f"Host {', '.join(repr(v[:80]) for v in values) or 'none'} "
                                    f"is not an address of this server; allowed: "
                                    f"{', '.join(allowed)} (a page reached under another name, "
                                    f"e.g. by DNS rebinding, may not use it)", refusal="host",
                               host=values[0][:200] if values else None,
                               allowed_hosts=list(allowed))
        return host

    def check_token(self) -> None:
        given = self.request.headers.get_list(ps.TOKEN_HEADER) + [
            v.decode("utf-8", "replace") for v in
            self.request.query_arguments.get(ps.TOKEN_PARAMETER, [])]
        where = (f"send it as the header {ps.TOKEN_HEADER} or the query parameter "
                 f"{ps.TOKEN_PARAMETER}; it is in the page's URL that the server printed")
        if not given or not all(hmac.compare_digest(v.strip().encode("utf-8", "replace"),
                                                    self.pick.token.encode()) for v in given):
            raise RequestError(403, f"wrong token: {where}" if given else
                               f"this API call needs the run's token: {where}", refusal="token")

    def check_same_origin(self) -> None:
        """A request that moves the arm or opens the stream must come from the page itself
        (its Origin, and what the browser says in Sec-Fetch-Site), or not from a page."""
        own, headers = f"http://{self.host}", self.request.headers
        origins = headers.get_list("Origin")
        if origins and (len(origins) != 1 or origins[0].strip().lower() != own):
            raise RequestError(403, f"Origin {', '.join(repr(v[:80]) for v in origins)} is not "
                                    f"this page's origin {own}: another web page may not move "
                                    f"the arm", refusal="origin", origin=origins[0][:200])
        site = (headers.get("Sec-Fetch-Site") or "").strip().lower()
        if site not in ("", "same-origin", "none"):
            raise RequestError(403, f"Sec-Fetch-Site {site[:40]!r}: the browser says this "
                                    f"request comes from another site; only the page itself "
                                    f"may move the arm", refusal="origin")

    def check_post(self) -> None:
        """A state-changing request: from the page itself, as JSON (a cross-site JSON POST
        needs a CORS preflight, never granted), and small."""
        self.check_same_origin()
        kind, body = self.request.headers.get("Content-Type"), self.request.body
        if kind is None or kind.split(";", 1)[0].strip().lower() != "application/json":
            raise RequestError(415, f"Content-Type must be application/json, got "
                                    f"{'none' if kind is None else repr(kind[:80])}",
                               refusal="content-type")
        if "Content-Length" not in self.request.headers:
            raise RequestError(411, "a Content-Length header is required")
        if len(body) > ps.MAX_CLICK_BODY_BYTES:
            raise RequestError(413, f"body of {len(body)} bytes is larger than the "
                                    f"{ps.MAX_CLICK_BODY_BYTES}-byte limit")

    def set_default_headers(self) -> None:   # the page's URL carries the token: no Referer
        self.set_header("Cache-Control", self.cache)
        self.set_header("X-Content-Type-Options", "nosniff")
        self.set_header("Referrer-Policy", "no-referrer")

    def send_json(self, code: int, payload: object) -> None:
        self.set_status(code)
        self.set_header("Content-Type", "application/json")
        self.finish(json_encode(payload))   # jsonable payloads: no NaN

    def log_exception(self, typ, value, tb) -> None:
        if isinstance(value, RequestError) and value.refusal is not None:
            self.pick.refusals[value.refusal] += 1
            _log.info("PickServer: refused %s %r from %s: %s", self.request.method,
                      self.request.uri[:200], self.request.remote_ip, value.message)
        elif not isinstance(value, HTTPError):
            self.pick.internal_errors += 1
            _log.error("PickServer: internal error answering %s %r", self.request.method,
                       self.request.uri[:200], exc_info=(typ, value, tb))

    def write_error(self, status_code: int, **kwargs) -> None:
        error = kwargs.get("exc_info", (None, None))[1]
        message = httputil.responses.get(status_code, "error")
        if isinstance(error, RequestError):
            for key, value in error.headers.items():
                self.set_header(key, value)
            message = error.message
        elif status_code == 405:
            self.set_header("Allow", ", ".join(self.allow))
            message = (f"method {self.request.method[:40]} is not allowed on "
                       f"{self.request.path[:80]}; use {' or '.join(self.allow)}")
        elif status_code == 404:   # no route, or no such file in web/
            message = (f"no resource at {self.request.path[:80]!r}; see the routes in "
                       f"diagram/web_handlers.py: /, /static/<name>, /api/...")
        self.send_json(status_code, {**getattr(error, "details", {}), "error": message})


class NotFoundHandler(_Checked, RequestHandler):
    api = False

    def prepare(self) -> None:
        super().prepare()
        raise HTTPError(404)


class StaticHandler(_Checked, StaticFileHandler):
    """The page and its files (``web/``)."""

    api, cache = False, "no-cache"


class GetHandler(_Checked, RequestHandler):
    async def get(self, what: str) -> None:
        if what == "status":
            return self.send_json(200, self.pick.status_snapshot()[1])
        if what == "config":   # may ask Meshcat for its page: off the IOLoop
            return self.send_json(200, await self.web.run(self.pick.config))
        if what == "probe":
            return await self.probe(rq.parse_probe_query(self.request.query_arguments))
        slot = self.pick.cloud if what == "frame" else self.pick.left
        encoded = await self.web.run(slot.encoded, slot.script_format)
        if encoded is None:
            kind = "cloud image" if what == "frame" else "left camera image"
            raise RequestError(503, f"no {kind} has been published yet", {"Retry-After": "1"})
        version, stamp, body, content_type, pose, _ = encoded
        self.etag = f'"{self.pick._instance}-{slot.kind}-{version}"'   # a new stamp: a new one
        self.set_header("Content-Type", content_type)
        self.set_header("X-Stamp", repr(stamp))
        if pose is not None:  # the view: X_WC, row-major 3x4
            self.set_header("X-Camera-Pose", ",".join(f"{x:.6g}" for x in pose))
        self.finish(body)   # Tornado answers a matching If-None-Match with 304

    def compute_etag(self) -> str | None:
        return getattr(self, "etag", None)

    head = get

    async def probe(self, values: list[float]) -> None:
        if self.web.probes.locked():
            raise RequestError(503, f"{MAX_PROBES} probes are being computed; ask again after "
                                    f"the answer to the last one", {"Retry-After": "1"})
        async with self.web.probes:
            try:
                answer = await self.web.run(self.pick.hover.probe, *values)
            except ValueError as error:   # a pixel outside the image
                raise RequestError(400, str(error)) from None
        self.send_json(200, ps.jsonable(answer))


class PostHandler(_Checked, RequestHandler):
    """A click, or a command (stop, undo, the hand's open or close)."""

    allow = ("POST",)

    async def post(self, kind: str) -> None:
        if kind == "click":
            c = rq.parse_body(self.request.body, rq.CLICK_BODY)
            item = Click(c["u"], c["v"], image_stamp=c["stamp"], source="page", mode=c["mode"],
                         preview=c["preview"])
        else:
            item = OperatorCommand(rq.parse_body(self.request.body, rq.HAND_BODY)["command"]
                                   if kind == "hand" else kind, source="page")
        self.send_json(*await self.web.run(self.pick.submit, item))


class StreamHandler(_Checked, WebSocketHandler):
    """One page's push: frames (binary) and status (JSON text). A message of a kind goes only
    once the page has taken the last of that kind (a frame: it acknowledged it with
    ``{"ack": kind}``; a status: it was written), and it is the newest then: a slow page skips
    frames and statuses, never queues them."""

    allow = ("GET",)

    def check_origin(self, origin: str) -> bool:   # Tornado's hook: the same check as a POST's
        self.check_same_origin()   # (a refusal is a RequestError: 403, JSON, counted)
        return True

    def open(self) -> None:
        if len(self.web.viewers) >= self.pick.max_connections:
            return self.close(1013, f"{self.pick.max_connections} viewers already; retry shortly")
        self.set_nodelay(True)
        self.kinds, self.sent, self.unsent = {"status", "cloud"}, {}, set()
        self.web.viewers.add(self)
        self.web.refresh_status()
        for kind in ("status", "cloud"):   # the status first
            self.send(kind)
        self.web.wake("frame")

    def on_message(self, message) -> None:
        try:
            data = json_decode(message)
        except (ValueError, TypeError):
            return
        if isinstance(data, dict) and data.get("ack") in ("cloud", "left"):
            self.taken(data["ack"])
        if isinstance(data, dict) and isinstance(data.get("left"), bool):
            (self.kinds.add if data["left"] else self.kinds.discard)("left")
            self.send("left")
            self.web.wake("frame")

    def send(self, kind: str) -> None:
        """The newest message of ``kind`` if this page wants it, lacks it and took the last."""
        version, message = self.web.messages.get(kind, (0, b""))
        if not (message and kind in self.kinds and kind not in self.unsent
                and version > self.sent.get(kind, -1)):
            return
        self.sent[kind] = version
        self.unsent.add(kind)
        try:
            future = self.write_message(message, binary=kind != "status")
        except WebSocketClosedError:
            return
        future.add_done_callback(   # an error: the socket closed (on_close follows)
            lambda f: f.exception() is None and kind == "status" and self.taken(kind))

    def taken(self, kind: str) -> None:   # then a newer one that came meanwhile
        self.unsent.discard(kind)
        self.send(kind)

    def on_close(self) -> None:
        self.web.viewers.discard(self)
