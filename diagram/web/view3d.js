// The 3-D view: Meshcat's own viewer, connected to the Meshcat server, drawn at most VIEW_FPS
// times a second with what Meshcat sent by then (view_pace.js); a shift-click on the stereo cloud picks that point (with the cloud's
// stamp); the previewed approach as a ghost palm (only here, not in the Meshcat server).
import { $, DRAG_PIXELS, FRONT_MARGIN_M, PICK_TOLERANCE_PX, state } from "./state.js";
import { fetchConfig } from "./api.js";
import { pick, showMessage } from "./preview.js";
import { VIEW_FPS, drawSoon, holdMessages, throttleAnimationFrames } from "./view_pace.js";

/* global MeshCat */

function note3d(text) {
  $("meshcat-note").textContent = text;
}

// A click: pointerdown and pointerup of the primary button close together. Pointer events
// carry the cursor's fractional CSS position (a click event's offsetX is rounded).
export function watchClicks(element, wanted, onClick) {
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
export function findCloudObjects(path) {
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
export function cloudStamp(points) {
  return typeof points.userData === "number" && Number.isFinite(points.userData)
    ? points.userData : null;
}

// The ghost of the previewed approach in this page's 3-D view only (it is not sent to the
// Meshcat server): an arrow from the pre-grasp point to the target and a translucent palm
// at the pre-grasp, its face towards the surface.
export function drawGhost() {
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
    drawSoon();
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
  drawSoon();
}

// The cloud point drawn nearest the cursor, within PICK_TOLERANCE_PX screen pixels, on the
// front surface there: {points, index, local (its position in the cloud's frame), pixels}.
export function nearestCloudPoint(clouds, clientX, clientY) {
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

export function pick3d(clientX, clientY) {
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
    viewer.dropMessages();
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

// Where WebGL is a software rasterizer (no GPU: SwiftShader, llvmpipe) the view draws without
// Meshcat's 4x multisampling and shadow maps: bench_realtime table 1c measured the browser's
// GPU process at 300-360 ms of CPU a second with them, at 2 draws a second. ?view_quality=full
// keeps them anyway; ?view_quality=fast drops them on any GPU; ?view_quality=debug is auto with
// three.js's shader error checks on (off otherwise: see startViewer).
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

// Meshcat replaces the stereo cloud's object at every publish, and the markers' hand trail at
// every draw of a moving arm, and disposes the old one's material; three.js then deletes that
// material's shader program and compiles the same program again for the next one (a link in
// the GPU process that the page waits for: getProgramInfoLog, then getProgramParameter, was
// the page's costliest JavaScript in a CPU profile). A material is not disposed here, so its
// program stays compiled: there is one per kind of material, and the renderer's record of a
// material is a WeakMap entry, collected with it; geometries (the buffers) are still disposed.
function keepPrograms() {
  MeshCat.THREE.Material.prototype.dispose = function keepProgram() {};
}

// Each cloud Meshcat sends is a new THREE.Points of some 30,000 points, and Meshcat's loader
// computes vertex normals for any geometry without them (a points material reads none), then
// three.js computes the new geometry's bounding sphere at its first draw (to cull it and to
// sort it): passes over every point, the costliest JavaScript of a draw in a CPU profile. The
// cloud is loaded without the normals, not culled, and its sphere (for the sort) is that of
// at most SPHERE_SAMPLES of its points.
const SPHERE_SAMPLES = 2000;
let loadingPoints = false;

function sampledSphere(THREE, geometry) {
  const position = geometry.attributes.position;
  if (!position || position.count === 0) return;
  const step = Math.max(1, Math.floor(position.count / SPHERE_SAMPLES));
  const box = new THREE.Box3();
  const p = new THREE.Vector3();
  for (let i = 0; i < position.count; i += step) box.expandByPoint(p.fromBufferAttribute(position, i));
  const sphere = new THREE.Sphere(box.getCenter(new THREE.Vector3()), 0);
  for (let i = 0; i < position.count; i += step) {
    sphere.radius = Math.max(sphere.radius, sphere.center.distanceTo(p.fromBufferAttribute(position, i)));
  }
  geometry.boundingSphere = sphere;
}

function loadCloudsCheaply(viewer) {
  const THREE = MeshCat.THREE;
  const normals = THREE.BufferGeometry.prototype.computeVertexNormals;
  THREE.BufferGeometry.prototype.computeVertexNormals = function normalsUnlessPoints() {
    if (!loadingPoints) normals.call(this);
  };
  const load = viewer.set_object_from_json.bind(viewer);
  viewer.set_object_from_json = (path, command) => {
    const points = !!(command && command.object && command.object.type === "Points");
    loadingPoints = points;
    try {
      load(path, command);
    } finally {
      loadingPoints = false;
    }
    if (!points) return;
    let object = null;
    try {
      object = viewer.scene_tree.find(path.concat(["<object>"])).object;
    } catch (error) { return; }  // not there: nothing to draw
    object.traverse((o) => {
      if (!o.isPoints) return;
      o.frustumCulled = false;
      if (o.geometry && o.geometry.boundingSphere === null) sampledSphere(THREE, o.geometry);
    });
  };
}

function startViewer() {
  const pane = $("meshcat-pane");
  throttleAnimationFrames(VIEW_FPS);
  if (typeof MeshCat === "undefined" || !MeshCat.Viewer || !MeshCat.THREE) {
    note3d("The Meshcat script loaded but defines no MeshCat.Viewer.");
    return;
  }
  keepPrograms();
  try {
    state.viewer = new MeshCat.Viewer(pane, true, viewRenderer(pane));
    // three.js asks the GPU process for every new program's logs (a round trip that waits
    // for the link) unless told not to.
    state.viewer.renderer.debug.checkShaderErrors = VIEW_QUALITY === "debug";
    loadCloudsCheaply(state.viewer);
    holdMessages(state.viewer);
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

export async function setup3d() {
  const config = await fetchConfig();
  if (!config.meshcat_url) {
    $("meshcat-wrap").hidden = true;
    note3d("No 3-D view: the PickServer was started without meshcat_url.");
    return;
  }
  note3d(`Loading the Meshcat viewer from ${config.meshcat_url}…`);
  loadViewerScript(config.meshcat_script_urls, 0);
}
