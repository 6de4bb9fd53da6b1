"""The two examples as users run them: the scripted run with its report and pictures, and the
interactive one (a real process, its HTTP pages, a real browser click, Ctrl-C)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from diagram.build import build_diagram
from diagram.cameras import camera_intrinsics, project_to_pixel
from diagram.config import Config
from diagram.ground_truth import visible_surface_point
from examples import scripted_reach
from tests.conftest import OPERATOR_STEREO_RATE

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
SMALL = ["--resolution", "640x360"]
SCRIPTED = [*SMALL, "--stereo-rate", str(OPERATOR_STEREO_RATE)]   # tests/conftest.py


@pytest.mark.timeout(400)
def test_scripted_reach_position_only_on_three_named_targets_writes_report_and_pictures(
        tmp_path):
    """--approach none: the 2013 notes' reach of r_hand onto each point, one after another."""
    report_path = tmp_path / "report.json"
    code = scripted_reach.main([
        "--target", "shifter_handle", "--target", "steering_wheel",
        "--target", "steering_wheel_hub", *SCRIPTED, "--no-progress", "--approach", "none",
        "--report", str(report_path), "--plot-dir", str(tmp_path / "plots")])
    assert code == 0
    report = json.loads(report_path.read_text())
    assert set(report["run"]) >= {"sim_seconds", "wall_seconds", "realtime_factor", "config"}
    assert report["run"]["config"]["reach"]["approach"] == "none"
    picks = report["picks"]
    assert [p["target"] for p in picks] == ["shifter_handle", "steering_wheel",
                                            "steering_wheel_hub"]
    for p in picks:
        print(p["target"], p["pick_error"], p["time_to_arrive"], p["final_hand_error"])
        assert p["accepted"], p["reason"]
        assert p["point"]["frame"] == "left_camera_optical_frame"
        assert p["pick_error"] < 0.01
        assert p["time_to_arrive"] is not None
        assert p["final_hand_error"] < 0.01
        assert len(p["goal_pelvis"]) == 3 and p["phase"] == "arrived"
    for name in ("hand_error.png", "clicks.png"):
        image = cv2.imread(str(tmp_path / "plots" / name))
        assert image is not None and image.shape[0] > 100, name


@pytest.mark.timeout(400)
def test_scripted_reach_with_the_approach_reports_each_touch(tmp_path):
    """The default approach, rim then hub: each pick reports its normal, phases, the angle and
    force of the touch and the deepest penetration. (From the shifter to the rim the straight
    way crosses the rim: that ends blocked until the reach avoids collisions.)"""
    report_path = tmp_path / "report.json"
    code = scripted_reach.main([
        "--target", "steering_wheel", "--target", "steering_wheel_hub", *SCRIPTED,
        "--no-progress", "--report", str(report_path)])
    assert code == 0
    picks = json.loads(report_path.read_text())["picks"]
    for k, p in enumerate(picks):
        print(p["target"], p["contact_time"], p["approach_error_deg"], p["peak_force"],
              p["penetration_max"], p["final_palm_error"])
        assert p["accepted"] and p["phase"] == "holding", p
        # From the start pose within 5 s; after a touch the palm departs along the normal and
        # goes by the start pose first.
        assert len(p["normal"]) == 3 and p["pregrasp_time"] < p["contact_time"] <= (
            5.0 if k == 0 else 8.0)
        assert p["approach_error_deg"] <= 15.0 and p["peak_force"] <= 30.0
        assert p["penetration_max"] <= 0.003 and p["final_palm_error"] <= 0.01


def test_scripted_reach_explains_bad_flags(capsys):
    with pytest.raises(SystemExit) as e:
        scripted_reach.main(["--pick", "10", "10"])
    assert e.value.code == 2
    assert "one --at per --pick" in capsys.readouterr().err


def _shifter_pixel(width: int, height: int) -> tuple[float, float]:
    cfg = Config(with_selector=False, with_reach=False).with_overrides(
        meshcat={"enabled": False}, stereo={"width": width, "height": height})
    built = build_diagram(cfg)
    context = built.create_context()
    plant = built.plant
    X_WC = plant.GetFrameByName("left_camera_optical_frame").CalcPoseInWorld(
        plant.GetMyContextFromRoot(context))
    p_W = visible_surface_point("shifter_handle", X_WC.translation())
    u, v, _ = project_to_pixel(X_WC, p_W, camera_intrinsics(cfg.stereo))
    return u, v


