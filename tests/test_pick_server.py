"""PickServer: the browser picking page and its small HTTP API.

Most clicks in these tests are answered by a *test consumer* (``CloudPickConsumer``): a small
function that runs on the simulation thread, in the monitor of a real Drake Simulator, takes the
clicks of the real ClickQueue and resolves each by indexing the synthetic organized cloud of the
stamp the click names, the way the ClickToPointSelector looks a click up in the very cloud the
user saw, and publishes the results as the examples do. Everything else is real: the server, its
sockets, the queue, the simulator loop, Drake's Meshcat and, for the page, headless Chromium.
The last browser test runs the real diagram (stereo, selector, cloud visualizer).
"""

from __future__ import annotations

import collections
import concurrent.futures
import http.client
import json
import math
import os
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus
from pydrake.systems.primitives import ConstantVectorSource, ZeroOrderHold

from diagram.click_queue import ClickQueue
from diagram.pick_server import (
    LONG_POLL_WAIT,
    TOKEN_HEADER,
    WEB_DIR,
    PickServer,
    RequestError,
    allowed_hosts,
    parse_click_body,
    request_path,
)
from diagram.types import CameraIntrinsics, Click, Header, OrganizedCloud, PointStamped

W, H = 64, 48
INTRINSICS = CameraIntrinsics(width=W, height=H, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
FRAME = "left_camera_optical_frame"
NO_MATCH_COLUMNS = 8  # columns 0..7: stereo found no match there (NaN xyz, pure red pixels)
PERIOD = 0.1  # s between stereo frames
UNCERTAINTY = 0.0015  # m, what the test consumer reports
CLOUD_PATH = "/drake/stereo_cloud"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-quic", "--no-first-run", "--disable-component-update",
                 "--disable-sync"]
STATUS = {"goal": {"frame": "pelvis", "xyz": [0.45, -0.25, 0.1]}, "hand_error": 0.012,
          "arm": {"joints": 7, "saturated": False}, "cloud_path": CLOUD_PATH,
          "camera": {"fx": INTRINSICS.fx, "fy": INTRINSICS.fy, "cx": INTRINSICS.cx,
                     "cy": INTRINSICS.cy, "width": W, "height": H}}


# The camera in pelvis: 90° about z, then a shift (what the examples' loop publishes).
X_PELVIS_CAMERA = np.array([[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, 0.2], [0.0, 0.0, 1.0, 0.3],
                            [0.0, 0.0, 0.0, 1.0]])


# ---- a synthetic stereo head ---------------------------------------------------------------

def synthetic_cloud(stamp: float) -> OrganizedCloud:
    """A tilted plane 0.8-0.93 m ahead whose depth also shifts a little from frame to frame,
    so a click resolved against the wrong stamp's cloud gives a different point."""
    k = round(stamp / PERIOD)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 0.8 + 0.002 * u + 0.001 * (k % 10)
    xyz = np.stack([(u - INTRINSICS.cx) * z / INTRINSICS.fx,
                    (v - INTRINSICS.cy) * z / INTRINSICS.fy, z], axis=-1).astype(np.float32)
    xyz[:, :NO_MATCH_COLUMNS] = np.nan
    rgb = np.stack([u * 3, v * 5, np.full_like(u, 128)], axis=-1).astype(np.uint8)
    return OrganizedCloud(Header(stamp, FRAME), xyz, rgb, INTRINSICS)


def cloud_image(cloud: OrganizedCloud) -> np.ndarray:
    rgba = np.concatenate([cloud.rgb, np.full((H, W, 1), 255, np.uint8)], axis=-1)
    rgba[~cloud.valid_mask()] = (255, 0, 0, 255)
    return rgba


def left_image(cloud: OrganizedCloud) -> np.ndarray:
    return np.ascontiguousarray(cloud.rgb[:, :, ::-1])


class CloudPickConsumer:
    """The test consumer: resolves clicks against the remembered cloud of the clicked stamp,
    taking pixel (floor(u + 0.5), floor(v + 0.5)) as the ClickToPointSelector does, and numbers
    every result (seq 1, 2, 3, ...) as the selector counts resolved clicks."""

    def __init__(self, keep: int = 200) -> None:
        self.clouds: collections.OrderedDict[float, OrganizedCloud] = collections.OrderedDict()
        self.keep = keep
        self.handled: list[tuple[Click, dict]] = []
        self.seq = 0
        self.previews = 0
        self.taken = 0  # ClickQueue number of the last click taken

    def preview_verdict(self) -> dict:
        return {"seq": self.previews, "taken": True if self.previews else None,
                "reason": "the reach would take it"}

    def remember(self, cloud: OrganizedCloud) -> None:
        self.clouds[cloud.header.stamp] = cloud
        while len(self.clouds) > self.keep:
            self.clouds.popitem(last=False)

    def resolve_clicks(self, queue: ClickQueue) -> list[dict]:
        """Resolves the queued clicks; returns their results, oldest first."""
        results = {}
        for index, click in queue.pending(self.taken):
            if click.preview:
                # A preview takes no pick number; the rig's reach would take every goal.
                self.previews += 1
                results[index] = {**self.pick(click), "seq": 0, "preview": True,
                                  "preview_seq": self.previews, "source": click.source,
                                  "image_stamp": click.image_stamp}
                self.taken = index
                continue
            self.seq += 1
            results[index] = {**self.pick(click), "seq": self.seq, "source": click.source,
                              "image_stamp": click.image_stamp}
            self.handled.append((click, results[index]))
            self.taken = index
        if results:
            queue.commit(self.taken, results)
        return list(results.values())

    def pick(self, click: Click) -> dict:
        cloud = self.clouds.get(click.image_stamp)
        if cloud is None:
            return {"accepted": False, "reason": f"no cloud with stamp {click.image_stamp!r}"}
        u, v = math.floor(click.u + 0.5), math.floor(click.v + 0.5)  # [k - 0.5, k + 0.5) -> k
        if not (0 <= u < cloud.width and 0 <= v < cloud.height):
            return {"accepted": False, "reason": f"pixel ({u}, {v}) is outside the "
                                                 f"{cloud.width}x{cloud.height} image"}
        xyz = cloud.xyz[v, u]
        if not np.all(np.isfinite(xyz)):
            return {"accepted": False, "reason": f"pixel ({u}, {v}) has no stereo match"}
        point = PointStamped(cloud.header, xyz.astype(float), seq=self.seq)
        return {"accepted": True, "reason": "", "point": point.to_dict(), "support": 1,
                "uncertainty": UNCERTAINTY, "pixel": [u, v]}


class StereoSim:
    """A real Drake Simulator whose 10 Hz ZeroOrderHold events pace the loop. Its monitor, on
    the simulation thread, plays the stereo head (one frame per period, stamped with the
    simulation time), publishes the status, runs the test consumer and publishes its picks."""

    def __init__(self, server: PickServer, queue: ClickQueue, consumer: CloudPickConsumer):
        builder = DiagramBuilder()
        source = builder.AddSystem(ConstantVectorSource([0.0]))
        hold = builder.AddSystem(ZeroOrderHold(PERIOD, 1))
        builder.Connect(source.get_output_port(), hold.get_input_port())
        self.server, self.queue, self.consumer = server, queue, consumer
        self._last_frame = None
        self.simulator = Simulator(builder.Build())
        self.simulator.set_monitor(self._monitor)
        self.simulator.Initialize()

    def _monitor(self, context) -> EventStatus:
        t = context.get_time()
        k = round(t / PERIOD)
        if k != self._last_frame and abs(t - k * PERIOD) < 1e-9:
            self._last_frame = k
            cloud = synthetic_cloud(t)
            self.consumer.remember(cloud)
            self.server.publish_frame(cloud_image(cloud), t, left_image(cloud), cloud=cloud,
                                      X_pelvis_camera=X_PELVIS_CAMERA)
        picks = self.consumer.resolve_clicks(self.queue)
        if picks:
            self.server.publish_picks(picks)
        self.server.publish_status({"sim_time": t, **STATUS,
                                    "preview_verdict": self.consumer.preview_verdict()})
        return EventStatus.Succeeded()

    @property
    def time(self) -> float:
        return self.simulator.get_context().get_time()

    def step(self, periods: int = 1) -> None:
        for _ in range(periods):
            self.simulator.AdvanceTo(self.time + PERIOD)

    def run_until(self, done, deadline_s: float = 30.0) -> bool:
        """Step until ``done()`` or a deadline (the HTTP threads run between the steps). With no
        click queued the loop waits for one (at most a period of wall time) before it steps:
        stepping flat out while a loaded browser is slow to send its click published hundreds
        of frames and the consumer had forgotten the clicked one (CI, load 4)."""
        deadline = time.monotonic() + deadline_s
        while time.monotonic() < deadline:
            if done():
                return True
            if not self.queue.pending(self.consumer.taken):
                self.queue.wait_received(self.queue.received, PERIOD)
            self.step()
        return done()


# ---- fixtures and HTTP helpers -------------------------------------------------------------

@dataclass
class Reply:
    status: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> object:
        return json.loads(self.body)


def wait_until_serving(server: PickServer, deadline_s: float = 10.0) -> None:
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        try:
            if request(server, "GET", "/api/status").status == 200:
                return
        except OSError:
            continue
    raise AssertionError(f"{server.url} did not answer")


def request(server: PickServer, method: str, path: str, body: bytes | None = None,
            headers: dict[str, str] | None = None, token: bool = True) -> Reply:
    """One request on a new connection; with the run's token unless ``token`` is False (a
    ``headers`` entry overrides it); Host is 127.0.0.1:PORT unless ``headers`` names one."""
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        connection.request(method, path, body=body, headers={
            **({TOKEN_HEADER: server.token} if token else {}), **(headers or {})})
        response = connection.getresponse()
        return Reply(response.status, {k.lower(): v for k, v in response.getheaders()},
                     response.read())
    finally:
        connection.close()


def post_click(server: PickServer, payload: object) -> Reply:
    return request(server, "POST", "/api/click", json.dumps(payload).encode(),
                   {"Content-Type": "application/json"})


def allowed(server: PickServer) -> bytes:
    """Header lines of a request the server takes: its Host, the token and a JSON body."""
    return (f"Host: 127.0.0.1:{server.port}\r\n{TOKEN_HEADER}: {server.token}\r\n"
            f"Content-Type: application/json\r\n").encode()


