// The picking page: polls the PickServer's API, shows the cloud and left images, the last pick
// and the arm status; turns a click on the cloud image (or a shift-click on a cloud point in the
// embedded Meshcat view) into POST /api/click with the stamp of the frame on screen.
"use strict";

(function () {
  const FRAME_POLL_MS = 200;
  const LEFT_POLL_MS = 500;
  const STATUS_POLL_MS = 400;
  const RAY_THRESHOLD_M = 0.01;   // THREE.Raycaster params.Points.threshold
  const DRAG_PIXELS = 4;          // a pointer that moved further is a drag, not a click

  const $ = (id) => document.getElementById(id);
  const state = {
    displayedStamp: null,   // X-Stamp of the cloud image on screen
    status: null,           // latest /api/status
    config: null,           // /api/config
    lastPickSeq: 0,         // newest pick shown (server's last_pick_seq / X-Pick-Seq)
    clicksSent: 0,
    viewer: null,
  };

  // ---- formatting -------------------------------------------------------------------------

  function mm(metres) {
    return Number.isFinite(metres) ? (metres * 1000).toFixed(1) : "?";
  }

  function seconds(s) {
    return Number.isFinite(s) ? s.toFixed(3) + " s" : "?";
  }

  function xyzOf(value) {
    if (Array.isArray(value)) return value;
    if (value && Array.isArray(value.xyz)) return value.xyz;
    if (value && Array.isArray(value.point)) return value.point;
    return null;
  }

  function describePick(result) {
    if (!result || typeof result !== "object") return ["error", "no answer"];
    if (result.accepted === true) {
      const p = result.point || {};
      const xyz = xyzOf(p) || [];
      let text = `Accepted: x ${mm(xyz[0])} mm, y ${mm(xyz[1])} mm, z ${mm(xyz[2])} mm`;
      if (Number.isFinite(result.uncertainty)) text += ` ± ${mm(result.uncertainty)} mm`;
      text += `\nframe ${p.frame || "?"}, stamp ${seconds(p.stamp)}`;
      if (Array.isArray(result.pixel)) {
        const px = result.pixel.map((c) => (Number.isInteger(c) ? String(c) : Number(c).toFixed(1)));
        text += `, pixel (${px.join(", ")})`;
      }
      if (Number.isFinite(result.support)) text += `, support ${result.support}`;
      return ["accepted", text];
    }
    if (result.accepted === false) return ["rejected", `Rejected: ${result.reason || "no reason given"}`];
    if (result.error) return ["error", `Error: ${result.error}`];
    return ["queued", `Queued: ${result.reason || "waiting for the simulation"}`];
  }

  function showPick(result, origin) {
    const [kind, text] = describePick(result);
    const box = $("pick-result");
    box.dataset.state = kind;
    box.textContent = text;
    const log = $("pick-log");
    const item = document.createElement("li");
    item.textContent = `${origin}: ${text.split("\n")[0]}`;
    log.prepend(item);
    while (log.children.length > 6) log.lastChild.remove();
  }

  function showMessage(kind, text) {
    const box = $("pick-result");
    box.dataset.state = kind;
    box.textContent = text;
  }

  function setConnection(ok) {
    const el = $("connection");
    el.dataset.state = ok ? "ok" : "lost";
    el.textContent = ok ? "connected" : "server unreachable, retrying…";
  }

  // ---- images -----------------------------------------------------------------------------

  // Polls an image endpoint and shows each new frame; onShown(stamp) runs once the frame is on
  // screen, so a click always pairs the picture under the cursor with its own stamp.
  function startImagePoller(url, img, stampEl, intervalMs, onShown) {
    let etag = null;
    let shownUrl = null;

    function display(blob, stamp) {
      return new Promise((resolve) => {
        const objectUrl = URL.createObjectURL(blob);
        img.onload = () => {
          if (shownUrl) URL.revokeObjectURL(shownUrl);
          shownUrl = objectUrl;
          onShown(stamp);
          resolve(true);
        };
        img.onerror = () => {
          URL.revokeObjectURL(objectUrl);
          resolve(false);
        };
        img.src = objectUrl;
      });
    }

    async function tick() {
      try {
        const headers = etag ? { "If-None-Match": etag } : {};
        const response = await fetch(url, { cache: "no-store", headers });
        setConnection(true);
        if (response.status === 200) {
          const stamp = parseFloat(response.headers.get("X-Stamp"));
          const blob = await response.blob();
          if (await display(blob, stamp)) etag = response.headers.get("ETag");
        } else if (response.status === 503) {
          if (!shownUrl) stampEl.textContent = "waiting for the first frame…";
        } else if (response.status !== 304) {
          stampEl.textContent = `frame request answered ${response.status}`;
        }
      } catch (error) {
        setConnection(false);
      }
      setTimeout(tick, intervalMs);
    }
    tick();
  }

  // ---- clicks -----------------------------------------------------------------------------

  async function sendClick(u, v, stamp, origin) {
    const n = ++state.clicksSent;
    showMessage("queued", `Sending ${origin} click #${n}: pixel (${u.toFixed(1)}, ${v.toFixed(1)}) `
      + `of the frame stamped ${seconds(stamp)}…`);
    let result;
    try {
      const response = await fetch("/api/click", {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ u: u, v: v, stamp: stamp }),
        cache: "no-store",
      });
      const seq = parseInt(response.headers.get("X-Pick-Seq"), 10);
      if (Number.isFinite(seq)) state.lastPickSeq = Math.max(state.lastPickSeq, seq);
      result = await response.json();
    } catch (error) {
      result = { error: `the click could not be sent (${error.message})` };
    }
    showPick(result, `${origin} click #${n}`);
  }

  function onCloudClick(event) {
    const img = $("cloud");
    if (state.displayedStamp === null || !img.naturalWidth || !img.clientWidth) {
      showMessage("error", "No frame on screen yet; wait for the cloud image.");
      return;
    }
    // Image pixels whatever the CSS scaling (the image has no border or padding), with integer
    // values at pixel centres as the selector rounds them: pixel k spans [k - 0.5, k + 0.5).
    const u = (event.offsetX / img.clientWidth) * img.naturalWidth - 0.5;
    const v = (event.offsetY / img.clientHeight) * img.naturalHeight - 0.5;
    const marker = $("cloud-marker");
    marker.style.left = `${event.offsetX}px`;
    marker.style.top = `${event.offsetY}px`;
    marker.hidden = false;
    sendClick(u, v, state.displayedStamp, "image");
  }

  // ---- status -----------------------------------------------------------------------------

  function describeArm(status) {
    const lines = [];
    const goal = status.goal;
    const goalXyz = xyzOf(goal);
    if (goalXyz) {
      const frame = goal && goal.frame ? ` in ${goal.frame}` : "";
      lines.push(`goal: x ${mm(goalXyz[0])} mm, y ${mm(goalXyz[1])} mm, z ${mm(goalXyz[2])} mm${frame}`);
    } else {
      lines.push("goal: none");
    }
    lines.push(`hand error: ${Number.isFinite(status.hand_error) ? mm(status.hand_error) + " mm" : "?"}`);
    lines.push(`sim time: ${seconds(status.sim_time)}`);
    if (status.arm && typeof status.arm === "object") {
      for (const [key, value] of Object.entries(status.arm)) {
        lines.push(`${key}: ${typeof value === "object" ? JSON.stringify(value) : value}`);
      }
    }
    return lines.join("\n");
  }

  async function pollStatus() {
    try {
      const response = await fetch("/api/status", { cache: "no-store" });
      if (response.ok) {
        const status = await response.json();
        state.status = status;
        $("arm-status").textContent = describeArm(status);
        if (status.last_pick_seq > state.lastPickSeq && status.last_pick) {
          state.lastPickSeq = status.last_pick_seq;
          showPick(status.last_pick, "pick");
        }
      }
    } catch (error) {
      setConnection(false);
    }
    setTimeout(pollStatus, STATUS_POLL_MS);
  }

  // ---- 3-D view (Meshcat) -----------------------------------------------------------------

  function note3d(text) {
    $("meshcat-note").textContent = text;
  }

  function cloudPath() {
    let path = (state.status && state.status.cloud_path) || state.config.cloud_path;
    if (!path.startsWith("/")) path = "/drake/" + path;  // Drake's relative Meshcat paths
    return path;
  }

  function isShown(object) {
    for (let o = object; o; o = o.parent) if (!o.visible) return false;
    return true;
  }

  // THREE.Points under a Meshcat path, found by walking the viewer's scene tree by name.
  function findCloudObjects(path) {
    const viewer = state.viewer;
    if (!viewer) return [];
    let node = viewer.scene_tree;
    for (const name of path.split("/").filter((s) => s.length > 0)) {
      node = node && node.children ? node.children[name] : undefined;
      if (!node) return [];
    }
    const found = [];
    node.object.traverse((o) => { if (o.isPoints && isShown(o)) found.push(o); });
    return found;
  }

  // The hit cloud point in the cloud object's own frame, which is the left optical frame.
  function localPoint(hit) {
    const THREE = MeshCat.THREE;
    const position = hit.object.geometry && hit.object.geometry.attributes.position;
    if (position && Number.isInteger(hit.index) && hit.index < position.count) {
      return new THREE.Vector3(position.getX(hit.index), position.getY(hit.index),
        position.getZ(hit.index));
    }
    return hit.object.worldToLocal(hit.point.clone());
  }

  function pick3d(clientX, clientY) {
    const THREE = MeshCat.THREE;
    const viewer = state.viewer;
    const camera = state.status && state.status.camera;
    if (!camera || !["fx", "fy", "cx", "cy"].every((k) => Number.isFinite(camera[k]))) {
      showMessage("error", "3-D pick: /api/status has no camera intrinsics yet.");
      return;
    }
    if (state.displayedStamp === null) {
      showMessage("error", "3-D pick: no cloud frame on screen yet.");
      return;
    }
    const path = cloudPath();
    const clouds = findCloudObjects(path);
    if (clouds.length === 0) {
      showMessage("error", `3-D pick: no point cloud at ${path} in the 3-D view.`);
      return;
    }
    const canvas = viewer.renderer.domElement;
    const rect = canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((clientX - rect.left) / rect.width) * 2 - 1,
      -((clientY - rect.top) / rect.height) * 2 + 1);
    viewer.scene.updateMatrixWorld(true);
    viewer.camera.updateMatrixWorld(true);
    const raycaster = new THREE.Raycaster();
    raycaster.params.Points.threshold = RAY_THRESHOLD_M;
    raycaster.setFromCamera(ndc, viewer.camera);
    const hits = raycaster.intersectObjects(clouds, false);
    if (hits.length === 0) {
      showMessage("rejected", `3-D pick: no cloud point within ${RAY_THRESHOLD_M * 100} cm of the ray.`);
      return;
    }
    // Of the points near the front of the ray, take the one closest to it.
    const front = hits.filter((h) => h.distance < hits[0].distance + 0.05);
    const hit = front.reduce((a, b) => (b.distanceToRay < a.distanceToRay ? b : a));
    const p = localPoint(hit);
    if (!(p.z > 0)) {
      showMessage("rejected", `3-D pick: the point is not in front of the camera (z = ${p.z.toFixed(3)} m).`);
      return;
    }
    // Pinhole projection; integer (u, v) are pixel centres, as for image clicks.
    const u = camera.fx * p.x / p.z + camera.cx;
    const v = camera.fy * p.y / p.z + camera.cy;
    sendClick(u, v, state.displayedStamp, "3-D");
  }

  function watchShiftClicks(pane) {
    let down = null;
    pane.addEventListener("pointerdown", (e) => {
      down = e.shiftKey ? { x: e.clientX, y: e.clientY } : null;
    }, true);
    pane.addEventListener("pointerup", (e) => {
      const start = down;
      down = null;
      if (!start || !e.shiftKey) return;
      if (Math.hypot(e.clientX - start.x, e.clientY - start.y) > DRAG_PIXELS) return;
      try {
        pick3d(e.clientX, e.clientY);
      } catch (error) {
        showMessage("error", `3-D pick failed: ${error.message}`);
      }
    }, true);
  }

  function connectViewer(isReconnect) {
    const viewer = state.viewer;
    const url = state.config.meshcat_ws_url;
    if (isReconnect) {
      // The server resends its whole scene on connect; drop ours so nothing stale remains.
      try { viewer.handle_command({ type: "delete", path: "/drake" }); } catch (e) { /* empty */ }
    }
    try {
      viewer.connect(url);
    } catch (error) {
      note3d(`Could not open the Meshcat websocket ${url}: ${error.message}; retrying…`);
      setTimeout(() => connectViewer(true), 2000);
      return;
    }
    const ws = viewer.connection;
    ws.addEventListener("open", () => {
      note3d(`Connected to Meshcat at ${state.config.meshcat_url}. `
        + "Shift-click a point of the stereo cloud to pick it.");
    });
    ws.addEventListener("close", () => {
      note3d(`Meshcat at ${state.config.meshcat_url} is not answering; retrying…`);
      setTimeout(() => connectViewer(true), 2000);
    });
  }

  function startViewer() {
    const pane = $("meshcat-pane");
    if (typeof MeshCat === "undefined" || !MeshCat.Viewer || !MeshCat.THREE) {
      note3d("The Meshcat script loaded but defines no MeshCat.Viewer.");
      return;
    }
    try {
      state.viewer = new MeshCat.Viewer(pane);
    } catch (error) {
      note3d(`The 3-D viewer could not start (is WebGL available?): ${error.message}`);
      return;
    }
    watchShiftClicks(pane);
    connectViewer(false);
  }

  function loadViewerScript(urls, index) {
    if (index >= urls.length) {
      note3d(`Could not load the Meshcat viewer from ${state.config.meshcat_url}; retrying…`);
      setTimeout(() => fetchConfig().then((c) => loadViewerScript(c.meshcat_script_urls, 0)), 3000);
      return;
    }
    const script = document.createElement("script");
    script.src = urls[index];
    script.onload = startViewer;
    script.onerror = () => {
      script.remove();
      loadViewerScript(urls, index + 1);
    };
    document.head.appendChild(script);
  }

  async function fetchConfig() {
    for (;;) {
      try {
        const response = await fetch("/api/config", { cache: "no-store" });
        if (response.ok) {
          state.config = await response.json();
          return state.config;
        }
      } catch (error) {
        setConnection(false);
      }
      await new Promise((resolve) => setTimeout(resolve, 1000));
    }
  }

  async function setup3d() {
    const config = await fetchConfig();
    if (!config.meshcat_url) {
      $("meshcat-wrap").hidden = true;
      note3d("No 3-D view: the PickServer was started without meshcat_url.");
      return;
    }
    note3d(`Loading the Meshcat viewer from ${config.meshcat_url}…`);
    loadViewerScript(config.meshcat_script_urls, 0);
  }

  // ---- start ------------------------------------------------------------------------------

  $("cloud").addEventListener("click", onCloudClick);
  startImagePoller("/api/frame", $("cloud"), $("cloud-stamp"), FRAME_POLL_MS, (stamp) => {
    state.displayedStamp = stamp;
    $("cloud-stamp").textContent = `stamp ${seconds(stamp)}`;
    $("cloud-stamp").dataset.stamp = String(stamp);
  });
  startImagePoller("/api/left", $("left"), $("left-stamp"), LEFT_POLL_MS, (stamp) => {
    $("left-stamp").textContent = `stamp ${seconds(stamp)}`;
  });
  pollStatus();
  setup3d();

  // For tests and the console.
  window.pickreach = { state, findCloudObjects, pick3d, sendClick };
})();
