// Picks and commands: a click becomes POST /api/click (at once, or first a preview that the
// reach checks: Enter executes it, Esc drops it); every pick is logged once by its seq, with
// what the reach made of its goal; stop, undo and the hand are POSTs too.
import { $, ACK_FADE_MS, LOG_LENGTH, mm, pixelOf, seconds, state, vecText, xyzOf, xyzText } from "./state.js";
import { postJson } from "./api.js";
import { addMark, drawOverlay } from "./image.js";
import { fetchProbe } from "./hover.js";
import { drawGhost } from "./view3d.js";

export function describePick(result) {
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

export function showMessage(kind, text) {
  const box = $("pick-result");
  box.dataset.state = kind;
  box.textContent = text;
}

// Every pick the simulation resolved, once, by its seq (from the status's "picks" or from the
// answer to this page's click, whichever comes first); #pick-result shows the newest.
export function recordPick(pick) {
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

// What the reach made of each pick's goal: a refusal in red, with the reach's own reason,
// beside the pick's own (accepted) outcome.
export function showGoalOutcomes(status) {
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

// Stop and undo (POST /api/stop, /api/undo); "open" and "close" go to POST /api/hand. The
// acknowledgement fades after ACK_FADE_MS: an old one is not taken for the last command's.
let ackTimer = null;
export async function sendCommand(kind) {
  const out = $("command-result");
  const say = (text, outcome) => {
    out.textContent = text;
    out.dataset.state = outcome;
    out.classList.remove("faded");
    clearTimeout(ackTimer);
    if (outcome !== "sending") ackTimer = setTimeout(() => out.classList.add("faded"), ACK_FADE_MS);
  };
  say(`${kind}…`, "sending");
  const hand = kind === "open" || kind === "close";
  try {
    const response = await postJson(hand ? "/api/hand" : `/api/${kind}`, hand ? { command: kind } : {});
    const result = await response.json();
    say(result.accepted ? `${kind}: sent (#${result.seq})`
      : `${kind}: ${result.reason || result.error || "not accepted"}`,
    result.accepted ? "accepted" : "rejected");
  } catch (error) {
    say(`${kind}: could not be sent (${error.message})`, "rejected");
  }
}

// What a click picks: a point, or a seed of the wheel's or the handle's shape fit.
export function clickMode() {
  const checked = document.querySelector('input[name="mode"]:checked');
  return checked ? checked.value : "point";
}

export function setMode(mode) {
  const input = document.querySelector(`input[name="mode"][value="${mode}"]`);
  if (input) input.checked = true;
}

// The one place a pick is posted: a click on the image, a shift-click in the 3-D view, or an
// executed preview all end here.
export async function sendClick(u, v, stamp, origin, mode) {
  const n = ++state.clicksSent;
  const [pu, pv] = pixelOf(u, v);
  showMessage("queued", `Sending ${origin} click #${n}: pixel (${pu}, ${pv}) of the `
    + `${origin === "3-D" ? "cloud" : "frame"} stamped ${seconds(stamp)}…`);
  let result;
  try {
    const response = await postJson("/api/click", { u, v, stamp, mode: mode || clickMode() });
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
export function pick(u, v, stamp, origin) {
  if ($("preview-toggle").checked) {
    startPreview(u, v, stamp, origin);
  } else {
    sendClick(u, v, stamp, origin);
  }
}

// A preview: the hover probe at once, then the same click posted with "preview": the
// selector resolves it exactly as executing it would (a wheel or handle fit included), and
// the reach's check says whether the goal would be taken; Execute waits for that verdict.
// "Last pick" yields to it: the box says a new target is being previewed.
async function startPreview(u, v, stamp, origin, note) {
  const mode = clickMode();
  const preview = { u, v, stamp, origin, mode, probe: null, resolved: null, verdict: null,
    note: note || "", queued: null, since: performance.now() };
  state.preview = preview;
  if (!note) {
    showMessage("superseded", state.newestSeq
      ? `Previewing a new target (above); pick #${state.newestSeq} and the earlier ones are in the log`
      : "Previewing a target (above): Enter executes it");
  }
  showPreview();
  const probe = await fetchProbe(u, v, stamp);
  if (state.preview !== preview) return;  // replaced or discarded meanwhile
  preview.probe = probe;
  showPreview();
  let resolved;
  try {
    const response = await postJson("/api/click", { u, v, stamp, mode, preview: true });
    resolved = await response.json();
  } catch (error) {
    resolved = { accepted: false, reason: `the preview could not be sent (${error.message})` };
  }
  if (state.preview !== preview) return;
  if (resolved.accepted !== true && resolved.accepted !== false
      && Number.isInteger(resolved.click_index)) {
    // Queued: the simulation has not resolved it within the server's wait (a slow machine).
    // Its resolution comes in a status (status.preview, by the click's queue number).
    preview.queued = { index: resolved.click_index, reason: resolved.reason || "" };
    if (state.status) checkPreview(state.status);
    showPreview();
    return;
  }
  adoptResolution(preview, resolved);
}

// The selector's resolution of the preview (the POST's answer, or the status's for a queued
// one): what executing it gives; then the verdict on it, from the newest status.
function adoptResolution(preview, resolved) {
  preview.resolved = resolved;
  preview.since = performance.now();   // from here the wait is the reach's check
  const probe = preview.probe;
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
export function checkPreview(status) {
  const preview = state.preview;
  if (!preview) return;
  const answer = status.preview;
  const queued = preview.queued;
  if (queued && !preview.resolved && answer && answer.preview
      && Number.isInteger(answer.click_index)) {
    if (answer.click_index === queued.index) {
      adoptResolution(preview, answer);   // it checks the verdict in this status
      return;
    }
    // The queue is resolved in order: a newer preview shown means this one's resolution
    // (and verdict) went by unseen, replaced by another client's preview.
    if (answer.click_index > queued.index && queued.supersededBy !== answer.click_index) {
      queued.supersededBy = answer.click_index;
      showPreview();
    }
  }
  const verdict = status.preview_verdict;
  const resolved = preview.resolved;
  if (resolved && resolved.preview && verdict && verdict.seq === resolved.preview_seq
      && JSON.stringify(preview.verdict) !== JSON.stringify(verdict)) {  // each status is new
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

export function executePreview() {
  const preview = state.preview;
  if (!preview || $("execute-button").disabled) return;
  state.preview = null;
  showPreview();
  sendClick(preview.u, preview.v, preview.stamp, preview.origin, preview.mode);
}

export function discardPreview() {
  if (!state.preview) return;
  state.preview = null;
  showPreview();
  $("cloud-marker").hidden = true;
}

// The panel's text: the verdict first (what Enter will do), then where, then how.
function previewText(preview) {
  const [pu, pv] = pixelOf(preview.u, preview.v);
  const head = `target: pixel (${pu}, ${pv}) of ${seconds(preview.stamp)}`;
  const keys = "Enter executes, Esc discards";
  const probe = preview.probe;
  const resolved = preview.resolved;
  const verdict = preview.verdict;
  let first;
  if (!resolved && preview.queued && preview.queued.supersededBy) {
    first = `no verdict: another preview (queued #${preview.queued.supersededBy}) was `
      + `resolved after this one (#${preview.queued.index}) before the page saw it; `
      + "click again to preview this target, Esc discards";
  } else if (!resolved && preview.queued) {
    first = `the simulation has not resolved the preview yet (queued ${waited(preview)}); `
      + "Execute waits for it, Esc discards";
  } else if (!probe || (probe.accepted && !resolved)) first = "computing…";
  else if (probe.error) first = `no preview: ${probe.error}`;
  else if (probe.available === false) first = `no preview: ${probe.reason}`;
  else if (!probe.accepted) first = `would be rejected: ${probe.reason}; Esc discards`;
  else if (!verdict) first = `checking whether the reach would take it… (${waited(preview)})`;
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
  return text;
}

export function showPreview() {
  const preview = state.preview;
  const panel = $("preview-panel");
  $("discard-button").disabled = !preview;
  // Execute only a preview the reach said it would take.
  $("execute-button").disabled = !(preview && preview.verdict && preview.verdict.taken === true
    && preview.resolved && preview.resolved.accepted === true);
  panel.dataset.state = preview ? "preview" : "none";
  if (!preview) {
    delete panel.dataset.verdict;
    $("preview-text").textContent = $("preview-toggle").checked
      ? "no target: click the cloud image (Enter then executes it)"
      : "preview off: a click moves the arm at once";
  } else {
    $("preview-text").textContent = previewText(preview);
    const verdict = preview.verdict;
    panel.dataset.verdict = !verdict ? "pending" : (verdict.taken ? "taken" : "refused");
  }
  pendingTick(preview);
  drawOverlay();
  drawGhost();
}

// How long the preview has waited (for the selector, then for the reach's check), and how
// fast the simulation runs when it is behind: on a busy machine the check can take many
// seconds (it runs in the simulation's time), and the panel says so rather than stand still.
function waited(preview) {
  const s = Math.floor((performance.now() - preview.since) / 1000);
  const rates = state.status && state.status.rates;
  const factor = rates ? Number(rates.realtime_factor) : NaN;
  return `${s} s so far` + (rates && Number.isFinite(factor) && factor < 0.9
    ? `; the simulation runs at ${factor.toFixed(2)}× real time` : "");
}

// While a preview waits, its panel's seconds go on once a second (the text only).
let pendingTimer = null;
const waiting = (p) => p && !p.verdict && ((p.queued && !p.queued.supersededBy && !p.resolved)
  || (p.resolved && p.resolved.accepted === true));
function pendingTick(preview) {
  if (waiting(preview) && pendingTimer === null) {
    pendingTimer = setInterval(() => {
      const p = state.preview;
      if (!waiting(p)) {
        clearInterval(pendingTimer);
        pendingTimer = null;
      } else {
        $("preview-text").textContent = previewText(p);
      }
    }, 1000);
  }
}