def raw_request(port: int, data: bytes, method: str = "GET") -> Reply:
    """Send raw bytes, half-close, and read one HTTP answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        try:
            sock.sendall(data)
            sock.shutdown(socket.SHUT_WR)
        except (BrokenPipeError, ConnectionResetError):
            pass
        response = http.client.HTTPResponse(sock, method=method)
        response.begin()
        return Reply(response.status, {k.lower(): v for k, v in response.getheaders()},
                     response.read())


def assert_json_error(reply: Reply, *statuses: int, mentions: str = "") -> str:
    assert reply.status in (statuses or range(400, 500)), (reply.status, reply.body)
    assert reply.headers["content-type"] == "application/json"
    message = reply.json()["error"]
    assert isinstance(message, str) and message
    assert mentions.lower() in message.lower(), message
    return message


@pytest.fixture
def queue() -> ClickQueue:
    return ClickQueue()


@pytest.fixture
def consumer() -> CloudPickConsumer:
    return CloudPickConsumer()


@pytest.fixture
def server(queue):
    with PickServer(click_queue=queue, port=0, click_timeout=30.0) as pick_server:
        wait_until_serving(pick_server)
        yield pick_server
    assert pick_server.internal_errors == 0


@pytest.fixture
def sim(server, queue, consumer) -> StereoSim:
    return StereoSim(server, queue, consumer)


@pytest.fixture
def background():
    with concurrent.futures.ThreadPoolExecutor(max_workers=4) as pool:
        yield pool


# ---- the page and its assets ---------------------------------------------------------------

@pytest.mark.timeout(30)
def test_page_has_the_element_ids_and_its_assets(server):
    page = request(server, "GET", "/")
    assert page.status == 200
    assert page.headers["content-type"].startswith("text/html")
    html = page.body.decode()
    for element_id in ("cloud", "cloud-stamp", "left", "pick-result", "arm-status",
                       "meshcat-pane"):
        assert f'id="{element_id}"' in html
    for asset, kind in (("pick.js", "text/javascript"), ("pick.css", "text/css")):
        assert f"/static/{asset}" in html
        reply = request(server, "GET", f"/static/{asset}")
        assert reply.status == 200 and reply.headers["content-type"].startswith(kind)
        assert reply.body == (WEB_DIR / asset).read_bytes()
    head = request(server, "HEAD", "/")
    assert head.status == 200 and head.body == b""


# ---- frames --------------------------------------------------------------------------------

@pytest.mark.timeout(30)
def test_frame_is_503_json_until_the_first_publish(server):
    assert_json_error(request(server, "GET", "/api/frame"), 503, mentions="no cloud image")
    assert_json_error(request(server, "GET", "/api/left"), 503, mentions="no left camera")


@pytest.mark.timeout(30)
def test_frame_after_publish_carries_its_stamp_and_decodes(server, sim):
    sim.step(3)
    stamp = sim.time
    reply = request(server, "GET", "/api/frame")
    assert reply.status == 200 and reply.headers["content-type"] == "image/png"
    assert float(reply.headers["x-stamp"]) == stamp
    assert reply.headers["cache-control"] == "no-store"
    image = cv2.imdecode(np.frombuffer(reply.body, np.uint8), cv2.IMREAD_UNCHANGED)
    expected = cloud_image(synthetic_cloud(stamp))
    assert image.shape == (H, W, 3)
    np.testing.assert_array_equal(image[:, :, ::-1], expected[:, :, :3])  # PNG is lossless
    assert tuple(image[10, 2]) == (0, 0, 255)  # pure red (BGR) where stereo failed

    again = request(server, "GET", "/api/frame", headers={"If-None-Match": reply.headers["etag"]})
    assert again.status == 304 and again.body == b"" and float(again.headers["x-stamp"]) == stamp

    left = request(server, "GET", "/api/left")
    assert left.status == 200 and left.headers["content-type"] == "image/jpeg"
    assert float(left.headers["x-stamp"]) == stamp
    decoded = cv2.imdecode(np.frombuffer(left.body, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (H, W, 3)

    sim.step()
    newer = request(server, "GET", "/api/frame", headers={"If-None-Match": reply.headers["etag"]})
    assert newer.status == 200 and float(newer.headers["x-stamp"]) == sim.time


@pytest.mark.timeout(30)
def test_publish_frame_copies_and_validates_its_input(server):
    image = cloud_image(synthetic_cloud(0.0))
    server.publish_frame(image, 0.5)
    image[:] = 0  # the caller may reuse its buffer at once
    reply = request(server, "GET", "/api/frame")
    decoded = cv2.imdecode(np.frombuffer(reply.body, np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded.any()
    with pytest.raises(ValueError, match="dtype uint8"):
        server.publish_frame(np.zeros((H, W, 4), np.float32), 1.0)
    with pytest.raises(ValueError, match=r"shape \(H, W, 4\) or \(H, W, 3\)"):
        server.publish_frame(np.zeros((H, W, 2), np.uint8), 1.0)
    with pytest.raises(ValueError, match="stamp"):
        server.publish_frame(np.zeros((H, W, 4), np.uint8), float("nan"))


# ---- status --------------------------------------------------------------------------------

@pytest.mark.timeout(30)
def test_status_reports_sim_time_goal_hand_error_and_last_pick(server, queue,
                                                               consumer):
    empty = request(server, "GET", "/api/status").json()
    assert empty["sim_time"] is None and empty["last_pick"] is None
    assert empty["goal"] is None and empty["hand_error"] is None
    sim = StereoSim(server, queue, consumer)
    sim.step(2)
    status = request(server, "GET", "/api/status").json()
    assert status["sim_time"] == sim.time
    assert status["goal"] == STATUS["goal"] and status["hand_error"] == STATUS["hand_error"]
    assert status["camera"] == STATUS["camera"] and status["arm"] == STATUS["arm"]
    assert status["frame_stamp"] == sim.time and status["last_pick"] is None

    server.publish_status({"sim_time": np.float64(2.5), "goal": np.array([0.1, 0.2, 0.3]),
                           "hand_error": float("nan"), "arm": {"q": np.zeros(2)}})
    status = request(server, "GET", "/api/status").json()
    assert status["sim_time"] == 2.5 and status["goal"] == [0.1, 0.2, 0.3]
    assert status["hand_error"] is None and status["arm"] == {"q": [0.0, 0.0]}

    server.publish_picks([{"seq": 1, "accepted": False, "reason": "scripted"}])
    status = request(server, "GET", "/api/status").json()
    assert status["last_pick"] == {"seq": 1, "accepted": False, "reason": "scripted"}
    assert status["last_pick_seq"] == 1 and status["picks"] == [status["last_pick"]]


# ---- clicks --------------------------------------------------------------------------------

@pytest.mark.timeout(60)
def test_click_round_trip_gives_the_point_of_the_clicked_frame(server, sim, consumer,
                                                              background):
    sim.step(3)
    clicked_stamp = sim.time
    sim.step(2)  # newer frames arrive before the click is handled
    answer = background.submit(post_click, server, {"u": 40.3, "v": 19.6, "stamp": clicked_stamp})
    assert sim.run_until(answer.done)
    reply = answer.result()
    assert reply.status == 200, reply.body
    result = reply.json()
    expected = synthetic_cloud(clicked_stamp).xyz[20, 40].astype(float)
    assert result["accepted"] is True and result["pixel"] == [40, 20]
    assert result["point"]["frame"] == FRAME and result["point"]["stamp"] == clicked_stamp
    np.testing.assert_allclose(result["point"]["xyz"], expected, rtol=0, atol=1e-7)
    click = consumer.handled[-1][0]
    assert (click.u, click.v, click.image_stamp, click.source) == (40.3, 19.6, clicked_stamp,
                                                                   "page")
    status = request(server, "GET", "/api/status").json()
    assert status["last_pick"] == result and status["last_pick_seq"] == result["seq"] == 1

    for payload, reason in (({"u": 3, "v": 10, "stamp": clicked_stamp}, "no stereo match"),
                            ({"u": 2000, "v": 5, "stamp": clicked_stamp}, "outside the 64x48"),
                            ({"u": 40, "v": 20, "stamp": 123.0}, "no cloud with stamp")):
        answer = background.submit(post_click, server, payload)
        assert sim.run_until(answer.done)
        rejected = answer.result()
        assert rejected.status == 200
        assert rejected.json()["accepted"] is False and reason in rejected.json()["reason"]


@pytest.mark.timeout(30)
def test_unhandled_click_is_202_and_recorded_once_the_simulation_publishes_it(queue, consumer):
    with PickServer(click_queue=queue, port=0, click_timeout=0.05) as server:
        sim = StereoSim(server, queue, consumer)
        sim.step()
        reply = post_click(server, {"u": 40, "v": 20, "stamp": sim.time})
        assert reply.status == 202
        assert reply.json()["accepted"] is None and reply.json()["seq"] is None
        assert reply.json()["reason"].startswith("queued; the simulation has not answered")
        assert len(queue) == 1
        status = request(server, "GET", "/api/status").json()
        assert status["last_pick"] is None and status["last_pick_seq"] == 0  # not recorded
        sim.step()
        status = request(server, "GET", "/api/status").json()
        assert status["last_pick"]["accepted"] is True and status["last_pick"]["pixel"] == [40, 20]
        assert status["last_pick_seq"] == 1 and len(status["picks"]) == 1
        assert server.internal_errors == 0


@pytest.mark.timeout(60)
def test_one_page_click_is_recorded_once(server, sim, background):
    """The answer to a click is not recorded again: only publish_picks records."""
    sim.step(2)
    before = request(server, "GET", "/api/status").json()["last_pick_seq"]
    for n in (1, 2):
        answer = background.submit(post_click, server, {"u": 40, "v": 20, "stamp": sim.time})
        assert sim.run_until(answer.done)
        result = answer.result().json()
        sim.step()
        status = request(server, "GET", "/api/status").json()
        assert status["last_pick_seq"] == before + n == result["seq"]
        assert [p["seq"] for p in status["picks"]] == list(range(before + 1, before + n + 1))
        assert status["last_pick"] == result


@pytest.mark.timeout(30)
def test_picks_published_together_all_appear_in_order(server):
    picks = [{"seq": k, "accepted": k != 2, "reason": "" if k != 2 else "no stereo match",
              "pixel": [k, 2 * k], "point": None, "source": "page"} for k in (1, 2, 3)]
    server.publish_picks(picks)
    status = request(server, "GET", "/api/status").json()
    assert status["picks"] == picks and status["last_pick"] == picks[-1]
    assert status["last_pick_seq"] == 3

    server.publish_picks(picks[1:] + [{"seq": np.int64(4), "accepted": True}])  # overlap: once
    assert [p["seq"] for p in request(server, "GET", "/api/status").json()["picks"]] == [1, 2,
                                                                                        3, 4]
    server.publish_picks([])
    server.publish_picks({"seq": k, "accepted": True} for k in range(5, 200))
    status = request(server, "GET", "/api/status").json()
    assert [p["seq"] for p in status["picks"]] == list(range(180, 200))  # the last 20
    assert status["last_pick_seq"] == 199
    for bad in ([{"accepted": True}], [{"seq": "7"}], [{"seq": True}], [None]):
        with pytest.raises(TypeError, match="int 'seq'"):
            server.publish_picks(bad)
    assert request(server, "GET", "/api/status").json()["last_pick_seq"] == 199


@pytest.mark.timeout(30)
def test_cloud_path_comes_from_the_constructor_or_the_status(queue):
    with PickServer(click_queue=queue, port=0) as server:
        assert request(server, "GET", "/api/status").json()["cloud_path"] is None
        assert request(server, "GET", "/api/config").json()["cloud_path"] is None
    with PickServer(click_queue=queue, port=0, cloud_path="/drake/a") as server:
        assert request(server, "GET", "/api/status").json()["cloud_path"] == "/drake/a"
        server.publish_status({"cloud_path": "/drake/b"})
        assert request(server, "GET", "/api/status").json()["cloud_path"] == "/drake/b"
        assert request(server, "GET", "/api/config").json()["cloud_path"] == "/drake/b"


MALFORMED_CLICKS = [
    (b"", "not valid JSON"),
    (b"u=1&v=2", "not valid JSON"),
    (b"\xff\xfe{}", "not UTF-8"),
    (b"[1, 2, 3]", "got a JSON array"),
    (b'"u"', "got a JSON string"),
    (b"null", "got a JSON null"),
    (b'{"u": 1, "v": 2}', "missing field 'stamp'"),
    (b'{"v": 2, "stamp": 1}', "missing field 'u'"),
    (b'{"u": "1", "v": 2, "stamp": 1}', "field 'u' must be a finite number, got a JSON string"),
    (b'{"u": 1, "v": true, "stamp": 1}', "field 'v' must be a finite number, got a JSON boolean"),
    (b'{"u": 1, "v": 2, "stamp": null}', "field 'stamp' must be a finite number"),
    (b'{"u": [1], "v": 2, "stamp": 1}', "field 'u' must be a finite number, got a JSON array"),
    (b'{"u": NaN, "v": 2, "stamp": 1}', "field 'u' must be a finite number, got nan"),
    (b'{"u": 1, "v": -Infinity, "stamp": 1}', "field 'v' must be a finite number"),
    (b'{"u": 1, "v": 2, "stamp": 1e999}', "field 'stamp' must be a finite number"),
    (b'{"u": 1, "v": 2, "stamp": 1' + b"0" * 400 + b"}", "field 'stamp' must be a finite"),
    (b'{"u": 1, "v": 2, "stamp": 1, "w": 4}', "unknown field 'w'"),
    (b"[" * 2000 + b"]" * 2000, "nested too deeply"),
]


@pytest.mark.timeout(30)
@pytest.mark.parametrize("body, message", MALFORMED_CLICKS)
def test_malformed_click_is_400_naming_what_was_expected(server, queue, body, message):
    reply = request(server, "POST", "/api/click", body, {"Content-Type": "application/json"})
    assert_json_error(reply, 400, mentions=message)
    assert len(queue) == 0


@pytest.mark.timeout(30)
def test_click_transport_errors_are_4xx_json(server, queue):
    port = server.port
    good = b'{"u": 1, "v": 2, "stamp": 0}'
    huge = request(server, "POST", "/api/click", b"{" + b" " * 100_000 + b"}",
                   {"Content-Type": "application/json"})
    assert_json_error(huge, 413, mentions="4096-byte limit")
    form = request(server, "POST", "/api/click", good, {"Content-Type": "text/plain"})
    assert_json_error(form, 415, mentions="application/json")
    no_length = raw_request(port, b"POST /api/click HTTP/1.1\r\n" + allowed(server) + b"\r\n"
                            + good)
    assert_json_error(no_length, 411, mentions="Content-Length")
    chunked = raw_request(port, b"POST /api/click HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n"
                                b"1c\r\n" + good + b"\r\n0\r\n\r\n")
    assert_json_error(chunked, 411, mentions="Transfer-Encoding")
    short = raw_request(port, b"POST /api/click HTTP/1.1\r\nContent-Length: 90\r\n\r\n" + good)
    assert_json_error(short, 400, mentions="body ended after 28 of the 90 bytes")
    for length in (b"-1", b"12abc", b"1e3", b"\xb2"):
        bad = raw_request(port, b"POST /api/click HTTP/1.1\r\nContent-Length: " + length +
                          b"\r\n\r\n" + good)
        assert_json_error(bad, 400, mentions="Content-Length must be one non-negative integer")
    twice = raw_request(port, b"POST /api/click HTTP/1.1\r\nContent-Length: 28\r\n"
                              b"Content-Length: 29\r\n\r\n" + good)
    assert_json_error(twice, 400, mentions="Content-Length")
    assert len(queue) == 0


@pytest.mark.timeout(30)
def test_content_type_may_carry_parameters_and_must_not_be_absent(queue):
    with PickServer(click_queue=queue, port=0, click_timeout=0.0) as server:
        body = b'{"u": 1, "v": 2, "stamp": 0}'
        reply = request(server, "POST", "/api/click", body,
                        {"Content-Type": "application/json; charset=utf-8"})
        assert reply.status == 202
        # A Blob body without a type, as a no-cors fetch from another site sends it.
        assert_json_error(request(server, "POST", "/api/click", body), 415,
                          mentions="Content-Type must be application/json, got none")
        assert [click.u for _, click in queue.pending(0)] == [1.0]
        assert server.refusals == {"content-type": 1}


@pytest.mark.timeout(30)
@pytest.mark.parametrize("method, path, allowed", [
    ("GET", "/api/click", "POST"), ("PUT", "/api/click", "POST"),
    ("POST", "/api/status", "GET, HEAD"), ("DELETE", "/", "GET, HEAD"),
    ("POST", "/api/frame", "GET, HEAD"), ("PATCH", "/static/pick.js", "GET, HEAD"),
    ("OPTIONS", "/api/left", "GET, HEAD"), ("get", "/", "GET, HEAD"),
])
def test_wrong_method_is_405_with_allow(server, method, path, allowed):
    reply = request(server, method, path)
    assert_json_error(reply, 405, mentions=f"method {method} is not allowed")
    assert reply.headers["allow"] == allowed


@pytest.mark.timeout(30)
@pytest.mark.parametrize("path", ["/nope", "/api", "/api/", "/api/frame/extra", "/static/",
                                  "/static/missing.js", "/static/pick", "/static/.hidden",
                                  "/favicon.ico", "/pick_server.py", "/web/index.html"])
def test_unknown_path_is_404_json(server, path):
    assert_json_error(request(server, "GET", path), 404)


TRAVERSALS = [
    "/static/../pick_server.py", "/static/%2e%2e/x", "/../etc/passwd", "/static/%2E%2E/types.py",
    "/static/..%2fpick_server.py", "/static/..%2F..%2Fetc%2Fpasswd", "/static/..%5cpick_server.py",
    "/static/..\\pick_server.py", "/static/%00", "/static/pick.js%00.png", "/static/%252e%252e/x",
    "/static/./pick.js", "/static/%2e/pick.js", "/static//etc/passwd", "//etc/passwd",
    "/static/%c0%ae%c0%ae/pick_server.py", "/static/%ff", "/api/frame/..", "/api/../api/status",
    "/static/pick.js/..", "etc/passwd", "http://127.0.0.1/../pick_server.py", "*",
    "/static/" + "/".join([".."] * 8) + "/etc/passwd",
]


@pytest.mark.timeout(30)
@pytest.mark.parametrize("path", TRAVERSALS)
def test_traversal_paths_never_reach_files_outside_web(server, path):
    reply = raw_request(server.port, f"GET {path} HTTP/1.1\r\n".encode("latin-1")
                        + allowed(server) + b"\r\n")
    assert_json_error(reply, 400, 404)
    assert b"root:" not in reply.body and b"PickServer" not in reply.body


BAD_REQUEST_LINES = [
    b"GARBAGE\r\n\r\n", b"GET /\r\n\r\n", b"GET / HTTP/2.0\r\n\r\n", b"GET / HTTP/1.1 x\r\n\r\n",
    b"GET / http/1.1\r\n\r\n", b"GET / HTTP/1.x\r\n\r\n", b"   \r\n\r\n",
    b"\x00\x01\x02 \xff\xfe HTTP/1.1\r\n\r\n", b"G\xc3\xa9T / HTTP/1.1\r\n\r\n",
    b"GET /" + b"a" * 70_000 + b" HTTP/1.1\r\n\r\n",
    b"GET / HTTP/1.1\r\nX-Long: " + b"a" * 70_000 + b"\r\n\r\n",
    b"GET / HTTP/1.1\r\n" + b"".join(b"X-%d: y\r\n" % i for i in range(150)) + b"\r\n",
]


@pytest.mark.timeout(30)
@pytest.mark.parametrize("data", BAD_REQUEST_LINES, ids=lambda d: repr(d[:30]))
def test_malformed_requests_are_4xx_json(server, data):
    assert_json_error(raw_request(server.port, data))


@pytest.mark.timeout(30)
def test_one_keep_alive_connection_serves_good_and_bad_requests(server, sim):
    sim.step()
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        for method, path, body, status in (("GET", "/api/status", None, 200),
                                           ("GET", "/nope", None, 404),
                                           ("GET", "/api/frame", b"ignored body", 200),
                                           ("POST", "/api/click", b"{}", 400),
                                           ("GET", "/", None, 200)):
            connection.request(method, path, body=body, headers={
                TOKEN_HEADER: server.token, "Content-Type": "application/json"})
            response = connection.getresponse()
            response.read()
            assert response.status == status
    finally:
        connection.close()


@pytest.mark.timeout(30)
def test_a_stalled_client_blocks_neither_the_simulation_nor_other_clients(server, sim):
    stalled = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    try:  # announces a 100-byte click body and sends one byte of it
        stalled.sendall(b"POST /api/click HTTP/1.1\r\nContent-Length: 100\r\n\r\n{")
        sim.step(2)  # publish_frame / publish_status from the simulation thread
        status = request(server, "GET", "/api/status").json()
        assert status["sim_time"] == sim.time and status["frame_stamp"] == sim.time
        assert request(server, "GET", "/api/frame").status == 200
    finally:
        stalled.close()


def read_answer(sock: socket.socket) -> Reply:
    response = http.client.HTTPResponse(sock)
    response.begin()
    return Reply(response.status, {k.lower(): v for k, v in response.getheaders()},
                 response.read())


@pytest.mark.timeout(60)
@pytest.mark.parametrize("start", [b"GET /api/status HTTP/1.1\r\n", b"GET /api/stat"])
def test_a_request_dribbled_slower_than_the_deadline_gets_408_json(queue, start):
    with PickServer(click_queue=queue, port=0, request_deadline=0.5) as server:
        wait_until_serving(server)
        with socket.create_connection(("127.0.0.1", server.port), timeout=30) as slow:
            slow.sendall(start)
            # One more byte every 50 ms: each wait is short, the request never ends.
            for _ in range(400):
                if select.select([slow], [], [], 0.05)[0]:
                    break
                try:
                    slow.sendall(b"X")
                except OSError:
                    break
            reply = read_answer(slow)
        assert_json_error(reply, 408, mentions="not complete within 0.5 s")
        assert reply.headers["connection"] == "close"
        assert request(server, "GET", "/api/status").status == 200
        assert server.internal_errors == 0


@pytest.mark.timeout(30)
def test_a_body_shorter_than_its_content_length_gets_408_json_at_the_deadline(queue):
    with PickServer(click_queue=queue, port=0, request_deadline=0.3) as server:
        wait_until_serving(server)
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as short:
            # 100 bytes announced, one sent, the socket kept open: only the deadline ends it.
            short.sendall(b"POST /api/click HTTP/1.1\r\n" + allowed(server)
                          + b"Content-Length: 100\r\n\r\n{")
            reply = read_answer(short)
        assert_json_error(reply, 408, mentions="not complete within 0.3 s")
        assert reply.headers["connection"] == "close"
        assert len(queue) == 0
        assert request(server, "GET", "/api/status").status == 200
        assert server.internal_errors == 0


@pytest.mark.timeout(60)
def test_a_trickle_flood_holds_no_more_threads_than_the_pool_and_each_gets_json(queue):
    """96 sockets each trickle header lines (the next one only after reading that no answer has
    come): the handler threads stay within max_handlers, every socket is answered with JSON,
    408 past the deadline or 503 when no handler came free, none is closed silently."""
    n, limit = 96, 16
    with PickServer(click_queue=queue, port=0, max_handlers=limit,
                    request_deadline=0.3) as server:
        wait_until_serving(server)
        threads_before = threading.active_count()
        socks = [socket.create_connection(("127.0.0.1", server.port), timeout=10)
                 for _ in range(n)]
        answers: dict[socket.socket, Reply] = {}
        most_handlers = most_threads = 0
        try:
            for sock in socks:
                sock.sendall(b"GET /api/status HTTP/1.1\r\n")
            while len(answers) < n:
                waiting = [sock for sock in socks if sock not in answers]
                most_handlers = max(most_handlers, server._httpd.handlers_active)
                most_threads = max(most_threads, threading.active_count() - threads_before)
                for sock in select.select(waiting, [], [], 0.2)[0]:
                    answers[sock] = read_answer(sock)
                for sock in waiting:  # one more header line to those not answered
                    if sock not in answers and not select.select([sock], [], [], 0)[0]:
                        sock.sendall(b"X-Trickle: 1\r\n")
        finally:
            for sock in socks:
                sock.close()
        statuses = collections.Counter(reply.status for reply in answers.values())
        print("answers:", dict(statuses), "most handlers:", most_handlers, "most threads:",
              most_threads)
        for reply in answers.values():
            assert_json_error(reply, 408, 503)
        assert statuses[408] >= limit and statuses[408] + statuses[503] == n
        assert most_handlers <= limit
        assert most_threads <= limit  # the closer thread was started with the server
        assert request(server, "GET", "/api/status").status == 200
        assert server.internal_errors == 0


@pytest.mark.timeout(60)
def test_connections_beyond_max_handlers_get_503_json_and_service_resumes(queue):
    with PickServer(click_queue=queue, port=0, max_handlers=2, request_deadline=30) as server:
        wait_until_serving(server)
        stalled = [socket.create_connection(("127.0.0.1", server.port), timeout=30)
                   for _ in range(2)]
        try:
            for sock in stalled:  # each holds a handler: its headers never end
                sock.sendall(b"GET /api/status HTTP/1.1\r\nHost: x\r\n")
            busy = request(server, "GET", "/api/status")
            assert_json_error(busy, 503, mentions="busy")
            assert busy.headers["retry-after"] == "1"
        finally:
            for sock in stalled:
                sock.close()
        for _ in range(200):  # the handlers see the clients gone and free their slots
            if request(server, "GET", "/api/status").status == 200:
                break
        assert request(server, "GET", "/api/status").status == 200
        assert server.internal_errors == 0


@pytest.mark.timeout(60)
def test_fifty_concurrent_frame_polls_all_get_the_one_encoding(server, sim):
    sim.step()
    with concurrent.futures.ThreadPoolExecutor(max_workers=50) as pool:
        replies = list(pool.map(lambda _: request(server, "GET", "/api/frame"), range(50)))
    assert [r.status for r in replies] == [200] * 50
    assert len({r.headers["etag"] for r in replies}) == 1 and len({r.body for r in replies}) == 1
    assert float(replies[0].headers["x-stamp"]) == sim.time


# ---- who may ask: Host, token, Origin, Content-Type ---------------------------------------

CLICK = b'{"u": 40, "v": 20, "stamp": 0.1}'


@pytest.mark.timeout(30)
def test_probe_answers_what_the_selectors_robust_pick_gives_with_the_point_in_pelvis(server,
                                                                                    sim):
    from diagram.config import SelectorConfig
    from diagram.systems.click_selector import robust_pick

    sim.step(2)
    stamp = sim.time
    reply = request(server, "GET", f"/api/probe?u=40.3&v=20.6&stamp={stamp!r}")
    assert reply.status == 200, reply.body
    probe = reply.json()
    expected = robust_pick(synthetic_cloud(stamp), Click(40.3, 20.6, image_stamp=stamp),
                           SelectorConfig())
    assert probe["accepted"] and probe["stereo_here"] and probe["pixel"] == [40, 21]
    assert probe["point"] == pytest.approx(expected.point.point.tolist(), abs=1e-12)
    assert probe["support"] == expected.support and probe["depth"] == probe["point"][2]
    assert probe["frame"] == FRAME and probe["pelvis_frame"] == "pelvis"
    p = np.array(probe["point"])
    assert probe["point_pelvis"] == pytest.approx(
        (X_PELVIS_CAMERA[:3, :3] @ p + X_PELVIS_CAMERA[:3, 3]).tolist())
    red = request(server, "GET", f"/api/probe?u=2&v=20&stamp={stamp!r}").json()
    assert red["stereo_here"] is False and red["accepted"] is False
    assert_json_error(request(server, "GET", f"/api/probe?u={W}&v=1&stamp={stamp!r}"), 400,
                      mentions=f"u must be in [-0.5, {W - 0.5})")
    old = request(server, "GET", "/api/probe?u=1&v=1&stamp=0.05").json()
    assert old["available"] is False and "no cloud stamped 0.05" in old["reason"]
    assert_json_error(request(server, "GET", f"/api/probe?u=1&stamp={stamp!r}"), 400,
                      mentions="v=missing")
    assert_json_error(request(server, "GET", f"/api/probe?u=nan&v=1&stamp={stamp!r}"), 400,
                      mentions="u='nan'")
    assert server.internal_errors == 0


@pytest.mark.timeout(30)
def test_a_rebinding_host_is_refused_for_the_page_the_api_and_a_click(server, sim, queue):
    sim.step()
    port = server.port
    for method, path, body in (("GET", "/api/status", None), ("GET", "/api/frame", None),
                               ("GET", "/api/left", None), ("GET", "/", None),
                               ("GET", "/static/pick.js", None), ("POST", "/api/click", CLICK)):
        for host in (f"evil.example:{port}", "evil.example", f"127.0.0.1:{port + 1}",
                     f"127.0.0.1.evil.example:{port}"):
            reply = request(server, method, path, body, {"Host": host,
                                                         "Content-Type": "application/json"})
            message = assert_json_error(reply, 403, mentions=f"Host {host!r} is not an address")
            assert f"127.0.0.1:{port}" in message and "DNS rebinding" in message
            assert reply.json()["host"] == host
            assert reply.json()["allowed_hosts"] == [f"127.0.0.1:{port}", f"localhost:{port}",
                                                     f"[::1]:{port}"]
    no_host = raw_request(port, b"GET /api/status HTTP/1.0\r\n" + TOKEN_HEADER.encode() +
                          b": " + server.token.encode() + b"\r\n\r\n")
    assert_json_error(no_host, 403, mentions="Host none is not an address")
    two = raw_request(port, f"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                            f"Host: evil.example\r\n\r\n".encode())
    assert_json_error(two, 403)
    assert len(queue) == 0 and sim.consumer.handled == []
    assert server.refusals == {"host": 6 * 4 + 2}
    for host in (f"127.0.0.1:{port}", f"LOCALHOST:{port}", f"[::1]:{port}"):
        assert request(server, "GET", "/api/status", headers={"Host": host}).status == 200


@pytest.mark.timeout(30)
def test_the_api_needs_the_runs_token_and_the_page_does_not(server, sim):
    sim.step()
    assert server.url == f"http://127.0.0.1:{server.port}/?token={server.token}"
    for path in ("/api/status", "/api/frame", "/api/left", "/api/config"):
        missing = request(server, "GET", path, token=False)
        assert_json_error(missing, 403, mentions=f"needs the run's token: send it as the header "
                                                 f"{TOKEN_HEADER} or the query parameter token")
        wrong = request(server, "GET", path, headers={TOKEN_HEADER: server.token + "x"})
        assert_json_error(wrong, 403, mentions="wrong token")
        assert request(server, "GET", path).status == 200                     # the header
        assert request(server, "GET", f"{path}?token={server.token}", token=False).status == 200
    assert_json_error(request(server, "GET", "/api/status?token=a&token=" + server.token,
                              token=False), 403, mentions="wrong token")
    for path in ("/", "/index.html", "/static/pick.js", "/static/pick.css"):  # the page
        reply = request(server, "GET", path, token=False)
        assert reply.status == 200
    assert request(server, "GET", "/", token=False).headers["referrer-policy"] == "no-referrer"
    click = request(server, "POST", "/api/click", CLICK, {"Content-Type": "application/json"},
                    token=False)
    assert_json_error(click, 403, mentions="token")
    assert len(sim.consumer.handled) == 0
    assert server.refusals == {"token": 4 * 2 + 2}
    with PickServer(click_queue=ClickQueue(), port=0, token="scripted-run_1") as scripted:
        assert scripted.url.endswith("/?token=scripted-run_1")
        assert request(scripted, "GET", "/api/status").status == 200
    for bad in ("", "a b", "a/b", "é", "x" * 257):
        with pytest.raises(ValueError, match="token must be"):
            PickServer(click_queue=ClickQueue(), token=bad)
    assert PickServer(click_queue=ClickQueue()).token != PickServer(click_queue=ClickQueue()).token


@pytest.mark.timeout(30)
def test_a_click_from_another_origin_or_without_json_content_type_is_refused(server, sim,
                                                                             background):
    sim.step()
    own = f"http://127.0.0.1:{server.port}"
    for headers, status, mentions in (
            ({"Origin": "http://evil.example"}, 403, "Origin 'http://evil.example' is not"),
            ({"Origin": "null"}, 403, "Origin 'null' is not this page's origin"),
            ({"Origin": f"http://127.0.0.1:{server.port + 1}"}, 403, "another web page"),
            ({"Origin": f"https://127.0.0.1:{server.port}"}, 403, "is not this page's origin"),
            ({"Origin": own, "Sec-Fetch-Site": "cross-site"}, 403, "Sec-Fetch-Site"),
            ({"Origin": own, "Sec-Fetch-Site": "same-site"}, 403, "another site"),
            ({"Origin": own, "Content-Type": None}, 415, "application/json, got none"),
            ({"Content-Type": "text/plain;charset=UTF-8"}, 415, "got 'text/plain"),
            ({"Content-Type": "application/x-www-form-urlencoded"}, 415, "application/json")):
        fields = {"Content-Type": "application/json", **headers}
        reply = request(server, "POST", "/api/click", CLICK,
                        {k: v for k, v in fields.items() if v is not None})
        assert_json_error(reply, status, mentions=mentions)
    assert sim.consumer.handled == [] and len(server._queue) == 0
    assert server.refusals == {"origin": 6, "content-type": 3}
    for headers in ({"Origin": own, "Sec-Fetch-Site": "same-origin"}, {}):  # the page; curl
        future = background.submit(request, server, "POST", "/api/click", CLICK,
                                   {"Content-Type": "application/json", **headers})
        n = len(sim.consumer.handled)
        assert sim.run_until(lambda n=n: len(sim.consumer.handled) > n)
        reply = future.result(timeout=30)
        assert reply.status == 200 and reply.json()["accepted"] is True


@pytest.mark.timeout(10)
def test_the_hosts_allowed_for_a_bind_address():
    loopback = ("127.0.0.1:7001", "localhost:7001", "[::1]:7001")
    assert allowed_hosts("127.0.0.1", 7001) == loopback
    assert allowed_hosts("192.168.1.5", 7001) == (*loopback, "192.168.1.5:7001")
    assert allowed_hosts("fe80::1", 7001)[-1] == "[fe80::1]:7001"
    wildcard = allowed_hosts("0.0.0.0", 7001)
    assert wildcard[:3] == loopback and f"{socket.gethostname().lower()}:7001" in wildcard
    assert not PickServer(click_queue=ClickQueue(), host="0.0.0.0").loopback_only


@pytest.mark.timeout(30)
def test_frame_after_a_stamp_waits_for_a_new_frame(server, sim, background):
    sim.step()
    first = request(server, "GET", "/api/frame")
    stamp = float(first.headers["x-stamp"])
    assert request(server, "GET", f"/api/frame?after={stamp - 0.1!r}").status == 200  # at once
    waiting = background.submit(request, server, "GET", f"/api/frame?after={stamp!r}")
    deadline = time.monotonic() + 10
    while server.long_polls_waiting == 0 and time.monotonic() < deadline:
        assert not waiting.done()
    assert server.long_polls_waiting == 1
    sim.step()  # publishes the next frame: the waiting request is answered with it
    reply = waiting.result(timeout=10)
    assert reply.status == 200 and float(reply.headers["x-stamp"]) == sim.time > stamp
    assert reply.headers["etag"] != first.headers["etag"]
    t0 = time.monotonic()  # nothing new within LONG_POLL_WAIT: 204 with the latest stamp
    idle = request(server, "GET", f"/api/frame?after={sim.time!r}")
    assert idle.status == 204 and idle.body == b"" and float(idle.headers["x-stamp"]) == sim.time
    assert time.monotonic() - t0 >= LONG_POLL_WAIT - 0.05
    for bad in ("x", "nan", "inf", "1&after=2"):
        assert_json_error(request(server, "GET", f"/api/frame?after={bad}"), 400,
                          mentions="must be one finite stamp")


@pytest.mark.timeout(30)
def test_while_most_handlers_are_busy_answers_close_their_connection(queue):
    with PickServer(click_queue=queue, port=0, max_handlers=4) as server:
        wait_until_serving(server)
        assert "connection" not in request(server, "GET", "/api/status").headers  # keep-alive
        idle = [socket.create_connection(("127.0.0.1", server.port), timeout=30)
                for _ in range(3)]  # accepted before the next: each holds a handler
        try:
            reply = request(server, "GET", "/api/status")
            assert reply.status == 200 and reply.headers["connection"] == "close"
        finally:
            for sock in idle:
                sock.close()


# ---- the request parsing rules on their own ------------------------------------------------

@pytest.mark.timeout(10)
def test_request_path_and_click_body_rules():
    assert request_path("/static/pick.js?t=1#x") == "/static/pick.js"
    assert request_path("/static/a%20b.js") == "/static/a b.js"
    for bad in ("/static/%2e%2e/x", "/a/./b", "/a\\b", "/a%00", "relative", "/%25"):
        with pytest.raises(RequestError) as error:
            request_path(bad)
        assert error.value.status == 400
    assert parse_click_body(b'{"u": 1, "v": 2.5, "stamp": 0}') == (1.0, 2.5, 0.0)


# ---- a property test: 1000+ generated malformed requests ----------------------------------

GET_ROUTES = ["/", "/index.html", "/api/frame", "/api/left", "/api/status", "/api/config",
              "/api/probe"]
STATIC_FILES = sorted(f"/static/{p.name}" for p in WEB_DIR.iterdir() if p.is_file())
KNOWN_PATHS = GET_ROUTES + STATIC_FILES + ["/api/click"]
OTHER_METHODS = ["PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT", "PROPFIND", "BREW",
                 "get", "Post", "head", "GET\x00", "G(E)T", "M" * 40]
HEADER_NAMES = ["Host", "Accept", "User-Agent", "Cookie", "Content-Type", "Content-Length",
                "Transfer-Encoding", "Connection", "Expect", "If-None-Match", "Range",
                "X-Forwarded-For", "Origin", "Referer", "X-Stamp", "Authorization"]
SOURCE_MARKERS = [b"root:x:", b"class PickServer", b"def parse_click_body",
                  b"from __future__ import annotations"]


def _servable(method: str, target: str) -> bool:
    """Whether a well-formed request of this method and target would succeed."""
    if target.startswith("//"):  # BaseHTTPRequestHandler reads '//x' as '/x'
        target = "/" + target.lstrip("/")
    try:
        path = request_path(target)
    except RequestError:
        return False
    if method in ("GET", "HEAD"):
        return path in GET_ROUTES or path in STATIC_FILES
    return method == "POST" and path == "/api/click"


def _is_valid_click(body: bytes) -> bool:
    try:
        data = json.loads(body)
    except (ValueError, RecursionError):
        return False
    return isinstance(data, dict) and set(data) == {"u", "v", "stamp"} and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
        for x in data.values())


header_value = st.text(st.characters(min_codepoint=32, max_codepoint=255), max_size=40)
header_name = st.one_of(st.sampled_from(HEADER_NAMES),
                        st.from_regex(r"[A-Za-z][A-Za-z0-9-]{0,15}", fullmatch=True))
headers = st.lists(st.tuples(header_name, header_value), max_size=6)
garbage_path = st.one_of(
    st.sampled_from(TRAVERSALS),
    st.builds(lambda s: "/" + s, st.text(st.characters(min_codepoint=33, max_codepoint=126),
                                         max_size=30)),
    st.builds(lambda p, s: p + s, st.sampled_from(["/static/", "/api/", "/static/..", "/%2e%2e/",
                                                   "/static/%2e%2e%2f", "//"]),
              st.text(st.characters(min_codepoint=33, max_codepoint=0x2FF,
                                    blacklist_characters="\x7f"), max_size=20)),
)
bad_click_value = st.one_of(st.text(max_size=5), st.booleans(), st.none(),
                            st.lists(st.integers(), max_size=2),
                            st.sampled_from([float("nan"), float("inf"), float("-inf")]),
                            st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@st.composite
def bad_click_body(draw) -> bytes:
    kind = draw(st.sampled_from(["bytes", "json", "missing", "wrong type", "unknown field"]))
    if kind == "bytes":
        body = draw(st.binary(max_size=200))
    elif kind == "json":
        body = json.dumps(draw(st.one_of(
            st.integers(), st.text(max_size=10), st.lists(st.floats(), max_size=4),
            st.dictionaries(st.text(max_size=6), st.floats(), max_size=4)))).encode()
    else:
        click = {"u": draw(st.floats(0, 100)), "v": draw(st.floats(0, 100)),
                 "stamp": draw(st.floats(0, 10))}
        if kind == "missing":
            del click[draw(st.sampled_from(sorted(click)))]
        elif kind == "wrong type":
            click[draw(st.sampled_from(sorted(click)))] = draw(bad_click_value)
        else:
            click[draw(st.text(min_size=1, max_size=8).filter(lambda k: k not in click))] = 1
        body = json.dumps(click).encode()
    return body


def _head(method: str, target: str, version: str, fields: list[tuple[str, str]]) -> bytes:
    lines = [f"{method} {target} {version}"] + [f"{k}: {v}" for k, v in fields]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1", "replace")


@st.composite
def malformed_request(draw) -> tuple[str, bytes]:
    """(method, raw bytes) of a request that no correct server may answer with success."""
    kind = draw(st.sampled_from(["method", "path", "click", "syntax", "framing"]))
    fields = draw(headers)
    if kind == "method":  # a method the path does not take
        target = draw(st.sampled_from(KNOWN_PATHS))
        method = draw(st.one_of(st.sampled_from(OTHER_METHODS),
                                st.from_regex(r"[A-Z]{1,12}", fullmatch=True),
                                st.just("POST" if target != "/api/click" else "GET")))
        if method in ("GET", "HEAD") and target != "/api/click":
            method = "PUT"
        if method == "POST" and target == "/api/click":
            method = "DELETE"
        body = draw(st.binary(max_size=64))
        fields = [f for f in fields if f[0] not in ("Content-Length", "Transfer-Encoding")]
        return method, _head(method, target, "HTTP/1.1",
                             [*fields, ("Content-Length", str(len(body)))]) + body
    if kind == "path":  # traversal or nonsense
        method = draw(st.sampled_from(["GET", "HEAD", "POST"]))
        target = draw(garbage_path.map(lambda p: p.encode("latin-1", "replace").decode(
            "latin-1")).filter(lambda p: not _servable(method, p)))
        return method, _head(method, target, "HTTP/1.1", fields)
    if kind == "click":  # POST /api/click with a body that is not a click
        body = draw(bad_click_body().filter(lambda b: not _is_valid_click(b)))
        fields = [f for f in fields if f[0] not in ("Content-Length", "Transfer-Encoding",
                                                    "Content-Type")]
        content_type = draw(st.sampled_from(["application/json", "application/json; a=b",
                                             None]))
        if content_type:
            fields.append(("Content-Type", content_type))
        return "POST", _head("POST", "/api/click", "HTTP/1.1",
                             [*fields, ("Content-Length", str(len(body)))]) + body
    if kind == "framing":  # a click whose framing or content type is wrong
        good = b'{"u": 40, "v": 20, "stamp": 0.1}'
        choice = draw(st.sampled_from(["no length", "chunked", "too long", "short", "bad length",
                                       "content type"]))
        fields = [f for f in fields if f[0] not in ("Content-Length", "Transfer-Encoding",
                                                    "Content-Type", "Expect")]
        body = good
        if choice == "chunked":
            fields.append(("Transfer-Encoding", draw(st.sampled_from(["chunked", "gzip, chunked",
                                                                      "identity"]))))
        elif choice == "too long":
            body = b'{"u": 1, "v": 2, "stamp": 0, "pad": "' + b"x" * draw(
                st.integers(4100, 70_000)) + b'"}'
            fields.append(("Content-Length", str(len(body))))
        elif choice == "short":
            fields.append(("Content-Length", str(len(good) + draw(st.integers(1, 4000)))))
        elif choice == "bad length":
            fields.append(("Content-Length", draw(st.sampled_from(
                ["-1", "abc", "1e2", " ", "0x20", "99999999999999999999", "²"]))))
        elif choice == "content type":
            fields.append(("Content-Length", str(len(good))))
            fields.append(("Content-Type", draw(st.sampled_from(
                ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data",
                 "application/jsonp", "json"]))))
        return "POST", _head("POST", "/api/click", "HTTP/1.1", fields) + body
    # syntax: a request line or header block that does not parse
    choice = draw(st.sampled_from(["garbage", "version", "words", "header"]))
    if choice == "garbage":
        line = draw(st.binary(min_size=1, max_size=80).filter(
            lambda b: b"\n" not in b and b.strip() and len(b.decode("latin-1").split()) != 3))
        return "GET", line + b"\r\n\r\n"
    if choice == "version":
        version = draw(st.sampled_from(["HTTP/2.0", "HTTP/3", "HTTP/1.1.1", "http/1.1", "HTTP/x",
                                        "HTTP/1." + "1" * 12, "HTTP/", "HTTPS/1.1", "HTTP/-1.1"]))
        return "GET", _head("GET", draw(st.sampled_from(KNOWN_PATHS)), version, fields)
    if choice == "words":
        words = draw(st.lists(st.from_regex(r"[!-~]{1,10}", fullmatch=True), min_size=1,
                              max_size=6).filter(lambda w: len(w) != 3))
        return "GET", " ".join(words).encode() + b"\r\n\r\n"
    many = draw(st.integers(101, 200))
    return "GET", b"GET / HTTP/1.1\r\n" + b"".join(b"X-%d: v\r\n" % i for i in range(many)) + \
        b"\r\n"


@pytest.mark.timeout(600)
def test_generated_malformed_requests_all_get_4xx_json_and_the_server_survives(queue):
    with PickServer(click_queue=queue, port=0, click_timeout=0.05) as server:
        server.publish_frame(cloud_image(synthetic_cloud(0.1)), 0.1)
        seen = collections.Counter()

        @settings(max_examples=1100, derandomize=True, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(malformed_request(), st.booleans())
        def answer_is_a_4xx_json_error(case: tuple[str, bytes], authorized: bool) -> None:
            method, data = case
            line, crlf, rest = data.partition(b"\r\n")
            if authorized and crlf:  # past the Host and token checks, to what comes after
                data = line + crlf + allowed(server).replace(b"Content-Type: application/json"
                                                             b"\r\n", b"") + rest
            reply = raw_request(server.port, data, method="HEAD" if method == "HEAD" else "GET")
            seen[reply.status] += 1
            assert 400 <= reply.status < 500, (data[:200], reply.status, reply.body[:200])
            assert reply.headers.get("content-type") == "application/json"
            if method != "HEAD":
                message = json.loads(reply.body)["error"]
                assert isinstance(message, str) and message
            assert not any(marker in reply.body for marker in SOURCE_MARKERS)
            assert len(queue) == 0, "a malformed request reached the click queue"

        answer_is_a_4xx_json_error()
        print("statuses of generated requests:", dict(seen))
        assert sum(seen.values()) >= 1000, seen
        assert request(server, "GET", "/api/status").status == 200
        good = request(server, "GET", "/api/frame")
        assert good.status == 200 and float(good.headers["x-stamp"]) == 0.1
        assert server.internal_errors == 0


# ---- lifecycle -----------------------------------------------------------------------------

@pytest.mark.timeout(30)
def test_start_stop_and_context_manager(queue):
    server = PickServer(click_queue=queue, port=0)
    with pytest.raises(RuntimeError, match="no port until start"):
        _ = server.url
    server.start()
    assert re.fullmatch(r"http://127\.0\.0\.1:\d+/\?token=[A-Za-z0-9_-]{32}", server.url)
    assert server.url.startswith(server.base_url) and server.serving and server.loopback_only
    with pytest.raises(RuntimeError, match="already serving"):
        server.start()
    idle = socket.create_connection(("127.0.0.1", server.port))  # an idle keep-alive client
    port = server.port
    server.stop()
    assert not server.serving
    server.stop()  # a second stop is harmless
    idle.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    with PickServer(click_queue=queue, port=0) as again:
        assert request(again, "GET", "/api/status").status == 200
    assert not again.serving
    with pytest.raises(ValueError, match="meshcat_url"):
        PickServer(click_queue=queue, meshcat_url="localhost:7000")
    with pytest.raises(TypeError, match="ClickQueue"):
        PickServer(click_queue=[])  # type: ignore[arg-type]


# ---- the cloud visualizer ------------------------------------------------------------------

@pytest.mark.timeout(60)
def test_cloud_visualizer_draws_each_new_cloud_once_with_its_stamp_and_pose():
    import struct

    from pydrake.common.value import AbstractValue
    from pydrake.math import RigidTransform
    from pydrake.systems.framework import LeafSystem
    from pydrake.systems.primitives import ConstantValueSource

    from diagram.build import start_meshcat
    from diagram.config import MeshcatConfig
    from diagram.systems.cloud_visualizer import CloudVisualizer

    class Head(LeafSystem):  # a new synthetic cloud every 0.3 s
        def __init__(self):
            super().__init__()
            self.DeclareAbstractOutputPort(
                "point_cloud", lambda: AbstractValue.Make(synthetic_cloud(0.0)),
                lambda ctx, out: out.set_value(synthetic_cloud(
                    round(math.floor(ctx.get_time() / 0.3 + 1e-9) * 0.3, 9))))

    meshcat = start_meshcat(MeshcatConfig())
    X_WC = RigidTransform([0.1, 0.2, 1.0])
    builder = DiagramBuilder()
    head = builder.AddSystem(Head())
    pose = builder.AddSystem(ConstantValueSource(AbstractValue.Make(X_WC)))
    viz = builder.AddSystem(CloudVisualizer(meshcat=meshcat, path=CLOUD_PATH, period=0.1,
                                            point_size=0.005, stride=2))
    builder.Connect(head.get_output_port(), viz.point_cloud_input_port())
    builder.Connect(pose.get_output_port(), viz.camera_pose_input_port())
    simulator = Simulator(builder.Build())
    context = viz.GetMyContextFromRoot(simulator.get_context())
    assert math.isnan(viz.drawn_stamp(context)) and not meshcat.HasPath(CLOUD_PATH)

    def drawn_stamp_in_meshcat() -> bytes:
        return meshcat._GetPackedProperty(f"{CLOUD_PATH}/<object>", "userData")

    simulator.AdvanceTo(0.05)
    assert viz.drawn_stamp(context) == 0.0 and meshcat.HasPath(CLOUD_PATH)
    assert struct.pack(">d", 0.0) in drawn_stamp_in_meshcat()
    assert struct.pack(">d", 1.0) in meshcat._GetPackedTransform(CLOUD_PATH)  # z of X_WC
    meshcat.Delete(CLOUD_PATH)
    simulator.AdvanceTo(0.25)  # updates at 0.1 and 0.2 see the same stamp: nothing redrawn
    assert viz.drawn_stamp(context) == 0.0 and not meshcat.HasPath(CLOUD_PATH)
    simulator.AdvanceTo(0.35)  # the update at 0.3 sees a new cloud
    assert viz.drawn_stamp(context) == 0.3 and meshcat.HasPath(CLOUD_PATH)
    assert struct.pack(">d", 0.3) in drawn_stamp_in_meshcat()
    with pytest.raises(ValueError, match="absolute Meshcat path"):
        CloudVisualizer(meshcat=meshcat, path="stereo_cloud", period=0.1, point_size=0.005,
                        stride=2)


# ---- the page in a real browser ------------------------------------------------------------

@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing (Debian's chromium package); the browser tests "
                    f"need it")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


def new_tab(browser, width: int, height: int, timeout_ms: int):
    """A page in a fresh browser context whose ``errors`` list collects its script errors and
    console errors."""
    tab = browser.new_context(viewport={"width": width, "height": height}).new_page()
    tab.set_default_timeout(timeout_ms)
    errors: list[str] = []
    tab.on("pageerror", lambda error: errors.append(f"page error: {error}"))
    tab.on("console", lambda m: errors.append(f"console {m.type}: {m.text}")
           if m.type == "error" else None)
    tab.errors = errors
    return tab


@pytest.fixture
def page(browser):
    tab = new_tab(browser, 1400, 1300, 20_000)
    yield tab
    tab.context.close()


def open_page(page, url: str, preview: bool = True, view_fps: int | None = 0) -> None:
    """Open the pick page; preview=False unticks "preview before executing" (a click is sent
    at once, as scripts and the API do). ``view_fps`` caps the 3-D view's frame rate (the
    page's default is 2; the tests draw every frame, so that the viewer's camera follows a
    scroll or a camera pose at once)."""
    if view_fps is not None:
        url += ("&" if "?" in url else "?") + f"view_fps={view_fps}"
    page.goto(url)
    if not preview:
        page.locator("#preview-toggle").uncheck()


def shown_numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"[xyz] (-?\d+\.\d) mm", text)]


@pytest.mark.timeout(120)
def test_browser_click_on_the_cloud_image_shows_the_accepted_point(server, sim, consumer,
                                                                    page):
    from playwright.sync_api import expect

    sim.step(3)
    open_page(page, server.url, preview=False)
    page.wait_for_function("() => window.pickreach && window.pickreach.state.displayedStamp"
                           " !== null && document.getElementById('cloud').naturalWidth > 0")
    shown = page.evaluate("() => window.pickreach.state.displayedStamp")
    client_w, _, natural_w, natural_h = page.evaluate(
        "() => { const i = document.getElementById('cloud');"
        " return [i.clientWidth, i.clientHeight, i.naturalWidth, i.naturalHeight]; }")
    assert (natural_w, natural_h) == (W, H) and client_w > 4 * W  # CSS scales the image up
    expect(page.locator("#cloud-stamp")).to_contain_text(f"{shown:.3f} s")
    expect(page.locator("#arm-status")).to_contain_text("hand error: 12.0 mm")
    expect(page.locator("#arm-status")).to_contain_text("goal: x 450.0 mm, y -250.0 mm, z 100.0")
    expect(page.locator("#meshcat-note")).to_contain_text("without meshcat_url")
    page.wait_for_function("() => document.getElementById('left').naturalWidth > 0")

    box = page.locator("#cloud").bounding_box()
    u0, v0 = 40, 20  # click near the lower right corner of that pixel, not its centre
    page.mouse.click(box["x"] + (u0 + 0.85) * box["width"] / W,
                     box["y"] + (v0 + 0.85) * box["height"] / H)
    assert sim.run_until(lambda: len(consumer.handled) >= 1)
    click, result = consumer.handled[0]
    assert (math.floor(click.u + 0.5), math.floor(click.v + 0.5)) == (u0, v0)
    assert click.u == pytest.approx(u0 + 0.35, abs=0.02)
    assert click.v == pytest.approx(v0 + 0.35, abs=0.02)
    assert click.image_stamp == shown and click.source == "page"
    assert result["accepted"] is True
    pick = page.locator("#pick-result")
    expect(pick).to_contain_text("Accepted")
    expect(pick).to_contain_text(f"± {UNCERTAINTY * 1000:.1f} mm")
    expect(pick).to_contain_text(f"frame {FRAME}, stamp {shown:.3f} s, pixel ({u0}, {v0})")
    np.testing.assert_allclose(shown_numbers(pick.text_content()),
                               np.array(result["point"]["xyz"]) * 1000, atol=0.051)

    # A red pixel (no stereo match) is rejected, and the page says why.
    page.mouse.click(box["x"] + 3.5 * box["width"] / W, box["y"] + 10.5 * box["height"] / H)
    assert sim.run_until(lambda: len(consumer.handled) >= 2)
    expect(pick).to_contain_text("Rejected: pixel (3, 10) has no stereo match")

    # Pixel k spans [k, k + 1) of the image from its left edge: just inside either border of
    # pixel (30, 12) is that pixel, just outside is its neighbour.
    for fx, fy, expected in ((0.03, 0.03, (30, 12)), (0.97, 0.97, (30, 12)),
                             (-0.03, 0.5, (29, 12)), (1.03, 0.5, (31, 12)),
                             (0.5, -0.03, (30, 11)), (0.5, 1.03, (30, 13))):
        n = len(consumer.handled)
        page.mouse.click(box["x"] + (30 + fx) * box["width"] / W,
                         box["y"] + (12 + fy) * box["height"] / H)
        assert sim.run_until(lambda n=n: len(consumer.handled) > n)
        click, result = consumer.handled[-1]
        assert (math.floor(click.u + 0.5), math.floor(click.v + 0.5)) == expected, (fx, fy)
        assert result["pixel"] == list(expected)

    # Each pick is in the page's log once, under its seq, also after more status polls.
    seqs = [r["seq"] for _, r in consumer.handled]
    assert seqs == list(range(1, 9))
    for _ in range(3):  # three more status polls that list the same picks again
        sim.step()
        page.wait_for_function("(t) => window.pickreach.state.status.sim_time >= t",
                               arg=sim.time)
    logged = page.eval_on_selector_all("#pick-log li", "items => items.map(i => i.dataset.seq)")
    assert logged == [str(seq) for seq in reversed(seqs)]
    assert page.errors == []


@pytest.mark.timeout(60)
def test_browser_logs_a_pick_once_whether_its_answer_or_its_publication_comes_first(server,
                                                                                    queue, page):
    from playwright.sync_api import expect

    cloud = synthetic_cloud(0.1)
    server.publish_frame(cloud_image(cloud), 0.1, left_image(cloud))
    server.publish_status({"sim_time": 0.0, **STATUS})
    open_page(page, server.url, preview=False)
    page.wait_for_function("() => document.getElementById('cloud').naturalWidth > 0")
    box = page.locator("#cloud").bounding_box()
    page.mouse.click(box["x"] + 40.5 * box["width"] / W, box["y"] + 20.5 * box["height"] / H)
    for _ in range(500):  # until the page's POST is in the queue
        if (pending := queue.pending(0)):
            break
        page.wait_for_timeout(10)
    index, click = pending[0]
    pick = {"seq": 1, "accepted": False, "reason": "answered first", "source": "page",
            "pixel": [40, 20], "image_stamp": click.image_stamp}
    queue.commit(index, {index: pick})  # answered, not yet published
    log = page.locator("#pick-log li")
    expect(log).to_have_count(1)
    for t in (0.1, 0.2):  # status polls that do not list the pick yet
        server.publish_status({"sim_time": t, **STATUS})
        page.wait_for_function("(t) => window.pickreach.state.status.sim_time >= t", arg=t)
    expect(log).to_have_count(1)
    server.publish_picks([pick, {**pick, "seq": 2, "reason": "published only"}])
    expect(log).to_have_count(2)
    assert log.evaluate_all("items => items.map(i => i.dataset.seq)") == ["2", "1"]
    expect(page.locator("#pick-result")).to_contain_text("Rejected: published only")
    assert page.errors == []


@pytest.mark.timeout(60)
def test_browser_shows_the_arms_reason_and_a_blocked_arm_in_red(server, page):
    from playwright.sync_api import expect

    cloud = synthetic_cloud(0.0)
    server.publish_frame(cloud_image(cloud), 0.0, left_image(cloud))
    server.publish_status({**STATUS, "arm": {"mode": "reaching", "reason": "", "goal_seq": 1}})
    page.goto(server.url)
    expect(page.locator("#arm-mode")).to_have_text("mode: reaching")
    expect(page.locator("#arm-reason")).to_be_hidden()
    expect(page.locator("#arm-status")).to_contain_text("goal_seq: 1")
    reason = "no progress for 1.5 s: the hand is pressed against the dashboard"
    server.publish_status({**STATUS, "arm": {"mode": "blocked", "reason": reason,
                                             "goal_seq": 1}})
    # A status without a phase: the mode stands in; a block's reason is in the phase line.
    expect(page.locator("#arm-phase")).to_have_text(f"blocked: {reason}")
    expect(page.locator("#arm-mode")).to_have_text("mode: blocked")
    expect(page.locator("#arm-reason")).to_be_hidden()
    for element in ("#arm-phase", "#arm-mode"):
        color = page.eval_on_selector(element, "e => getComputedStyle(e).color")
        r, g, b = (int(c) for c in re.findall(r"\d+", color)[:3])
        assert r > 200 and g < 120 and b < 120, (element, color)
    server.publish_status({**STATUS, "arm": {"mode": "idle", "reason": "goal seq 2 rejected: "
                                                                       "stamp too old"}})
    expect(page.locator("#arm-reason")).to_have_text("goal seq 2 rejected: stamp too old")
    assert page.locator("#arm-reason").get_attribute("data-mode") == "idle"
    # A goal refused before moving (the plan-before-execute check), the old one kept: red.
    refused = ("goal seq 3 rejected before moving: no collision-free touch: a pre-grasp exists, "
               "but touching the point puts steering_wheel and r_larm 41 mm into each other")
    server.publish_status({**STATUS, "arm": {"mode": "idle", "rejected": True,
                                             "reason": refused}})
    expect(page.locator("#arm-reason")).to_have_text(refused)
    color = page.eval_on_selector("#arm-reason", "e => getComputedStyle(e).color")
    r, g, b = (int(c) for c in re.findall(r"\d+", color)[:3])
    assert r > 200 and g < 160 and b < 160, color
    assert page.errors == []


@pytest.mark.timeout(120)
def test_browser_arm_panel_says_the_state_in_a_word_plots_the_error_and_does_not_jump(
        server, page):
    """idle, reaching, arrived, blocked (with its reason), stopped; the hand error plotted
    against time with the tolerance; the goal in both frames with their names, the time since
    it; the achieved rates; and a log of 30 picks moves nothing else on the page."""
    from playwright.sync_api import expect

    cloud = synthetic_cloud(0.0)
    server.publish_frame(cloud_image(cloud), 0.0, left_image(cloud))
    base = {**STATUS, "goal": [0.45, -0.25, 0.1], "goal_frame": "pelvis",
            "goal_camera": [0.1, 0.05, 0.5], "goal_camera_frame": FRAME, "goal_stamp": 1.0,
            "rates": {"stereo_hz": 9.84, "realtime_factor": 0.97}}
    arm = {"approach": "normal", "goal_seq": 1, "goal_time": 1.0, "arrive_tolerance": 0.01,
           "reason": ""}
    server.publish_status({**base, "goal": None, "goal_camera": None, "sim_time": 0.5,
                           "arm": {**arm, "mode": "idle", "phase": "idle", "goal_time": None}})
    open_page(page, server.url)
    word = page.locator("#arm-state")
    expect(word).to_have_text("idle")
    expect(page.locator("#arm-goal")).to_have_text("goal: none yet")
    expect(page.locator("#rates")).to_have_text("stereo 9.8 Hz · realtime 0.97×")
    reason = "pressing on an obstacle"
    for k, (mode, phase, expected) in enumerate([
            ("reaching", "pregrasp", "reaching"), ("reaching", "approach", "reaching"),
            ("arrived", "holding", "arrived"), ("blocked", "blocked", "blocked"),
            ("reaching", "stopped", "stopped")]):
        t = 2.0 + k
        server.publish_status({**base, "sim_time": t, "hand_error": 0.2 / (k + 1), "arm": {
            **arm, "mode": mode, "phase": phase, "reason": reason if mode == "blocked" else ""}})
        page.wait_for_function("(t) => window.pickreach.state.status.sim_time === t", arg=t)
        expect(word).to_have_text(expected)
        if expected == "blocked":
            expect(page.locator("#arm-phase")).to_have_text(f"blocked: {reason}")
        if expected == "stopped":
            expect(page.locator("#arm-phase")).to_contain_text("stopped: the arm holds")
    goal = page.locator("#arm-goal")
    expect(goal).to_contain_text("goal #1: 5.0 s since the goal")
    expect(goal).to_contain_text("pelvis:")
    expect(goal).to_contain_text("(450.0, -250.0, 100.0) mm")
    expect(goal).to_contain_text(f"{FRAME}: (100.0, 50.0, 500.0) mm at stamp 1.000 s")
    assert page.evaluate("() => window.pickreach.state.errorSeries.length") >= 5
    # The plot drew something: the tolerance line in bluish green is among its pixels.
    assert page.evaluate("""() => { const c = document.getElementById('error-plot');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        for (let i = 0; i < d.length; i += 4) {
          if (d[i] < 40 && d[i + 1] > 130 && d[i + 1] < 175 && d[i + 2] > 95 && d[i + 2] < 135)
            return true; }
        return false; }""")

    def boxes() -> dict:
        return {s: page.locator(s).bounding_box() for s in (
            "#cloud", "#hover-readout", "#preview-panel", "#arm-panel", "#meshcat-note")}

    before = boxes()
    for first in (1, 16):  # /api/status lists the last 20
        server.publish_picks([{"seq": n, "accepted": n % 3 != 0, "reason": "r",
                               "pixel": [n, 10], "image_stamp": 0.0, "source": "page"}
                              for n in range(first, first + 15)])
        expect(page.locator("#pick-log li")).to_have_count(first + 14)
    assert boxes() == before
    marks = page.evaluate("() => window.pickreach.state.marks.map(m => m.seq)")
    assert marks == list(range(25, 31))  # the last six
    assert page.errors == []


def red_green_blue(page, selector: str) -> tuple[int, int, int]:
    color = page.eval_on_selector(selector, "e => getComputedStyle(e).color")
    r, g, b = (int(c) for c in re.findall(r"\d+", color)[:3])
    return r, g, b


@pytest.mark.timeout(60)
def test_browser_shows_the_approach_phase_angle_force_and_times_in_words(server, page):
    from playwright.sync_api import expect

    cloud = synthetic_cloud(0.0)
    server.publish_frame(cloud_image(cloud), 0.0, left_image(cloud))
    arm = {"mode": "reaching", "phase": "approach", "approach": "normal", "reason": "",
           "goal_seq": 2, "approach_angle_deg": 4.27, "contact_angle_deg": None,
           "contact_force": 0.0, "pregrasp_time": 1.84, "contact_time": None,
           "palm_error": 0.0523, "normal_pelvis": [-1.0, 0.0, 0.0],
           "pregrasp_pelvis": [0.37, -0.25, 0.1]}
    server.publish_status({**STATUS, "sim_time": 3.0, "arm": arm})
    page.set_viewport_size({"width": 1280, "height": 720})
    page.goto(server.url)
    phase = page.locator("#arm-phase")
    expect(phase).to_have_text("approaching: palm first along the surface normal")

    def fact(key: str):
        return page.locator(f'#arm-approach dd[data-key="{key}"]')

    expect(fact("approach")).to_have_text("along the surface normal")
    expect(fact("approach_angle_deg")).to_have_text("4.3°")
    expect(fact("contact_force")).to_have_text("0.0 N")
    expect(fact("pregrasp_time")).to_have_text("1.84 s after the goal")
    expect(fact("palm_error")).to_have_text("52.3 mm")
    for unknown in ("contact_time", "contact_angle_deg"):  # not yet known: not shown
        expect(fact(unknown)).to_have_count(0)
    status = page.locator("#arm-status")
    expect(status).to_contain_text("pre-grasp: x 370.0 mm, y -250.0 mm, z 100.0 mm in pelvis")
    expect(status).to_contain_text("normal: (-1.000, 0.000, 0.000) in pelvis")
    expect(status).to_contain_text("goal_seq: 2")
    assert "approach_angle_deg" not in status.text_content()  # in words above, not raw

    # At 1280x720 the images and the arm's phase are on the first screen, nothing wider.
    assert page.evaluate("() => document.documentElement.scrollWidth") <= 1280
    box = phase.bounding_box()
    assert box["y"] + box["height"] <= 720 and box["x"] + box["width"] <= 1280
    cloud_box = page.locator("#cloud").bounding_box()
    assert cloud_box["width"] > 400 and cloud_box["y"] + cloud_box["height"] <= 720
    assert cloud_box["x"] + cloud_box["width"] <= box["x"]  # side by side, apart

    # The palm presses: the words, the angle at contact, the force and both times.
    server.publish_status({**STATUS, "sim_time": 4.0, "arm": {
        **arm, "mode": "arrived", "phase": "holding", "approach_angle_deg": 3.04,
        "contact_angle_deg": 3.12, "contact_force": 2.56, "contact_time": 3.021,
        "palm_error": 0.003}})
    expect(phase).to_have_text("holding: the palm presses gently on the surface")
    expect(fact("approach_angle_deg")).to_have_text("3.0°")
    expect(fact("contact_angle_deg")).to_have_text("3.1°")
    expect(fact("contact_force")).to_have_text("2.6 N")
    expect(fact("contact_time")).to_have_text("3.02 s after the goal")
    r, g, b = red_green_blue(page, "#arm-phase")
    assert g > 150 and r < 200, (r, g, b)  # green, not red

    for name, words in (("pregrasp", "pre-grasp: moving the palm 80.0 mm out along the "
                                     "camera ray"),
                        ("contact", "touching: the palm is on the surface, settling")):
        server.publish_status({**STATUS, "arm": {
            **arm, "phase": name, "approach": "ray",
            "pregrasp_pelvis": [0.37, -0.25, 0.1]}})  # STATUS's goal + 80 mm along -x
        expect(phase).to_have_text(words)
    expect(fact("approach")).to_have_text("along the camera ray")

    # Blocked: red, with its reason, in the phase line.
    reason = "no contact 30 mm beyond the picked point"
    server.publish_status({**STATUS, "arm": {**arm, "mode": "blocked", "phase": "blocked",
                                             "reason": reason}})
    expect(phase).to_have_text(f"blocked: {reason}")
    assert phase.get_attribute("data-phase") == "blocked"
    r, g, b = red_green_blue(page, "#arm-phase")
    assert r > 200 and g < 120 and b < 120, (r, g, b)
    expect(page.locator("#arm-reason")).to_be_hidden()

    # Position only: no approach measures but the force-free facts.
    server.publish_status({**STATUS, "arm": {"mode": "reaching", "phase": "reaching",
                                             "approach": "none", "reason": "",
                                             "contact_force": 0.0}})
    expect(phase).to_have_text("reaching: the hand to the point (position only)")
    expect(fact("approach")).to_have_text("none (position only)")
    expect(fact("contact_force")).to_have_count(0)
    assert page.errors == []


SCREEN_POINT_JS = """([path, target]) => {
    // Where the drawn cloud point nearest ``target`` (cloud frame) is on screen.
    const THREE = MeshCat.THREE;
    const viewer = window.pickreach.state.viewer;
    const cloud = window.pickreach.findCloudObjects(path)[0];
    const pos = cloud.geometry.attributes.position;
    let best = -1, bestD = Infinity;
    for (let i = 0; i < pos.count; i++) {
        const d = Math.hypot(pos.getX(i) - target[0], pos.getY(i) - target[1],
                             pos.getZ(i) - target[2]);
        if (d < bestD) { bestD = d; best = i; }
    }
    viewer.scene.updateMatrixWorld(true);
    const p = new THREE.Vector3(pos.getX(best), pos.getY(best), pos.getZ(best));
    const xyz = [p.x, p.y, p.z];
    cloud.localToWorld(p);
    p.project(viewer.camera);
    const rect = viewer.renderer.domElement.getBoundingClientRect();
    return {x: rect.left + (p.x + 1) / 2 * rect.width, y: rect.top + (1 - p.y) / 2 * rect.height,
            d: bestD, xyz: xyz, stamp: window.pickreach.cloudStamp(cloud),
            inside: Math.abs(p.x) < 1 && Math.abs(p.y) < 1 && rect.top >= 0
                    && rect.bottom <= window.innerHeight};
}"""


@pytest.mark.timeout(180)
def test_browser_shift_click_picks_in_the_drawn_cloud_with_its_stamp(queue, consumer, page):
    """The 3-D view draws an older cloud than the image on screen: a shift-click a few pixels
    off a drawn point picks that point, in the drawn cloud's stamp."""
    from playwright.sync_api import expect
    from pydrake.math import RigidTransform, RotationMatrix

    from diagram.build import start_meshcat
    from diagram.config import MeshcatConfig
    from diagram.systems.cloud_visualizer import draw_cloud

    meshcat = start_meshcat(MeshcatConfig())  # 127.0.0.1, 7000 or the next free port
    with PickServer(click_queue=queue, port=0, meshcat_url=meshcat.web_url(),
                    click_timeout=30.0) as server:
        sim = StereoSim(server, queue, consumer)
        sim.step(2)
        drawn_stamp = sim.time
        sim.step(2)  # the image on the page is two frames newer than the drawn cloud
        # The left optical frame at 1 m height looking along world +x (+x right, +y down).
        R_WC = RotationMatrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
        cloud = synthetic_cloud(drawn_stamp)
        draw_cloud(meshcat, CLOUD_PATH, cloud, RigidTransform(R_WC, [0.0, 0.0, 1.0]),
                   point_size=0.01, stride=1)
        meshcat.SetCameraPose(camera_in_world=[-0.7, 0.0, 1.0], target_in_world=[1.0, 0.0, 1.0])

        open_page(page, server.url, preview=False)
        page.wait_for_function(
            "(path) => window.pickreach && window.pickreach.findCloudObjects(path).length > 0"
            " && window.pickreach.cloudStamp(window.pickreach.findCloudObjects(path)[0]) !== null"
            " && window.pickreach.state.displayedStamp !== null && window.pickreach.state.status"
            " && window.pickreach.state.status.camera", arg=CLOUD_PATH)
        expect(page.locator("#meshcat-note")).to_contain_text("Connected to Meshcat")
        shown = page.evaluate("() => window.pickreach.state.displayedStamp")
        assert shown == pytest.approx(drawn_stamp + 2 * PERIOD)
        # Headless Chromium with --disable-gpu has software WebGL (SwiftShader): the view draws
        # without multisampling and shadow maps; the picks below are made in that view.
        assert page.evaluate(VIEW_RENDERER_JS) == {"quality": "fast", "antialias": False,
                                                   "shadows": False}

        page.locator("#meshcat-pane").scroll_into_view_if_needed()
        u0, v0 = 44, 30
        screen = page.evaluate(SCREEN_POINT_JS, [CLOUD_PATH, cloud.xyz[v0, u0].astype(float)
                                                 .tolist()])
        assert screen["d"] < 1e-6 and screen["inside"] and screen["stamp"] == drawn_stamp, screen
        right, below = (page.evaluate(SCREEN_POINT_JS, [CLOUD_PATH, cloud.xyz[v, u].astype(
            float).tolist()]) for u, v in ((u0 + 1, v0), (u0, v0 + 1)))
        dx, dy = right["x"] - screen["x"], below["y"] - screen["y"]
        assert 1.5 < abs(dx) < 12 and 1.5 < abs(dy) < 12, (dx, dy)  # points a few px apart
        page.keyboard.down("Shift")
        page.mouse.click(screen["x"] + 0.35 * dx, screen["y"] - 0.35 * dy)  # off the point
        page.keyboard.up("Shift")
        assert sim.run_until(lambda: len(consumer.handled) >= 1)
        click, result = consumer.handled[0]
        assert click.u == pytest.approx(u0, abs=0.01) and click.v == pytest.approx(v0, abs=0.01)
        assert click.image_stamp == drawn_stamp and result["accepted"] is True
        np.testing.assert_allclose(result["point"]["xyz"], cloud.xyz[v0, u0], atol=1e-7)
        expect(page.locator("#pick-result")).to_contain_text(f"pixel ({u0}, {v0})")
        expect(page.locator("#pick-result")).to_contain_text(f"stamp {drawn_stamp:.3f} s")
        expect(page.locator("#pick-result")).to_contain_text("Accepted")

        # Nothing drawn within 6 px of the cursor (the NaN columns' side): no click is sent.
        left = page.evaluate(SCREEN_POINT_JS, [CLOUD_PATH, cloud.xyz[v0, NO_MATCH_COLUMNS]
                                               .astype(float).tolist()])
        page.keyboard.down("Shift")
        page.mouse.click(left["x"] - 40, left["y"])
        page.keyboard.up("Shift")
        expect(page.locator("#pick-result")).to_contain_text("no cloud point within 6 px")

        # A plain click (no shift) in the 3-D view only moves the camera: no pick.
        page.mouse.click(screen["x"], screen["y"])
        sim.step(3)
        assert len(consumer.handled) == 1

        # With the preview, a shift-click is shown first and sent by Enter, unchanged.
        page.locator("#preview-toggle").check()
        page.keyboard.down("Shift")
        page.mouse.click(screen["x"] + 0.35 * dx, screen["y"] - 0.35 * dy)
        page.keyboard.up("Shift")
        expect(page.locator("#preview-panel")).to_have_attribute("data-state", "preview")
        expect(page.locator("#preview-text")).to_contain_text(f"pixel ({u0}, {v0})")
        # The preview is resolved as the click would be, and checked; Execute waits for that.
        assert sim.run_until(lambda: consumer.previews >= 1)
        assert len(consumer.handled) == 1 and len(queue) == 0
        expect(page.locator("#execute-button")).to_be_enabled()
        expect(page.locator("#preview-text")).to_contain_text("the reach would take it")
        page.keyboard.press("Enter")
        assert sim.run_until(lambda: len(consumer.handled) >= 2)
        click = consumer.handled[1][0]
        assert click.u == pytest.approx(u0, abs=0.01) and click.v == pytest.approx(v0, abs=0.01)
        assert click.image_stamp == drawn_stamp

        # ?view_quality=full keeps Meshcat's own renderer (multisampled, shadow maps).
        open_page(page, server.url + "&view_quality=full", preview=False)
        expect(page.locator("#meshcat-note")).to_contain_text("Connected to Meshcat")
        assert page.evaluate(VIEW_RENDERER_JS) == {"quality": "full", "antialias": True,
                                                   "shadows": True}
        assert server.internal_errors == 0
    assert page.errors == []


