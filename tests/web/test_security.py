"""Who may ask: Host, token, Origin, Content-Type, over raw sockets and in real Chromium."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest

from diagram.pick_server import allowed_hosts
from tests.web.rig import (
    CHROMIUM,
    CHROMIUM_ARGS,
    FRAME,
    TOKEN_HEADER,
    X_PELVIS_CAMERA,
    Click,
    ClickQueue,
    PickServer,
    W,
    assert_json_error,
    assert_refused,
    raw_request,
    request,
    synthetic_cloud,
)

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
                               ("GET", "/static/main.js", None), ("POST", "/api/click", CLICK)):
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
    assert_refused(two)   # Tornado refuses two Host headers itself (a bare 400)
    assert len(queue) == 0 and sim.consumer.handled == []
    assert server.refusals == {"host": 6 * 4 + 1}  # and the two Hosts, refused by Tornado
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
    for path in ("/", "/index.html", "/static/main.js", "/static/pick.css"):  # the page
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
def test_a_script_polls_the_frame_with_its_etag(server, sim):
    """Scripts poll GET /api/frame with If-None-Match (the page has the push; no long poll)."""
    sim.step()
    first = request(server, "GET", "/api/frame")
    etag = {"If-None-Match": first.headers["etag"]}
    same = request(server, "GET", "/api/frame", headers=etag)
    assert same.status == 304 and same.body == b"" and same.headers["etag"] == etag[
        "If-None-Match"]
    sim.step()  # publishes the next frame
    newer = request(server, "GET", "/api/frame", headers=etag)
    assert newer.status == 200 and float(newer.headers["x-stamp"]) == sim.time
    assert newer.headers["etag"] != first.headers["etag"]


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


