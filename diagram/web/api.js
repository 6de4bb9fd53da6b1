// The server: the run's token on every call, the one WebSocket that pushes frames and status,
// and what the header says about the connection.
import { $, setData, setText, state } from "./state.js";

// The run's token, from the URL the server printed (http://127.0.0.1:7001/?token=...); every
// /api/* call sends it as a header (the WebSocket, which cannot, in its query).
export const TOKEN = new URLSearchParams(window.location.search).get("token");

export function api(path, options) {
  const init = Object.assign({ cache: "no-store" }, options || {});
  init.headers = Object.assign({}, init.headers || {}, TOKEN ? { "X-Pickreach-Token": TOKEN } : {});
  return fetch(path, init).then((response) => {
    if (response.status === 403) showRefusal(response.clone());
    return response;
  });
}

export function postJson(path, body) {
  return api(path, { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body) });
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
  el.title = el.textContent;
}

export function setConnection(ok) {
  const el = $("connection");
  if (refusalShown) return;
  if (state.stopped) {      // the simulation died: say that, not "unreachable"
    setData(el, "state", "stopped");
    setText(el, state.stopped);
    el.title = state.stopped;  // the header may cut it
    return;
  }
  setData(el, "state", ok ? "ok" : "lost");
  setText(el, ok ? "connected" : "server unreachable, retrying…");
}

export async function fetchConfig() {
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

// The push: frames ({kind, stamp, pose} and the image, binary) and status (JSON). Each frame
// is acknowledged once it is on screen; the server sends the next only then, so a busy page
// skips frames instead of queueing them. A lost socket: ask /api/status why (a restarted
// server answers "wrong token"), then connect again.
let socket = null;
let wantLeft = false;

export function connectStream({ onFrame, onStatus }) {
  const scheme = window.location.protocol === "https:" ? "wss" : "ws";
  const url = `${scheme}://${window.location.host}/api/stream?token=${encodeURIComponent(TOKEN || "")}`;
  const ws = new WebSocket(url);
  ws.binaryType = "arraybuffer";
  socket = ws;
  let opened = false;
  ws.addEventListener("open", () => {
    opened = true;
    setConnection(true);
    if (wantLeft) ws.send(JSON.stringify({ left: true }));
  });
  ws.addEventListener("message", (event) => {
    if (typeof event.data === "string") {
      const message = JSON.parse(event.data);
      if (message.type === "status") onStatus(message.status);
      return;
    }
    const view = new DataView(event.data);
    const length = view.getUint32(0);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(event.data, 4, length)));
    const blob = new Blob([new Uint8Array(event.data, 4 + length)], { type: header.content_type });
    onFrame(header, blob).finally(() => {
      if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ ack: header.kind }));
    });
  });
  ws.addEventListener("close", async () => {
    if (socket !== ws) return;
    socket = null;
    try {
      const response = await api("/api/status");
      if (response.ok) onStatus(await response.json());
      else if (!opened) state.statusFailures += 1;
    } catch (error) {
      state.statusFailures += 1;
      setConnection(false);
    }
    setTimeout(() => connectStream({ onFrame, onStatus }), 1000);
  });
}

// The left camera's frames come only while its tab is shown.
export function streamLeft(on) {
  wantLeft = on;
  if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify({ left: on }));
}
