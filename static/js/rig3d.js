// A rig whose muscles sit around the backbone (issue 38): how the dashboard tells it from a
// planar one, its sections and muscle angles, the bend editor's compass, and the 3D shape panel
// (top and side views of the centreline, the error per bending plane).
//
// Frames (docs/conventions.md): world x, y, z down, the clamp at the origin; a muscle's angle
// runs from body axis 1 (x at the clamp) toward axis 2 (y), and the rod bends toward a muscle at
// its angle. The top view is drawn as seen from above (the clamp): x to the right, y down the
// screen, so an angle turns clockwise on screen; the compass uses the same picture.

/* global uPlot */

import { axis, fmt, makeChart } from "./charts.js";
import { TARGET_COLOUR } from "./muscles.js";
import { num } from "./ui.js";

// A snapshot of a 3D rig carries its 3D fields (app/loop/snapshot.py); /api/health says which
// kind of rig it is (`dimension`: 3 or 2), read first.
export function snapshotIs3D(s) {
  return !!s && (Array.isArray(s.points3d_m) || Array.isArray(s.target_points3d_m) || Array.isArray(s.error_axes_rad));
}

export function healthIs3D(h) {
  if (!h) return null;
  if (h.dimension === 3 || h.dimension === 2) return h.dimension === 3;
  if (typeof h.three_d === "boolean") return h.three_d;
  if (typeof h.planar === "boolean") return !h.planar;
  return null;
}

const wrap360 = (d) => ((d % 360) + 360) % 360;

// Each muscle's angle [deg]: the server's when it gives one; else evenly spaced from 90 deg
// (muscle 1 toward +y, as rigs/sim_ring3.toml: 90/210/330), said to be assumed.
export function muscleAngles(muscles) {
  const given = muscles.map((m) => (m.angle_deg !== undefined && m.angle_deg !== null ? Number(m.angle_deg)
    : m.angle_rad !== undefined && m.angle_rad !== null ? (Number(m.angle_rad) * 180) / Math.PI : null));
  if (given.every((a) => Number.isFinite(a))) return { angles: given.map(wrap360), assumed: false };
  return { angles: muscles.map((_, i) => wrap360(90 + (360 * i) / muscles.length)), assumed: true };
}

// The sections, from the clamp outward: the muscles sharing a span (core's sections_of).
export function sectionsOf(muscles) {
  const key = (m) => `${Number(m.span_start_m ?? 0).toFixed(6)}-${Number(m.span_end_m ?? 0).toFixed(6)}`;
  const byKey = new Map();
  for (const m of muscles) {
    const k = key(m);
    if (!byKey.has(k)) byKey.set(k, { start: Number(m.span_start_m ?? 0), end: Number(m.span_end_m ?? 0), muscles: [] });
    byKey.get(k).muscles.push(m);
  }
  return [...byKey.values()].sort((a, b) => a.start - b.start || a.end - b.end);
}

// The largest magnitude [kPa] toward `dirDeg` the section's muscles allow: the two either side
// share it (core/target3d.py bracket_weights), each within its maximum. null: out of reach.
export function maxMagnitude(muscles, angles, dirDeg) {
  const items = muscles.map((m) => ({ a: wrap360(angles[m.index]), top: Number(m.max_pressure_kpa) || 30 }))
    .sort((p, q) => p.a - q.a);
  const d = wrap360(dirDeg);
  const onMuscle = items.find((it) => Math.abs(((d - it.a + 540) % 360) - 180) < 1e-6);
  if (items.length < 2) return onMuscle ? onMuscle.top : null;
  let gapMax = 0;
  for (let i = 0; i < items.length; i++) gapMax = Math.max(gapMax, wrap360(items[(i + 1) % items.length].a - items[i].a) || 360);
  if (gapMax >= 180 - 1e-9) return onMuscle ? onMuscle.top : null;
  let j = items.length - 1;
  for (let i = 0; i < items.length; i++) if (items[i].a <= d) j = i;
  const a = items[j];
  const b = items[(j + 1) % items.length];
  const gap = (wrap360(b.a - a.a) * Math.PI) / 180;
  const off = (wrap360(d - a.a) * Math.PI) / 180;
  const wa = Math.sin(gap - off) / Math.sin(gap);
  const wb = Math.sin(off) / Math.sin(gap);
  let best = Infinity;
  if (wa > 1e-9) best = Math.min(best, a.top / wa);
  if (wb > 1e-9) best = Math.min(best, b.top / wb);
  return Number.isFinite(best) ? best : null;
}

