"""Tornado's limits and the push: slow clients are closed at the header timeout with bounded
buffers, connections beyond the bound get 503, and the WebSocket sends each frame encoded once,
a frame of a kind only after the last was acknowledged (a slow viewer skips frames)."""

from __future__ import annotations

import asyncio
import json
import select
import socket
import struct

import numpy as np
import pytest
from tornado.httpclient import HTTPClientError, HTTPRequest
from tornado.websocket import websocket_connect

from diagram.pick_server import PickServer
from diagram.web_handlers import MAX_HEADER_BYTES
from tests.web.rig import assert_json_error, request, wait_until_serving


@pytest.mark.timeout(120)
def test_two_hundred_trickling_sockets_are_all_closed_at_the_header_timeout(queue):
    """Each socket sends a request line and then one header byte after another and never
    ends its headers: Tornado closes every one at the header timeout (those beyond the bound
    at once, with a 503; as the first are closed, more are let in), each holding at most
    max_header_size bytes meanwhile; the server answers others all along."""
    n = 200
    with PickServer(click_queue=queue, port=0, header_timeout=0.5, max_connections=64) as server:
        wait_until_serving(server)
        socks = [socket.create_connection(("127.0.0.1", server.port), timeout=10)
                 for _ in range(n)]
        closed: dict[socket.socket, bytes] = {}
        most_buffered = most_open = 0
        try:
            for sock in socks:
                sock.sendall(b"GET /api/status HTTP/1.1\r\nX-Trickle: ")
            while len(closed) < n:
                web = server._web
                conns = list(web.http._connections)
                most_open = max(most_open, len(conns))
                most_buffered = max(most_buffered, max(
                    (c.stream._read_buffer_size for c in conns if c.stream), default=0))
                for sock in select.select([s for s in socks if s not in closed], [], [],
                                          0.05)[0]:
                    try:
                        data = sock.recv(4096)
                    except ConnectionResetError:
                        data = b""
                    closed[sock] = closed.get(sock, b"") + data if data else closed.get(
                        sock, b"<closed>")
                for sock in socks:
                    if sock not in closed:
                        try:
                            sock.sendall(b"x")
                        except OSError:
                            closed[sock] = b"<closed>"
        finally:
            for sock in socks:
                sock.close()
        busy = sum(1 for data in closed.values() if data.startswith(b"HTTP/1.1 503"))
        print(f"{n} trickling sockets: {busy} got 503 at once, the rest closed at the header "
              f"timeout; at most {most_open} open, {most_buffered} bytes buffered in one")
        assert all(data.startswith(b"HTTP/1.1 503") or data == b"<closed>"
                   for data in closed.values())
        assert busy > 0 and most_open <= 64
        assert most_buffered <= MAX_HEADER_BYTES
        assert request(server, "GET", "/api/status").status == 200
        assert server.internal_errors == 0


@pytest.mark.timeout(60)
def test_connections_beyond_the_bound_get_503_json_and_service_resumes(queue):
    with PickServer(click_queue=queue, port=0, max_connections=2, header_timeout=30) as server:
        wait_until_serving(server)
        while server.connections["http"] > 0:  # wait_until_serving's connection has gone
            select.select([], [], [], 0.01)
        stalled = [socket.create_connection(("127.0.0.1", server.port), timeout=30)
                   for _ in range(2)]
        try:
            for sock in stalled:  # each holds a connection: its headers never end
                sock.sendall(b"GET /api/status HTTP/1.1\r\nHost: x\r\n")
            while server.connections["http"] < 2:
                select.select([], [], [], 0.01)
            busy = request(server, "GET", "/api/status")
            assert_json_error(busy, 503, mentions="busy")
            assert busy.headers["retry-after"] == "1"
        finally:
            for sock in stalled:
                sock.close()
        for _ in range(500):  # the server sees the clients gone and frees their places
            if request(server, "GET", "/api/status").status == 200:
                break
        assert request(server, "GET", "/api/status").status == 200
        assert server.internal_errors == 0


def frame_of(message: bytes) -> tuple[dict, bytes]:
    length = struct.unpack(">I", message[:4])[0]
    return json.loads(message[4:4 + length]), message[4 + length:]


