"""Whole-diagram speed: the interactive loop in real-time mode (per renderer, idle or with the arm
moving between three targets, with the pick page open in Chromium or not), with its achieved
stereo rate, dropped frames, click-to-goal latency and the CPU split per thread, and each row's
CPU budget (what one frame costs, what the rest leaves it, the rate that allows); then the
deterministic loop at three resolutions.

    python -m benchmarks.bench_realtime [--quick] [--seconds S] [--renderers vtk,gl]
    python -m benchmarks.bench_realtime --against DIR[,DIR] [--repeats N] [--browsers
                                      playwright,plain] [--rate R] [--stereo rate_hz=N]
                                      # the page's CPU, before (the checkouts at DIR) and
                                      # after (this one), in turn; --rate, --stereo: every
                                      # tree at one realtime rate and stereo rate

Each live case runs in its own process (RenderEngineGl and VTK do not share one well, and the
thread accounting wants a clean process), as hmi_reach's loop does: 50 ms chunks, WallClock
pacing, the page publisher, a PickServer; clicks come over HTTP as the page sends them. GL runs
under $DISPLAY, or an Xvfb this benchmark starts.

CPU split (CPU ms per simulated second, from /proc per thread): main = the simulation thread
less its render calls and the page publishing; render = the render calls' CPU on the
simulation thread plus the renderer's own threads (Mesa's llvmpipe); match = the stereo worker
and OpenCV's thread pool; page = the PickServer's HTTP threads plus the loop's publishing;
browser = every Chromium process; rest = Meshcat's server and every other thread.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np

from benchmarks.report import print_header, print_table, progress

RESOLUTIONS = ((640, 360), (1024, 544), (2048, 1088))
TARGETS = ("shifter_handle", "steering_wheel_hub", "dashboard")
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-quic", "--no-first-run", "--disable-component-update",
                 "--disable-sync"]
TICK = os.sysconf("SC_CLK_TCK")


# ------------------------------------------------------------------------------ CPU accounting
def _task_cpu() -> dict[int, float]:
    """CPU seconds (user + system) of every thread of this process, by native thread id."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(tid)] = (int(fields[11]) + int(fields[12])) / TICK
    return out


def _process_cpu() -> float:
    """CPU seconds of this whole process (with its threads that have ended)."""
    with open("/proc/self/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


BROWSER_PARTS = ("renderer", "gpu", "browser", "driver", "other")


def _processes() -> dict[int, tuple[int, float]]:
    """Every process: pid -> (parent pid, CPU seconds, its children's waited-for included)."""
    out = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(pid)] = (int(fields[1]), (int(fields[11]) + int(fields[12]) + int(fields[13])
                                          + int(fields[14])) / TICK)
    return out


def _worker_processes_cpu() -> float:
    """CPU seconds of this process's multiprocessing children (real-time mode's feasibility
    worker)."""
    me, total = os.getpid(), 0.0
    for pid, (parent, cpu) in _processes().items():
        if parent != me:
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if b"multiprocessing" in f.read():
                    total += cpu
        except OSError:
            continue
    return total


