// What every module of the page shares: the constants, the page's state, formatting.

export const PICK_TOLERANCE_PX = 6;   // a 3-D pick takes the cloud point nearest the cursor within this
export const FRONT_MARGIN_M = 0.05;   // ... among the points at most this far behind the nearest one
export const DRAG_PIXELS = 4;         // a pointer that moved further is a drag, not a click
export const LOG_LENGTH = 30;
export const MARKS_SHOWN = 6;         // the last picks drawn on the image, fading with age
export const VIEWS_KEPT = 100;        // camera poses of the frames shown, by stamp
// Camera poses closer than this are one view: 3 mm and 3 mrad move a marker by about 2 px
// at 0.6 m (a seated robot's head sways that much while the arm moves; a neck scan, more).
export const SAME_VIEW_M = 3e-3;
export const SAME_VIEW_ROTATION = 3e-3;
export const PLOT_SECONDS = 20;       // simulated seconds of hand error in the plot
export const MAGNIFY = 8;             // magnifier: screen pixels per image pixel
export const ACK_FADE_MS = 4000;      // a command's acknowledgement fades after this

export const $ = (id) => document.getElementById(id);

// Text and data attributes written only when they change: each write makes the browser lay
// out and paint again, and most of a status pushed is what the page shows already.
export function setText(el, text) {
  if (el.textContent !== text) el.textContent = text;
}

export function setData(el, key, value) {
  if (el.dataset[key] !== value) el.dataset[key] = value;
}

export const state = {
  displayedStamp: null,   // stamp of the cloud image on screen
  displayedSize: null,    // its [width, height] in pixels
  displayedPose: null,    // X_WC of the frame on screen (12 numbers, row-major 3x4) or null
  status: null,           // the latest status pushed (what /api/status answers)
  config: null,           // /api/config
  loggedSeqs: new Set(),  // seq of every pick logged so far
  newestSeq: 0,           // newest pick shown in #pick-result
  instance: null,         // the status's server_instance the picks belong to
  stopped: null,          // "the simulation stopped: ..." once the status says so
  statusFailures: 0,      // times the push was lost and the server did not answer
  refusedShown: new Set(),  // picks whose goal refusal has been shown in #pick-result
  clicksSent: 0,
  viewer: null,
  views: new Map(),       // stamp -> X_WC of the frames shown
  hover: null,            // the last /api/probe answer under the cursor
  hoverActive: false,
  preview: null,          // {u, v, stamp, origin, probe, resolved, verdict}: waiting for Enter
  marks: [],              // {u, v, stamp, accepted, seq, goalRefused}, newest last
  fit: null,              // the newest accepted grasp: {fit, grasp, stamp} (camera frame)
  errorSeries: [],        // [sim_time, hand_error] for the plot
  frames: { cloud: 0, left: 0 },  // frames shown, by kind
  holdFrames: false,      // true: the cloud image on screen stays (tests hold it still)
};

export function mm(metres) {
  return Number.isFinite(metres) ? (metres * 1000).toFixed(1) : "?";
}

export function seconds(s) {
  return Number.isFinite(s) ? s.toFixed(3) + " s" : "?";
}

export function degrees(value) {
  return `${value.toFixed(1)}°`;
}

export function xyzOf(value) {
  if (Array.isArray(value)) return value;
  if (value && Array.isArray(value.xyz)) return value.xyz;
  if (value && Array.isArray(value.point)) return value.point;
  return null;
}

export function vectorOf(value) {
  const v = xyzOf(value);
  return v && v.length === 3 && v.every(Number.isFinite) ? v : null;
}

// The pixel the selector takes for continuous (u, v): pixel k spans [k - 0.5, k + 0.5).
export function pixelOf(u, v) {
  return [Math.floor(u + 0.5), Math.floor(v + 0.5)];
}

export function xyzText(p) {
  return Array.isArray(p) && p.length === 3
    ? `(${p.map((c) => (c * 1000).toFixed(1)).join(", ")}) mm` : "?";
}

export function vecText(n) {
  return Array.isArray(n) && n.length === 3 ? `(${n.map((c) => c.toFixed(3)).join(", ")})` : "?";
}
