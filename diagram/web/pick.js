// The picking page: polls the PickServer's API, shows the cloud and left images, the picks and
// the arm status; turns a click on the cloud image into POST /api/click with the stamp of the
// frame on screen, and a shift-click on a cloud point in the embedded Meshcat view into one with
// the stamp of the cloud drawn there.
"use strict";

(function () {
  const FRAME_POLL_MS = 200;
  const LEFT_POLL_MS = 500;
  const STATUS_POLL_MS = 400;
  const PICK_TOLERANCE_PX = 6;    // a 3-D pick takes the cloud point nearest the cursor within this
  const FRONT_MARGIN_M = 0.05;    // ... among the points at most this far behind the nearest one
  const DRAG_PIXELS = 4;          // a pointer that moved further is a drag, not a click
  const LOG_LENGTH = 30;
  const MARKS_SHOWN = 6;          // the last picks drawn on the image, fading with age
  const VIEWS_KEPT = 100;         // camera poses of the frames shown, by stamp
  // Camera poses closer than this are one view: 3 mm and 3 mrad move a marker by about 2 px
  // at 0.6 m (a seated robot's head sways that much while the arm moves; a neck scan, more).
  const SAME_VIEW_M = 3e-3;
  const SAME_VIEW_ROTATION = 3e-3;
  const PLOT_SECONDS = 20;        // simulated seconds of hand error in the plot
  const MAGNIFY = 8;              // magnifier: screen pixels per image pixel

  const $ = (id) => document.getElementById(id);

  // The run's token, from the URL the server printed (http://127.0.0.1:7001/?token=...); every
  // /api/* call sends it as a header. Without it the API answers 403.
  const TOKEN = new URLSearchParams(window.location.search).get("token");

  function api(path, options) {
    const init = Object.assign({ cache: "no-store" }, options || {});
    init.headers = Object.assign({}, init.headers || {}, TOKEN ? { "X-Pickreach-Token": TOKEN } : {});
    return fetch(path, init).then((response) => {
      if (response.status === 403) showRefusal(response.clone());
      return response;
    });
  }

  // A refused API call: say why, once, where the connection state is shown.
  let refusalShown = false;
  async function showRefusal(response) {
    if (refusalShown) return;
    refusalShown = true;
    let message = "";
    try { message = (await response.json()).error || ""; } catch (e) { /* not JSON */ }
    const el = $("connection");
    el.dataset.state = "refused";
    if (TOKEN && state.instance !== null && message.startsWith("wrong token")) {
      // This page talked to a server with this token before: that server was restarted.
      el.dataset.state = "restarted";
      el.textContent = "pickreach was restarted: open the new URL printed in the terminal";
      return;
    }
    el.textContent = TOKEN ? `refused by the server: ${message}`
      : "this page needs the run's token: open the URL the example printed "
        + "(http://…/?token=…)";
  }
  const state = {
    displayedStamp: null,   // X-Stamp of the cloud image on screen
    displayedSize: null,    // its [width, height] in pixels (naturalWidth is 0 while a new
                            // frame loads, and the old one is still on screen)
    status: null,           // latest /api/status
    config: null,           // /api/config
    loggedSeqs: new Set(),  // seq of every pick logged so far
    newestSeq: 0,           // newest pick shown in #pick-result
    instance: null,         // /api/status server_instance the picks belong to
    stopped: null,          // "the simulation stopped: ..." once /api/status says so
    statusFailures: 0,      // /api/status polls that got no answer
    refusedShown: new Set(),  // picks whose goal refusal has been shown in #pick-result
    clicksSent: 0,
    viewer: null,
    displayedPose: null,    // X_WC of the frame on screen (12 numbers, row-major 3x4) or null
    views: new Map(),       // stamp -> X_WC of the frames shown
    hover: null,            // the last /api/probe answer under the cursor
    preview: null,          // {u, v, stamp, origin, probe}: a target waiting for Enter
    marks: [],              // {u, v, stamp, accepted, seq}, newest last
    fit: null,              // the newest accepted grasp: {fit, grasp, stamp} (camera frame)
    errorSeries: [],        // [sim_time, hand_error] for the plot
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

  // The pixel the selector takes for continuous (u, v): pixel k spans [k - 0.5, k + 0.5).
  function pixelOf(u, v) {
    return [Math.floor(u + 0.5), Math.floor(v + 0.5)];
  }

  function describePick(result) {
    if (!result || typeof result !== "object") return ["error", "no answer"];
    if (result.accepted === true) {
      const p = result.point || {};
      const xyz = xyzOf(p) || [];
      let text = `Accepted: x ${mm(xyz[0])} mm, y ${mm(xyz[1])} mm, z ${mm(xyz[2])} mm`;
      if (Number.isFinite(result.uncertainty)) text += ` ± ${mm(result.uncertainty)} mm`;
      text += `\nframe ${p.frame || "?"}, stamp ${seconds(p.stamp)}`;
      if (Array.isArray(result.pixel) && result.pixel.length === 2) {
        text += `, pixel (${pixelOf(Number(result.pixel[0]), Number(result.pixel[1])).join(", ")})`;
      }
      if (Number.isFinite(result.support)) text += `, support ${result.support}`;
      const fit = result.fit;
      if (fit && fit.accepted) {
        const what = result.mode === "wheel" ? "Wheel (torus)" : "Handle (sphere)";
        const c = Array.isArray(fit.center) ? fit.center : [];
        text = `${what} grasp: fit centre x ${mm(c[0])} mm, y ${mm(c[1])} mm, z ${mm(c[2])} mm, `
          + `residual ${mm(fit.residual)} mm, ${fit.inliers} inliers from ${fit.seeds} click(s)`
          + `\ngrasp point ${text.slice("Accepted: ".length)}`;
      }
      return ["accepted", text];
    }
    if (result.accepted === false) return ["rejected", `Rejected: ${result.reason || "no reason given"}`];
    if (result.error) return ["error", `Error: ${result.error}`];
    return ["queued", `Queued: ${result.reason || "waiting for the simulation"}`];
  }

  function showMessage(kind, text) {
    const box = $("pick-result");
    box.dataset.state = kind;
    box.textContent = text;
  }

  // Every pick the simulation resolved, once, by its seq (from /api/status "picks" or from the
  // answer to this page's click, whichever comes first); #pick-result shows the newest.
  function recordPick(pick) {
    if (!pick || !Number.isInteger(pick.seq) || state.loggedSeqs.has(pick.seq)) return;
    state.loggedSeqs.add(pick.seq);
    addMark(pick);
    if (pick.accepted === true && pick.fit && pick.fit.accepted && pick.grasp
        && (!state.fit || pick.seq > state.fit.seq)) {
      state.fit = { fit: pick.fit, grasp: pick.grasp, stamp: pick.image_stamp, seq: pick.seq };
    }
    const [kind, text] = describePick(pick);
    const log = $("pick-log");
    const item = document.createElement("li");
    item.value = pick.seq;
    item.dataset.seq = String(pick.seq);
    item.textContent = `${pick.source || "pick"}: ${text.split("\n")[0]}`;
    const later = Array.from(log.children).find((li) => Number(li.dataset.seq) < pick.seq);
    log.insertBefore(item, later || null);
    while (log.children.length > LOG_LENGTH) log.lastChild.remove();
    if (pick.seq > state.newestSeq) {
      state.newestSeq = pick.seq;
      showMessage(kind, text);
    }
  }

  function setConnection(ok) {
    const el = $("connection");
    if (refusalShown) return;
    if (state.stopped) {      // the simulation died: say that, not "unreachable"
      el.dataset.state = "stopped";
      el.textContent = state.stopped;
      return;
    }
    el.dataset.state = ok ? "ok" : "lost";
    el.textContent = ok ? "connected" : "server unreachable, retrying…";
  }

  // ---- images -----------------------------------------------------------------------------

  // Polls an image endpoint and shows each new frame; onShown(stamp) runs once the frame is on
  // screen, so a click always pairs the picture under the cursor with its own stamp. With
  // longPoll, it asks for a frame after the one on screen (?after=STAMP): the server answers
  // when a new one is published (or 204 after a while), and the next ask follows at once.
  function startImagePoller(url, img, stampEl, intervalMs, onShown, longPoll) {
    let etag = null;
    let shownUrl = null;
    let shownStamp = null;

    function display(blob, stamp, pose) {
      return new Promise((resolve) => {
        const objectUrl = URL.createObjectURL(blob);
        img.onload = () => {
          if (shownUrl) URL.revokeObjectURL(shownUrl);
          shownUrl = objectUrl;
          onShown(stamp, img.naturalWidth, img.naturalHeight, pose);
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
      const started = performance.now();
      let next = intervalMs;
      try {
        const headers = etag ? { "If-None-Match": etag } : {};
        const query = longPoll && shownStamp !== null ? `?after=${shownStamp}` : "";
        const response = await api(url + query, { headers });
        setConnection(true);
        if (response.status === 200) {
          const stamp = parseFloat(response.headers.get("X-Stamp"));
          const pose = parsePose(response.headers.get("X-Camera-Pose"));
          const blob = await response.blob();
          if (await display(blob, stamp, pose)) {
            etag = response.headers.get("ETag");
            shownStamp = stamp;
          }
          if (longPoll) next = 0;
        } else if (response.status === 503) {
          if (!shownUrl) stampEl.textContent = "waiting for the first frame…";
        } else if (response.status === 204) {
          next = Math.max(0, intervalMs - (performance.now() - started));
        } else if (response.status !== 304) {
          stampEl.textContent = `frame request answered ${response.status}`;
        }
      } catch (error) {
        setConnection(false);
      }
      setTimeout(tick, next);
    }
    tick();
  }

  // ---- stop and undo ------------------------------------------------------------------------

  // Stop and undo (POST /api/stop, /api/undo); "open" and "close" go to POST /api/hand.
  async function sendCommand(kind) {
    const out = document.getElementById("command-result");
    out.textContent = `${kind}…`;
    const hand = kind === "open" || kind === "close";
    try {
      const response = await api(hand ? "/api/hand" : `/api/${kind}`, {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: hand ? JSON.stringify({ command: kind }) : "{}",
      });
      const result = await response.json();
      out.textContent = result.accepted ? `${kind}: sent (#${result.seq})`
        : `${kind}: ${result.reason || result.error || "not accepted"}`;
      out.dataset.state = result.accepted ? "accepted" : "rejected";
    } catch (error) {
      out.textContent = `${kind}: could not be sent (${error.message})`;
      out.dataset.state = "rejected";
    }
  }

  document.getElementById("stop-button").addEventListener("click", () => sendCommand("stop"));
  document.getElementById("undo-button").addEventListener("click", () => sendCommand("undo"));
  document.getElementById("open-hand-button").addEventListener("click", () => sendCommand("open"));

  // What a click picks: a point, or a seed of the wheel's or the handle's shape fit.
  function clickMode() {
    const checked = document.querySelector('input[name="mode"]:checked');
    return checked ? checked.value : "point";
  }

  function setMode(mode) {
    const input = document.querySelector(`input[name="mode"][value="${mode}"]`);
    if (input) input.checked = true;
  }
  document.addEventListener("keydown", (event) => {
    const target = event.target;
    if (target && ["INPUT", "TEXTAREA", "SELECT"].includes(target.tagName)
        && target.type !== "checkbox") return;
    if (event.code === "Space") {
      event.preventDefault();
      sendCommand("stop");
    } else if (event.key === "u" || event.key === "U") {
      sendCommand("undo");
    } else if (event.key === "o" || event.key === "O") {
      sendCommand("open");
    } else if (["1", "2", "3"].includes(event.key)) {
      setMode(["point", "wheel", "handle"][Number(event.key) - 1]);
    } else if (event.key === "Enter") {
      if (target && target.tagName === "BUTTON") return;  // the focused button's own click
      event.preventDefault();
      executePreview();
    } else if (event.key === "Escape") {
      discardPreview();
    }
  });

  // ---- clicks -----------------------------------------------------------------------------

  // The one place a pick is posted: a click on the image, a shift-click in the 3-D view, or an
  // executed preview all end here.
  async function sendClick(u, v, stamp, origin, mode) {
    const n = ++state.clicksSent;
    const [pu, pv] = pixelOf(u, v);
    showMessage("queued", `Sending ${origin} click #${n}: pixel (${pu}, ${pv}) of the `
      + `${origin === "3-D" ? "cloud" : "frame"} stamped ${seconds(stamp)}…`);
    let result;
    try {
      const response = await api("/api/click", {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ u: u, v: v, stamp: stamp, mode: mode || clickMode() }),
      });
      result = await response.json();
    } catch (error) {
      result = { error: `the click could not be sent (${error.message})` };
    }
    if (Number.isInteger(result.seq)) {
      recordPick(result);
    } else {
      showMessage(...describePick(result));
    }
  }

  // A pick: sent at once, or, with "preview before executing", shown first (target, approach
  // arrow, ghost palm in the 3-D view) until Enter / Execute sends it or Esc / Discard drops it.
  function pick(u, v, stamp, origin) {
    if ($("preview-toggle").checked) {
      startPreview(u, v, stamp, origin);
    } else {
      sendClick(u, v, stamp, origin);
    }
  }

  // A preview: the hover probe at once, then the same click posted with "preview": the
  // selector resolves it exactly as executing it would (a wheel or handle fit included), and
  // the reach's check says whether the goal would be taken; Execute waits for that verdict.
  async function startPreview(u, v, stamp, origin, note) {
    const mode = clickMode();
    const preview = { u, v, stamp, origin, mode, probe: null, resolved: null, verdict: null,
      note: note || "" };
    state.preview = preview;
    showPreview();
    const probe = await fetchProbe(u, v, stamp);
    if (state.preview !== preview) return;  // replaced or discarded meanwhile
    preview.probe = probe;
    showPreview();
    let resolved;
    try {
      const response = await api("/api/click", {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ u: u, v: v, stamp: stamp, mode: mode, preview: true }),
      });
      resolved = await response.json();
    } catch (error) {
      resolved = { accepted: false, reason: `the preview could not be sent (${error.message})` };
    }
    if (state.preview !== preview) return;
    preview.resolved = resolved;
    if (resolved.accepted === true && probe && !probe.error) {
      // Draw what executing it gives: the fitted grasp, not the plane-fit point.
      probe.point = xyzOf(resolved.point) || probe.point;
      if (Array.isArray(resolved.normal)) probe.normal = resolved.normal;
      probe.accepted = true;
    } else if (probe) {
      probe.accepted = false;
      probe.reason = resolved.reason || resolved.error || "rejected";
    }
    if (state.status) checkPreview(state.status);
    showPreview();
  }

  // On each status: the reach's verdict on the preview, and a preview whose cloud is about
  // to age out of the history is resolved again, same pixel, on the newest frame (and says so).
  function checkPreview(status) {
    const preview = state.preview;
    if (!preview) return;
    const verdict = status.preview_verdict;
    const resolved = preview.resolved;
    if (resolved && resolved.preview && verdict && verdict.seq === resolved.preview_seq
        && preview.verdict !== verdict) {
      preview.verdict = verdict;
      if (preview.probe && verdict.goal_pelvis) {
        preview.probe.point_pelvis = verdict.goal_pelvis;
        if (verdict.normal_pelvis) preview.probe.normal_pelvis = verdict.normal_pelvis;
      }
      showPreview();
    }
    const history = Number(status.history);
    const newest = state.displayedStamp;
    if (Number.isFinite(history) && Number.isFinite(newest) && newest !== preview.stamp
        && newest - preview.stamp > history - 1.0) {
      startPreview(preview.u, preview.v, newest, preview.origin,
        `re-resolved on the newest frame (${seconds(newest)}): the frame of `
        + `${seconds(preview.stamp)} was about to age out of the ${history} s history`);
    }
  }

  // What the reach made of each pick's goal: a refusal in red, with the reach's own reason,
  // beside the pick's own (accepted) outcome.
  function showGoalOutcomes(status) {
    for (const outcome of status.goal_outcomes || []) {
      if (!outcome || outcome.outcome !== "refused") continue;
      const mark = state.marks.find((m) => m.seq === outcome.seq);
      if (mark && !mark.goalRefused) { mark.goalRefused = true; drawOverlay(); }
      const item = $("pick-log").querySelector(`li[data-seq="${outcome.seq}"]`);
      if (item && item.dataset.goal !== "refused") {
        item.dataset.goal = "refused";
        item.textContent += ` — goal refused: ${outcome.reason}`;
      }
      if (outcome.seq === state.newestSeq && !state.refusedShown.has(outcome.seq)) {
        state.refusedShown.add(outcome.seq);
        showMessage("refused", `Pick #${outcome.seq} accepted, but the reach refused its `
          + `goal: ${outcome.reason}`);
      }
    }
  }

  function executePreview() {
    const preview = state.preview;
    if (!preview || $("execute-button").disabled) return;
    state.preview = null;
    showPreview();
    sendClick(preview.u, preview.v, preview.stamp, preview.origin, preview.mode);
  }

  function discardPreview() {
    if (!state.preview) return;
    state.preview = null;
    showPreview();
    $("cloud-marker").hidden = true;
  }

  $("execute-button").addEventListener("click", executePreview);
  $("discard-button").addEventListener("click", discardPreview);
  $("preview-toggle").addEventListener("change", () => {
    if (!$("preview-toggle").checked) discardPreview();
  });

  function showPreview() {
    const preview = state.preview;
    const panel = $("preview-panel");
    $("discard-button").disabled = !preview;
    // Execute only a preview the reach said it would take.
    $("execute-button").disabled = !(preview && preview.verdict && preview.verdict.taken === true
      && preview.resolved && preview.resolved.accepted === true);
    panel.dataset.state = preview ? "preview" : "none";
    if (!preview) {
      $("preview-text").textContent = $("preview-toggle").checked
        ? "no target: click the cloud image (Enter then executes it)"
        : "preview off: a click moves the arm at once";
    } else {
      const [pu, pv] = pixelOf(preview.u, preview.v);
      const head = `target: pixel (${pu}, ${pv}) of ${seconds(preview.stamp)}`;
      const keys = "Enter executes, Esc discards";
      const probe = preview.probe;
      const resolved = preview.resolved;
      const verdict = preview.verdict;
      // The verdict first (what Enter will do), then where, then how.
      let first;
      if (!probe || (probe.accepted && !resolved)) first = "computing…";
      else if (probe.error) first = `no preview: ${probe.error}`;
      else if (probe.available === false) first = `no preview: ${probe.reason}`;
      else if (!probe.accepted) first = `would be rejected: ${probe.reason}; Esc discards`;
      else if (!verdict) first = "checking whether the reach would take it…";
      else if (verdict.taken) first = `${verdict.reason} · ${keys}`;
      else first = `Execute is off: ${verdict.reason}`;
      let text = first;
      if (probe && !probe.error && probe.available !== false && probe.accepted) {
        const source = resolved && resolved.normal_source ? resolved.normal_source
          : probe.normal_source;
        text += `\n${head} → ${probe.pelvis_frame} ${xyzText(probe.point_pelvis)}`
          + `\napproach along ${vecText(probe.normal_pelvis)} (${source}), `
          + `pre-grasp ${mm(probe.standoff)} mm out`;
        if (resolved && resolved.fit && resolved.fit.accepted) {
          text += `; ${resolved.fit.shape} fit: the grasp point, ${resolved.fit.inliers} inliers`;
        }
      } else if (probe) text += `\n${head}`;
      if (preview.note) text = `${preview.note}\n${text}`;
      panel.dataset.verdict = !verdict ? "pending" : (verdict.taken ? "taken" : "refused");
      $("preview-text").textContent = text;
    }
    drawOverlay();
    drawGhost();
  }

  // A click: pointerdown and pointerup of the primary button close together. Pointer events
  // carry the cursor's fractional CSS position (a click event's offsetX is rounded).
  function watchClicks(element, wanted, onClick) {
    let down = null;
    element.addEventListener("pointerdown", (e) => {
      down = e.button === 0 && wanted(e) ? { x: e.clientX, y: e.clientY } : null;
    }, true);
    element.addEventListener("pointerup", (e) => {
      const start = down;
      down = null;
      if (!start || !wanted(e)) return;
      if (Math.hypot(e.clientX - start.x, e.clientY - start.y) > DRAG_PIXELS) return;
      onClick(e);
    }, true);
  }

  // Image coordinates of a pointer event, whatever the CSS scaling (the image has no border
  // or padding): the cursor x CSS pixels from the left edge is x / width * naturalWidth pixels
  // in, and pixel k spans [k, k + 1) of that, so u = that - 0.5 has pixel centres at integers.
  function imageCoordinates(event) {
    const img = $("cloud");
    const size = state.displayedSize;
    if (state.displayedStamp === null || !size || !img.clientWidth) return null;
    const rect = img.getBoundingClientRect();
    const x = event.clientX - rect.left;
    const y = event.clientY - rect.top;
    // Within [-0.5, W - 0.5): the cursor on the last CSS pixel's far edge is still inside.
    const inside = (c, n) => Math.min(Math.max(c, -0.5), n - 0.5 - 1e-6);
    return { x, y, u: inside((x / rect.width) * size[0] - 0.5, size[0]),
      v: inside((y / rect.height) * size[1] - 0.5, size[1]), rect };
  }

  function onCloudClick(event) {
    const at = imageCoordinates(event);
    if (!at) {
      showMessage("error", "No frame on screen yet; wait for the cloud image.");
      return;
    }
    const marker = $("cloud-marker");
    marker.style.left = `${at.x}px`;
    marker.style.top = `${at.y}px`;
    marker.hidden = false;
    pick(at.u, at.v, state.displayedStamp, "image");
  }

  // ---- hover: what a click there would pick -------------------------------------------------

  async function fetchProbe(u, v, stamp) {
    try {
      const response = await api(`/api/probe?u=${u}&v=${v}&stamp=${stamp}`);
      return await response.json();
    } catch (error) {
      return { error: `the probe could not be sent (${error.message})` };
    }
  }

  // One probe in flight at a time; a move meanwhile is remembered and asked for next.
  let probeBusy = false;
  let probeWanted = null;
  async function requestProbe(u, v, stamp) {
    probeWanted = { u, v, stamp };
    if (probeBusy) return;
    probeBusy = true;
    while (probeWanted) {
      const ask = probeWanted;
      probeWanted = null;
      const probe = await fetchProbe(ask.u, ask.v, ask.stamp);
      if (state.hoverActive) showHover(probe);
    }
    probeBusy = false;
  }

  function xyzText(p) {
    return Array.isArray(p) && p.length === 3
      ? `(${p.map((c) => (c * 1000).toFixed(1)).join(", ")}) mm` : "?";
  }

  function vecText(n) {
    return Array.isArray(n) && n.length === 3 ? `(${n.map((c) => c.toFixed(3)).join(", ")})` : "?";
  }

  function showHover(probe) {
    state.hover = probe;
    const box = $("hover-readout");
    if (!probe || probe.error || probe.available === false) {
      box.dataset.state = "none";
      box.textContent = probe ? probe.error || probe.reason : "";
      return;
    }
    const [pu, pv] = probe.pixel;
    const head = `pixel (${pu}, ${pv}) of ${seconds(probe.stamp)}`;
    if (!probe.stereo_here) {
      box.dataset.state = "nostereo";
      box.textContent = `${head}\nno stereo here (red)`
        + (probe.accepted ? `\na click would take the surface around it: ${xyzText(probe.point)} `
          + `in ${probe.frame}, support ${probe.support}` : `\n${probe.reason}`);
      return;
    }
    if (!probe.accepted) {
      box.dataset.state = "rejected";
      box.textContent = `${head}\na click here would be rejected:\n${probe.reason}`;
      return;
    }
    box.dataset.state = "point";
    const sigma = Number.isFinite(probe.normal_sigma_deg) ? ` ±${probe.normal_sigma_deg.toFixed(1)}°` : "";
    box.textContent = [
      `${head}, support ${probe.support} points`,
      `${probe.frame}: ${xyzText(probe.point)}`,
      `${probe.pelvis_frame}: ${probe.point_pelvis ? xyzText(probe.point_pelvis) : "? (no transform)"}`,
      `depth ${mm(probe.depth)} ± ${mm(probe.uncertainty)} mm · normal ${vecText(probe.normal)} `
        + `(${probe.normal_source}${sigma})`,
    ].join("\n");
  }

  function drawMagnifier(at) {
    const canvas = $("magnifier");
    const img = $("cloud");
    const size = state.displayedSize;
    if (!at || !size) {
      canvas.hidden = true;
      return;
    }
    if (!img.complete || !img.naturalWidth) return;  // a new frame is loading: keep the last
    const [pu, pv] = pixelOf(at.u, at.v);
    const half = Math.floor(canvas.width / MAGNIFY / 2);  // image pixels each side
    const ctx = canvas.getContext("2d");
    ctx.imageSmoothingEnabled = false;
    ctx.fillStyle = "#000";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const span = 2 * half + 1;
    const offset = (canvas.width - span * MAGNIFY) / 2;
    ctx.drawImage(img, pu - half, pv - half, span, span, offset, offset, span * MAGNIFY,
      span * MAGNIFY);
    ctx.strokeStyle = "#f0e442";
    ctx.lineWidth = 2;
    ctx.strokeRect(offset + half * MAGNIFY, offset + half * MAGNIFY, MAGNIFY, MAGNIFY);
    // Beside the cursor, on the side with room.
    const w = at.rect.width;
    const left = at.x + 24 + canvas.width < w ? at.x + 24 : at.x - 24 - canvas.width;
    const top = Math.max(0, Math.min(at.y - canvas.height / 2, at.rect.height - canvas.height));
    canvas.style.left = `${left}px`;
    canvas.style.top = `${top}px`;
    canvas.hidden = false;
  }

  // The readout is live: it follows the cursor and each new frame under a resting cursor.
  function hoverAt(clientX, clientY) {
    const at = imageCoordinates({ clientX, clientY });
    if (!at) return;
    state.hoverActive = true;
    state.hoverClient = [clientX, clientY];
    drawMagnifier(at);
    requestProbe(at.u, at.v, state.displayedStamp);
  }

  function refreshHover() {
    if (state.hoverActive && state.hoverClient) hoverAt(...state.hoverClient);
  }

  $("cloud").addEventListener("pointermove", (event) => hoverAt(event.clientX, event.clientY));
  $("cloud").addEventListener("pointerleave", () => {
    state.hoverActive = false;
    $("magnifier").hidden = true;
  });

  // ---- markers on the image ----------------------------------------------------------------

  function parsePose(text) {
    if (!text) return null;
    const values = text.split(",").map(Number);
    return values.length === 12 && values.every(Number.isFinite) ? values : null;
  }

  function sameView(a, b) {
    // a, b: X_WC row-major 3x4; entries 3, 7, 11 are the translation.
    return !!a && !!b && a.every((x, i) => Math.abs(x - b[i])
      <= (i % 4 === 3 ? SAME_VIEW_M : SAME_VIEW_ROTATION));
  }

  function rememberView(stamp, pose) {
    state.views.set(stamp, pose);
    while (state.views.size > VIEWS_KEPT) state.views.delete(state.views.keys().next().value);
  }

  // A pick's marker, drawn only on frames of the view (camera pose) of the image it was made
  // on: with the head still, every new frame shows the same scene at the same pixel.
  function addMark(pick) {
    const pixel = pick.pixel;
    if (!Array.isArray(pixel) || pixel.length !== 2 || !Number.isFinite(pick.image_stamp)) return;
    if (state.marks.some((m) => m.seq === pick.seq)) return;
    state.marks.push({ u: Number(pixel[0]), v: Number(pixel[1]), stamp: pick.image_stamp,
      accepted: pick.accepted === true, seq: pick.seq });
    state.marks.sort((a, b) => a.seq - b.seq);
    while (state.marks.length > MARKS_SHOWN) state.marks.shift();
    drawOverlay();
  }

  function viewOf(stamp) {
    for (const [s, pose] of state.views) if (Math.abs(s - stamp) <= 1e-3) return pose;
    return undefined;
  }

  // Image pixel (u, v) to overlay canvas coordinates.
  function toCanvas(canvas, u, v) {
    const size = state.displayedSize;
    return [(u + 0.5) / size[0] * canvas.width, (v + 0.5) / size[1] * canvas.height];
  }

  function drawOverlay() {
    const canvas = $("cloud-overlay");
    const img = $("cloud");
    const size = state.displayedSize;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(img.clientWidth * dpr);
    const h = Math.round(img.clientHeight * dpr);
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
    }
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!size || !w) return;
    const r = 7 * dpr;
    const shown = state.marks.filter((m) => {
      const view = viewOf(m.stamp);
      return view === undefined ? m.stamp === state.displayedStamp
        : (view === null ? m.stamp === state.displayedStamp : sameView(view, state.displayedPose));
    });
    state.shownMarks = shown.map((m) => m.seq);
    shown.forEach((m, i) => {
      const age = shown.length - 1 - i;                       // 0 = newest
      ctx.globalAlpha = Math.max(0.25, 1 - 0.15 * age);
      const [x, y] = toCanvas(canvas, m.u, m.v);
      ctx.lineWidth = 4 * dpr;
      ctx.strokeStyle = "#000";                               // an outline on any colour
      if (m.accepted) {
        ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke();
        // The pick's ring; red (vermillion) when the reach refused the goal it gave.
        ctx.lineWidth = 2 * dpr; ctx.strokeStyle = m.goalRefused ? "#d55e00" : "#56b4e9";
        ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke();
      } else {
        const cross = () => {
          ctx.beginPath();
          ctx.moveTo(x - r, y - r); ctx.lineTo(x + r, y + r);
          ctx.moveTo(x + r, y - r); ctx.lineTo(x - r, y + r);
          ctx.stroke();
        };
        cross();
        ctx.lineWidth = 2 * dpr; ctx.strokeStyle = "#e69f00";
        cross();
      }
    });
    ctx.globalAlpha = 1;
    drawFit(canvas, ctx, dpr);
    drawPreviewArrow(canvas, ctx, dpr);
  }

  // The newest grasp's fitted shape (yellow: the torus's centre line and tube edges, or the
  // sphere's outline) and its grasp frame (x vermillion, y green, z = into the palm, blue),
  // projected with the camera's intrinsics, on frames of the view it was fitted in.
  function drawFit(canvas, ctx, dpr) {
    const item = state.fit;
    const camera = state.status && state.status.camera;
    if (!item || !camera) return;
    if (item.stamp !== state.displayedStamp && !sameView(viewOf(item.stamp), state.displayedPose)) {
      return;
    }
    const project = (pt) => (pt[2] > 0 ? toCanvas(canvas, camera.fx * pt[0] / pt[2] + camera.cx,
      camera.fy * pt[1] / pt[2] + camera.cy) : null);
    const polyline = (points, color, width) => {
      ctx.strokeStyle = color;
      ctx.lineWidth = width * dpr;
      ctx.beginPath();
      let started = false;
      for (const pt of points) {
        const xy = project(pt);
        if (!xy) { started = false; continue; }
        if (started) ctx.lineTo(...xy); else ctx.moveTo(...xy);
        started = true;
      }
      ctx.stroke();
    };
    const fit = item.fit;
    const c = fit.center;
    const add = (a, b, k) => a.map((x, i) => x + k * b[i]);
    const circle = (centre, e1, e2, radius) => Array.from({ length: 65 }, (_, i) => {
      const t = (2 * Math.PI * i) / 64;
      return add(add(centre, e1, radius * Math.cos(t)), e2, radius * Math.sin(t));
    });
    const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
      a[0] * b[1] - a[1] * b[0]];
    const unit = (a) => { const n = Math.hypot(...a); return a.map((x) => x / n); };
    ctx.globalAlpha = 0.9;
    if (fit.shape === "torus" && Array.isArray(fit.axis)) {
      const a = unit(fit.axis);
      const e1 = unit(cross(a, Math.abs(a[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0]));
      const e2 = cross(a, e1);
      for (const radius of [fit.radius - fit.tube_radius, fit.radius, fit.radius + fit.tube_radius]) {
        polyline(circle(c, e1, e2, radius), "#000", 3);
        polyline(circle(c, e1, e2, radius), "#f0e442", 1.5);
      }
    } else {
      // The sphere's outline: the circle perpendicular to the viewing ray.
      const ray = unit(c);
      const e1 = unit(cross(ray, [0, 1, 0]));
      const e2 = cross(ray, e1);
      polyline(circle(c, e1, e2, fit.radius), "#000", 3);
      polyline(circle(c, e1, e2, fit.radius), "#f0e442", 1.5);
    }
    const g = item.grasp;
    if (g && Array.isArray(g.xyz) && Array.isArray(g.normal)) {
      const z = g.normal.map((x) => -x);
      const x = Array.isArray(g.palm_x) ? g.palm_x
        : unit(cross(z, Math.abs(z[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0]));
      const y = cross(z, x);
      for (const [axis, color] of [[x, "#d55e00"], [y, "#009e73"], [z, "#0072b2"]]) {
        polyline([g.xyz, add(g.xyz, axis, 0.04)], color, 2.5);
      }
    }
    ctx.globalAlpha = 1;
  }

  // The previewed target and its approach: from the pre-grasp point (standoff out along the
  // normal) to the point, projected with the camera's intrinsics.
  function drawPreviewArrow(canvas, ctx, dpr) {
    const preview = state.preview;
    const camera = state.status && state.status.camera;
    if (!preview || preview.stamp !== state.displayedStamp && !sameView(
      viewOf(preview.stamp), state.displayedPose)) return;
    const [x, y] = toCanvas(canvas, preview.u, preview.v);
    ctx.strokeStyle = "#f0e442";
    ctx.lineWidth = 2 * dpr;
    ctx.setLineDash([4 * dpr, 3 * dpr]);
    ctx.beginPath(); ctx.arc(x, y, 10 * dpr, 0, 2 * Math.PI); ctx.stroke();
    ctx.setLineDash([]);
    const probe = preview.probe;
    if (!probe || !probe.accepted || !camera || !Array.isArray(probe.normal)) return;
    const p = probe.point;
    const q = p.map((c, i) => c + probe.standoff * probe.normal[i]);
    if (!(q[2] > 0)) return;
    const project = (pt) => toCanvas(canvas, camera.fx * pt[0] / pt[2] + camera.cx,
      camera.fy * pt[1] / pt[2] + camera.cy);
    const [x0, y0] = project(q);
    const [x1, y1] = project(p);
    ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); ctx.stroke();
    const angle = Math.atan2(y1 - y0, x1 - x0);
    const head = 9 * dpr;
    if (Math.hypot(x1 - x0, y1 - y0) > 2) {
      ctx.beginPath();
      ctx.moveTo(x1, y1);
      ctx.lineTo(x1 - head * Math.cos(angle - 0.4), y1 - head * Math.sin(angle - 0.4));
      ctx.lineTo(x1 - head * Math.cos(angle + 0.4), y1 - head * Math.sin(angle + 0.4));
      ctx.closePath();
      ctx.fillStyle = "#f0e442";
      ctx.fill();
    }
    ctx.beginPath(); ctx.arc(x0, y0, 4 * dpr, 0, 2 * Math.PI); ctx.stroke();
  }

  // The ghost of the previewed approach in this page's 3-D view only (it is not sent to the
  // Meshcat server): an arrow from the pre-grasp point to the target and a translucent palm
  // at the pre-grasp, its face towards the surface.
  function drawGhost() {
    const viewer = state.viewer;
    if (!viewer || typeof MeshCat === "undefined") return;
    const path = ["pickreach", "preview"];
    const THREE = MeshCat.THREE;
    const preview = state.preview;
    const probe = preview && preview.probe;
    const X = probe && probe.X_WC;
    if (!probe || !probe.accepted || !Array.isArray(X)) {
      try { viewer.scene_tree.find(path).set_property("visible", false); } catch (e) { /* none */ }
      viewer.set_dirty();
      return;
    }
    const toWorld = (v, w) => new THREE.Vector3(
      X[0][0] * v[0] + X[0][1] * v[1] + X[0][2] * v[2] + w * X[0][3],
      X[1][0] * v[0] + X[1][1] * v[1] + X[1][2] * v[2] + w * X[1][3],
      X[2][0] * v[0] + X[2][1] * v[1] + X[2][2] * v[2] + w * X[2][3]);
    const p = toWorld(probe.point, 1);
    const n = toWorld(probe.normal, 0).normalize();
    const q = p.clone().addScaledVector(n, probe.standoff);
    const group = new THREE.Group();
    const arrow = new THREE.ArrowHelper(n.clone().negate(), q, probe.standoff, 0xf0e442,
      0.025, 0.012);
    group.add(arrow);
    const palm = new THREE.Mesh(new THREE.BoxGeometry(0.08, 0.08, 0.015),
      new THREE.MeshBasicMaterial({ color: 0xf0e442, transparent: true, opacity: 0.35,
        depthWrite: false }));
    palm.position.copy(q);
    palm.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), n);
    group.add(palm);
    viewer.set_object(path, group);
    viewer.scene_tree.find(path).set_property("visible", true);
    viewer.set_dirty();
  }

  // ---- status -----------------------------------------------------------------------------

  function degrees(value) {
    return `${value.toFixed(1)}°`;
  }

  function vectorOf(value) {
    const v = xyzOf(value);
    return v && v.length === 3 && v.every(Number.isFinite) ? v : null;
  }

  // The reach's phase in words (ReachStatus.phase; the mode where a status has no phase).
  function describePhase(arm, status) {
    const phase = typeof arm.phase === "string" && arm.phase ? arm.phase
      : (typeof arm.mode === "string" ? arm.mode : "");
    const reason = typeof arm.reason === "string" ? arm.reason.trim() : "";
    const along = arm.approach === "ray" ? "the camera ray" : "the surface normal";
    const goal = vectorOf(status.goal);
    const pregrasp = vectorOf(arm.pregrasp_pelvis);
    const standoff = goal && pregrasp
      ? Math.hypot(pregrasp[0] - goal[0], pregrasp[1] - goal[1], pregrasp[2] - goal[2]) : NaN;
    const out = Number.isFinite(standoff) ? `${mm(standoff)} mm ` : "";
    switch (phase) {
      case "": return [phase, "phase: ?"];
      case "idle": return [phase, "idle: no goal yet"];
      case "pregrasp": return [phase, `pre-grasp: moving the palm ${out}out along ${along}`];
      case "approach": return [phase, `approaching: palm first along ${along}`];
      case "contact": return [phase, "touching: the palm is on the surface, settling"];
      case "holding": return [phase, "holding: the palm presses gently on the surface"];
      case "reaching": return [phase, "reaching: the hand to the point (position only)"];
      case "arrived": return [phase, "arrived: the hand is at the point"];
      case "blocked": return [phase, `blocked: ${reason || "no reason given"}`];
      case "stopped": return [phase, "stopped: the arm holds where it is (a new pick or Undo goes on)"];
      case "depart": return [phase, "departing: backing the palm out along the last contact's normal"];
      case "release": return [phase, "releasing: holding still while the hand opens"];
      case "retreated": return [phase, "retreated: the open hand is back at the pre-grasp pose"];
      default: return [phase, `phase: ${phase}`];
    }
  }

  // Keys of status.arm that showArm puts in words; the others are listed as they come.
  const ARM_SHOWN = new Set(["mode", "phase", "reason", "approach", "approach_angle_deg",
    "contact_angle_deg", "contact_force", "pregrasp_time", "contact_time", "palm_error",
    "normal_pelvis", "pregrasp_pelvis", "arrive_tolerance", "goal_time", "min_clearance",
    "goal_min_clearance", "safety_distance", "repelled", "path"]);

  // The approach's measures, each only when known: [key, label, text].
  function approachFacts(arm) {
    const facts = [];
    const approach = arm.approach;
    if (approach === "normal") facts.push(["approach", "approach", "along the surface normal"]);
    else if (approach === "ray") facts.push(["approach", "approach", "along the camera ray"]);
    else if (approach === "none") facts.push(["approach", "approach", "none (position only)"]);
    // The palm's axis against the approach axis (−normal), now and when it touched.
    if (Number.isFinite(arm.approach_angle_deg)) {
      facts.push(["approach_angle_deg", "approach angle", degrees(arm.approach_angle_deg)]);
    }
    if (Number.isFinite(arm.contact_angle_deg)) {
      facts.push(["contact_angle_deg", "angle at contact", degrees(arm.contact_angle_deg)]);
    }
    if (Number.isFinite(arm.contact_force) && approach !== "none") {
      facts.push(["contact_force", "contact force", `${arm.contact_force.toFixed(1)} N`]);
    }
    if (Number.isFinite(arm.pregrasp_time)) {
      facts.push(["pregrasp_time", "to pre-grasp", `${arm.pregrasp_time.toFixed(2)} s after the goal`]);
    }
    if (Number.isFinite(arm.contact_time)) {
      facts.push(["contact_time", "to contact", `${arm.contact_time.toFixed(2)} s after the goal`]);
    }
    if (Number.isFinite(arm.palm_error)) {
      facts.push(["palm_error", "palm to point", `${mm(arm.palm_error)} mm`]);
    }
    // Collision awareness: the least arm-obstacle distance over this goal (against the safety
    // distance), which arm bodies the damper holds off, and a planned way round.
    if (Number.isFinite(arm.goal_min_clearance)) {
      const limit = Number.isFinite(arm.safety_distance)
        ? ` (safety ${mm(arm.safety_distance)} mm)` : "";
      facts.push(["goal_min_clearance", "least clearance", `${mm(arm.goal_min_clearance)} mm${limit}`]);
    }
    if (Array.isArray(arm.repelled) && arm.repelled.length) {
      const bodies = [...new Set(arm.repelled.map((pair) => String(pair).split("/")[0]))];
      facts.push(["repelled", "held off", bodies.join(", ")]);
    }
    if (Number(arm.checking) > 0) {
      facts.push(["checking", "new goal", `seq ${arm.checking}: checking it can be reached clear of the cabin…`]);
    }
    if (arm.path && typeof arm.path === "object") {
      const text = arm.path.found
        ? `planned round a local minimum: ${arm.path.waypoints} waypoint(s) in ${(1000 * arm.path.seconds).toFixed(0)} ms`
        : `no way round: ${String(arm.path.reason || "")}`;
      facts.push(["path", "path", text]);
    }
    return facts;
  }

  // The arm's state in one word: idle, reaching, arrived, blocked or stopped.
  function armState(arm, phase, blocked) {
    if (blocked) return "blocked";
    if (phase === "stopped") return "stopped";
    if (phase === "" || phase === "idle") return phase === "" ? "?" : "idle";
    if (arm.mode === "arrived" || ["arrived", "contact", "holding", "retreated"].includes(phase)) {
      return "arrived";
    }
    return "reaching";
  }

  function showGoal(status, arm) {
    const lines = [];
    const goal = vectorOf(status.goal);
    if (!goal) {
      $("arm-goal").textContent = "goal: none yet";
      return;
    }
    const since = Number.isFinite(arm.goal_time) && Number.isFinite(status.sim_time)
      ? `${(status.sim_time - arm.goal_time).toFixed(1)} s since the goal` : "time since the goal: ?";
    lines.push(`goal #${arm.goal_seq ?? "?"}: ${since}`);
    const base = status.goal_frame || "pelvis";
    const camera = vectorOf(status.goal_camera);
    const cameraFrame = status.goal_camera_frame || "left_camera_optical_frame";
    const width = Math.max(base.length, cameraFrame.length) + 1;
    lines.push(`  ${(base + ":").padEnd(width)} ${xyzText(goal)}`);
    lines.push(`  ${(cameraFrame + ":").padEnd(width)} ${camera ? xyzText(camera) : "?"}`
      + (Number.isFinite(status.goal_stamp) ? ` at stamp ${seconds(status.goal_stamp)}` : ""));
    $("arm-goal").textContent = lines.join("\n");
  }

  // Hand error against simulated time, the arrival tolerance dashed, the goal's time marked.
  function drawErrorPlot(status, arm) {
    const series = state.errorSeries;
    const t = status.sim_time;
    if (Number.isFinite(t)) {
      if (series.length && t < series[series.length - 1][0]) series.length = 0;  // a new run
      if (!series.length || t > series[series.length - 1][0]) {
        series.push([t, Number.isFinite(status.hand_error) ? status.hand_error : null]);
      }
      while (series.length && series[0][0] < t - PLOT_SECONDS) series.shift();
    }
    const canvas = $("error-plot");
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(canvas.clientWidth * dpr);
    const h = Math.round(canvas.clientHeight * dpr);
    if (!w || !h) return;
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
    }
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, w, h);
    const tol = Number.isFinite(arm.arrive_tolerance) ? arm.arrive_tolerance : null;
    const values = series.map((p) => p[1]).filter(Number.isFinite);
    const top = Math.max(tol ? 3 * tol : 0.01, ...values.map((e) => 1.1 * e));
    const t1 = Number.isFinite(t) ? t : 0;
    const t0 = t1 - PLOT_SECONDS;
    const pad = 4 * dpr;
    const x = (time) => pad + (time - t0) / PLOT_SECONDS * (w - 2 * pad);
    const y = (e) => h - pad - e / top * (h - 2 * pad);
    ctx.font = `${10 * dpr}px ui-monospace, monospace`;
    if (tol) {
      ctx.strokeStyle = "#009e73";
      ctx.setLineDash([5 * dpr, 4 * dpr]);
      ctx.lineWidth = dpr;
      ctx.beginPath(); ctx.moveTo(pad, y(tol)); ctx.lineTo(w - pad, y(tol)); ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = "#009e73";
      ctx.fillText(`arrival tolerance ${mm(tol)} mm`, pad + 2 * dpr, y(tol) - 3 * dpr);
    }
    if (Number.isFinite(arm.goal_time) && arm.goal_time >= t0) {
      ctx.strokeStyle = "#a0a0a8";
      ctx.beginPath(); ctx.moveTo(x(arm.goal_time), pad); ctx.lineTo(x(arm.goal_time), h - pad);
      ctx.stroke();
    }
    ctx.strokeStyle = "#56b4e9";
    ctx.lineWidth = 1.5 * dpr;
    ctx.beginPath();
    let drawing = false;
    for (const [time, e] of series) {
      if (!Number.isFinite(e)) { drawing = false; continue; }
      if (drawing) ctx.lineTo(x(time), y(e)); else ctx.moveTo(x(time), y(e));
      drawing = true;
    }
    ctx.stroke();
    ctx.fillStyle = "#c0c0c8";
    ctx.textAlign = "right";
    const last = values.length ? values[values.length - 1] : null;
    ctx.fillText(`hand error ${last === null ? "?" : mm(last) + " mm"} · ${mm(top)} mm top · last `
      + `${PLOT_SECONDS} s`, w - pad, pad + 10 * dpr);
    ctx.textAlign = "left";
  }

  function showRates(status) {
    const rates = status.rates || {};
    const hz = Number.isFinite(rates.stereo_hz) ? rates.stereo_hz.toFixed(1) : "?";
    const rtf = Number.isFinite(rates.realtime_factor) ? rates.realtime_factor.toFixed(2) : "?";
    const el = $("rates");
    el.textContent = `stereo ${hz} Hz · realtime ${rtf}×`;
    el.dataset.slow = String(Number.isFinite(rates.realtime_factor) && rates.realtime_factor < 0.8);
  }

  // The hand: open, closing, grasped (both fingers on the object) or missed, with why.
  function showHand(hand) {
    const el = $("hand-state");
    if (!hand || typeof hand !== "object") {
      el.dataset.state = "";
      el.textContent = "hand: ?";
      return;
    }
    const forces = Array.isArray(hand.finger_forces)
      ? hand.finger_forces.map((f) => `${Number(f).toFixed(1)} N`).join(" / ") : "?";
    let text = `hand: ${hand.state}`;
    if (hand.state === "grasped") text += ` — both fingers on the object (${forces})`;
    else if (hand.state === "closing") text += ` — fingers at ${Number(hand.angle).toFixed(2)} rad (${forces})`;
    else if (hand.state === "missed") text += ` — ${hand.reason || "no reason given"}`;
    el.dataset.state = hand.state;
    el.textContent = text;
  }

  function showArm(status) {
    const arm = status.arm && typeof status.arm === "object" ? status.arm : {};
    const mode = typeof arm.mode === "string" ? arm.mode : "";
    const [phase, words] = describePhase(arm, status);
    const blocked = mode === "blocked" || phase === "blocked";
    const word = armState(arm, phase, blocked);
    $("arm-state").dataset.state = word;
    $("arm-state").textContent = word;
    showGoal(status, arm);
    showHand(status.hand);
    drawErrorPlot(status, arm);
    showRates(status);
    const phaseEl = $("arm-phase");
    phaseEl.dataset.phase = blocked ? "blocked" : phase;
    phaseEl.textContent = words;
    $("arm-mode").dataset.mode = mode;
    $("arm-mode").textContent = `mode: ${mode || "?"}`;
    // A block's reason is in the phase line, in red; any other reason (a rejected goal) here.
    const reason = $("arm-reason");
    const text = typeof arm.reason === "string" ? arm.reason.trim() : "";
    reason.hidden = text === "" || blocked;
    reason.dataset.mode = mode;
    // A goal refused (before moving, or as stale), the old one kept: in red, as a block is.
    reason.dataset.rejected = arm.rejected === true ? "true" : "false";
    reason.textContent = text;

    const facts = approachFacts(arm);
    const list = $("arm-approach");
    list.replaceChildren(...facts.flatMap(([key, label, value]) => {
      const dt = document.createElement("dt");
      dt.textContent = label;
      const dd = document.createElement("dd");
      dd.dataset.key = key;
      dd.textContent = value;
      return [dt, dd];
    }));
    list.hidden = facts.length === 0;

    const lines = [];
    const goal = status.goal;
    const goalXyz = xyzOf(goal);
    const frame = goal && goal.frame ? ` in ${goal.frame}` : (status.goal_frame ? ` in ${status.goal_frame}` : "");
    if (goalXyz) {
      lines.push(`goal: x ${mm(goalXyz[0])} mm, y ${mm(goalXyz[1])} mm, z ${mm(goalXyz[2])} mm${frame}`);
    } else {
      lines.push("goal: none");
    }
    const pregrasp = vectorOf(arm.pregrasp_pelvis);
    if (pregrasp) {
      lines.push(`pre-grasp: x ${mm(pregrasp[0])} mm, y ${mm(pregrasp[1])} mm, z ${mm(pregrasp[2])} mm in pelvis`);
    }
    const normal = vectorOf(arm.normal_pelvis);
    if (normal) lines.push(`normal: (${normal.map((c) => c.toFixed(3)).join(", ")}) in pelvis`);
    lines.push(`hand error: ${Number.isFinite(status.hand_error) ? mm(status.hand_error) + " mm" : "?"}`);
    lines.push(`sim time: ${seconds(status.sim_time)}`);
    for (const [key, value] of Object.entries(arm)) {
      if (ARM_SHOWN.has(key)) continue;
      lines.push(`${key}: ${typeof value === "object" ? JSON.stringify(value) : value}`);
    }
    $("arm-status").textContent = lines.join("\n");
  }

  async function pollStatus() {
    try {
      const response = await api("/api/status");
      if (response.ok) {
        const status = await response.json();
        state.status = status;
        if (status.stopped) state.stopped = status.stopped;
        setConnection(true);
        showArm(status);
        showGoalOutcomes(status);
        checkPreview(status);
        if (state.instance !== status.server_instance) {  // a restarted server counts from 1
          if (state.instance !== null) {
            state.loggedSeqs.clear();
            state.newestSeq = 0;
            state.marks = [];
            $("pick-log").replaceChildren();
          }
          state.instance = status.server_instance;
        }
        for (const pick of status.picks || []) recordPick(pick);
      }
    } catch (error) {
      state.statusFailures += 1;
      setConnection(false);
    }
    setTimeout(pollStatus, STATUS_POLL_MS);
  }

  // ---- 3-D view (Meshcat) -----------------------------------------------------------------

  function note3d(text) {
    $("meshcat-note").textContent = text;
  }

  function cloudPath() {
    let path = (state.status && state.status.cloud_path) || (state.config && state.config.cloud_path);
    if (!path) return null;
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
    if (!viewer || !path) return [];
    let node = viewer.scene_tree;
    for (const name of path.split("/").filter((s) => s.length > 0)) {
      node = node && node.children ? node.children[name] : undefined;
      if (!node) return [];
    }
    const found = [];
    node.object.traverse((o) => { if (o.isPoints && isShown(o)) found.push(o); });
    return found;
  }

  // The capture stamp the cloud visualizer put on the drawn points (three.js userData).
  function cloudStamp(points) {
    return typeof points.userData === "number" && Number.isFinite(points.userData)
      ? points.userData : null;
  }

  // The cloud point drawn nearest the cursor, within PICK_TOLERANCE_PX screen pixels, on the
  // front surface there: {points, index, local (its position in the cloud's frame), pixels}.
  function nearestCloudPoint(clouds, clientX, clientY) {
    const THREE = MeshCat.THREE;
    const viewer = state.viewer;
    const camera = viewer.camera;
    const rect = viewer.renderer.domElement.getBoundingClientRect();
    viewer.scene.updateMatrixWorld(true);
    camera.updateMatrixWorld(true);
    const cx = clientX - rect.left;
    const cy = clientY - rect.top;
    const toView = new THREE.Matrix4();
    const p = new THREE.Vector3();
    const near = [];
    for (const points of clouds) {
      toView.multiplyMatrices(camera.matrixWorldInverse, points.matrixWorld);
      const position = points.geometry.attributes.position;
      for (let i = 0; i < position.count; i++) {
        p.set(position.getX(i), position.getY(i), position.getZ(i)).applyMatrix4(toView);
        const depth = -p.z;
        if (!(depth > 0)) continue;
        p.applyMatrix4(camera.projectionMatrix);
        const sx = (p.x + 1) / 2 * rect.width;
        const sy = (1 - p.y) / 2 * rect.height;
        const pixels = Math.hypot(sx - cx, sy - cy);
        if (pixels <= PICK_TOLERANCE_PX && Math.abs(p.z) <= 1) near.push({ points, index: i, depth, pixels });
      }
    }
    if (near.length === 0) return null;
    const front = near.reduce((a, b) => (b.depth < a.depth ? b : a)).depth + FRONT_MARGIN_M;
    const best = near.filter((c) => c.depth <= front).reduce((a, b) => (b.pixels < a.pixels ? b : a));
    const position = best.points.geometry.attributes.position;
    best.local = new THREE.Vector3(position.getX(best.index), position.getY(best.index),
      position.getZ(best.index));
    return best;
  }

  function pick3d(clientX, clientY) {
    const camera = state.status && state.status.camera;
    if (!camera || !["fx", "fy", "cx", "cy"].every((k) => Number.isFinite(camera[k]))) {
      showMessage("error", "3-D pick: /api/status has no camera intrinsics yet.");
      return;
    }
    const path = cloudPath();
    if (!path) {
      showMessage("error", "3-D pick: the server was given no Meshcat path for the cloud.");
      return;
    }
    const clouds = findCloudObjects(path);
    if (clouds.length === 0) {
      showMessage("error", `3-D pick: no point cloud at ${path} in the 3-D view.`);
      return;
    }
    const hit = nearestCloudPoint(clouds, clientX, clientY);
    if (!hit) {
      showMessage("rejected", `3-D pick: no cloud point within ${PICK_TOLERANCE_PX} px of the cursor.`);
      return;
    }
    const stamp = cloudStamp(hit.points);
    if (stamp === null) {
      showMessage("error", "3-D pick: the drawn cloud carries no stamp yet; try again.");
      return;
    }
    const p = hit.local;  // in the left camera's optical frame, where the cloud is drawn
    if (!(p.z > 0)) {
      showMessage("rejected", `3-D pick: the point is not in front of the camera (z = ${p.z.toFixed(3)} m).`);
      return;
    }
    // Pinhole projection; integer (u, v) are pixel centres, as for image clicks.
    pick(camera.fx * p.x / p.z + camera.cx, camera.fy * p.y / p.z + camera.cy, stamp, "3-D");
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

  // Meshcat's viewer draws on every animation frame. In a browser without a GPU each draw of
  // the cloud costs milliseconds of CPU on the cores the simulation runs on, so the page's 3-D
  // view draws at most VIEW_FPS (2) frames a second (?view_fps=N sets it; 0: every frame). The
  // page itself never asks for animation frames, so only the viewer is slowed.
  const VIEW_FPS = (() => {
    const value = Number(new URLSearchParams(window.location.search).get("view_fps"));
    return Number.isFinite(value) && value >= 0 && new URLSearchParams(window.location.search)
      .has("view_fps") ? value : 2;
  })();

  function throttleAnimationFrames(fps) {
    if (!(fps > 0)) return;
    const frame = window.requestAnimationFrame.bind(window);
    let last = 0;
    window.requestAnimationFrame = (callback) => {
      const wait = Math.max(0, last + 1000 / fps - performance.now());
      return setTimeout(() => frame((time) => {
        last = performance.now();
        callback(time);
      }), wait);
    };
  }

  // Where WebGL is a software rasterizer (no GPU: SwiftShader, llvmpipe) the view draws without
  // Meshcat's 4x multisampling and shadow maps: bench_realtime table 1c measured the browser's
  // GPU process at 300-360 ms of CPU a second with them, at 2 draws a second. ?view_quality=full
  // keeps them anyway; ?view_quality=fast drops them on any GPU.
  const VIEW_QUALITY = new URLSearchParams(window.location.search).get("view_quality") || "auto";

  function softwareWebGL() {
    try {
      const gl = document.createElement("canvas").getContext("webgl2")
        || document.createElement("canvas").getContext("webgl");
      if (!gl) return false;
      const info = gl.getExtension("WEBGL_debug_renderer_info");
      const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
      const lose = gl.getExtension("WEBGL_lose_context");
      if (lose) lose.loseContext();
      return /swiftshader|llvmpipe|softpipe|software/i.test(name);
    } catch (error) {
      return false;
    }
  }

  // The renderer for MeshCat.Viewer: undefined (Meshcat's own) or a cheaper one.
  function viewRenderer(pane) {
    const fast = VIEW_QUALITY === "fast" || (VIEW_QUALITY !== "full" && softwareWebGL());
    state.viewQuality = fast ? "fast" : "full";
    if (!fast) return undefined;
    const renderer = new MeshCat.THREE.WebGLRenderer({ antialias: false, alpha: true });
    renderer.shadowMap.enabled = false;
    pane.appendChild(renderer.domElement);
    return renderer;
  }

  function startViewer() {
    const pane = $("meshcat-pane");
    throttleAnimationFrames(VIEW_FPS);
    if (typeof MeshCat === "undefined" || !MeshCat.Viewer || !MeshCat.THREE) {
      note3d("The Meshcat script loaded but defines no MeshCat.Viewer.");
      return;
    }
    try {
      state.viewer = new MeshCat.Viewer(pane, true, viewRenderer(pane));
    } catch (error) {
      note3d(`The 3-D viewer could not start (is WebGL available?): ${error.message}`);
      return;
    }
    watchClicks(pane, (e) => e.shiftKey, (e) => {
      try {
        pick3d(e.clientX, e.clientY);
      } catch (error) {
        showMessage("error", `3-D pick failed: ${error.message}`);
      }
    });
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
        const response = await api("/api/config");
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

  watchClicks($("cloud"), () => true, onCloudClick);
  startImagePoller("/api/frame", $("cloud"), $("cloud-stamp"), FRAME_POLL_MS, (stamp, width, height, pose) => {
    state.displayedStamp = stamp;
    state.displayedSize = [width, height];
    state.displayedPose = pose;
    rememberView(stamp, pose);
    drawOverlay();
    refreshHover();
    $("cloud-stamp").textContent = `stamp ${seconds(stamp)}`;
    $("cloud-stamp").dataset.stamp = String(stamp);
  }, true);
  startImagePoller("/api/left", $("left"), $("left-stamp"), LEFT_POLL_MS, (stamp) => {
    $("left-stamp").textContent = `stamp ${seconds(stamp)}`;
  });
  window.addEventListener("resize", drawOverlay);
  showPreview();
  pollStatus();
  setup3d();

  // For tests and the console.
  window.pickreach = { state, api, findCloudObjects, cloudStamp, nearestCloudPoint, pick3d, sendClick,
    pick, executePreview, discardPreview, fetchProbe };
})();