class App:
    """python -m examples.hmi_reach as a child process."""

    def __init__(self, *extra: str) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "examples.hmi_reach", "--port", "0", *SMALL,
             "--duration", "300", *extra],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self.url = self._wait_for_line("Pick page:").split()[-1]   # .../?token=...
        self.page, _, self.token = self.url.partition("?token=")
        assert self.token, self.url
        self.meshcat = next(ln for ln in self.lines if ln.startswith("Meshcat:")).split()[-1]

    def _wait_for_line(self, prefix: str) -> str:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if line.startswith(prefix):
                return line.strip()
        raise AssertionError("the app exited early:\n" + "\n".join(self.lines))

    def get(self, path: str, timeout: float = 10.0):
        return urllib.request.urlopen(urllib.request.Request(
            self.page.rstrip("/") + path, headers={"X-Pickreach-Token": self.token}),
            timeout=timeout)

    def wait_for_frame(self) -> float:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:      # each try waits on the server, not a sleep
            try:
                with self.get("/api/frame") as r:
                    return float(r.headers["X-Stamp"])
            except urllib.error.HTTPError as e:
                if e.code != 503:
                    raise
                with self.get("/api/status"):
                    pass
        raise AssertionError("no stereo frame reached the page")

    def stop(self, signum: int = signal.SIGINT, times: int = 1) -> tuple[int, str]:
        if self.proc.poll() is None:
            for _ in range(times):
                self.proc.send_signal(signum)
        out, _ = self.proc.communicate(timeout=60)
        self.lines += out.splitlines()
        return self.proc.returncode, "\n".join(self.lines)


@pytest.mark.timeout(300)
def test_interactive_example_serves_both_pages_takes_a_click_and_stops_on_sigint():
    u, v = _shifter_pixel(640, 360)
    app = App()
    try:
        with app.get("/") as r:
            assert "cloud" in r.read().decode()
        with urllib.request.urlopen(app.meshcat, timeout=10) as r:
            assert r.status == 200 and "meshcat" in r.read().decode().lower()
        stamp = app.wait_for_frame()
        body = json.dumps({"u": u, "v": v, "stamp": stamp}).encode()
        request = urllib.request.Request(app.page + "api/click", data=body, method="POST",
                                         headers={"Content-Type": "application/json",
                                                  "X-Pickreach-Token": app.token})
        with urllib.request.urlopen(request, timeout=30) as r:
            result = json.loads(r.read())
        print("click result:", result)
        assert result["accepted"], result
        assert result["point"]["stamp"] == pytest.approx(stamp)
        with pytest.raises(urllib.error.HTTPError) as bad:
            urllib.request.urlopen(urllib.request.Request(
                app.page + "api/click", data=b"{not json", method="POST",
                headers={"Content-Type": "application/json", "X-Pickreach-Token": app.token}),
                timeout=10)
        assert bad.value.code == 400
        assert "error" in json.loads(bad.value.read())
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:      # until the goal reaches the integrator
            with app.get("/api/status") as r:
                status = json.loads(r.read())
            if status["arm"]["goal_seq"] >= 1 and status["goal"] is not None:
                break
        assert status["arm"]["goal_seq"] >= 1, status
        assert status["sim_time"] > stamp                  # the loop kept running
    finally:
        code, output = app.stop()
    print(output[-2000:])
    assert code == 130, output
    assert "SIGINT: stopping" in output and "simulated " in output
    assert "Traceback" not in output and "Exception ignored" not in output
    assert re.search(r"pick #1 at pixel \([0-9.]+, [0-9.]+\) accepted", output), output
    assert "taken (goal) in pelvis" in output
    # The page's click is logged once.
    assert len(re.findall(r"pick #\d+ at pixel", output)) == 1, output


@pytest.mark.timeout(120)
def test_sigterm_and_a_double_ctrl_c_stop_as_cleanly_as_one_ctrl_c():
    app = App()
    code, output = app.stop(signal.SIGTERM)
    assert code == 143, output
    assert "SIGTERM: stopping" in output and "simulated " in output
    assert "Traceback" not in output
    app = App()
    code, output = app.stop(signal.SIGINT, times=2)
    assert code == 130, output
    assert "Traceback" not in output and "Exception ignored" not in output, output