// The canvas's backing store at its CSS size and the device's pixel ratio; its size in CSS px.
function fitCanvas(c, fallbackW, fallbackH) {
  const dpr = window.devicePixelRatio || 1;
  const w = c.clientWidth || fallbackW;
  const h = c.clientHeight || fallbackH;
  if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
    c.width = Math.round(w * dpr);
    c.height = Math.round(h * dpr);
  }
  const ctx = c.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  return { ctx, w, h };
}

// Screen direction of an angle in the top view (x right, y down: seen from above).
const screenDir = (deg) => [Math.cos((deg * Math.PI) / 180), Math.sin((deg * Math.PI) / 180)];

// A small top view of one section: the rod's ring, each muscle at its angle in its colour, and
// the chosen direction as an arrow (longer toward the magnitude's limit).
export function drawCompass(canvas, muscles, angles, dirDeg, fraction = 1) {
  const { ctx, w, h } = fitCanvas(canvas, 120, 120);
  const cx = w / 2;
  const cy = h / 2;
  const r = Math.min(w, h) / 2 - 16;
  ctx.strokeStyle = "#c3ccd6";
  ctx.lineWidth = 1;
  ctx.beginPath();
  ctx.arc(cx, cy, r, 0, 2 * Math.PI);
  ctx.stroke();
  ctx.fillStyle = "#8c8c8c";
  ctx.beginPath();
  ctx.arc(cx, cy, 5, 0, 2 * Math.PI);
  ctx.fill();
  ctx.font = "10px system-ui, sans-serif";
  ctx.textAlign = "center";
  ctx.textBaseline = "middle";
  ctx.fillStyle = "#6b7684";
  ctx.fillText("x", cx + r + 9, cy);
  ctx.fillText("y", cx, cy + r + 9);
  for (const m of muscles) {
    const [ux, uy] = screenDir(angles[m.index]);
    ctx.fillStyle = m.colour;
    ctx.beginPath();
    ctx.arc(cx + ux * r, cy + uy * r, 6, 0, 2 * Math.PI);
    ctx.fill();
    ctx.fillStyle = "#fff";
    ctx.font = "bold 9px system-ui, sans-serif";
    ctx.fillText(String(m.channel), cx + ux * r, cy + uy * r + 0.5);
  }
  if (Number.isFinite(dirDeg)) {
    const [ux, uy] = screenDir(dirDeg);
    const len = 8 + (r - 10) * Math.max(0.15, Math.min(1, fraction));
    const tx = cx + ux * len;
    const ty = cy + uy * len;
    ctx.strokeStyle = TARGET_COLOUR;
    ctx.fillStyle = TARGET_COLOUR;
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(cx, cy);
    ctx.lineTo(tx, ty);
    ctx.stroke();
    const a = Math.atan2(uy, ux);
    ctx.beginPath();
    ctx.moveTo(tx, ty);
    ctx.lineTo(tx - 7 * Math.cos(a - 0.4), ty - 7 * Math.sin(a - 0.4));
    ctx.lineTo(tx - 7 * Math.cos(a + 0.4), ty - 7 * Math.sin(a + 0.4));
    ctx.closePath();
    ctx.fill();
  }
}

// The angle [deg] a click at (px, py) on a compass canvas points to.
export function compassAngle(canvas, px, py) {
  const w = canvas.clientWidth || 120;
  const h = canvas.clientHeight || 120;
  return wrap360((Math.atan2(py - h / 2, px - w / 2) * 180) / Math.PI);
}

// A marker's confidence (0..1) as a colour: red (unsure) to green (sure).
export function confidenceColour(c) {
  if (!Number.isFinite(c)) return "#8c8c8c";
  const k = Math.max(0, Math.min(1, c));
  return `hsl(${Math.round(120 * k)}, 70%, 40%)`;
}

const PLANE_COLOURS = ["#1f5fbf", "#d9711c", "#6a3d9a"];
export const PLANE_LABELS = ["bend axis 1", "bend axis 2", "twist"];
const WINDOW_S = 60;

