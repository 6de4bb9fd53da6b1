"""Recordings (issue 26): MCAP files read back with the mcap package and decoded with the
schemas they carry, the live Foxglove server over a real WebSocket, repick to the bit, Ctrl-C."""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram
from diagram.config import Config
from diagram.systems.recorder import TOPICS
from diagram.systems.recording_reader import Recording
from diagram.types import Click
from examples import repick, scripted_reach

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"width": 320, "height": 176}
SUBPROTOCOL = "foxglove.sdk.v1"


def _stamp(ts) -> float:
    return ts.seconds + ts.nanos * 1e-9


@pytest.fixture(scope="module")
def scripted(tmp_path_factory):
    """A short scripted_reach run with --report: a pixel that stereo cannot match (rejected),
    then the shifter handle (accepted, reached)."""
    out = tmp_path_factory.mktemp("scripted")
    report_path = out / "report.json"
    status = scripted_reach.main([
        "--pick", "1", "1", "--at", "0.35", "--target", "shifter_handle", "--first-at", "0.5",
        "--timeout", "2.0", "--settle", "0.2", "--resolution", "320x176", "--no-progress",
        "--report", str(report_path)])
    assert status == 0
    report = json.loads(report_path.read_text())
    return report, Recording(out / "run.mcap")


def test_scripted_reach_with_report_writes_run_mcap_with_every_channel(scripted):
    report, rec = scripted
    channels = rec.channels()
    assert set(channels) == set(TOPICS)
    for topic, (encoding, schema, schema_encoding, _) in channels.items():
        assert (encoding, schema_encoding) in (("protobuf", "protobuf"), ("json", "jsonschema")), \
            topic
        assert schema, topic
    assert channels["/stereo/points"][1] == "foxglove.PointCloud"
    assert channels["/tf"][1] == "foxglove.FrameTransforms"
    assert rec.run_config()["stereo"]["width"] == 320
    assert report["run"]["config"]["recording"]["path"] == str(Path(rec.path))


def test_one_image_and_cloud_per_stereo_frame_at_the_frames_stamps(scripted):
    report, rec = scripted
    by_topic: dict[str, list[float]] = {}
    for m in rec.messages(["/stereo/left", "/stereo/cloud_image", "/stereo/points",
                           "/stereo/disparity", "/stereo/calibration"]):
        assert m.t == pytest.approx(_stamp(m.value.timestamp), abs=1e-9)   # log time = stamp
        by_topic.setdefault(m.topic, []).append(_stamp(m.value.timestamp))
    stamps = by_topic["/stereo/points"]
    # Every frame captured at 10 Hz, once, in order, up to the one published last.
    assert stamps == pytest.approx([k / 10 for k in range(len(stamps))], abs=1e-9)
    assert len(stamps) >= int(report["run"]["sim_seconds"] * 10) - 1
    for topic, got in by_topic.items():
        assert got == stamps, topic


def test_tf_at_its_rate_with_monotonic_stamps(scripted):
    report, rec = scripted
    times, frames = [], set()
    for m in rec.messages(["/tf"]):
        stamps = [_stamp(tf.timestamp) for tf in m.value.transforms]
        assert stamps == pytest.approx([m.t] * len(stamps), abs=1e-9)
        times.append(m.t)
        frames |= {(tf.parent_frame_id, tf.child_frame_id) for tf in m.value.transforms}
    assert np.all(np.diff(times) > 0)
    assert np.diff(times) == pytest.approx(np.full(len(times) - 1, 0.05), abs=1e-9)   # 20 Hz
    assert ("head", "left_camera_optical_frame") in frames and ("pelvis", "r_palm") in frames


def test_one_pick_message_per_selector_outcome_with_the_reports_seq_and_reason(scripted):
    report, rec = scripted
    picks = [m.value for m in rec.messages(["/picks"])]
    assert [p["seq"] for p in picks] == list(range(1, len(report["picks"]) + 1))
    assert [p["accepted"] for p in picks] == [False, True]
    for p, r in zip(picks, report["picks"], strict=True):
        assert p["reason"] == r["reason"]
        assert p["image_stamp"] == r["image_stamp"]
        assert (p["point"] or {}).get("xyz") == (r["point"] or {}).get("xyz")
    assert picks[0]["reason"]
    points = [m.value for m in rec.messages(["/picks/point"])]
    assert len(points) == 1
    assert [points[0].point.x, points[0].point.y, points[0].point.z] == \
        report["picks"][1]["point"]["xyz"]