@pytest.mark.timeout(120)
def test_ctrl_c_while_the_diagram_is_built_exits_130_without_a_traceback():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "examples.hmi_reach", "--port", "0", *SMALL], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("building the diagram"):
            proc.send_signal(signal.SIGINT)
            break
    out, _ = proc.communicate(timeout=60)
    output = "".join(lines) + out
    assert proc.returncode == 130, output
    assert "Traceback" not in output and "Exception ignored" not in output, output


def _malformed_requests(n: int, seed: int = 7):
    """Seeded random bad requests: methods, paths, headers and bodies the page never sends."""
    rng = np.random.default_rng(seed)
    paths = ["/api/click", "/api/frame", "/../etc/passwd", "/static/../pick_server.py",
             "/static/%2e%2e/%2e%2e/etc/passwd", "/api/nope", "/static/",
             "/api/click?u=1", "/%00", "/static/..%5c..%5cx"]
    bodies = [b"", b"{", b"[]", b"null", b'{"u": 1}', b'{"u": "a", "v": 2, "stamp": 0}',
              b'{"u": NaN, "v": 1, "stamp": 0}', b'{"u": true, "v": 1, "stamp": 0}',
              b'{"u": 1e999, "v": 1, "stamp": 0}', b"\xff\xfe", b"x" * 9000]
    for _ in range(n):
        method = str(rng.choice(["POST", "GET", "PUT", "DELETE", "PATCH", "POST"]))
        path = str(rng.choice(paths))
        body = bodies[int(rng.integers(len(bodies)))]
        if method == "GET" and path == "/api/frame":
            path = "/api/frame/../../x"
        if method == "POST" and path == "/api/click" and body == b'{"u": 1}':
            body = b'{"v": 1}'
        ctype = str(rng.choice(["application/json", "text/plain", ""]))
        yield method, path, body, ctype


@pytest.mark.timeout(300)
def test_hundreds_of_malformed_requests_to_the_running_app_get_4xx_and_it_keeps_stepping():
    import http.client
    from urllib.parse import urlsplit

    app = App()
    try:
        app.wait_for_frame()
        with app.get("/api/status") as r:
            t0 = json.loads(r.read())["sim_time"]
        host = urlsplit(app.page)
        codes = []
        for method, path, body, ctype in _malformed_requests(300):
            conn = http.client.HTTPConnection(host.hostname, host.port, timeout=10)
            headers = {"Content-Type": ctype} if ctype else {}
            conn.request(method, path, body=body, headers=headers)
            response = conn.getresponse()
            payload = response.read()
            conn.close()
            codes.append(response.status)
            assert 400 <= response.status < 500, (method, path, body[:40], response.status)
            assert "error" in json.loads(payload), payload[:200]
            assert b"import" not in payload and b"root:" not in payload
        with app.get("/api/status") as r:
            t1 = json.loads(r.read())["sim_time"]
        print(f"{len(codes)} bad requests, codes {sorted(set(codes))}; sim time {t0:.2f} -> "
              f"{t1:.2f} s")
        assert t1 > t0
    finally:
        code, output = app.stop()
    assert code == 130, output          # stopped by SIGINT


@pytest.mark.timeout(300)
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser at {CHROMIUM}; "
                    "install Debian's chromium (.ci/run does)")
