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
import json
import logging
import math
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from tornado import httputil
from tornado.escape import json_encode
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


class WebServer:
    """The IOLoop thread, the HTTP server and the viewers of one PickServer."""

    def __init__(self, pick: ps.PickServer) -> None:
        self.pick, self._sockets = pick, bind_sockets(pick._port, pick.host or None)
        self.port = int(self._sockets[0].getsockname()[1])
        self.loop = IOLoop(make_current=False)   # runs on the thread; callbacks from any
        self.thread = threading.Thread(target=self._run, name=f"PickServer:{self.port}",
                                       daemon=True)
        self.viewers: set[StreamHandler] = set()
        self.pool = ThreadPoolExecutor(32, "PickServer")  # encodes, probes, waits on answers
        self.probes = 0                                   # being computed now
        self.frames: dict[str, tuple[int, bytes]] = {}    # kind -> (version, message), newest
        self.status = (0, "")                             # (version, message), newest pushed
        self._encoding, self._status_at, self._status_timer = False, -math.inf, None
        self._status_sim = None                           # its sim_time
        files = {"path": ps.WEB_DIR, "default_filename": "index.html"}
        # "/+": a client that joins "http://host:port/" and "/api/click" sends "//api/click".
        self.app = Application([(r"/+" + path, *rest) for path, *rest in (
            (r"()", StaticHandler, files), (r"(index\.html)", StaticHandler, files),
            (r"static/([A-Za-z0-9_-][A-Za-z0-9_.-]{0,99})", StaticHandler, files),
            (r"api/stream", StreamHandler), (r"api/(frame|left|status|config|probe)", GetHandler),
            (r"api/(click|stop|undo|hand)", PostHandler))],
            default_handler_class=NotFoundHandler, web=self, pick=pick,
            websocket_max_message_size=4096, websocket_ping_interval=10.0,
            log_function=lambda handler: None)

    def start(self) -> None:   # the sockets listen already: clients wait in their backlog
        self.thread.start()

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop.asyncio_loop)
        self.http = _BoundedHTTPServer(
            self.app, idle_connection_timeout=self.pick.header_timeout,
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

    async def _push_frames(self) -> None:
        """Encodes the newest image of each kind a viewer wants, once, and offers it to all."""
        if self._encoding:
            return                   # the running push takes the newest when it is done
        self._encoding = True
        try:
            while slots := [s for s in (self.pick.cloud, self.pick.left)
                            if s.version > self.frames.get(s.kind, (0,))[0]
                            and any(s.kind in v.kinds for v in self.viewers)]:
                for slot in slots:
                    version, stamp, data, content_type, pose, published = await self.run(
                        slot.encoded)
                    header = json_encode({"type": "frame", "kind": slot.kind, "stamp": stamp,
                                          "version": version, "pose": pose,
                                          "published": published,
                                          "content_type": content_type}).encode()
                    self.frames[slot.kind] = (version, struct.pack(">I", len(header)) + header
                                              + data)
                    for viewer in list(self.viewers):
                        viewer.send_frame(slot.kind)
        except RuntimeError:        # the pool was shut down: the server is stopping
            pass
        finally:
            self._encoding = False

    def _push_status(self) -> None:
        urgent = self.pick.urgent_version > self.status[0]   # a pick, a stop, a verdict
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
            for viewer in list(self.viewers):
                viewer.send_status()   # to those that have not got this version

    def refresh_status(self) -> None:
        version, snapshot = self.pick.status_snapshot()
        if version != self.status[0] or not self.status[1]:
            self.status = (version, json_encode({"type": "status", "status": snapshot}))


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

    def initialize(self, **files) -> None:
        self.pick, self.web = self.settings["pick"], self.settings["web"]
        if files:
            super().initialize(**files)

    def prepare(self) -> None:
        host = self.check_host()
        if self.api:
            self.check_token()
        if self.request.method == "POST" and "POST" in self.allow:
            self.check_post(host)

    def check_host(self) -> str:
        """The request's Host (lower case) if it is one of the server's own addresses."""
        allowed, values = self.pick.allowed_hosts, self.request.headers.get_list("Host")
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

    def check_post(self, host: str) -> None:
        """A state-changing request must come from the page itself (or not from a page), as
        JSON (a cross-site JSON POST needs a CORS preflight, never granted), and be small."""
        own, headers, body = f"http://{host}", self.request.headers, self.request.body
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
        kind = headers.get("Content-Type")
        if kind is None or kind.split(";", 1)[0].strip().lower() != "application/json":
            raise RequestError(415, f"Content-Type must be application/json, got "
                                    f"{'none' if kind is None else repr(kind[:80])}",
                               refusal="content-type")
        if "Content-Length" not in headers:
            raise RequestError(411, "a Content-Length header is required")
        if len(body) > ps.MAX_CLICK_BODY_BYTES:
            raise RequestError(413, f"body of {len(body)} bytes is larger than the "
                                    f"{ps.MAX_CLICK_BODY_BYTES}-byte limit")

    def set_default_headers(self) -> None:
        self.set_header("Cache-Control", "no-store")
        self.set_header("X-Content-Type-Options", "nosniff")

    def send_json(self, code: int, payload: object) -> None:
        self.set_status(code)
        self.set_header("Content-Type", "application/json")
        self.finish(json_encode(payload))   # jsonable payloads: no NaN

    def log_exception(self, typ, value, tb) -> None:
        if isinstance(value, RequestError) and value.refusal is not None:
            self.pick.counts[value.refusal] += 1
            _log.info("PickServer: refused %s %r from %s: %s", self.request.method,
                      self.request.uri[:200], self.request.remote_ip, value.message)
        elif not isinstance(value, HTTPError):
            self.pick.counts["internal"] += 1
            _log.error("PickServer: internal error answering %s %r", self.request.method,
                       self.request.uri[:200], exc_info=(typ, value, tb))

    def write_error(self, status_code: int, **kwargs) -> None:
        error = kwargs.get("exc_info", (None, None))[1]
        self.clear_header("Etag")
        message = httputil.responses.get(status_code, "error")
        if isinstance(error, RequestError):
            for key, value in error.headers.items():
                self.set_header(key, value)
            message = error.message
        elif status_code == 405:
            self.set_header("Allow", ", ".join(self.allow))
            message = (f"method {self.request.method[:40]} is not allowed on "
                       f"{self.request.path[:80]}; use {' or '.join(self.allow)}")
        elif status_code == 404:
            message = (f"no resource at {self.request.path[:80]!r}; see the routes in "
                       f"diagram/web_handlers.py: /, /static/<name>, /api/...")
        self.send_json(status_code, {**getattr(error, "details", {}), "error": message})


class NotFoundHandler(_Checked, RequestHandler):
    api = False

    def prepare(self) -> None:
        super().prepare()
        raise HTTPError(404)


class StaticHandler(_Checked, StaticFileHandler):
    """The page and its files (``web/``); its URL carries the token: no Referer with it."""

    api = False

    def set_default_headers(self) -> None:
        self.set_header("Cache-Control", "no-cache")
        self.set_header("X-Content-Type-Options", "nosniff")
        self.set_header("Referrer-Policy", "no-referrer")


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
        if self.web.probes >= MAX_PROBES:
            raise RequestError(503, f"{MAX_PROBES} probes are being computed; ask again after "
                                    f"the answer to the last one", {"Retry-After": "1"})
        self.web.probes += 1
        try:
            self.send_json(200, ps.jsonable(await self.web.run(self.pick.hover.probe, *values)))
        except ValueError as error:   # a pixel outside the image
            raise RequestError(400, str(error)) from None
        finally:
            self.web.probes -= 1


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
    """One page's push: frames (binary) and status (JSON text). A frame of a kind goes only
    after the page acknowledged the last one of that kind ({"ack": kind}), and it is the newest
    then: a slow page skips frames, never queues them; a status goes once the last is written."""

    allow = ("GET",)

    def check_origin(self, origin: str) -> bool:
        own = f"http://{self.check_host()}"
        if origin.strip().lower() != own:
            self.pick.counts["origin"] += 1
            _log.info("PickServer: refused a WebSocket from Origin %r (not %s)", origin[:80], own)
        return origin.strip().lower() == own

    def open(self) -> None:
        if len(self.web.viewers) >= self.pick.max_connections:
            return self.close(1013, f"{self.pick.max_connections} viewers already; retry shortly")
        self.set_nodelay(True)
        self.kinds, self.sent, self.unacked = {"cloud"}, {}, set()
        self.status_sent, self.status_writing = -1, False
        self.web.viewers.add(self)
        self.web.refresh_status()
        self.send_status()
        self.send_frame("cloud")
        self.web.wake("frame")

    def on_message(self, message) -> None:
        try:
            data = json.loads(message)
        except (ValueError, TypeError):
            return
        if isinstance(data, dict) and data.get("ack") in ("cloud", "left"):
            self.unacked.discard(data["ack"])
            self.send_frame(data["ack"])
        if isinstance(data, dict) and isinstance(data.get("left"), bool):
            (self.kinds.add if data["left"] else self.kinds.discard)("left")
            self.send_frame("left")
            self.web.wake("frame")

    def send_frame(self, kind: str) -> None:
        """The newest frame of ``kind`` if this page wants it, lacks it and showed the last."""
        version, message = self.web.frames.get(kind, (0, b""))
        if kind in self.kinds and kind not in self.unacked and version > self.sent.get(kind, 0):
            self.sent[kind] = version
            self.unacked.add(kind)
            self._write(message, binary=True)

    def send_status(self) -> None:
        version, message = self.web.status
        if not self.status_writing and version > self.status_sent and message:
            self.status_sent, self.status_writing = version, True
            future = self._write(message, binary=False)
            if future is not None:
                future.add_done_callback(lambda _: self._status_written())

    def _status_written(self) -> None:   # then a newer one that came meanwhile
        self.status_writing = False
        self.send_status()

    def _write(self, message, binary: bool):
        try:
            future = self.write_message(message, binary=binary)
        except WebSocketClosedError:
            return None
        future.add_done_callback(lambda f: f.exception())  # a closed socket: on_close follows
        return future

    def on_close(self) -> None:
        self.web.viewers.discard(self)
