// The arm as a status: its state in a word, the phase in words, what an operator reads (the
// goal it holds, a refused goal's reason, error, force, hand), a plot of the hand error, and
// the internals behind "details".
import {
  $, PLOT_SECONDS, degrees, mm, seconds, setData, setText, state, vectorOf, xyzOf, xyzText,
} from "./state.js";
import { setConnection } from "./api.js";
import { checkPreview, recordPick, showGoalOutcomes } from "./preview.js";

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

// Keys of status.arm put in words; the others are listed as they come (in the details).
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

// The goal the arm holds (ReachStatus.goal_seq names it), where it is, how long ago.
function showGoal(status, arm) {
  const goal = vectorOf(status.goal);
  if (!goal) {
    setText($("arm-goal"), "goal: none yet");
    return;
  }
  const since = Number.isFinite(arm.goal_time) && Number.isFinite(status.sim_time)
    ? `${(status.sim_time - arm.goal_time).toFixed(1)} s since the goal` : "time since the goal: ?";
  const base = status.goal_frame || "pelvis";
  const camera = vectorOf(status.goal_camera);
  const cameraFrame = status.goal_camera_frame || "left_camera_optical_frame";
  const width = Math.max(base.length, cameraFrame.length) + 1;
  setText($("arm-goal"), [
    `goal #${arm.goal_seq ?? "?"}: ${since}`,
    `  ${(base + ":").padEnd(width)} ${xyzText(goal)}`,
    `  ${(cameraFrame + ":").padEnd(width)} ${camera ? xyzText(camera) : "?"}`
      + (Number.isFinite(status.goal_stamp) ? ` at stamp ${seconds(status.goal_stamp)}` : ""),
  ].join("\n"));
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
  setText(el, `stereo ${hz} Hz · realtime ${rtf}×`);
  setData(el, "slow", String(Number.isFinite(rates.realtime_factor) && rates.realtime_factor < 0.8));
}

// The hand: open, closing, grasped (both fingers on the object) or missed, with why.
function showHand(hand) {
  const el = $("hand-state");
  if (!hand || typeof hand !== "object") {
    setData(el, "state", "");
    setText(el, "hand: ?");
    return;
  }
  const forces = Array.isArray(hand.finger_forces)
    ? hand.finger_forces.map((f) => `${Number(f).toFixed(1)} N`).join(" / ") : "?";
  let text = `hand: ${hand.state}`;
  if (hand.state === "grasped") text += ` — both fingers on the object (${forces})`;
  else if (hand.state === "closing") text += ` — fingers at ${Number(hand.angle).toFixed(2)} rad (${forces})`;
  else if (hand.state === "missed") text += ` — ${hand.reason || "no reason given"}`;
  setData(el, "state", hand.state);
  setText(el, text);
}

// Error and force, the two numbers an operator watches while the arm moves.
function showMeasures(status, arm) {
  const parts = [`hand error ${Number.isFinite(status.hand_error) ? mm(status.hand_error) + " mm" : "?"}`];
  if (Number.isFinite(arm.contact_force) && arm.approach !== "none") {
    parts.push(`contact force ${arm.contact_force.toFixed(1)} N`);
  }
  if (Number.isFinite(arm.goal_min_clearance)) parts.push(`clearance ${mm(arm.goal_min_clearance)} mm`);
  setText($("arm-measures"), parts.join(" · "));
}

function showArm(status) {
  const arm = status.arm && typeof status.arm === "object" ? status.arm : {};
  const mode = typeof arm.mode === "string" ? arm.mode : "";
  const [phase, words] = describePhase(arm, status);
  const blocked = mode === "blocked" || phase === "blocked";
  const word = status.stopped ? "stopped" : armState(arm, phase, blocked);  // a dead simulation
  setData($("arm-state"), "state", status.stopped ? "blocked" : word);
  setText($("arm-state"), word);
  showGoal(status, arm);
  showHand(status.hand);
  showMeasures(status, arm);
  drawErrorPlot(status, arm);
  showRates(status);
  const phaseEl = $("arm-phase");
  setData(phaseEl, "phase", blocked || status.stopped ? "blocked" : phase);
  setText(phaseEl, status.stopped || words);   // a dead simulation's reason, whole, in red
  setData($("arm-mode"), "mode", mode);
  setText($("arm-mode"), `mode: ${mode || "?"}`);
  // A block's reason is in the phase line, in red; a refused goal message here, in red, with
  // its number (the goal held is the one the goal line names).
  const reason = $("arm-reason");
  const text = typeof arm.reason === "string" ? arm.reason.trim() : "";
  const refused = arm.rejected === true || (Number(arm.refused_seq) > 0 && arm.refused_reason
    && arm.refused_reason === text);
  if (reason.hidden !== (text === "" || blocked)) reason.hidden = text === "" || blocked;
  setData(reason, "mode", mode);
  setData(reason, "rejected", refused ? "true" : "false");
  setText(reason, refused && Number(arm.refused_seq) > 0 && arm.refused_seq !== arm.goal_seq
    ? `goal #${arm.refused_seq} refused: ${text}` : text);

  const facts = approachFacts(arm);
  const list = $("arm-approach");
  const factsKey = JSON.stringify(facts);
  if (list.dataset.facts !== factsKey) list.replaceChildren(...facts.flatMap(([key, label, value]) => {
    const dt = document.createElement("dt");
    dt.textContent = label;
    const dd = document.createElement("dd");
    dd.dataset.key = key;
    dd.textContent = value;
    return [dt, dd];
  }));
  list.dataset.facts = factsKey;
  if (list.hidden !== (facts.length === 0)) list.hidden = facts.length === 0;

  const lines = [];
  const goalXyz = xyzOf(status.goal);
  const frame = status.goal_frame ? ` in ${status.goal_frame}` : "";
  lines.push(goalXyz ? `goal: x ${mm(goalXyz[0])} mm, y ${mm(goalXyz[1])} mm, z ${mm(goalXyz[2])} mm${frame}`
    : "goal: none");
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
  setText($("arm-status"), lines.join("\n"));
}

// Each status pushed (or fetched after the push was lost).
export function onStatus(status) {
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