// The 3D shape panel: the centreline seen from above (x-y) and from the side (y-z), estimate
// and target, the markers coloured by confidence; and the error per bending plane over the
// last 60 s, with ‖e‖.
export class Shape3DPanel {
  constructor(root) {
    this.root = root;
    this.top = root.querySelector("#view-top");
    this.side = root.querySelector("#view-side");
    this.readout = root.querySelector("#error-axes-now");
    this.t = [];
    this.cols = [[], [], [], []];
    this.snap = null;
    this.muscles = [];
    this.angles = [];
    this.chart = null;
    this.drawn = { top: 0, planes: 0 };
  }

  setMuscles(muscles, angles) {
    this.muscles = muscles;
    this.angles = angles;
  }

  ensureChart() {
    if (this.chart || this.root.hidden) return;
    const el = this.root.querySelector("#chart-error-axes");
    this.chart = makeChart(el, {
      scales: { x: { time: false, range: () => [-WINDOW_S, 0] }, y: { range: (u, min, max) => {
        const m = Math.max(0.2, Math.abs(min || 0), Math.abs(max || 0)) * 1.1;
        return [-m, m];
      } } },
      axes: [axis("t − now [s]"), axis("rad")],
      cursor: { drag: { x: false, y: false }, points: { size: 5 } },
      legend: { live: false },
      series: [
        { label: "t" },
        ...PLANE_LABELS.map((label, i) => ({ label, stroke: PLANE_COLOURS[i], width: 1.5, value: fmt(3) })),
        { label: "‖e‖", stroke: "#222222", width: 1.25, dash: [5, 4], value: fmt(3) },
      ],
    }, this.data());
  }

  data() {
    const last = this.t.length ? this.t[this.t.length - 1] : 0;
    return [this.t.map((t) => t - last), ...this.cols];
  }

  push(s) {
    this.snap = s;
    if (this.t.length && s.t < this.t[this.t.length - 1]) { this.t = []; this.cols = [[], [], [], []]; }
    const e = Array.isArray(s.error_axes_rad) ? s.error_axes_rad : [null, null, null];
    this.t.push(s.t);
    for (let i = 0; i < 3; i++) this.cols[i].push(e[i] ?? null);
    this.cols[3].push(s.error_norm ?? null);
    let drop = 0;
    while (drop < this.t.length && this.t[drop] < s.t - WINDOW_S) drop++;
    if (drop) { this.t.splice(0, drop); this.cols.forEach((c) => c.splice(0, drop)); }
    this.readout.textContent = Array.isArray(s.error_axes_rad)
      ? `${PLANE_LABELS.map((l, i) => `${l} ${num(e[i], 3)}`).join(" · ")} · ‖e‖ ${num(s.error_norm, 3)} rad`
      : "no 3D target set: the error per plane shows once one is";
    this.root.dataset.errorAxes = Array.isArray(s.error_axes_rad) ? s.error_axes_rad.join(",") : "";
    const now = performance.now();
    if (now - this.drawn.top > 150) { this.drawViews(); this.drawn.top = now; }
    if (now - this.drawn.planes > 200) {
      this.ensureChart();
      if (this.chart) this.chart.setData(this.data());
      this.drawn.planes = now;
    }
  }

  // What the views drew last (the browser test reads it).
  drawViews() {
    const s = this.snap || {};
    const est = Array.isArray(s.points3d_m) ? s.points3d_m : null;
    const tgt = Array.isArray(s.target_points3d_m) ? s.target_points3d_m : null;
    const markers = Array.isArray(s.markers3d_m) ? s.markers3d_m : null;
    const conf = Array.isArray(s.confidence) ? s.confidence : [];
    this.view(this.top, est, tgt, markers, conf, ([x, y]) => [x, y], "top");
    this.view(this.side, est, tgt, markers, conf, ([, y, z]) => [y, z], "side");
    const tip = (pts) => (pts && pts.length ? pts[pts.length - 1] : null);
    const te = tip(est);
    const tt = tip(tgt);
    const dir = (p) => (p && Math.hypot(p[0], p[1]) > 0.005 ? `${num(wrap360((Math.atan2(p[1], p[0]) * 180) / Math.PI), 0)}°` : "—");
    this.root.querySelector("#view-top-info").textContent =
      `tip: estimate ${te ? `${num(Math.hypot(te[0], te[1]) * 100, 1)} cm toward ${dir(te)}` : "—"}`
      + ` · target ${tt ? `${num(Math.hypot(tt[0], tt[1]) * 100, 1)} cm toward ${dir(tt)}` : "none"}`;
    this.root.dataset.tip = te ? te.join(",") : "";
    this.root.dataset.targetTip = tt ? tt.join(",") : "";
  }

