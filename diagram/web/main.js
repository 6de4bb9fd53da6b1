// The picking page: the cloud and left images and the status come pushed over one WebSocket;
// a click on the cloud image (or a shift-click on a cloud point in the 3-D view) becomes
// POST /api/click with the stamp of the frame on screen. Modules: state (shared state and
// formatting), api (token, push), image (frames, overlays), hover, preview (picks, commands),
// status (the arm panel and plot), view3d (Meshcat).
import { $, state } from "./state.js";
import { api, connectStream, streamLeft } from "./api.js";
import { imageCoordinates, drawOverlay, showFrame } from "./image.js";
import { clearHover, fetchProbe, watchHover } from "./hover.js";
import {
  discardPreview, executePreview, pick, sendClick, sendCommand, setMode, showMessage, showPreview,
} from "./preview.js";
import { onStatus } from "./status.js";
import { cloudStamp, findCloudObjects, nearestCloudPoint, pick3d, setup3d, watchClicks } from "./view3d.js";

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

// The right column's tabs: the 3-D view or the left camera (whose frames are pushed only
// while it is shown).
function showTab(name) {
  for (const tab of document.querySelectorAll("[role=tab]")) {
    const on = tab.dataset.tab === name;
    tab.setAttribute("aria-selected", String(on));
    $(tab.getAttribute("aria-controls")).hidden = !on;
  }
  streamLeft(name === "left");
}

document.addEventListener("keydown", (event) => {
  const target = event.target;
  if (target && ["INPUT", "TEXTAREA", "SELECT"].includes(target.tagName)
      && target.type !== "checkbox" && target.type !== "radio") return;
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

$("stop-button").addEventListener("click", () => sendCommand("stop"));
$("undo-button").addEventListener("click", () => sendCommand("undo"));
$("open-hand-button").addEventListener("click", () => sendCommand("open"));
$("execute-button").addEventListener("click", executePreview);
$("discard-button").addEventListener("click", discardPreview);
$("preview-toggle").addEventListener("change", () => {
  if (!$("preview-toggle").checked) discardPreview();
  showPreview();
});
for (const tab of document.querySelectorAll("[role=tab]")) {
  tab.addEventListener("click", () => showTab(tab.dataset.tab));
}
watchClicks($("cloud"), () => true, onCloudClick);
watchHover($("cloud"));
window.addEventListener("resize", drawOverlay);
clearHover();
showPreview();
connectStream({ onFrame: showFrame, onStatus });
setup3d();

// For tests and the console.
window.pickreach = { state, api, findCloudObjects, cloudStamp, nearestCloudPoint, pick3d, sendClick,
  pick, executePreview, discardPreview, fetchProbe };
