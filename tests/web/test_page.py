"""The page in real Chromium on the rig: clicks, the log, the arm panel, the 3-D view."""

from __future__ import annotations

import math
import re

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from tests.web.rig import (
    CLOUD_PATH,
    FRAME,
    NO_MATCH_COLUMNS,
    PERIOD,
    SCREENSHOT_DIR,
    STATUS,
    UNCERTAINTY,
    H,
    PickServer,
    StereoSim,
    W,
    cloud_image,
    left_image,
    new_tab,
    open_page,
    shown_numbers,
    synthetic_cloud,
)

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
    # The left camera is behind its tab, and its frames are pushed only while it is shown.
    assert page.evaluate("() => window.pickreach.state.frames.left") == 0
    assert not page.locator("#left").is_visible()
    page.get_by_role("tab", name="Left camera").click()
    page.wait_for_function("() => document.getElementById('left').naturalWidth > 0")
    expect(page.locator("#left-stamp")).to_contain_text(" s")
    page.get_by_role("tab", name="3-D view").click()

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
        # A drawn point (every stride-th pixel) in the middle of a densely matched patch.
        s = viz._stride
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




@pytest.mark.timeout(120)
def test_browser_3d_view_applies_only_the_newest_of_each_kind_when_it_draws(queue, page):
    """At the default 2 frames a second the 3-D view applies Meshcat's messages when it draws:
    of a burst of 50 transforms of one path, the newest (and at most a few others); of two
    clouds drawn in a row, the second with its own stamp (a property after its object)."""
    from playwright.sync_api import expect
    from pydrake.geometry import Box, Rgba
    from pydrake.math import RigidTransform, RotationMatrix

    from diagram.build import start_meshcat
    from diagram.config import MeshcatConfig
    from diagram.systems.cloud_visualizer import draw_cloud

    meshcat = start_meshcat(MeshcatConfig())
    with PickServer(click_queue=queue, port=0, meshcat_url=meshcat.web_url()) as server:
        open_page(page, server.url, preview=False, view_fps=None)
        expect(page.locator("#meshcat-note")).to_contain_text("Connected to Meshcat")
        meshcat.SetObject("/pickreach_test/box", Box(0.1, 0.1, 0.1), Rgba(1, 0, 0, 1))
        box = "window.pickreach.state.viewer.scene_tree.find(['pickreach_test', 'box'])"
        page.wait_for_function(f"() => {box}.children['<object>'] !== undefined"
                               f" && {box}.children['<object>'].object.isMesh === true")
        held = "() => ({...window.pickreach.state.viewer.held})"
        before = page.evaluate(held)
        for i in range(1, 51):
            meshcat.SetTransform("/pickreach_test/box", RigidTransform([0.01 * i, 0.0, 0.0]))
        page.wait_for_function(f"() => Math.abs({box}.object.position.x - 0.5) < 1e-9")
        after = page.evaluate(held)
        assert after["received"] - before["received"] >= 50
        assert after["applied"] - before["applied"] <= 10, (before, after)

        R_WC = RotationMatrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
        for stamp in (1.0, 2.0):
            draw_cloud(meshcat, CLOUD_PATH, synthetic_cloud(stamp),
                       RigidTransform(R_WC, [0.0, 0.0, 1.0]), point_size=0.01, stride=1)
        page.wait_for_function(
            "(path) => { const c = window.pickreach.findCloudObjects(path);"
            " return c.length === 1 && window.pickreach.cloudStamp(c[0]) === 2.0; }",
            arg=CLOUD_PATH)
        assert server.internal_errors == 0
    assert page.errors == []