def _process_kind(pid: int) -> str:
    """Which part of the browser a process is: Chromium's page renderer, its GPU process (with
    --disable-gpu: SwiftShader's software WebGL and the compositor), the browser process, the
    automation driver (Playwright's node and our Python client: not there for a user), or
    another helper (network, storage)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "other"
    if "--type=renderer" in cmd:
        return "renderer"
    if "--type=gpu-process" in cmd:
        return "gpu"
    if "--type=" in cmd:
        return "other"
    if "chrom" in cmd.split(" ")[0]:
        return "browser"
    return "driver"


def _renderer_threads_cpu(root: int) -> dict[str, float]:
    """CPU seconds of the threads of the page's renderer processes under ``root``, by thread
    name (CrRendererMain: JavaScript, style, layout; Compositor; CompositorTileW: raster;
    ThreadPool...: image decode and the like)."""
    processes = _processes()
    parents = {pid: parent for pid, (parent, _) in processes.items()}
    out: dict[str, float] = {}
    stack = [root]
    while stack:
        pid = stack.pop()
        stack.extend(p for p, parent in parents.items() if parent == pid)
        if _process_kind(pid) != "renderer":
            continue
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    text = f.read()
            except OSError:
                continue
            name = text[text.index("(") + 1:text.rindex(")")].rstrip("0123456789")
            fields = text.rsplit(")", 1)[1].split()
            out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / TICK
    return out


def _process_tree_cpu(root: int) -> dict[str, float]:
    """CPU seconds of ``root`` and all its descendants (the browser's processes), per
    BROWSER_PARTS kind."""
    processes = _processes()
    parents = {pid: parent for pid, (parent, _) in processes.items()}
    cpu = {pid: c for pid, (_, c) in processes.items()}
    total = dict.fromkeys(BROWSER_PARTS, 0.0)
    stack = [root]
    while stack:
        pid = stack.pop()
        total[_process_kind(pid)] += cpu.get(pid, 0.0)
        stack.extend(p for p, parent in parents.items() if parent == pid)
    return total


_BROWSER = r"""
import json, os, sys, time
from playwright.sync_api import sync_playwright
with sync_playwright() as p:
    browser = p.chromium.launch(executable_path=sys.argv[2], args=sys.argv[3:])
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    profile = os.environ.get("BENCH_PROFILE")  # a file: the page's JavaScript profile summary
    if profile:   # count the WebGL programs linked (a compile in the GPU process each)
        page.add_init_script("for (const C of [WebGLRenderingContext, WebGL2RenderingContext]) {"
                             " const link = C.prototype.linkProgram; C.prototype.linkProgram ="
                             " function (p) { window.__links = (window.__links || 0) + 1;"
                             " return link.call(this, p); }; }")
    page.goto(sys.argv[1])
    page.wait_for_function("() => { const i = document.querySelector('#cloud');"
                           " return i && i.naturalWidth > 0; }", timeout=120000)
    print("open", flush=True)
    cdp = page.context.new_cdp_session(page) if profile else None
    trace = os.environ.get("BENCH_TRACE")  # a file: Chromium's trace of the measured window
    started = sys.stdin.readline().strip() == "start"
    if started and trace:
        browser.start_tracing(page=page, path=trace, categories=[
            "toplevel", "devtools.timeline", "disabled-by-default-devtools.timeline"])
    STATS = ("() => { const v = window.pickreach.state.viewer; return {links: window.__links,"
             " held: v && {...v.held}, programs: v && v.renderer.info.programs.length}; }")
    if started and cdp is not None:   # the measured window
        stats0 = page.evaluate(STATS)
        cdp.send("Performance.enable")
        metrics0 = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
        cdp.send("Profiler.enable")
        cdp.send("Profiler.setSamplingInterval", {"interval": 1000})
        cdp.send("Profiler.start")
    sys.stdin.read()           # until the benchmark closes our stdin
    if started and trace:
        browser.stop_tracing()
    if cdp is not None:
        metrics1 = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
        nodes = cdp.send("Profiler.stop")["profile"]
        with open(profile, "w") as f:
            json.dump({"metrics": {k: metrics1[k] - metrics0.get(k, 0) for k in metrics1},
                       "page": [stats0, page.evaluate(STATS)], "profile": nodes}, f)
    browser.close()
"""


# The page in Chromium without an automation client attached: Playwright enables the DevTools
# Network domain, and the renderer then copies every WebSocket message (Meshcat's, the push's)
# into a DevTools event for the driver; a user's browser does not. One DevTools call (Runtime,
# no domain enabled) asks whether the page shows a frame; then the connection closes.
_PLAIN_BROWSER = r"""
import asyncio, json, os, re, subprocess, sys, threading, urllib.request
from tornado.websocket import websocket_connect
chromium = subprocess.Popen([sys.argv[2], *sys.argv[3:], "--remote-debugging-port=0",
                             "--window-size=1280,720", sys.argv[1]], stderr=subprocess.PIPE,
                            text=True)
for line in chromium.stderr:
    found = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
    if found:
        break
threading.Thread(target=chromium.stderr.read, daemon=True).start()
SHOWN = ("(() => { const i = document.querySelector('#cloud');"
         " return !!(i && i.naturalWidth > 0); })()")
def devtools(path):
    with urllib.request.urlopen(f"http://127.0.0.1:{found[1]}/json/{path}") as r:
        return json.load(r)
async def shown():
    pages = []
    while not pages:
        pages = [t for t in devtools("list") if t["type"] == "page"]
    ws = await websocket_connect(pages[0]["webSocketDebuggerUrl"])
    for n in range(1, 10**6):
        ws.write_message(json.dumps({"id": n, "method": "Runtime.evaluate", "params": {
            "expression": SHOWN, "returnByValue": True}}))
        if json.loads(await ws.read_message())["result"]["result"].get("value"):
            break
        await asyncio.sleep(0.2)
    ws.close()
asyncio.run(asyncio.wait_for(shown(), 120))
print("open", flush=True)
# BENCH_TRACE (a file): Chromium's trace of the measured window, recorded through the browser
# target's Tracing domain (no domain of the page's enabled), as Chrome's trace-event JSON.
trace = os.environ.get("BENCH_TRACE")
async def traced():
    ws = await websocket_connect(devtools("version")["webSocketDebuggerUrl"],
                                 max_message_size=1 << 30)
    ws.write_message(json.dumps({"id": 1, "method": "Tracing.start", "params": {
        "transferMode": "ReportEvents", "traceConfig": {"includedCategories": [
            "toplevel", "devtools.timeline", "disabled-by-default-devtools.timeline", "v8",
            "blink", "cc", "gpu", "ipc", "mojom", "net", "loading"]}}}))
    await ws.read_message()
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
    ws.write_message(json.dumps({"id": 2, "method": "Tracing.end"}))
    events = []
    while True:
        message = json.loads(await ws.read_message())
        if message.get("method") == "Tracing.dataCollected":
            events.extend(message["params"]["value"])
        elif message.get("method") == "Tracing.tracingComplete":
            break
    with open(trace, "w") as f:
        json.dump({"traceEvents": events}, f)
    ws.close()
if trace and sys.stdin.readline().strip() == "start":
    asyncio.run(traced())
sys.stdin.read()           # until the benchmark closes our stdin
chromium.terminate()
chromium.wait(timeout=30)
"""


# ------------------------------------------------------------------------------ one live case
def run_case(renderer: str, moving: bool, page: bool, seconds: float, width: int = 1024,
             height: int = 544, overrides: dict | None = None) -> dict:
    """hmi_reach's real-time loop for ``seconds`` simulated seconds after a 1 s warm-up."""
    import cv2
    from pydrake.systems.analysis import Simulator

    from diagram.build import build_diagram, start_meshcat
    from diagram.cameras import camera_intrinsics, project_to_pixel
    from diagram.click_queue import ClickQueue
    from diagram.config import Config
    from diagram.ground_truth import visible_surface_point
    from diagram.pick_server import PickServer
    from diagram.systems.frame_gate import WallClock
    from diagram.systems.stereo_match import match_stereo
    from examples.common import EventLog
    from examples.hmi_reach import statuses

    groups: dict[int, str] = {tid: "main" for tid in _task_cpu()}
    rng = np.random.default_rng(0)
    tiny = rng.integers(0, 255, (64, 200, 3), dtype=np.uint8)
    match_stereo(tiny, np.roll(tiny, -20, axis=1))             # OpenCV's pool starts here
    groups.update({t: "match" for t in _task_cpu() if t not in groups})
    overrides = dict(overrides or {})
    cfg = Config().with_overrides(**{**overrides, "stereo": {
        "width": width, "height": height, "renderer": renderer, **overrides.get("stereo", {})}})
    meshcat = start_meshcat(cfg.meshcat) if cfg.meshcat.enabled else None
    groups.update({t: "rest" for t in _task_cpu() if t not in groups})
    clock = WallClock(cfg.realtime)
    queue = ClickQueue()
    server = PickServer(click_queue=queue, port=0,
                        meshcat_url=meshcat.web_url() if meshcat is not None
                        and not os.environ.get("BENCH_NO_VIEW") else None,  # no 3-D view
                        cloud_path=cfg.meshcat.cloud_path, selector_config=cfg.selector,
                        block_size=cfg.stereo.block_size, standoff=cfg.reach.standoff)
    built = build_diagram(cfg, meshcat=meshcat, click_queue=queue, pipelined_stereo=True,
                          wall_clock=clock, page=server)
    # The render engines' own threads (GL makes llvmpipe's when the diagram adds it).
    groups.update({t: "render" for t in _task_cpu() if t not in groups})
    server.start()
    groups.update({t: "page" for t in _task_cpu() if t not in groups})
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()                                            # the first render
    groups.update({t: "render" for t in _task_cpu() if t not in groups})
    clock.attach(sim)
    stereo, reach = built.systems["stereo"], built.systems["reach"]
    sc, rc = stereo.GetMyContextFromRoot(context), reach.GetMyContextFromRoot(context)
    publisher = built.systems["page"]      # its periodic publish runs on this thread
    with contextlib.redirect_stdout(io.StringIO()):
        log = EventLog(stream=io.StringIO())
    main_tid = threading.main_thread().native_id
    browser = None
    if page:
        url = server.url
        if os.environ.get("BENCH_VIEW_FPS"):   # the page's 3-D view frame cap (pick.js)
            url += f"&view_fps={os.environ['BENCH_VIEW_FPS']}"
        if os.environ.get("BENCH_VIEW_QUALITY"):   # the 3-D view's renderer (pick.js)
            url += f"&view_quality={os.environ['BENCH_VIEW_QUALITY']}"
        script = _PLAIN_BROWSER if os.environ.get("BENCH_BROWSER") == "plain" else _BROWSER
        browser = subprocess.Popen([sys.executable, "-c", script, url, CHROMIUM,
                                    *CHROMIUM_ARGS], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, text=True)
    samples: list[tuple[float, float]] = []                     # (wall, sim) per chunk
    publish_cpu = [0.0]
    render = {"seen": -1, "wall": 0.0}              # the published frames' render time

    def advance(until: float) -> None:
        while context.get_time() < until - 1e-9:
            sim.AdvanceTo(min(context.get_time() + 0.05, until))
            clock.pace(sim)
            log.update(context.get_time(), *statuses(built, context))
            samples.append((time.perf_counter(), context.get_time()))
            frame = stereo.frame(sc)
            if frame.index != render["seen"]:
                render["seen"] = frame.index
                render["wall"] += frame.timing.get("render_cpu", 0.0)

    # Warm-up (and, with the page, until it shows a frame), then the measured window.
    advance(1.0)
    if browser is not None:
        deadline = time.perf_counter() + 120
        while browser.stdout.readline().strip() != "open":
            if time.perf_counter() > deadline or browser.poll() is not None:
                raise RuntimeError("the browser did not open the page")
        advance(context.get_time() + 0.5)
    k = camera_intrinsics(cfg.stereo)
    X_WC = stereo.frame(sc).X_WC
    pixels = [project_to_pixel(X_WC, visible_surface_point(n, X_WC.translation()), k)[:2]
              for n in TARGETS]
    clicks: list[dict] = []
    stop = threading.Event()

    def client() -> None:
        i = 0
        while not stop.is_set():
            with urllib.request.urlopen(server.base_url + f"api/status?token={server.token}",
                                        timeout=10) as r:
                stamp = json.loads(r.read()).get("frame_stamp")
            u, v = pixels[i % len(pixels)]
            body = json.dumps({"u": u, "v": v, "stamp": stamp}).encode()
            req = urllib.request.Request(
                server.base_url + "api/click", data=body, method="POST",
                headers={"Content-Type": "application/json",
                         "X-Pickreach-Token": server.token})
            posted = time.perf_counter()
            with urllib.request.urlopen(req, timeout=30) as r:
                result = json.loads(r.read())
            clicks.append({"posted": posted, "answered": time.perf_counter(),
                           "accepted": bool(result.get("accepted")),
                           "reason": result.get("reason")})
            i += 1
            stop.wait(3.5)                          # the next target once this one is reached

    none = dict.fromkeys(BROWSER_PARTS, 0.0)
    if browser is not None:
        browser.stdin.write("start\n")
        browser.stdin.flush()
    cpu0, browser0 = _task_cpu(), _process_tree_cpu(browser.pid) if browser else none
    threads0 = _renderer_threads_cpu(browser.pid) if browser else {}
    check0 = _worker_processes_cpu()
    total0 = _process_cpu()
    stats0, sim0, wall0 = stereo.stats(sc), context.get_time(), time.perf_counter()
    publish0 = publisher.cpu_seconds
    render["wall"] = 0.0
    thread = threading.Thread(target=client, daemon=True) if moving else None
    if thread is not None:
        thread.start()
    # Each goal message the integrator handled: taken (its simulated goal_time) or refused
    # before moving (the feasibility check; the old goal kept, so its time is the chunk's end,
    # up to 0.05 simulated s late).
    handled: list[tuple[float, str]] = []           # (simulated time, "" or refusal reason)
    last_seq = reach.status_output_port().Eval(rc).goal_seq
    start = context.get_time()
    while context.get_time() < start + seconds - 1e-9:
        advance(context.get_time() + 0.05)
        status = reach.status_output_port().Eval(rc)
        if status.goal_seq != last_seq:
            if status.rejected:
                handled.append((context.get_time(), status.reason))
            elif status.goal_time is not None:
                handled.append((status.goal_time, ""))
            last_seq = status.goal_seq
    wall = time.perf_counter() - wall0
    sim_s = context.get_time() - sim0
    cpu1, browser1 = _task_cpu(), _process_tree_cpu(browser.pid) if browser else none
    threads1 = _renderer_threads_cpu(browser.pid) if browser else {}
    check1 = _worker_processes_cpu()
    total1 = _process_cpu()
    stats1 = stereo.stats(sc)
    python = {t.native_id: t.name for t in threading.enumerate()}
    publish_cpu[0] = publisher.cpu_seconds - publish0
    stop.set()
    if browser is not None:
        browser.stdin.close()
        browser.wait(timeout=30)
    server.stop()
    built.close()

    # Render CPU on the simulation thread: the published frames' own timings.
    render_main = render["wall"]
    split = {g: 0.0 for g in ("main", "render", "match", "page", "rest")}
    for tid, c in cpu1.items():
        used = c - cpu0.get(tid, 0.0)
        if tid == main_tid:
            group = "main"
        elif tid in groups and groups[tid] != "main":
            group = groups[tid]
        elif python.get(tid, "").startswith("stereo"):
            group = "match"
        elif tid in python:
            group = "page"
        else:
            group = "rest"
        split[group] += used
    # Threads that ended in the window (HTTP connections; with gl, the driver's own) count as page.
    ended = (total1 - total0) - sum(split.values())
    split["page"] += ended
    split["main"] -= render_main + publish_cpu[0]
    split["render"] += render_main
    split["page"] += publish_cpu[0]
    # A process that ended in the window is missing from browser1: counted as 0 from then.
    parts = {k: max(0.0, browser1[k] - browser0[k]) for k in BROWSER_PARTS}
    split["browser"] = sum(parts.values())
    split["check"] = check1 - check0

    # Click to goal: POST to the integrator taking the goal (its simulated goal_time, mapped
    # to wall time through the loop's chunk samples): the first goal after each accepted POST.
    walls, sims = np.array([s[0] for s in samples]), np.array([s[1] for s in samples])
    events = [(float(np.interp(t, sims, walls)), why) for t, why in handled]
    latency, refused, unseen = [], [], 0
    nexts = [c["posted"] for c in clicks[1:]] + [math.inf]
    for c, after in zip(clicks, nexts[:len(clicks)], strict=True):
        if not c["accepted"]:
            continue
        # This click's goal: the first handled after its POST (within one chunk's error) and
        # before the next click's.
        mine = [(w, why) for w, why in events if c["posted"] - 0.06 <= w < after - 0.06]
        if not mine:
            unseen += 1                 # e.g. posted at the window's end
        elif mine[0][1]:
            refused.append(mine[0][1])
        else:
            latency.append(mine[0][0] - c["posted"])
    # The CPU one stereo frame costs: its render (the rendered frames' own render CPU, over
    # the frames rendered) and its matching (the match group's CPU over the frames matched).
    frames = stats1.published - stats0.published
    rendered = stats1.rendered - stats0.rendered
    return {"renderer": renderer, "moving": moving, "page": page, "sim_s": sim_s,
            "wall_s": wall, "rtf": sim_s / wall,
            "frames": frames,
            "captured": stats1.captured - stats0.captured,
            "rendered": rendered,
            # With gl the driver renders in short-lived threads (counted as page above): here
            # they count as render.
            "render_ms_per_frame": 1000 * (split["render"] + (ended if renderer == "gl" else 0.0))
            / rendered if rendered else None,
            "ended_cpu": ended / sim_s,
            "match_ms_per_frame": 1000 * split["match"] / frames if frames else None,
            "busy": stats1.dropped_busy - stats0.dropped_busy,
            "late": stats1.dropped_late - stats0.dropped_late, "slips": clock.stats["slips"],
            "cpu": {g: v / sim_s for g, v in split.items()},
            "clicks": len(clicks), "rejected": [c["reason"] for c in clicks
                                                if not c["accepted"]],
            "answered_ms": [1000 * (c["answered"] - c["posted"]) for c in clicks],
            "to_goal_ms": [1000 * x for x in latency],
            "refused": refused, "unseen": unseen,
            "browser_parts": {k: v / sim_s for k, v in parts.items()},
            "renderer_threads": {k: (v - threads0.get(k, 0.0)) / sim_s
                                 for k, v in threads1.items() if v > threads0.get(k, 0.0)},
            "cv_threads": cv2.getNumThreads()}


# ------------------------------------------------------------------------------ the tables
class _Xvfb:
    """$DISPLAY if set, else an Xvfb started for the GL cases (None when it cannot start)."""

    def __init__(self) -> None:
        self.display = os.environ.get("DISPLAY")
        self.proc = None
        if self.display or shutil.which("Xvfb") is None:
            return
        for n in range(90, 140):
            if not os.path.exists(f"/tmp/.X11-unix/X{n}") and not os.path.exists(
                    f"/tmp/.X{n}-lock"):
                break
        self.proc = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1280x1024x24",
                                      "-nolisten", "tcp"], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while not os.path.exists(f"/tmp/.X11-unix/X{n}") and time.monotonic() < deadline:
            time.sleep(0.05)
        self.display = f":{n}" if os.path.exists(f"/tmp/.X11-unix/X{n}") else None

    def close(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


def _case_in_subprocess(case: dict, display: str | None, cwd: str | None = None) -> dict:
    """One live case in a new process, of this checkout or of the one at ``cwd``."""
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    if case["renderer"] == "gl":
        env["DISPLAY"] = display
    out = subprocess.run([sys.executable, "-m", "benchmarks.bench_realtime", "--case",
                          json.dumps(case)], env=env, capture_output=True, text=True,
                         timeout=1200, cwd=cwd)
    if out.returncode != 0:
        raise RuntimeError(f"case {case} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def live_table(seconds: float, renderers, pages, stereo: dict | None = None) -> None:
    xvfb = _Xvfb() if "gl" in renderers else None
    rows, latency_rows, budget_rows, browser_rows, refusals = [], [], [], [], []
    try:
        for renderer in renderers:
            if renderer == "gl" and (xvfb is None or xvfb.display is None):
                progress("gl: no $DISPLAY and Xvfb did not start: skipped")
                continue
            for page in pages:
                for moving in (False, True):
                    case = {"renderer": renderer, "moving": moving, "page": page,
                            "seconds": seconds}
                    if stereo:
                        case["overrides"] = {"stereo": stereo}
                    progress(f"live: {case}")
                    r = _case_in_subprocess(case, xvfb.display if xvfb else None)
                    c = r["cpu"]
                    rows.append([renderer, "moving" if moving else "idle",
                                 "open" if page else "-", f"{r['rtf']:.2f}",
                                 f"{r['frames'] / r['sim_s']:.1f}",
                                 f"{r['rendered']}/{r['captured']}", f"{r['busy']}",
                                 f"{r['late']}", f"{r['slips']}",
                                 *(f"{c[g] * 1000:.0f}" for g in (
                                     "main", "render", "match", "check", "page", "browser",
                                     "rest"))])
                    budget_rows.append(_budget_row(r))
                    if page:
                        b = r["browser_parts"]
                        browser_rows.append([renderer, "moving" if moving else "idle",
                                             *(f"{b[k] * 1000:.0f}" for k in BROWSER_PARTS),
                                             f"{sum(b.values()) * 1000:.0f}"])
                    if moving:
                        lat, ans = r["to_goal_ms"], r["answered_ms"]
                        latency_rows.append([
                            renderer, "open" if page else "-", f"{len(lat)}",
                            f"{np.median(ans):.0f}" if ans else "-",
                            f"{np.median(lat):.0f}" if lat else "-",
                            f"{np.max(lat):.0f}" if lat else "-",
                            f"{len(r['rejected'])}" + (f" {r['rejected']}"
                                                       if r["rejected"] else ""),
                            f"{len(r['refused'])}", f"{r['unseen']}"])
                        refusals.extend(r["refused"])
    finally:
        if xvfb is not None:
            xvfb.close()
    print_table(
        f"Table 1. Real-time mode (hmi_reach's loop, 1024x544, {seconds:g} simulated s per row "
        "after a 1 s warm-up" + (f"; stereo {stereo}" if stereo else "") + ")",
        ["renderer", "arm", "page", "RTF", "stereo Hz", "rendered", "busy", "late", "slips",
         "main", "render", "match", "check", "page", "browser", "rest"], rows, left=3, notes=[
            "stereo Hz = frames published per simulated second; rendered = captures rendered "
            "of those made (the others reused the last pair: nothing had moved); busy / late = "
            "captures dropped",
            "because the previous frame was still being matched / the simulation was behind "
            "the wall clock; slips = times the lost time was given up (> 0.5 s behind);",
            "CPU ms per simulated second: main = simulation thread less render and page work "
            "(physics, control, events), render = render calls' CPU + renderer threads, match = "
            "stereo worker + OpenCV pool, check = the feasibility worker's process,",
            "page = HTTP threads + the loop's publishing, browser = all Chromium processes, "
            "rest = Meshcat and the other threads; threads that ended in the window count as "
            "page (with gl that is mostly the GL driver's own short-lived threads).",
            "2 cores = 2000 ms per wall second.",
            "moving: a click over HTTP every 3.5 s, cycling shifter_handle, steering_wheel_hub, "
            "dashboard. Targets: RTF >= 0.95 with stereo >= 5 Hz (vtk) / >= 8 Hz (gl), page "
            "open, arm moving.",
        ])
    print_table(
        "Table 1b. The CPU budget of each row (ms of CPU; 2 cores give 2000 ms per wall second, "
        "2000 / RTF per simulated second)",
        ["renderer", "arm", "page", "render/frame", "match/frame", "others/s", "left/s",
         "ceiling Hz", "stereo Hz", "target Hz", "target needs/s"], budget_rows, left=3, notes=[
            "render/frame = render CPU per rendered pair (gl: with the driver's short-lived "
            "threads, table 1's page otherwise); match/frame = matching CPU per published "
            "frame; others = main + check + page + browser + rest per simulated s;",
            "left = 2000 / RTF - others: what stereo could have had; ceiling = left / the "
            "mean frame cost (render weighted by the share of captures rendered, + match);",
            "target needs = others + target Hz x (render + match) per frame, arm moving (every "
            "capture rendered): above 2000 / RTF the target cannot be met at these costs.",
        ])
    if browser_rows:
        print_table(
            "Table 1c. The browser's CPU by process (ms per simulated s, page open)",
            ["renderer", "arm", *BROWSER_PARTS, "total"], browser_rows, left=2, notes=[
                "renderer = the page's renderer process (its JavaScript: Meshcat's messages, "
                "the images, the status polls; layout and paint); gpu = the GPU process,",
                "with --disable-gpu SwiftShader's software WebGL (the 3-D view's draws, at most "
                "2 a second) and the compositor; browser = Chromium's browser process;",
                "driver = Playwright's node and its Python client (automation: not there for a "
                "user); other = Chromium's network and storage helpers.",
            ])
    if latency_rows:
        print_table(
            "Table 2. Click to goal in real-time mode (wall ms)",
            ["renderer", "page", "clicks", "POST answered", "to goal median", "to goal worst",
             "rejected", "refused", "unseen"], latency_rows, left=2, notes=[
                "POST answered = POST /api/click to its answer (the selector resolved it); to "
                "goal = POST to the integrator taking the goal (its simulated goal_time, mapped "
                "to wall",
                "time through the loop's chunks), over the goals taken. Target: <= 100 ms. "
                "rejected = by the selector; refused = before moving, by the",
                "integrator's feasibility check (the old goal kept); unseen = no goal handled "
                "before the next click or the window's end.",
                *(f"refused: {why}" for why in dict.fromkeys(refusals)),
            ])


TARGET_HZ = {"vtk": 5.0, "gl": 8.0}


def compare_table(against: list[str], seconds: float, repeats: int,
                  browsers: tuple[str, ...] = ("playwright",), rate: float | None = None,
                  stereo: dict | None = None) -> None:
    """The page's costs, vtk with the arm moving and the page open, in the checkouts at
    ``against`` (before) and in this one (after), in turn, ``repeats`` times each: on a
    machine whose load changes, before and after then see the same load. ``browsers``:
    "playwright" (the page driven by Playwright, as the issue measured it) and/or "plain"
    (Chromium with no automation client attached, what a user runs). ``rate``: every tree's
    simulation paced at that realtime rate (RealtimeConfig.rate) instead of 1, so that rows
    whose trees can keep it have the same RTF (a cost per simulated second depends on it);
    ``stereo``: StereoConfig overrides for every tree (e.g. a rate_hz all of them keep, so
    that all push as many frames per simulated second)."""
    rows, trees = [], [*((d, d) for d in against), ("this checkout", None)]
    for i in range(repeats):
        for browser in browsers:
            for label, cwd in trees:
                case = {"renderer": "vtk", "moving": True, "page": True, "seconds": seconds}
                overrides = {**({"realtime": {"rate": rate}} if rate is not None else {}),
                             **({"stereo": stereo} if stereo else {})}
                if overrides:
                    case["overrides"] = overrides
                progress(f"compare {label} {browser} {i + 1}/{repeats}: {case}")
                os.environ["BENCH_BROWSER"] = browser
                r = _case_in_subprocess(case, None, cwd=cwd)
                b, per_wall = r["browser_parts"], r["sim_s"] / r["wall_s"]
                if browser == "plain" and b["driver"] > 0.02:
                    # A checkout whose bench_realtime predates BENCH_BROWSER (81afb25's) drives
                    # the page with Playwright whatever it is asked.
                    raise RuntimeError(f"{label}: the page was driven ({b['driver'] * 1000:.0f} "
                                       "ms/s of driver CPU): its bench_realtime has no plain "
                                       "browser; give it this one's _PLAIN_BROWSER")
                main = r.get("renderer_threads", {}).get("chromium")
                rows.append([label, browser, f"{i + 1}", f"{r['rtf']:.2f}",
                             f"{r['frames'] / r['sim_s']:.1f}", f"{r['cpu']['page'] * 1000:.0f}",
                             f"{b['renderer'] * 1000:.0f}",
                             f"{main * 1000:.0f}" if main is not None else "-",
                             f"{b['gpu'] * 1000:.0f}", f"{sum(b.values()) * 1000:.0f}",
                             f"{r['cpu']['page'] * per_wall * 1000:.0f}",
                             f"{b['renderer'] * per_wall * 1000:.0f}"])
    os.environ.pop("BENCH_BROWSER", None)
    print_table(
        f"Table 0. The page's CPU in {', '.join(against)} and this checkout, in turn, same run: "
        f"vtk, arm moving, page open, 1024x544, {seconds:g} simulated s per row"
        + (f", paced at realtime rate {rate:g}" if rate is not None else "")
        + (f"; stereo {stereo}" if stereo else ""),
        ["tree", "browser", "run", "RTF", "stereo Hz", "page ms/s", "renderer ms/s",
         "its main ms/s", "gpu ms/s", "browser ms/s", "page ms/wall s", "renderer ms/wall s"],
        rows, left=3, notes=[
            "ms/s = CPU ms per simulated second (the target's unit); ms/wall s = the same per "
            "wall second (an RTF below 1 gives each simulated second more wall time, and more "
            "stereo frames, so per simulated second costs grow as the RTF falls: compare rows "
            "of like RTF); page = the PickServer's threads + the publisher; renderer = "
            "Chromium's page renderer process, its main = that process's main thread "
            "(JavaScript, style, layout, the WebSocket messages); browser = every Chromium "
            "process with the driver (playwright: its node and Python client; plain: none)."])


def _budget_row(r: dict) -> list[str]:
    """Table 1b's row for one live case."""
    c = {g: v * 1000 for g, v in r["cpu"].items()}
    others = c["main"] + c["check"] + c["page"] + c["browser"] + c["rest"]
    if r["renderer"] == "gl":           # the driver's short-lived threads render (run_case)
        others -= r["ended_cpu"] * 1000
    capacity = 2000.0 / r["rtf"]
    render, match = r["render_ms_per_frame"], r["match_ms_per_frame"]
    share = r["rendered"] / r["captured"] if r["captured"] else 0.0
    mean = (render or 0.0) * share + (match or 0.0)
    target = TARGET_HZ.get(r["renderer"], 5.0)
    full = (render or 0.0) + (match or 0.0)
    return [r["renderer"], "moving" if r["moving"] else "idle", "open" if r["page"] else "-",
            f"{render:.0f}" if render else "-", f"{match:.0f}" if match else "-",
            f"{others:.0f}", f"{capacity - others:.0f}",
            f"{(capacity - others) / mean:.1f}" if mean > 0 else "-",
            f"{r['frames'] / r['sim_s']:.1f}", f"{target:g}",
            f"{others + target * full:.0f}" if render and match else "-"]


def _deterministic_run(cfg, seconds: float, *, pipelined: bool) -> dict:
    from pydrake.systems.analysis import Simulator

    from diagram.build import build_diagram

    built = build_diagram(cfg, pipelined_stereo=pipelined)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    sim.AdvanceTo(0.3)                              # warm-up: first renders, caches
    stereo = built.systems.get("stereo")
    sc = stereo.GetMyContextFromRoot(context) if stereo is not None else None
    s0 = stereo.stats(sc) if stereo is not None else None
    cpu0 = time.thread_time()
    t0 = context.get_time()
    wall0 = time.perf_counter()
    sim.AdvanceTo(t0 + seconds)
    wall = time.perf_counter() - wall0
    main = time.thread_time() - cpu0
    out = {"wall": wall, "rtf": seconds / wall, "main": main / seconds}
    if stereo is not None:
        s1 = stereo.stats(sc)
        out.update(frames=s1.published - s0.published, rendered=s1.rendered - s0.rendered,
                   captured=s1.captured - s0.captured)
        stereo.close()
    return out


def deterministic_table(seconds: float, resolutions) -> None:
    from diagram.config import Config

    base = Config().with_overrides(meshcat={"enabled": False})
    bare = dataclasses.replace(base, with_stereo=False, with_selector=False, with_reach=False)
    progress(f"deterministic: bare plant, {seconds:g} simulated s")
    physics = _deterministic_run(bare, seconds, pipelined=False)
    rows = []
    for w, h in resolutions:
        cfg = base.with_overrides(stereo={"width": w, "height": h}, neck_scan={"enabled": True})
        for pipelined in (False, True):
            mode = "pipelined" if pipelined else "synchronous"
            progress(f"deterministic: {w}x{h} {mode}, {seconds:g} simulated s")
            r = _deterministic_run(cfg, seconds, pipelined=pipelined)
            rows.append([f"{w}x{h}", mode, f"{r['rtf']:.2f}", f"{r['wall'] / seconds * 1000:.0f}",
                         f"{r['main'] * 1000:.0f}", f"{r['frames']}",
                         f"{r['rendered']}/{r['captured']}"])
    print_table(
        f"Table 3. Deterministic mode (no frame dropped; scripted_reach, tests, hmi_reach "
        f"--deterministic), neck scanning, {seconds:g} simulated s per row, without Meshcat",
        ["resolution", "stereo", "RTF", "wall ms/s", "main CPU ms/s", "frames", "rendered"],
        rows, left=2, notes=[
            f"the bare plant alone: {physics['wall'] / seconds * 1000:.0f} ms per simulated s "
            f"(RTF {physics['rtf']:.2f}); main CPU = the simulation thread's CPU per simulated "
            "second.",
        ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_realtime",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="vtk only, page open only, 10 s rows, 1024x544 deterministic")
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="simulated s per row (default %(default)s; at least 10 for the "
                             "issue's measurements)")
    parser.add_argument("--renderers", default="vtk,gl",
                        help="comma-separated renderers for table 1 (default %(default)s)")
    parser.add_argument("--no-page", action="store_true", help="never open the page")
    parser.add_argument("--live-only", action="store_true", help="only tables 1 and 2")
    parser.add_argument("--stereo", action="append", default=[], metavar="FIELD=VALUE",
                        help="a StereoConfig override for the live cases (with --against: "
                             "for every tree's), the value as JSON (e.g. --stereo "
                             "coarse_to_fine=true); repeatable")
    parser.add_argument("--against", default=None, metavar="DIR[,DIR]",
                        help="only the page's costs, before (the checkouts at DIR, comma-"
                             "separated) and after (this one), in turn")
    parser.add_argument("--browsers", default="playwright", metavar="KIND[,KIND]",
                        help="with --against: playwright (driven, as the issue measured) "
                             "and/or plain (no automation client attached)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per tree with --against")
    parser.add_argument("--rate", type=float, default=None,
                        help="with --against: pace every tree at this realtime rate (below "
                             "what the slowest keeps: rows of the same RTF)")
    parser.add_argument("--case", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.case is not None:                        # one live case, in this process
        case = json.loads(args.case)
        with contextlib.redirect_stdout(sys.stderr):
            result = run_case(case["renderer"], case["moving"], case["page"], case["seconds"],
                              overrides=case.get("overrides"))
        print(json.dumps(result))
        return 0
    if args.seconds <= 0:
        parser.error("--seconds must be positive")
    from diagram.config import StereoConfig

    stereo = {}
    for item in args.stereo:
        name, sep, value = item.partition("=")
        if not sep or name not in StereoConfig.__dataclass_fields__:
            parser.error(f"--stereo {item!r}: want FIELD=VALUE with a StereoConfig field")
        try:
            stereo[name] = json.loads(value)
        except json.JSONDecodeError:
            stereo[name] = value                      # a bare string, e.g. mode=sgbm
    if args.against is not None:
        print_header("pickreach: the page's CPU, before and after")
        if args.rate is not None and not 0 < args.rate <= 1:
            parser.error(f"--rate {args.rate!r}: want a realtime rate in (0, 1]")
        compare_table(args.against.split(","), args.seconds, args.repeats,
                      tuple(args.browsers.split(",")), args.rate, stereo)
        return 0
    renderers = ("vtk",) if args.quick else tuple(args.renderers.split(","))
    have_browser = os.path.exists(CHROMIUM)
    pages = (False,) if args.no_page or not have_browser else \
        ((True,) if args.quick else (True, False))
    print_header("pickreach whole-diagram speed" + (" (--quick)" if args.quick else ""))
    live_table(args.seconds, renderers, pages, stereo)
    if not args.live_only:
        deterministic_table(args.seconds, ((1024, 544),) if args.quick else RESOLUTIONS)
    return 0


if __name__ == "__main__":
    sys.exit(main())
