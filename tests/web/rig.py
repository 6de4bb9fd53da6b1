"""The pick page's test rig: a synthetic stereo head, the test consumer that plays the
selector, a real Drake Simulator that publishes as the PagePublisher does, HTTP helpers,
the browser (Debian's Chromium through Playwright) and the running example as a process."""

from __future__ import annotations

import collections
import http.client
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus
from pydrake.systems.primitives import ConstantVectorSource, ZeroOrderHold

from diagram.click_queue import ClickQueue
from diagram.pick_server import (
    TOKEN_HEADER,
    PickServer,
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


@dataclass(frozen=True)
class _Kept:
    cloud: OrganizedCloud

    @property
    def stamp(self) -> float:
        return self.cloud.header.stamp


@dataclass(frozen=True)
class KeptClouds:
    """The interface of the selector's kept clouds that the probe reads: ``clouds`` (each with
    a ``stamp``) and ``find(stamp)``."""

    items: tuple

    @property
    def clouds(self) -> tuple:
        return tuple(_Kept(c) for c in self.items)

    def find(self, stamp: float, restored: dict | None = None) -> OrganizedCloud | None:
        best = min(self.items, key=lambda c: abs(c.header.stamp - stamp), default=None)
        return best if best is not None and abs(best.header.stamp - stamp) <= 1e-3 else None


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

    def kept(self) -> KeptClouds:
        """The clouds it keeps as an immutable snapshot, as the selector hands its history."""
        return KeptClouds(tuple(self.clouds.values()))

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
            self.server.publish_frame(cloud_image(cloud), t, left_image(cloud),
                                      clouds=self.consumer.kept(),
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
    """Send raw bytes and read one HTTP answer (status 0: closed without one). No half-close:
    Tornado takes a client's EOF for the end of the connection and drops its answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        try:
            sock.sendall(data)
        except OSError:   # the server closed it already (broken pipe, reset)
            pass
        response = http.client.HTTPResponse(sock, method=method)
        try:
            response.begin()
        except (http.client.RemoteDisconnected, ConnectionResetError):
            return Reply(0, {}, b"")   # closed without an answer (Tornado's parser, a limit)
        return Reply(response.status, {k.lower(): v for k, v in response.getheaders()},
                     response.read())


def assert_refused(reply: Reply, method: str = "GET") -> None:
    """Refused, never served: our handlers answer a 4xx JSON error; what Tornado's HTTP parser
    cannot read (a broken request line or framing, headers over max_header_size) it answers
    with a bare 400 or by closing the connection (status 0 here), before any handler runs."""
    if reply.status == 0 or (reply.status == 400 and "content-type" not in reply.headers):
        assert reply.body == b""
        return
    assert 400 <= reply.status < 500, (reply.status, reply.body[:200])
    assert reply.headers.get("content-type") == "application/json"
    if method != "HEAD":
        message = json.loads(reply.body)["error"]
        assert isinstance(message, str) and message


def assert_json_error(reply: Reply, *statuses: int, mentions: str = "") -> str:
    assert reply.status in (statuses or range(400, 500)), (reply.status, reply.body)
    assert reply.headers["content-type"] == "application/json"
    message = reply.json()["error"]
    assert isinstance(message, str) and message
    assert mentions.lower() in message.lower(), message
    return message

# ---- the page in a real browser ------------------------------------------------------------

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
    # Poll conditions every 100 ms, not on animation frames: the page's 3-D view gates
    # requestAnimationFrame to 2 frames a second (view3d.js), and Playwright's default rAF
    # polling then lost most turns to Meshcat's own render loop: a hover that had arrived was
    # still unseen after 60 s in 3 of 4 runs of the running example's test.
    wait_for_function = tab.wait_for_function
    tab.wait_for_function = lambda expression, *, polling=100, **kw: wait_for_function(
        expression, polling=polling, **kw)
    return tab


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


# ---- the operator's page on the running example --------------------------------------------

ROOT = Path(__file__).resolve().parent.parent.parent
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