@pytest.mark.timeout(120)
def test_browser_the_page_fits_1280x720_with_the_image_readout_preview_arm_and_plot(
        server, browser):
    """At 1280x720 nothing scrolls; the image, the hover readout, the preview, the arm's state
    and the plot are all on screen at once; the arm's internals wait behind "details"."""
    from playwright.sync_api import expect

    w, h = 1024, 544
    image = np.zeros((h, w, 4), np.uint8)
    image[..., 1] = np.linspace(40, 200, w, dtype=np.uint8)
    image[..., 3] = 255
    image[:, :60] = (255, 0, 0, 255)
    server.publish_frame(image, 1.0, image[:, :, :3])
    arm = {"mode": "reaching", "phase": "approach", "approach": "normal", "goal_seq": 3,
           "goal_time": 0.5, "contact_force": 2.5, "arrive_tolerance": 0.01,
           "reason": "goal #4 is out of reach: no collision-free pre-grasp pose",
           "refused_seq": 4, "refused_reason": "goal #4 is out of reach: no collision-free "
           "pre-grasp pose", "rejected": True, "goal_min_clearance": 0.02, "control_mode": "x"}
    status = {"sim_time": 2.0, "goal": [0.45, -0.25, 0.1], "goal_frame": "pelvis",
              "hand_error": 0.031, "arm": arm, "hand": {"state": "open"},
              "camera": {"fx": 500.0, "fy": 500.0, "cx": w / 2, "cy": h / 2,
                         "width": w, "height": h}}
    server.publish_status(status)
    server.publish_picks([{"seq": n, "accepted": True, "reason": "", "source": "page",
                           "pixel": [100 + 40 * n, 300], "image_stamp": 1.0,
                           "point": {"frame": FRAME, "stamp": 1.0, "xyz": [0.1, 0.0, 0.8]}}
                          for n in range(1, 5)])
    tab = new_tab(browser, 1280, 720, 20_000)
    try:
        open_page(tab, server.url)
        tab.wait_for_function("() => document.getElementById('cloud').naturalWidth > 0"
                              " && window.pickreach.state.status !== null")
        expect(tab.locator("#arm-state")).to_have_text("reaching")
        assert tab.evaluate("() => document.documentElement.scrollHeight") <= 720
        assert tab.evaluate("() => document.documentElement.scrollWidth") <= 1280
        header = tab.locator("header").bounding_box()
        assert header["height"] <= 40  # one row
        for selector in ("#cloud", "#hover-readout", "#preview-panel", "#arm-state",
                         "#arm-phase", "#arm-reason", "#arm-goal", "#hand-state",
                         "#error-plot", "#pick-result"):
            box = tab.locator(selector).bounding_box()
            assert box is not None and box["height"] > 0, selector
            assert box["y"] >= 0 and box["y"] + box["height"] <= 720, (selector, box)
            assert box["x"] >= 0 and box["x"] + box["width"] <= 1280, (selector, box)
        assert not tab.locator("#arm-status").is_visible()   # behind "details"
        assert not tab.locator("#left").is_visible()         # behind its tab
        expect(tab.locator("#arm-reason")).to_contain_text("goal #4 refused")
        expect(tab.locator("#arm-goal")).to_contain_text("goal #3")
        SCREENSHOT_DIR.mkdir(parents=True, exist_ok=True)
        tab.screenshot(path=str(SCREENSHOT_DIR / "page_1280x720.png"))
        # The hover readout says what is under the cursor, and clears when it leaves.
        box = tab.locator("#cloud").bounding_box()
        tab.mouse.move(box["x"] + 200, box["y"] + 200)
        tab.wait_for_function("() => window.pickreach.state.hover !== null")
        tab.mouse.move(box["x"] + 200, box["y"] + box["height"] + 300)
        expect(tab.locator("#hover-readout")).to_have_text("move the cursor over the cloud image")
        # A long refusal in "Last pick": two lines at rest, the whole reason on hover (or
        # focus, or by scrolling the box), and still nothing scrolls the page.
        reason = ("goal #4 is out of reach: the pre-grasp pose 0.12 m before the handle is "
                  "0.08 m outside the arm's workspace (the shoulder reaches 0.62 m, the "
                  "pre-grasp is 0.70 m from it); no collision-free pre-grasp pose within 30° "
                  "of the surface normal: the nearest candidate's forearm is 13 mm inside the "
                  "steering wheel's rim and its palm 4 mm inside the dashboard; move the seat "
                  "or pick a point nearer the shoulder. END-OF-REASON")
        server.publish_status({**status, "sim_time": 2.1, "goal_outcomes": [
            {"seq": 4, "outcome": "refused", "reason": reason}]})
        result = tab.locator("#pick-result")
        expect(result).to_contain_text("END-OF-REASON")
        fits = "(e) => e.scrollHeight <= e.clientHeight + 1"
        assert not result.evaluate(fits)   # clipped at rest: the box keeps its two lines
        assert result.evaluate("(e) => getComputedStyle(e).overflowY") == "auto"  # scrolls
        tab.screenshot(path=str(SCREENSHOT_DIR / "page_1280x720_long_refusal_at_rest.png"))
        result.hover()
        tab.wait_for_function(f"() => ({fits})(document.getElementById('pick-result'))")
        box = result.bounding_box()
        assert box["y"] >= 0 and box["y"] + box["height"] <= 720, box
        assert tab.evaluate("() => document.documentElement.scrollHeight") <= 720
        tab.screenshot(path=str(SCREENSHOT_DIR / "page_1280x720_long_refusal.png"))
        tab.mouse.move(5, 5)
        tab.wait_for_function(f"() => !({fits})(document.getElementById('pick-result'))")
        result.focus()   # the keyboard's way: the same
        tab.wait_for_function(f"() => ({fits})(document.getElementById('pick-result'))")
        tab.locator("#arm-details summary").click()
        assert tab.evaluate("() => document.documentElement.scrollHeight") <= 720
        tab.screenshot(path=str(SCREENSHOT_DIR / "page_1280x720_details.png"))
        assert tab.errors == []
    finally:
        tab.context.close()