async def viewer(server: PickServer, origin: str | None = None, token: str | None = None):
    token = server.token if token is None else token
    headers = {"Origin": origin or f"http://127.0.0.1:{server.port}"}
    return await websocket_connect(HTTPRequest(
        f"ws://127.0.0.1:{server.port}/api/stream?token={token}", headers=headers))


async def next_frame(ws) -> tuple[dict, bytes]:
    while True:
        message = await asyncio.wait_for(ws.read_message(), 30)
        assert message is not None, "the server closed the stream"
        if isinstance(message, bytes):
            return frame_of(message)


def images(k: int) -> np.ndarray:
    rgba = np.zeros((360, 640, 4), np.uint8)
    rgba[..., 0] = (np.arange(640) + 7 * k) % 256
    rgba[..., 3] = 255
    return rgba


@pytest.mark.timeout(120)
def test_fifty_viewers_get_each_frame_encoded_once_and_a_slow_one_only_the_newest(queue):
    async def run(server: PickServer) -> None:
        viewers = [await viewer(server) for _ in range(50)]
        slow = await viewer(server)   # reads, but never acknowledges
        for ws in viewers + [slow]:
            status = json.loads(await asyncio.wait_for(ws.read_message(), 30))
            assert status["type"] == "status"
        for k in range(1, 6):
            server.publish_frame(images(k), 0.1 * k)
            received = [await next_frame(ws) for ws in viewers]
            assert {h["stamp"] for h, _ in received} == {0.1 * k}
            assert len({data for _, data in received}) == 1   # one encoding, sent to all
            assert received[0][0]["content_type"] == "image/jpeg"
            for ws in viewers:
                ws.write_message(json.dumps({"ack": "cloud"}))
            if k == 1:
                first, _ = await next_frame(slow)
                assert first["stamp"] == 0.1
        assert server.cloud.encodings == 5
        # The slow viewer got only the first; acknowledging it brings the newest, no other.
        slow.write_message(json.dumps({"ack": "cloud"}))
        newest, _ = await next_frame(slow)
        assert newest["stamp"] == 0.5
        server.publish_status({"sim_time": 1.0})
        for ws in viewers[:3]:
            while True:
                message = await asyncio.wait_for(ws.read_message(), 30)
                if isinstance(message, str) and json.loads(message)["status"]["sim_time"] == 1.0:
                    break
        for ws in viewers + [slow]:
            ws.close()

    with PickServer(click_queue=queue, port=0) as server:
        asyncio.run(run(server))
        assert server.internal_errors == 0


@pytest.mark.timeout(60)
def test_the_stream_needs_the_token_and_the_pages_own_origin(queue):
    async def run(server: PickServer) -> None:
        for origin, token, code in (("http://evil.example", None, 403), (None, "wrong", 403),
                                    ("null", None, 403)):
            with pytest.raises(HTTPClientError) as error:
                await viewer(server, origin=origin, token=token)
            assert error.value.code == code
        ws = await viewer(server)
        assert json.loads(await ws.read_message())["type"] == "status"
        ws.close()

    with PickServer(click_queue=queue, port=0) as server:
        asyncio.run(run(server))
        assert server.refusals == {"origin": 2, "token": 1}
        assert server.internal_errors == 0


@pytest.mark.timeout(60)
def test_a_refused_stream_says_why_as_json_like_a_refused_post(queue):
    """The WebSocket's check_origin is the POSTs' check: another Origin, or a browser that
    says the request is cross-site, gets the same 403 JSON message."""
    async def run(server: PickServer) -> None:
        own = f"http://127.0.0.1:{server.port}"
        for headers, mentions in (({"Origin": "http://evil.example"},
                                   f"is not this page's origin {own}"),
                                  ({"Origin": own, "Sec-Fetch-Site": "cross-site"},
                                   "Sec-Fetch-Site 'cross-site'")):
            with pytest.raises(HTTPClientError) as error:
                await websocket_connect(HTTPRequest(
                    f"ws://127.0.0.1:{server.port}/api/stream?token={server.token}",
                    headers=headers))
            assert error.value.code == 403
            assert mentions in json.loads(error.value.response.body)["error"]

    with PickServer(click_queue=queue, port=0) as server:
        asyncio.run(run(server))
        assert server.refusals == {"origin": 2}
        assert server.internal_errors == 0
