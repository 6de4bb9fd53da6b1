"""The page's HTTP API against the Tornado server: the page and its assets, frames, status,
clicks, malformed requests (also 1000+ generated ones), the probe, the lifecycle."""

from __future__ import annotations

import collections
import concurrent.futures
import http.client
import json
import math
import re
import socket

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diagram.pick_server import WEB_DIR, RequestError, parse_click_body
from tests.web.rig import (
    FRAME,
    STATUS,
    TOKEN_HEADER,
    H,
    PickServer,
    StereoSim,
    W,
    allowed,
    assert_json_error,
    assert_refused,
    cloud_image,
    post_click,
    raw_request,
    request,
    synthetic_cloud,
)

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
    assert '<script type="module" src="/static/main.js">' in html
    assert "/static/pick.css" in html
    modules = sorted(p.name for p in WEB_DIR.glob("*.js"))
    assert {"main.js", "api.js", "image.js", "hover.js", "preview.js", "status.js",
            "view3d.js", "state.js"} <= set(modules)
    for asset in [*modules, "pick.css"]:
        kind = "text/css" if asset.endswith(".css") else "text/javascript"
        reply = request(server, "GET", f"/static/{asset}")
        assert reply.status == 200 and reply.headers["content-type"].startswith(kind), asset
        assert reply.body == (WEB_DIR / asset).read_bytes()
        if asset.endswith(".js"):  # every import is a module of web/ (no bundler)
            for name in re.findall(r'from "\./([a-z0-9]+\.js)"', reply.body.decode()):
                assert name in modules, (asset, name)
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
    # Over our 4096 bytes: 413; over Tornado's max_body_size (64 KiB) it is refused unread.
    huge = request(server, "POST", "/api/click", b"{" + b" " * 60_000 + b"}",
                   {"Content-Type": "application/json"})
    assert_json_error(huge, 413, mentions="4096-byte limit")
    form = request(server, "POST", "/api/click", good, {"Content-Type": "text/plain"})
    assert_json_error(form, 415, mentions="application/json")
    no_length = raw_request(port, b"POST /api/click HTTP/1.1\r\n" + allowed(server) + b"\r\n"
                            + good)
    assert_json_error(no_length, 411, mentions="Content-Length")
    head = b"POST /api/click HTTP/1.1\r\n" + allowed(server)
    chunked = raw_request(port, head + b"Transfer-Encoding: chunked\r\n\r\n1c\r\n" + good
                          + b"\r\n0\r\n\r\n")
    assert_json_error(chunked, 411, mentions="Content-Length")
    # Framing Tornado's parser refuses before any handler: a bare 400, or closed.
    for length in (b"-1", b"12abc", b"1e3", b"\xb2", b"28\r\nContent-Length: 29"):
        assert_refused(raw_request(port, head + b"Content-Length: " + length + b"\r\n\r\n" + good))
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
def test_malformed_requests_are_refused(server, data):
    assert_refused(raw_request(server.port, data))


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


@pytest.mark.timeout(60)
def test_fifty_concurrent_frame_polls_all_get_the_one_encoding(server, sim):
    sim.step()
    with concurrent.futures.ThreadPoolExecutor(max_workers=50) as pool:
        replies = list(pool.map(lambda _: request(server, "GET", "/api/frame"), range(50)))
    assert [r.status for r in replies] == [200] * 50
    assert len({r.headers["etag"] for r in replies}) == 1 and len({r.body for r in replies}) == 1
    assert float(replies[0].headers["x-stamp"]) == sim.time


# ---- the request parsing rules on their own ------------------------------------------------

@pytest.mark.timeout(10)
def test_click_body_rules():
    with pytest.raises(RequestError) as error:
        parse_click_body(b'{"u": 1}')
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
    """Whether a well-formed request of this method and target would succeed (Tornado routes
    the path as sent, percent-encoding and all)."""
    path = target.split("?", 1)[0]
    if path.startswith("/"):  # "//api/status" is "/api/status" (as http.server took it)
        path = "/" + path.lstrip("/")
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
    many = draw(st.integers(1800, 2500))   # headers past Tornado's max_header_size (16 KiB)
    return "GET", b"GET / HTTP/1.1\r\n" + b"".join(b"X-%d: v\r\n" % i for i in range(many)) + \
        b"\r\n"


@pytest.mark.timeout(600)
def test_generated_malformed_requests_are_all_refused_and_the_server_survives(queue):
    # Short timeouts: a body shorter than its Content-Length is closed at body_timeout.
    with PickServer(click_queue=queue, port=0, click_timeout=0.05, header_timeout=0.5,
                    body_timeout=0.2) as server:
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
            assert_refused(reply, method)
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