def test_goal_equals_the_reports_goal_pelvis(scripted):
    report, rec = scripted
    goal = report["picks"][1]["goal_pelvis"]
    poses = [m.value for m in rec.messages(["/goal"])]
    assert poses and all(p.frame_id == "pelvis" for p in poses)
    last = poses[-1].pose.position
    assert [last.x, last.y, last.z] == goal
    status = [m.value for m in rec.messages(["/reach/status"])][-1]
    assert status["goal_pelvis"] == goal and status["active_seq"] == 2


def test_repick_on_the_recorded_cloud_gives_the_live_point_to_the_bit(scripted, capsys):
    report, rec = scripted
    live = [m.value for m in rec.messages(["/picks"])][1]
    result = repick.repick(rec.path, live["image_stamp"], *live["pixel"])
    assert result.accepted
    assert result.point.point.tolist() == report["picks"][1]["point"]["xyz"]
    assert result.support == live["support"] and result.uncertainty == live["uncertainty"]
    assert result.normal.tolist() == live["normal"]
    status = repick.main([rec.path, "--stamp", repr(live["image_stamp"]), "--pixel",
                          *(repr(x) for x in live["pixel"])])
    assert status == 0 and "accepted" in capsys.readouterr().out
    with pytest.raises(ValueError, match="no cloud stamped 99.0000 s"):
        repick.repick(rec.path, 99.0, 10, 10)


def _expected_points(cloud, budget: int) -> np.ndarray:
    """The valid points of every n-th pixel, n the smallest stride within the budget."""
    n = 1
    while math.ceil(cloud.width / n) * math.ceil(cloud.height / n) > budget:
        n += 1
    xyz = cloud.xyz[::n, ::n].reshape(-1, 3)
    rgb = cloud.rgb[::n, ::n].reshape(-1, 3)
    keep = np.isfinite(xyz[:, 2])
    return xyz[keep], rgb[keep]


def test_recorded_clouds_are_the_organized_clouds_valid_points_within_the_budget(tmp_path):
    budget = 3000
    cfg = Config(with_reach=False).with_overrides(
        stereo=SMALL, meshcat={"enabled": False},
        recording={"path": str(tmp_path / "r.mcap"), "cloud_max_points": budget})
    built = build_diagram(cfg, pipelined_stereo=True)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    stereo = built.systems["stereo"]
    frames = {}
    for k in range(1, 61):                  # every poll tick, so no published frame is missed
        sim.AdvanceTo(0.01 * k)
        frame = stereo.frame(stereo.GetMyContextFromRoot(context))
        frames[frame.cloud.header.stamp] = frame
    built.systems["recorder"].close()
    built.close()
    rec = Recording(tmp_path / "r.mcap")
    clouds = list(rec.messages(["/stereo/points"]))
    assert [_stamp(m.value.timestamp) for m in clouds] == sorted(frames)
    fields = [(f.name, f.offset) for f in clouds[0].value.fields]
    dtype = np.dtype({"names": [n for n, _ in fields], "offsets": [o for _, o in fields],
                      "formats": ["<f4"] * 3 + ["u1"] * 4,
                      "itemsize": clouds[0].value.point_stride})
    for m, stamp in zip(clouds, sorted(frames), strict=True):
        assert m.value.frame_id == "left_camera_optical_frame"
        points = np.frombuffer(m.value.data, dtype)
        xyz, rgb = _expected_points(frames[stamp].cloud, budget)
        assert 0 < len(points) <= budget
        np.testing.assert_array_equal(np.stack([points[c] for c in "xyz"], axis=1), xyz)
        np.testing.assert_array_equal(np.stack([points[c] for c in ("red", "green", "blue")],
                                               axis=1), rgb)
    # The disparity map is the cloud's own; the left image is the camera's (JPEG: close).
    for m in rec.messages(["/stereo/disparity"]):
        frame = frames[_stamp(m.value.timestamp)]
        d = np.frombuffer(m.value.data, "<f4").reshape(m.value.height, m.value.width)
        np.testing.assert_array_equal(d, frame.cloud.disparity)
        rebuilt = rec.cloud(frame.cloud.header.stamp)
        np.testing.assert_array_equal(rebuilt.xyz, frame.cloud.xyz)
    for m in rec.messages(["/stereo/left"]):
        frame = frames[_stamp(m.value.timestamp)]
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(m.value.data, np.uint8),
                                        cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert m.value.format == "jpeg"
        assert cv2.PSNR(rgb, np.ascontiguousarray(frame.left_rgba[..., :3])) > 30


