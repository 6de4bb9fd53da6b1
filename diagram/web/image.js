// The cloud image and what is drawn over it: the picks' marks, the newest grasp's fitted
// shape, the previewed target and its approach arrow.
import { $, MARKS_SHOWN, SAME_VIEW_M, SAME_VIEW_ROTATION, VIEWS_KEPT, seconds, state } from "./state.js";
import { refreshHover } from "./hover.js";

const shownUrls = {};

// Shows a pushed frame; resolves once it is on screen, so that a click always pairs the
// picture under the cursor with its own stamp.
export function showFrame(header, blob) {
  if (state.holdFrames && header.kind === "cloud") return Promise.resolve(false);  // tests
  const img = $(header.kind === "left" ? "left" : "cloud");
  return new Promise((resolve) => {
    const objectUrl = URL.createObjectURL(blob);
    img.onload = () => {
      if (shownUrls[header.kind]) URL.revokeObjectURL(shownUrls[header.kind]);
      shownUrls[header.kind] = objectUrl;
      state.frames[header.kind] += 1;
      if (header.kind === "left") {
        $("left-stamp").textContent = `stamp ${seconds(header.stamp)}`;
      } else {
        cloudShown(header.stamp, img.naturalWidth, img.naturalHeight, header.pose);
      }
      resolve(true);
    };
    img.onerror = () => {
      URL.revokeObjectURL(objectUrl);
      resolve(false);
    };
    img.src = objectUrl;
  });
}

function cloudShown(stamp, width, height, pose) {
  state.displayedStamp = stamp;
  state.displayedSize = [width, height];
  state.displayedPose = Array.isArray(pose) && pose.length === 12 ? pose : null;
  rememberView(stamp, state.displayedPose);
  drawOverlay();
  refreshHover();
  $("cloud-stamp").textContent = `stamp ${seconds(stamp)}`;
  $("cloud-stamp").dataset.stamp = String(stamp);
}

export function sameView(a, b) {
  // a, b: X_WC row-major 3x4; entries 3, 7, 11 are the translation.
  return !!a && !!b && a.every((x, i) => Math.abs(x - b[i])
    <= (i % 4 === 3 ? SAME_VIEW_M : SAME_VIEW_ROTATION));
}

function rememberView(stamp, pose) {
  state.views.set(stamp, pose);
  while (state.views.size > VIEWS_KEPT) state.views.delete(state.views.keys().next().value);
}

export function viewOf(stamp) {
  for (const [s, pose] of state.views) if (Math.abs(s - stamp) <= 1e-3) return pose;
  return undefined;
}

// A pick's marker, drawn only on frames of the view (camera pose) of the image it was made
// on: with the head still, every new frame shows the same scene at the same pixel.
export function addMark(pick) {
  const pixel = pick.pixel;
  if (!Array.isArray(pixel) || pixel.length !== 2 || !Number.isFinite(pick.image_stamp)) return;
  if (state.marks.some((m) => m.seq === pick.seq)) return;
  state.marks.push({ u: Number(pixel[0]), v: Number(pixel[1]), stamp: pick.image_stamp,
    accepted: pick.accepted === true, seq: pick.seq });
  state.marks.sort((a, b) => a.seq - b.seq);
  while (state.marks.length > MARKS_SHOWN) state.marks.shift();
  drawOverlay();
}

// Image coordinates of a pointer event, whatever the CSS scaling (the image has no border
// or padding): the cursor x CSS pixels from the left edge is x / width * naturalWidth pixels
// in, and pixel k spans [k, k + 1) of that, so u = that - 0.5 has pixel centres at integers.
export function imageCoordinates(event) {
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

// Image pixel (u, v) to overlay canvas coordinates.
function toCanvas(canvas, u, v) {
  const size = state.displayedSize;
  return [(u + 0.5) / size[0] * canvas.width, (v + 0.5) / size[1] * canvas.height];
}

function onThisView(stamp) {
  return stamp === state.displayedStamp || sameView(viewOf(stamp), state.displayedPose);
}

export function drawOverlay() {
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
    return view === undefined || view === null ? m.stamp === state.displayedStamp
      : sameView(view, state.displayedPose);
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

function projector(canvas, camera) {
  return (pt) => (pt[2] > 0 ? toCanvas(canvas, camera.fx * pt[0] / pt[2] + camera.cx,
    camera.fy * pt[1] / pt[2] + camera.cy) : null);
}

// The newest grasp's fitted shape (yellow: the torus's centre line and tube edges, or the
// sphere's outline) and its grasp frame (x vermillion, y green, z = into the palm, blue),
// projected with the camera's intrinsics, on frames of the view it was fitted in.
function drawFit(canvas, ctx, dpr) {
  const item = state.fit;
  const camera = state.status && state.status.camera;
  if (!item || !camera || !onThisView(item.stamp)) return;
  const project = projector(canvas, camera);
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
  const outline = (points) => { polyline(points, "#000", 3); polyline(points, "#f0e442", 1.5); };
  ctx.globalAlpha = 0.9;
  if (fit.shape === "torus" && Array.isArray(fit.axis)) {
    const a = unit(fit.axis);
    const e1 = unit(cross(a, Math.abs(a[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0]));
    const e2 = cross(a, e1);
    for (const radius of [fit.radius - fit.tube_radius, fit.radius, fit.radius + fit.tube_radius]) {
      outline(circle(c, e1, e2, radius));
    }
  } else {
    // The sphere's outline: the circle perpendicular to the viewing ray.
    const ray = unit(c);
    const e1 = unit(cross(ray, [0, 1, 0]));
    outline(circle(c, e1, cross(ray, e1), fit.radius));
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
  if (!preview || !onThisView(preview.stamp)) return;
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
  const project = projector(canvas, camera);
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