VIEW_RENDERER_JS = """() => {
    const r = window.pickreach.state.viewer.renderer;
    return {quality: window.pickreach.state.viewQuality,
            antialias: r.getContext().getContextAttributes().antialias,
            shadows: r.shadowMap.enabled};
}"""


@pytest.mark.timeout(300)
def test_browser_shift_click_on_the_real_stereo_cloud_is_accepted(page):
    """The real diagram (stereo, selector, the cloud visualizer in Meshcat): a shift-click on a
    densely matched patch of the drawn cloud is sent with the drawn cloud's stamp and
    accepted by the ClickToPointSelector."""
    from playwright.sync_api import expect
    from pydrake.systems.analysis import Simulator

    from diagram.build import build_diagram, start_meshcat
    from diagram.config import Config, MeshcatConfig

    cfg = Config(with_reach=False).with_overrides(stereo={"width": 640, "height": 360})
    meshcat = start_meshcat(MeshcatConfig())
    built = build_diagram(cfg, meshcat=meshcat)
    stereo, viz = built.systems["stereo"], built.systems["stereo.cloud_visualizer"]
    context = built.create_context()
    simulator = Simulator(built.diagram, context)
    simulator.Initialize()
    k = stereo.intrinsics
    camera = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}

    with PickServer(click_queue=built.click_queue, port=0, meshcat_url=meshcat.web_url(),
                    cloud_path=cfg.meshcat.cloud_path, click_timeout=60.0) as server:
        def step(dt: float) -> None:
            simulator.AdvanceTo(context.get_time() + dt)
            frame = stereo.frame(stereo.GetMyContextFromRoot(context))
            server.publish_frame(frame.cloud_rgba, frame.cloud.header.stamp,
                                 frame.left_rgba[:, :, :3])
            server.publish_status({"sim_time": context.get_time(), "camera": camera})

        step(0.25)
        frame = stereo.frame(stereo.GetMyContextFromRoot(context))
        drawn = viz.drawn_stamp(viz.GetMyContextFromRoot(context))
        assert drawn == frame.cloud.header.stamp > 0
        # Look along the left camera from just in front of it, as the operator would.
        p, z_axis = frame.X_WC.translation(), frame.X_WC.rotation().matrix()[:, 2]
        meshcat.SetCameraPose(camera_in_world=p + 0.05 * z_axis, target_in_world=p + z_axis)
        # A drawn point (every cloud_stride-th pixel) in the middle of a densely matched patch.
        s = cfg.meshcat.cloud_stride
        valid = np.isfinite(frame.cloud.xyz[..., 2]).astype(np.float32)
        density = cv2.boxFilter(valid, -1, (21, 21))
        density[:, : k.width // 4] = density[:, -k.width // 4:] = 0  # away from the borders
        density[: k.height // 4] = density[-k.height // 4:] = 0
        drawable = np.zeros_like(valid, bool)
        drawable[::s, ::s] = True
        v0, u0 = np.unravel_index(np.argmax(np.where(drawable & (valid > 0), density, 0)),
                                  valid.shape)
        assert density[v0, u0] > 0.9

        open_page(page, server.url, preview=False)
        page.wait_for_function(
            "([path, stamp]) => { const c = window.pickreach.findCloudObjects(path);"
            " return c.length > 0 && window.pickreach.cloudStamp(c[0]) === stamp"
            " && window.pickreach.state.status && window.pickreach.state.status.camera; }",
            arg=[cfg.meshcat.cloud_path, drawn])
        page.locator("#meshcat-pane").scroll_into_view_if_needed()
        screen = page.evaluate(SCREEN_POINT_JS, [cfg.meshcat.cloud_path,
                                                 frame.cloud.xyz[v0, u0].astype(float).tolist()])
        assert screen["d"] < 1e-6 and screen["inside"], screen

        with page.expect_request("**/api/click") as sent:
            page.keyboard.down("Shift")
            page.mouse.click(screen["x"], screen["y"])
            page.keyboard.up("Shift")
        click = sent.value.post_data_json
        assert click["stamp"] == drawn
        assert (math.floor(click["u"] + 0.5), math.floor(click["v"] + 0.5)) == (u0, v0)
        result = page.locator("#pick-result")
        for _ in range(200):  # the selector takes the click at its next update
            if result.get_attribute("data-state") in ("accepted", "rejected", "error"):
                break
            step(0.02)
            page.wait_for_timeout(20)
        expect(result).to_contain_text("Accepted")
        expect(result).to_contain_text(f"stamp {drawn:.3f} s")
        expect(result).to_contain_text(f"pixel ({u0}, {v0})")
        assert server.internal_errors == 0
    assert page.errors == []


# ---- another web site in the same browser ----------------------------------------------------

# A page of another origin that tries every way a browser lets it send the click: fetch in
# no-cors mode with a Blob body (no Content-Type) with and without the (leaked) token, a text
# body, a CORS JSON request (needs a preflight), a sandboxed frame (Origin: null) and a form.
EVIL_PAGE = """<!DOCTYPE html><html><body><iframe name="sink"></iframe><script>
const target = TARGET, token = TOKEN, click = CLICK;
const results = {};
async function attempt(name, url, init) {
  try { const r = await fetch(url, init); results[name] = `${r.type} ${r.status}`; }
  catch (e) { results[name] = `blocked: ${e.message}`; }
}
(async () => {
  const withToken = `${target}/api/click?token=${token}`;
  await attempt("no-cors blob, token", withToken,
                {method: "POST", mode: "no-cors", body: new Blob([click])});
  await attempt("no-cors blob", `${target}/api/click`,
                {method: "POST", mode: "no-cors", body: new Blob([click])});
  await attempt("no-cors text, token", withToken, {method: "POST", mode: "no-cors", body: click});
  await attempt("cors json, token", withToken, {method: "POST", body: click,
                headers: {"Content-Type": "application/json", "X-Pickreach-Token": token}});
  await new Promise((resolve) => {
    window.addEventListener("message", (e) => { results["sandboxed frame, token"] = e.data;
                                                resolve(); });
    const frame = document.createElement("iframe");
    frame.sandbox = "allow-scripts";
    frame.srcdoc = "<script>fetch(" + JSON.stringify(withToken) + ", {method: 'POST', "
      + "mode: 'no-cors', body: new Blob([" + JSON.stringify(click) + "])}).then("
      + "(r) => parent.postMessage(r.type + ' ' + r.status, '*'), "
      + "(e) => parent.postMessage('blocked: ' + e.message, '*'));<\\/script>";
    document.body.appendChild(frame);
  });
  await new Promise((resolve) => {
    const sink = document.querySelector("iframe[name=sink]");
    sink.addEventListener("load", () => { results["form, token"] = "submitted"; resolve(); },
                          {once: true});
    const form = document.createElement("form");
    form.method = "POST"; form.action = withToken; form.enctype = "text/plain";
    form.target = "sink";
    const input = document.createElement("input");
    input.name = click.slice(0, -1) + ', "x": "'; input.value = '"}';
    form.appendChild(input); document.body.appendChild(form); form.submit();
  });
  window.done = results;
})();
</script></body></html>"""


@pytest.fixture
def evil_site():
    """Another origin (127.0.0.1, another port): an http.server that serves one page."""
    import http.server
    import threading

    pages: dict[str, bytes] = {}

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (http.server's name)
            body = pages.get(self.path.split("?")[0], b"not here")
            self.send_response(200 if self.path.split("?")[0] in pages else 404)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield pages, f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


@pytest.mark.timeout(120)
def test_browser_a_page_of_another_origin_cannot_move_the_arm(server, sim, evil_site, page):
    """Even with the token leaked to it, nothing another site's page can send is a click."""
    pages, evil = evil_site
    sim.step(2)
    click = json.dumps({"u": 40, "v": 20, "stamp": sim.time})
    pages["/"] = (EVIL_PAGE.replace("TARGET", json.dumps(f"http://127.0.0.1:{server.port}"))
                  .replace("TOKEN", json.dumps(server.token))
                  .replace("CLICK", json.dumps(click))).encode()
    page.goto(evil + "/")
    page.wait_for_function("() => window.done !== undefined")
    results = page.evaluate("() => window.done")
    print("the other site's requests:", results)
    assert len(results) == 6 and results["cors json, token"].startswith("blocked")
    expected = {"origin": 4, "token": 1}  # the preflight of the CORS request: 405, no POST
    deadline = time.monotonic() + 20
    while server.refusals != expected and time.monotonic() < deadline:
        sim.step()
    assert server.refusals == expected
    sim.step(3)
    assert sim.consumer.handled == [] and len(server._queue) == 0
    assert request(server, "GET", "/api/status").json()["last_pick_seq"] == 0

    # The page itself, opened without its token, says so instead of failing silently.
    page.goto(server.base_url)
    from playwright.sync_api import expect
    expect(page.locator("#connection")).to_contain_text("needs the run's token")
    assert page.locator("#connection").get_attribute("data-state") == "refused"


@pytest.mark.timeout(120)
def test_browser_a_rebound_name_gets_neither_the_page_nor_the_api(server, sim, browser):
    """DNS rebinding: evil.example resolves to 127.0.0.1 (Chromium's resolver rules), so the
    browser sends Host: evil.example:PORT to this server."""
    sim.step()
    chromium = browser.browser_type.launch(executable_path=CHROMIUM, args=[
        *CHROMIUM_ARGS, "--host-resolver-rules=MAP evil.example 127.0.0.1"])
    try:
        tab = chromium.new_page()
        for path in ("/", f"/?token={server.token}", f"/api/status?token={server.token}",
                     f"/api/frame?token={server.token}"):
            response = tab.goto(f"http://evil.example:{server.port}{path}")
            assert response.status == 403, path
            assert "Host 'evil.example:" in response.json()["error"]
    finally:
        chromium.close()
    refusals = server.refusals  # the four, and the browser's favicon requests
    assert set(refusals) == {"host"} and refusals["host"] >= 4, refusals


# ---- the operator's page on the running example --------------------------------------------

ROOT = Path(__file__).resolve().parent.parent
SCREENSHOT_DIR = ROOT / "build" / "test-output"


class RunningExample:
    """python -m examples.hmi_reach as a child process, small images, any free port."""

    def __init__(self) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            # At 0.3x real time (the rate this machine ran the page at before the real-time
            # mode): a test that holds the page's image still for some wall seconds still
            # finds its cloud among the selector.history (5 s) of clouds kept.
            [sys.executable, "-m", "examples.hmi_reach", "--port", "0", "--resolution",
             "640x360", "--duration", "300", "--realtime-rate", "0.3"], cwd=ROOT, env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if line.startswith("Pick page:"):
                self.url = line.split()[-1]
                break
        else:
            raise AssertionError("the example exited early:\n" + "\n".join(self.lines))
        # Keep reading its output so that a full pipe never stalls it.
        self._reader = threading.Thread(target=lambda: self.lines.extend(
            line.rstrip() for line in self.proc.stdout), daemon=True)
        self._reader.start()
        self.token = urllib.parse.parse_qs(urllib.parse.urlsplit(self.url).query)["token"][0]

    def wait_for_frame(self) -> None:
        """Until /api/frame has a frame (each try waits on the server's long poll)."""
        parts = urllib.parse.urlsplit(self.url)
        for _ in range(600):
            connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
            try:
                connection.request("GET", "/api/frame?after=-1", headers={
                    TOKEN_HEADER: self.token})
                if connection.getresponse().status == 200:
                    return
            finally:
                connection.close()
            assert self.proc.poll() is None, "\n".join(self.lines)
        raise AssertionError("no frame reached the page")

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=10)
        return "\n".join(self.lines)


def sim_time_reached(page, t: float) -> None:
    """Wait (on the page's own status polls) until the simulation is at t s."""
    page.wait_for_function("(t) => window.pickreach.state.status.sim_time >= t", arg=t,
                           timeout=60_000)


def mouse_at_pixel(page, u: float, v: float, size: tuple[int, int]) -> tuple[float, float]:
    """The screen point over the centre of image pixel (u, v) of the cloud image."""
    box = page.locator("#cloud").bounding_box()
    return (box["x"] + (u + 0.5) * box["width"] / size[0],
            box["y"] + (v + 0.5) * box["height"] / size[1])


@pytest.mark.timeout(240)
def test_browser_on_the_running_example_hover_preview_execute_and_a_screenshot(browser):
    """On the real example at 1280x720: the hover readout gives the point that a click on that
    pixel then picks (within 1 mm, camera frame and pelvis); a previewed click shows its
    target and is not sent; Esc drops it and the goal stays; Enter sends it and the arm moves;
    accepted and rejected picks get their own markers; a screenshot is saved."""
    from playwright.sync_api import expect
    from pydrake.math import RigidTransform, RotationMatrix

    from diagram.cameras import project_to_pixel
    from diagram.ground_truth import visible_surface_point
    from diagram.types import CameraIntrinsics

    app = RunningExample()
    app.wait_for_frame()
    t_start = time.monotonic()
    page = new_tab(browser, 1280, 720, 60_000)
    errors = page.errors
    clicks: list[dict] = []
    previews: list[dict] = []
    page.on("request", lambda r: (previews if (r.post_data_json or {}).get("preview")
                                  else clicks).append(r.post_data_json)
            if r.url.endswith("/api/click") else None)
    page.on("response", lambda r: errors.append(f"{r.status} {r.url}") if r.status >= 400
            else None)
    try:
        page.goto(app.url)
        page.wait_for_function(
            "() => { const s = window.pickreach.state; return s.displayedStamp !== null"
            " && s.displayedPose && s.status && s.status.camera && s.status.arm; }")
        camera = page.evaluate("() => window.pickreach.state.status.camera")
        size = (camera["width"], camera["height"])
        pose = np.array(page.evaluate("() => window.pickreach.state.displayedPose")).reshape(3, 4)
        X_WC = RigidTransform(RotationMatrix(pose[:, :3]), pose[:, 3])
        k = CameraIntrinsics(width=camera["width"], height=camera["height"], fx=camera["fx"],
                             fy=camera["fy"], cx=camera["cx"], cy=camera["cy"])

        def pixel_of(target: str) -> tuple[int, int]:
            u, v, _ = project_to_pixel(
                X_WC, visible_surface_point(target, X_WC.translation()), k)
            return math.floor(u + 0.5), math.floor(v + 0.5)

        u0, v0 = pixel_of("shifter_handle")

        # Hold the image still: the page's next frame request answers "no newer frame".
        page.route("**/api/frame?*", lambda route: route.fulfill(status=204, headers={
            "X-Stamp": urllib.parse.parse_qs(urllib.parse.urlsplit(route.request.url).query)[
                "after"][0]}))
        held: list[float] = []
        for _ in range(2):  # the request already on its way may still bring a new frame
            page.wait_for_event("requestfinished", lambda r: "/api/frame?" in r.url)
            held.append(page.evaluate("() => window.pickreach.state.displayedStamp"))
        stamp = held[-1]

        x, y = mouse_at_pixel(page, u0, v0, size)
        page.mouse.move(x, y)
        page.wait_for_function(
            "([u, v, s]) => { const h = window.pickreach.state.hover;"
            " return h && h.pixel && h.pixel[0] === u && h.pixel[1] === v && h.stamp === s; }",
            arg=[u0, v0, stamp])
        hover = page.evaluate("() => window.pickreach.state.hover")
        assert hover["available"] and hover["accepted"] and hover["stereo_here"], hover
        readout = page.locator("#hover-readout")
        expect(readout).to_have_attribute("data-state", "point")
        expect(readout).to_contain_text("left_camera_optical_frame: (")
        expect(readout).to_contain_text("pelvis: (")
        expect(page.locator("#magnifier")).to_be_visible()
        print("hover:", hover["pixel"], hover["point"], hover["point_pelvis"],
              hover["uncertainty"], hover["support"])

        # Preview, then Esc: nothing is sent and the goal stays.
        goal_seq = page.evaluate("() => window.pickreach.state.status.arm.goal_seq")
        page.mouse.click(x, y)
        panel = page.locator("#preview-panel")
        expect(panel).to_have_attribute("data-state", "preview")
        expect(page.locator("#preview-text")).to_contain_text("pre-grasp 80.0 mm out")
        page.keyboard.press("Escape")
        expect(panel).to_have_attribute("data-state", "none")
        t_esc = page.evaluate("() => window.pickreach.state.status.sim_time")
        sim_time_reached(page, t_esc + 0.5)  # 25 selector periods, 10 chunks of the loop
        assert page.evaluate("() => window.pickreach.state.status.arm.goal_seq") == goal_seq
        assert clicks == []

        # Preview, then Enter: the click is sent, picks the hovered point, the arm moves.
        page.mouse.click(x, y)
        expect(panel).to_have_attribute("data-state", "preview")
        # Execute waits for the selector's resolution of the preview and the reach's verdict.
        expect(page.locator("#execute-button")).to_be_enabled(timeout=60_000)
        expect(page.locator("#preview-text")).to_contain_text("the reach would take it")
        assert previews and all(p["preview"] for p in previews)
        with page.expect_response(lambda r: r.url.endswith("/api/click")
                                  and not (r.request.post_data_json or {}).get("preview")
                                  ) as answer:
            page.keyboard.press("Enter")
        result = answer.value.json()
        assert clicks == [{"u": pytest.approx(u0, abs=0.05), "v": pytest.approx(v0, abs=0.05),
                           "stamp": stamp, "mode": "point"}]
        assert result["accepted"], result
        gap_camera = np.linalg.norm(np.subtract(result["point"]["xyz"], hover["point"]))
        page.wait_for_function("(n) => window.pickreach.state.status.arm.goal_seq > n",
                               arg=goal_seq)
        status = page.evaluate("() => window.pickreach.state.status")
        gap_pelvis = np.linalg.norm(np.subtract(status["goal"], hover["point_pelvis"]))
        print(f"hover vs click: {gap_camera * 1000:.4f} mm in the camera frame, "
              f"{gap_pelvis * 1000:.4f} mm in pelvis")
        assert gap_camera < 1e-3 and gap_pelvis < 1e-3
        error0 = status["hand_error"]
        page.wait_for_function(  # in simulated time: the error falls by 2 cm
            "(e) => window.pickreach.state.status.hand_error < e - 0.02", arg=error0)
        expect(page.locator("#arm-state")).to_have_text(re.compile("reaching|arrived"))
        expect(page.locator("#arm-goal")).to_contain_text("pelvis:")
        expect(page.locator("#arm-goal")).to_contain_text("left_camera_optical_frame:")
        expect(page.locator("#arm-goal")).to_contain_text("s since the goal")
        expect(page.locator("#rates")).to_have_text(re.compile(r"stereo \d+\.\d Hz"))

        # Beside the image's unmatched left border: "no stereo here" on hover, and a click
        # there is rejected: an orange cross.
        red = mouse_at_pixel(page, 2, size[1] // 2, size)
        page.mouse.move(*red)
        expect(readout).to_have_attribute("data-state", "nostereo")
        expect(readout).to_contain_text("no stereo here")
        page.locator("#preview-toggle").uncheck()
        with page.expect_response("**/api/click") as answer:
            page.mouse.click(*red)
        assert answer.value.json()["accepted"] is False
        marks = page.evaluate("() => window.pickreach.state.marks")
        assert [m["accepted"] for m in marks] == [True, False]
        page.locator("#preview-toggle").check()

        # The screenshot: hover readout and magnifier over the pick, a new target previewed.
        page.unroute("**/api/frame?*")
        page.wait_for_function("(s) => window.pickreach.state.displayedStamp > s", arg=stamp)
        page.mouse.click(*mouse_at_pixel(page, *pixel_of("steering_wheel_hub"), size))
        rim = pixel_of("steering_wheel")
        page.mouse.move(*mouse_at_pixel(page, rim[0], rim[1], size))
        page.wait_for_function("() => window.pickreach.state.hover && "
                               "window.pickreach.state.preview.probe")
        sway = page.evaluate("""(s) => { const v = window.pickreach.state.views;
            const held = v.get(s), now = window.pickreach.state.displayedPose;
            return [0, 1, 2].map((r) => Math.abs(held[4 * r + 3] - now[4 * r + 3])); }""", stamp)
        print(f"the camera moved {max(sway) * 1000:.2f} mm since the pick's frame; markers shown:",
              page.evaluate("() => window.pickreach.state.shownMarks"))
        SCREENSHOT_DIR.mkdir(parents=True, exist_ok=True)
        shot = SCREENSHOT_DIR / "pick_page_1280x720.png"
        page.screenshot(path=str(shot))
        print(f"screenshot: {shot}; the page's part took {time.monotonic() - t_start:.1f} s")
        assert page.evaluate("() => document.documentElement.scrollWidth") <= 1280
        for selector in ("#cloud", "#hover-readout", "#preview-panel", "#arm-headline",
                         "#error-plot", "#stop-button"):
            box = page.locator(selector).bounding_box()
            assert box["y"] + box["height"] <= 720, selector
        assert errors == []
    finally:
        page.context.close()
        output = app.stop()
    assert "Traceback" not in output, output[-3000:]


def test_the_loops_rates_are_frames_and_simulated_seconds_per_wall_second():
    from examples.hmi_reach import RATE_WINDOW, PagePublisher

    publisher = PagePublisher(built=None, server=None)  # type: ignore[arg-type]
    rates = publisher.rates(0.0, wall=100.0)
    assert rates["stereo_hz"] is None and rates["realtime_factor"] is None
    for k in range(1, 21):  # 0.25 s of wall per chunk: 0.2 s simulated, a frame every other
        publisher._frames += k % 2
        rates = publisher.rates(0.2 * k, wall=100.0 + 0.25 * k)
    assert rates["realtime_factor"] == pytest.approx(0.8)
    assert rates["stereo_hz"] == pytest.approx(2.0, abs=0.25)
    assert RATE_WINDOW <= rates["window_s"] <= RATE_WINDOW + 0.25


def test_click_queue_wait_received_returns_once_a_click_is_in_and_not_before():
    """The consumer's wait: True at once for a click already received, True when another
    thread puts one while it waits, False when none comes within the timeout (0 s here)."""
    queue = ClickQueue()
    assert queue.wait_received(0, 0.0) is False
    click = Click(u=1.0, v=2.0, image_stamp=0.1, source="test")
    queue.put(click)
    assert queue.wait_received(0, 0.0) is True
    assert queue.wait_received(1, 0.0) is False
    woke = []
    waiter = threading.Thread(target=lambda: woke.append(queue.wait_received(1, 30.0)))
    waiter.start()
    queue.put(click)           # wakes the waiter (or it finds the click when it starts)
    waiter.join(30.0)
    assert woke == [True] and queue.received == 2


@pytest.mark.timeout(120)
def test_browser_says_the_simulation_stopped_then_that_pickreach_was_restarted(queue, consumer,
                                                                                page):
    """The simulation dies: the page says why, and keeps saying it (not "unreachable") once
    the server is gone; a new run on the same port (a new token) is "restarted", not "wrong
    token"."""
    from playwright.sync_api import expect

    server = PickServer(click_queue=queue, port=0, click_timeout=30.0).start()
    wait_until_serving(server)
    sim = StereoSim(server, queue, consumer)
    sim.step(3)
    open_page(page, server.url, preview=False)
    page.wait_for_function("() => window.pickreach.state.status !== null")
    connection = page.locator("#connection")
    expect(connection).to_have_text("connected")
    server.publish_stopped("the simulation stopped at t=0.30 s: RuntimeError: injected")
    expect(connection).to_have_attribute("data-state", "stopped")
    expect(connection).to_have_text(re.compile("the simulation stopped at t=0.30 s"))
    port = server.port
    server.stop()
    page.wait_for_function("() => window.pickreach.state.statusFailures > 1")
    expect(connection).to_have_attribute("data-state", "stopped")
    expect(connection).to_contain_text("RuntimeError: injected")
    restarted = PickServer(click_queue=ClickQueue(), port=port, click_timeout=1.0).start()
    try:
        expect(connection).to_have_attribute("data-state", "restarted")
        expect(connection).to_have_text("pickreach was restarted: open the new URL printed in "
                                        "the terminal")
    finally:
        restarted.stop()
    assert not [e for e in page.errors if "403" not in e and "Failed to load" not in e
                and "ERR_CONNECTION_REFUSED" not in e], page.errors


def test_browser_on_the_running_example_wheel_preview_refused_preview_and_refused_goal(
        browser, tmp_path):
    """The real example at 1280x720, wheel mode: the preview is the fitted grasp with the
    reach's verdict, and Execute sends it; a target the reach would refuse previews with
    Execute off and the reason; executed anyway (no preview), the pick is accepted and its
    goal refused: a vermillion ring and the reach's reason."""
    from playwright.sync_api import expect
    from pydrake.math import RigidTransform, RotationMatrix

    from benchmarks.bench_collision import TARGETS
    from diagram.cameras import project_to_pixel
    from diagram.ground_truth import visible_surface_point
    from diagram.types import CameraIntrinsics

    app = RunningExample()
    app.wait_for_frame()
    page = new_tab(browser, 1280, 720, 90_000)
    try:
        page.goto(app.url)
        page.wait_for_function(
            "() => { const s = window.pickreach.state; return s.displayedStamp !== null"
            " && s.displayedPose && s.status && s.status.camera && s.status.arm; }")
        camera = page.evaluate("() => window.pickreach.state.status.camera")
        size = (camera["width"], camera["height"])
        k = CameraIntrinsics(width=camera["width"], height=camera["height"], fx=camera["fx"],
                             fy=camera["fy"], cx=camera["cx"], cy=camera["cy"])

        def pixel_of(p_W) -> tuple[float, float]:
            pose = np.array(page.evaluate("() => window.pickreach.state.displayedPose")
                            ).reshape(3, 4)
            X_WC = RigidTransform(RotationMatrix(pose[:, :3]), pose[:, 3])
            if isinstance(p_W, str):
                p_W = visible_surface_point(p_W, X_WC.translation())
            u, v, _ = project_to_pixel(X_WC, p_W, k)
            return mouse_at_pixel(page, u, v, size)

        panel, text = page.locator("#preview-panel"), page.locator("#preview-text")
        execute = page.locator("#execute-button")
        page.keyboard.press("2")                                  # wheel mode
        page.mouse.click(*pixel_of("steering_wheel"))
        expect(panel).to_have_attribute("data-state", "preview")
        expect(text).to_contain_text("torus fit: the grasp point")
        expect(text).to_contain_text("the reach would take it")
        expect(execute).to_be_enabled()
        page.screenshot(path=str(tmp_path / "wheel_preview.png"))
        resolved = page.evaluate("() => window.pickreach.state.preview.resolved")
        with page.expect_response(lambda r: r.url.endswith("/api/click")
                                  and not (r.request.post_data_json or {}).get("preview")
                                  ) as answer:
            page.keyboard.press("Enter")
        result = answer.value.json()
        assert result["accepted"] and result["fit"]["shape"] == "torus", result
        np.testing.assert_allclose(result["point"]["xyz"], resolved["point"]["xyz"], atol=1e-9)
        expect(page.locator("#pick-result")).to_contain_text("Wheel (torus) grasp")
        page.wait_for_function("() => { const s = window.pickreach.state.status;"
                               " return s.hand && s.hand.state === 'grasped'; }",
                               timeout=180_000)

        p, _ = TARGETS["dashboard behind the rim, low (rim, column)"]
        page.keyboard.press("1")                                  # point mode
        page.mouse.click(*pixel_of(p))
        expect(text).to_contain_text("Execute is off: the reach would refuse it before moving")
        expect(panel).to_have_attribute("data-verdict", "refused")
        expect(execute).to_be_disabled()
        page.screenshot(path=str(tmp_path / "refused_preview.png"))
        page.keyboard.press("Enter")                              # does nothing
        page.keyboard.press("Escape")
        page.locator("#preview-toggle").uncheck()
        with page.expect_response("**/api/click") as answer:
            page.mouse.click(*pixel_of(p))
        refused = answer.value.json()
        assert refused["accepted"], refused
        expect(page.locator("#pick-result")).to_contain_text(
            f"Pick #{refused['seq']} accepted, but the reach refused its goal")
        page.wait_for_function("(n) => window.pickreach.state.marks.some("
                               "(m) => m.seq === n && m.goalRefused)", arg=refused["seq"])
        page.screenshot(path=str(tmp_path / "refused_goal.png"))
        errors = [e for e in page.errors if "net::" not in e]
        assert not errors, errors
    finally:
        page.context.close()
        output = app.stop()
    assert f"goal #{refused['seq']} refused" in output, output[-3000:]
    assert "Traceback" not in output, output[-3000:]