class _Client:
    """A WebSocket client (Tornado) speaking the Foxglove SDK's subprotocol, in its own thread:
    JSON text frames (serverInfo, advertise) and binary message data frames."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.text: queue.Queue = queue.Queue()
        self.binary: queue.Queue = queue.Queue()
        self.protocol = None
        self._loop = None
        self._conn = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self._ready.wait(30), "the client did not connect"

    def _run(self) -> None:
        import asyncio

        from tornado.websocket import websocket_connect

        async def main():
            self._loop = asyncio.get_running_loop()
            self._conn = await websocket_connect(self.url, subprotocols=[SUBPROTOCOL])
            self.protocol = self._conn.selected_subprotocol
            self._ready.set()
            while True:
                data = await self._conn.read_message()
                if data is None:
                    return
                (self.binary if isinstance(data, bytes) else self.text).put(data)

        asyncio.run(main())

    def send(self, obj: dict) -> None:
        self._loop.call_soon_threadsafe(self._conn.write_message, json.dumps(obj))

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._conn.close)
        self._thread.join(10)


def _listening_addresses(port: int) -> set[str]:
    """The local addresses of the sockets listening on ``port`` (/proc/net/tcp and tcp6)."""
    out = set()
    for name in ("tcp", "tcp6"):
        path = Path(f"/proc/net/{name}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:      # 0A: LISTEN
                out.add(address)
    return out


def test_live_server_advertises_the_channels_and_sends_messages_on_loopback_only():
    cfg = Config(with_reach=False).with_overrides(
        stereo=SMALL, meshcat={"enabled": False}, recording={"live": True, "port": 0})
    built = build_diagram(cfg, scheduled_clicks=[(1.5, Click(160, 100, 1.4, "script"))])
    recorder = built.systems["recorder"]
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()                        # the first publish starts the server
    client = None
    try:
        port = recorder.live_port
        assert port and recorder.live_url == f"ws://127.0.0.1:{port}"
        assert _listening_addresses(port) == {"0100007F"}           # 127.0.0.1, nothing else
        client = _Client(recorder.live_url)
        assert client.protocol == SUBPROTOCOL
        channels = {}
        while not set(TOPICS) - {"/picks/point", "/goal", "/goal/pregrasp", "/reach/status",
                                 "/hand/status", "/contact"} <= set(channels):
            message = json.loads(client.text.get(timeout=30))
            if message["op"] == "advertise":
                channels.update({c["topic"]: c for c in message["channels"]})
        assert channels["/stereo/points"]["schemaName"] == "foxglove.PointCloud"
        assert channels["/stereo/points"]["encoding"] == "protobuf"
        wanted = {"/tf": 1, "/stereo/points": 2, "/picks": 3}
        client.send({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": channels[topic]["id"]} for topic, sid in wanted.items()]})
        got: dict[int, list[int]] = {}
        t = 0.0
        while len(got) < len(wanted) and t < 5.0:      # step until each has arrived
            t += 0.1
            sim.AdvanceTo(t)
            try:
                while True:
                    data = client.binary.get(timeout=0.2)
                    op, sid, log_time = struct.unpack_from("<BIQ", data)
                    assert op == 1
                    got.setdefault(sid, []).append(log_time)
            except queue.Empty:
                pass
        assert set(got) == set(wanted.values())
        for times in got.values():
            assert all(0 <= ns <= round(t * 1e9) for ns in times)    # log time = simulated
            assert times == sorted(times)
    finally:
        if client is not None:
            client.close()
        recorder.close()
        built.close()


def test_a_recording_survives_ctrl_c(tmp_path):
    path = tmp_path / "interrupted.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "examples.scripted_reach", "--target", "shifter_handle",
         "--first-at", "0.3", "--duration", "60", "--resolution", "320x176", "--no-progress",
         "--record-mcap", str(path)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        for line in proc.stdout:                      # the first pick: the loop is running
            if "pick #1" in line:
                break
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, rest
    rec = Recording(path)
    assert set(rec.channels()) >= {"/stereo/points", "/tf", "/picks", "/reach/status"}
    picks = [m.value for m in rec.messages(["/picks"])]
    assert picks and picks[0]["seq"] == 1
    last = max(m.t for m in rec.messages(["/tf"]))
    assert 0.3 < last < 60


def test_committed_layout_shows_recorded_topics():
    layout = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    configs = layout["configById"]
    assert {k.split("!")[0] for k in configs} == {"3D", "Image", "Plot", "RawMessages"}
    three = configs["3D!pickreach"]
    assert set(three["topics"]) <= set(TOPICS) and "/stereo/points" in three["topics"]
    assert three["topics"]["/stereo/points"]["colorMode"] == "rgba-fields"
    images = {c["imageMode"]["imageTopic"] for k, c in configs.items() if k.startswith("Image")}
    assert images == {"/stereo/left", "/stereo/cloud_image"}
    paths = [p["value"] for k, c in configs.items() if k.startswith("Plot") for p in c["paths"]]
    assert "/reach/status.hand_error_norm" in paths and "/contact.hand_force" in paths
    assert all(p.split(".")[0] in TOPICS for p in paths)

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(
            node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(configs)