def test_browser_click_on_the_shifter_handle_shows_the_accepted_point_and_grasps_it(tmp_path):
    from playwright.sync_api import sync_playwright

    u, v = _shifter_pixel(640, 360)
    app = App()
    try:
        app.wait_for_frame()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-quic", "--no-first-run", "--disable-component-update",
                "--disable-sync"])
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(app.url)
            page.wait_for_function(
                "() => { const i = document.querySelector('#cloud');"
                " return i && i.naturalWidth > 0; }", timeout=60000)
            box = page.locator("#cloud").bounding_box()
            scale = box["width"] / 640.0
            # Handle mode (key 3): the click seeds the ball's fit, the hand grasps it; then
            # Open hand.
            page.keyboard.press("3")
            page.locator("#cloud").click(position={"x": (u + 0.5) * scale,
                                                   "y": (v + 0.5) * scale})
            # The preview's Execute, once the selector's fit and the reach's verdict are in.
            page.wait_for_function(
                "() => !document.querySelector('#execute-button').disabled", timeout=60000)
            page.keyboard.press("Enter")
            page.wait_for_function(
                "() => document.querySelector('#pick-result').dataset.state === 'accepted'",
                timeout=60000)
            text = page.locator("#pick-result").inner_text()
            page.wait_for_function(
                "() => document.querySelector('#hand-state').dataset.state === 'grasped'",
                timeout=180000)
            hand_text = page.locator("#hand-state").inner_text()
            page.screenshot(path=str(tmp_path / "pick_page_grasp.png"))
            page.locator("#open-hand-button").click()
            page.wait_for_function(
                "() => document.querySelector('#hand-state').dataset.state === 'open'",
                timeout=60000)
            browser.close()
        print("page shows:", text, "|", hand_text)
        assert "left_camera_optical_frame" in text, text
        assert re.search(r"[-+]?\d+(\.\d+)? mm", text), text
        assert "Handle (sphere) grasp" in text and "inliers" in text, text
        assert "both fingers on the object" in hand_text, hand_text
    finally:
        code, output = app.stop()
    assert code == 130, output          # stopped by SIGINT


def test_a_report_s_config_is_loadable_and_bad_config_files_are_named(tmp_path, capsys):
    from diagram.config import Config

    cfg = Config().with_overrides(stereo={"width": 320, "height": 240},
                                  reach={"max_step": 0.02, "anti_windup": False})
    (tmp_path / "report.json").write_text(json.dumps({"run": {"config": cfg.to_dict()}}))
    assert Config.from_file(tmp_path / "report.json") == cfg
    (tmp_path / "few.yaml").write_text("reach:\n  max_step: 0.03\n")
    assert Config.from_file(tmp_path / "few.yaml").reach.max_step == 0.03
    (tmp_path / "bad.yaml").write_text("stereo:\n  widht: 640\n")
    with pytest.raises(SystemExit) as e:
        scripted_reach.main(["--config", str(tmp_path / "bad.yaml"), "--target",
                             "shifter_handle"])
    assert e.value.code == 2
    assert "unknown field stereo.widht" in capsys.readouterr().err


@pytest.mark.timeout(300)
def test_stop_and_undo_through_the_running_example_s_api():
    u, v = _shifter_pixel(640, 360)
    app = App()

    def post(path: str, payload: dict) -> dict:
        request = urllib.request.Request(
            app.page + path, data=json.dumps(payload).encode(), method="POST",
            headers={"Content-Type": "application/json", "X-Pickreach-Token": app.token})
        with urllib.request.urlopen(request, timeout=30) as r:
            return json.loads(r.read())

    def arm() -> dict:
        with app.get("/api/status") as r:
            return json.loads(r.read())["arm"] or {}

    try:
        stamp = app.wait_for_frame()
        assert post("api/click", {"u": u, "v": v, "stamp": stamp})["accepted"]
        # Real-time mode checks the goal in a worker process: undo and stop act on it once it
        # is the arm's goal (before that, they drop it: tests/test_collision.py).
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (arm().get("goal_seq") == 1
                                                   and not arm().get("checking")):
            pass
        assert arm().get("mode") == "reaching", arm()
        stopped = post("api/stop", {})
        assert stopped["accepted"] and stopped["command"] == "stop"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and arm().get("mode") != "stopped":
            pass
        assert arm().get("mode") == "stopped"
        # Undo: back, in joint space, to the pose the arm held before goal 1 (the start pose).
        undone = post("api/undo", {})
        assert undone["accepted"] and undone["command"] == "undo"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
                arm().get("phase") == "idle" and "undo" in arm().get("reason", "")):
            pass
        assert arm().get("phase") == "idle", arm()
        assert "before goal seq 1" in arm()["reason"], arm()
    finally:
        code, output = app.stop()
    assert code == 130, output
    assert "stopped by the operator" in output
    assert "undo: back to the pose the arm held before goal seq 1" in output, output[-2000:]
