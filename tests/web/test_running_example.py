"""The operator's page on the running example (python -m examples.hmi_reach) in Chromium."""

from __future__ import annotations

import math
import re
import threading
import time

import numpy as np
import pytest

from tests.web.rig import (
    SCREENSHOT_DIR,
    Click,
    ClickQueue,
    PickServer,
    RunningExample,
    StereoSim,
    mouse_at_pixel,
    new_tab,
    open_page,
    sim_time_reached,
    wait_until_serving,
)

# How long a preview may wait for the selector's resolution and the reach's verdict. Both come
# in simulated time, on the simulation's thread: at load 12 on the 2 cores here the example ran
# at 0.01-0.1x real time and the refused target's check alone took 3.8-4.1 s of wall time, its
# verdict 5-6 s after the click (Playwright's default 5 s failed 4 runs of 5); the reach's
# refusal of that goal, executed, is the same check.
VERDICT_WAIT_MS = 120_000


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

        # Hold the image still: the page shows no newer pushed frame (it still acks them).
        page.evaluate("() => { window.pickreach.state.holdFrames = true; }")
        stamp = page.evaluate("() => window.pickreach.state.displayedStamp")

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
        expect(page.locator("#execute-button")).to_be_enabled(timeout=VERDICT_WAIT_MS)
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
        page.evaluate("() => { window.pickreach.state.holdFrames = false; }")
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
        assert page.evaluate("() => document.documentElement.scrollHeight") <= 720
        for selector in ("#cloud", "#hover-readout", "#preview-panel", "#arm-headline",
                         "#arm-state", "#hand-state", "#error-plot", "#stop-button",
                         "#meshcat-pane"):
            box = page.locator(selector).bounding_box()
            assert box["y"] + box["height"] <= 720, selector
        assert errors == []
    finally:
        page.context.close()
        output = app.stop()
    assert "Traceback" not in output, output[-3000:]


def test_the_loops_rates_are_frames_and_simulated_seconds_per_wall_second():
    from diagram.config import Config
    from diagram.page_publisher import RATE_WINDOW, PagePublisher

    publisher = PagePublisher(sink=None, config=Config(), port_models={})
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
    SCREENSHOT_DIR.mkdir(parents=True, exist_ok=True)
    page.set_viewport_size({"width": 1280, "height": 720})
    page.screenshot(path=str(SCREENSHOT_DIR / "stopped.png"))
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
        browser):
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
        expect(text).to_contain_text("torus fit: the grasp point", timeout=VERDICT_WAIT_MS)
        expect(text).to_contain_text("the reach would take it", timeout=VERDICT_WAIT_MS)
        expect(execute).to_be_enabled()
        # The long preview scrolls in its box, which shows whole lines (none cut in half).
        lines = text.evaluate("(e) => [e.scrollHeight > e.clientHeight + 1, e.clientHeight"
                              " / parseFloat(getComputedStyle(e).lineHeight)]")
        assert lines[0] and abs(lines[1] - round(lines[1])) < 0.05, lines
        page.screenshot(path=str(SCREENSHOT_DIR / "wheel_preview.png"))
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
        expect(text).to_contain_text("Execute is off: the reach would refuse it before moving",
                                     timeout=VERDICT_WAIT_MS)
        expect(panel).to_have_attribute("data-verdict", "refused")
        expect(execute).to_be_disabled()
        page.screenshot(path=str(SCREENSHOT_DIR / "refused_preview.png"))
        page.keyboard.press("Enter")                              # does nothing
        page.keyboard.press("Escape")
        page.locator("#preview-toggle").uncheck()
        with page.expect_response("**/api/click") as answer:
            page.mouse.click(*pixel_of(p))
        refused = answer.value.json()
        assert refused["accepted"], refused
        expect(page.locator("#pick-result")).to_contain_text(  # the reach's own check
            f"Pick #{refused['seq']} accepted, but the reach refused its goal",
            timeout=VERDICT_WAIT_MS)
        page.wait_for_function("(n) => window.pickreach.state.marks.some("
                               "(m) => m.seq === n && m.goalRefused)", arg=refused["seq"])
        page.screenshot(path=str(SCREENSHOT_DIR / "refused_goal.png"))
        page.locator("#preview-toggle").check()                   # handle mode, previewed
        page.keyboard.press("3")
        page.mouse.click(*pixel_of("shifter_handle"))
        expect(panel).to_have_attribute("data-state", "preview")
        expect(text).to_contain_text("fit", timeout=VERDICT_WAIT_MS)
        page.screenshot(path=str(SCREENSHOT_DIR / "handle_preview.png"))
        assert page.evaluate("() => document.documentElement.scrollHeight") <= 720
        errors = [e for e in page.errors if "net::" not in e]
        assert not errors, errors
    finally:
        page.context.close()
        output = app.stop()
    assert f"goal #{refused['seq']} refused" in output, output[-3000:]
    assert "Traceback" not in output, output[-3000:]