  view(canvas, est, tgt, markers, conf, project, kind) {
    const { ctx, w, h } = fitCanvas(canvas, 200, 200);
    const L = 0.32;
    let toPx;
    if (kind === "top") {
      const scale = (Math.min(w, h) - 24) / (2 * L);
      toPx = ([a, b]) => [w / 2 + a * scale, h / 2 + b * scale];
      ctx.strokeStyle = "#e3e7ec";
      ctx.lineWidth = 1;
      ctx.beginPath();
      for (const cm of [10, 20, 30]) { const r = (cm / 100) * scale; ctx.moveTo(w / 2 + r, h / 2); ctx.arc(w / 2, h / 2, r, 0, 2 * Math.PI); }
      ctx.moveTo(w / 2 - L * scale, h / 2); ctx.lineTo(w / 2 + L * scale, h / 2);
      ctx.moveTo(w / 2, h / 2 - L * scale); ctx.lineTo(w / 2, h / 2 + L * scale);
      ctx.stroke();
      // Each muscle's direction at the rim, in its colour.
      for (const m of this.muscles) {
        const [ux, uy] = screenDir(this.angles[m.index] ?? 0);
        ctx.fillStyle = m.colour;
        ctx.beginPath();
        ctx.arc(w / 2 + ux * (L * scale + 2), h / 2 + uy * (L * scale + 2), 4, 0, 2 * Math.PI);
        ctx.fill();
      }
      ctx.fillStyle = "#6b7684";
      ctx.font = "10px system-ui, sans-serif";
      ctx.fillText("+x", w - 16, h / 2 - 4);
      ctx.fillText("+y", w / 2 + 4, h - 4);
    } else {
      const scale = Math.min(w / (2 * L), (h - 14) / L);
      toPx = ([a, b]) => [w / 2 + a * scale, 10 + b * scale];
      ctx.strokeStyle = "#e3e7ec";
      ctx.lineWidth = 1;
      ctx.beginPath();
      for (let cm = -30; cm <= 30; cm += 10) { const [x] = toPx([cm / 100, 0]); ctx.moveTo(x, 10); ctx.lineTo(x, h); }
      for (let cm = 10; cm <= 30; cm += 10) { const [, y] = toPx([0, cm / 100]); ctx.moveTo(0, y); ctx.lineTo(w, y); }
      ctx.stroke();
      ctx.fillStyle = "#4a5563";
      ctx.fillRect(w / 2 - 22, 2, 44, 8);
      ctx.fillStyle = "#6b7684";
      ctx.font = "10px system-ui, sans-serif";
      ctx.fillText("+y", w - 16, h - 4);
    }
    const line = (pts, colour, width, dash) => {
      if (!pts || pts.length < 2) return;
      ctx.strokeStyle = colour;
      ctx.lineWidth = width;
      ctx.setLineDash(dash || []);
      ctx.beginPath();
      pts.forEach((p, i) => { const [x, y] = toPx(project(p)); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
      ctx.stroke();
      ctx.setLineDash([]);
      const [tx, ty] = toPx(project(pts[pts.length - 1]));
      ctx.fillStyle = colour;
      ctx.beginPath();
      ctx.arc(tx, ty, 3, 0, 2 * Math.PI);
      ctx.fill();
    };
    line(tgt, TARGET_COLOUR, 2, [6, 4]);
    line(est, "#1f5fbf", 2.5);
    if (markers) {
      markers.forEach((p, i) => {
        if (!Array.isArray(p) || p.some((v) => v === null)) return;
        const [x, y] = toPx(project(p));
        ctx.fillStyle = confidenceColour(conf[i]);
        ctx.beginPath();
        ctx.arc(x, y, 3.5, 0, 2 * Math.PI);
        ctx.fill();
      });
    }
    canvas.dataset.drawn = String((Number(canvas.dataset.drawn) || 0) + 1);
  }
}
