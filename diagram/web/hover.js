// Hover: what a click under the cursor would pick (GET /api/probe: the selector's own pick in
// the selector's kept cloud of the frame on screen), and a magnifier beside the cursor. The
// readout clears when the cursor leaves the image.
import { $, MAGNIFY, mm, pixelOf, seconds, state, vecText, xyzText } from "./state.js";
import { api } from "./api.js";
import { imageCoordinates } from "./image.js";

const IDLE_TEXT = "move the cursor over the cloud image";

export async function fetchProbe(u, v, stamp) {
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

export function refreshHover() {
  if (state.hoverActive && state.hoverClient) hoverAt(...state.hoverClient);
}

export function clearHover() {
  state.hoverActive = false;
  state.hover = null;
  probeWanted = null;
  $("magnifier").hidden = true;
  const box = $("hover-readout");
  box.dataset.state = "none";
  box.textContent = IDLE_TEXT;
}

export function watchHover(img) {
  img.addEventListener("pointermove", (event) => hoverAt(event.clientX, event.clientY));
  img.addEventListener("pointerleave", clearHover);
}
