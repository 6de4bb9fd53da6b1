// When the 3-D view draws, and what it has been sent by then. Meshcat's viewer draws on every
// animation frame after any message, and Meshcat sends about 450 messages a simulated second
// (the robot's link transforms and the markers at its publish rate, the stereo cloud with each
// frame). In a browser without a GPU a draw costs milliseconds of CPU on the cores the
// simulation runs on, and so does each message applied (a cloud's geometry, a marker's new
// object and its GUI controls, each a layout): so the view draws at most VIEW_FPS (2) frames a
// wall second (?view_fps=N sets it; 0: every frame) and, while the simulation runs, as often
// per simulated second; and a message is applied only when the view draws, the newest of its
// kind (the same transform, object or property of the same path) in place of the older ones.
// The pointer or a key in the view (orbiting) and the page's own changes (the preview's
// ghost) draw at the wall rate; nothing waits more than VIEW_HELD_MS. The page itself never
// asks for animation frames, so only the viewer is slowed.
import { $, state } from "./state.js";

export const VIEW_FPS = (() => {
  const query = new URLSearchParams(window.location.search);
  const value = Number(query.get("view_fps"));
  return Number.isFinite(value) && value >= 0 && query.has("view_fps") ? value : 2;
})();
const VIEW_HELD_MS = 5000;
const drawn = { wall: -Infinity, sim: null, touched: false, shown: true };

// The next draw goes as soon as the wall rate lets it (the page changed the scene itself).
export function drawSoon() {
  drawn.touched = true;
}

// Whether a draw may start now; if so it counts as drawn at once, so that a second chain of
// animation frames (Meshcat may run more than one) firing in the same tick waits its turn.
// The simulated time is the status's (pushed twice a simulated second): the view draws once
// per new status, and not again until the next (or VIEW_HELD_MS).
function viewMayDraw(now) {
  const sim = state.status && state.status.sim_time;
  const may = drawn.shown && now - drawn.wall >= 1000 / VIEW_FPS - 1 && (drawn.touched || !Number.isFinite(sim)
    || !Number.isFinite(drawn.sim) || now - drawn.wall >= VIEW_HELD_MS || sim < drawn.sim
    || sim - drawn.sim >= 1 / VIEW_FPS - 1e-3);
  if (may) Object.assign(drawn, { wall: now, sim: Number.isFinite(sim) ? sim : null, touched: false });
  return may;
}

// The view draws only while some of it is on screen (not behind the left camera's tab, not
// scrolled away); what Meshcat sends meanwhile is held (the newest of each kind), and drawn
// as soon as it shows again.
function watchShown(pane) {
  if (typeof IntersectionObserver === "undefined") return;
  new IntersectionObserver((entries) => {
    const shown = entries[entries.length - 1].isIntersecting;
    if (shown && !drawn.shown) drawn.touched = true;
    drawn.shown = shown;
  }).observe(pane);
}

export function throttleAnimationFrames(fps) {
  watchShown($("meshcat-pane"));
  if (!(fps > 0)) return;
  const frame = window.requestAnimationFrame.bind(window);
  for (const kind of ["pointerdown", "pointermove", "wheel", "keydown"]) {  // orbiting
    $("meshcat-pane").addEventListener(kind, (e) => {
      if (kind !== "pointermove" || e.buttons) drawn.touched = true;
    }, true);
  }
  window.requestAnimationFrame = (callback) => {
    const attempt = (wait) => setTimeout(() => {
      if (!viewMayDraw(performance.now())) { attempt(1000 / fps); return; }  // ask again then
      frame(callback);
    }, wait);
    return attempt(Math.max(0, drawn.wall + 1000 / fps - performance.now()));
  };
}

const UTF8 = new TextDecoder();  // one for every message (making one costs more than a head)

// A Meshcat message's type, path and (set_property) property, read from the head of its
// msgpack map (Drake's server writes them first), without decoding the rest; null if the
// head is not that.
function messageHead(bytes) {
  let at = 0;
  const n = bytes[at] >= 0x80 && bytes[at] <= 0x8f ? bytes[at++] & 0x0f : 0;
  const string = () => {
    const b = bytes[at++];
    let length = -1;
    if (b >= 0xa0 && b <= 0xbf) length = b & 0x1f;
    else if (b === 0xd9) length = bytes[at++];
    else if (b === 0xda) { length = (bytes[at] << 8) | bytes[at + 1]; at += 2; }
    if (length < 0 || at + length > bytes.length) return null;
    const text = UTF8.decode(bytes.subarray(at, at + length));
    at += length;
    return text;
  };
  const head = {};
  for (let i = 0; i < n; i++) {
    const key = string();
    if (!["type", "path", "property"].includes(key)) break;
    const value = string();
    if (value === null) return null;
    head[key] = value;
  }
  return typeof head.type === "string" ? head : null;
}

// Kinds a newer message of the same key replaces (realtime_rate: Drake's own panel, unused).
const REPLACEABLE = new Set(["set_transform", "set_object", "set_property", "realtime_rate"]);

// Meshcat's messages held until the view draws: the newest of each key, in the order of their
// arrival. Any other message (a delete, an animation, a capture) applies what is held and
// then itself, at once. ``viewer.flushMessages()`` applies what is held; ``dropMessages()``
// forgets it (a new connection resends the whole scene); ``viewer.held`` counts the messages
// received and applied, and the draws.
export function holdMessages(viewer) {
  const handle = viewer.handle_command_message.bind(viewer);
  const held = new Map();
  viewer.held = { received: 0, applied: 0, draws: 0 };
  const apply = (message) => {
    viewer.held.applied += 1;
    handle(message);
  };
  viewer.flushMessages = () => {
    const messages = [...held.values()];
    held.clear();
    for (const message of messages) apply(message);
  };
  viewer.dropMessages = () => held.clear();
  viewer.handle_command_message = (message) => {
    viewer.held.received += 1;
    const head = message.data instanceof ArrayBuffer
      ? messageHead(new Uint8Array(message.data)) : null;
    if (!head || !REPLACEABLE.has(head.type)) {
      viewer.flushMessages();
      apply(message);
      return;
    }
    if (head.type === "set_object") {  // what was set on the object it replaces goes with it
      const object = `${head.path}/<object>`;
      for (const key of held.keys()) {
        if (key.startsWith(`set_property\n${object}\n`)) held.delete(key);
      }
    }
    const key = `${head.type}\n${head.path}\n${head.property || ""}`;
    held.delete(key);
    held.set(key, message);
    viewer.set_dirty();
  };
  const render = viewer.render.bind(viewer);
  viewer.render = (...args) => {
    viewer.held.draws += 1;
    viewer.flushMessages();
    return render(...args);
  };
}
