// Live uPlot charts fed by the telemetry snapshots: a 60 s window, redrawn at most at 30 Hz.

/* global uPlot */

import { MUSCLE_COLOURS, rigMuscles } from "./muscles.js";

export const COLORS = {
  error: "#1f5fbf",
  stop: "#c62828",
  m1: MUSCLE_COLOURS[0],
  m2: MUSCLE_COLOURS[1],
  estimate: "#1f5fbf",
  target: "#222222", // muscles.js TARGET_COLOUR: no muscle's colour
  residual: "#6a3d9a",
  grid: "rgba(0,0,0,0.07)",
  axis: "#4a5563",
};

const WINDOW_S = 60;
const FRAME_MS = 1000 / 30;

export function axis(label, extra = {}) {
  return {
    label,
    stroke: COLORS.axis,
    grid: { stroke: COLORS.grid, width: 1 },
    ticks: { stroke: COLORS.grid, width: 1 },
    font: "11px system-ui, sans-serif",
    labelFont: "11px system-ui, sans-serif",
    size: 42,
    labelSize: 16,
    ...extra,
  };
}

// A chart that follows its container's width (and the CSS height of the container).
// The layouts leave room for one line of legend below a chart; a legend that wraps (four
// muscles' names) takes its extra lines from the plot, so the panel keeps its height.
const LEGEND_LINE_PX = 22;

export function makeChart(el, opts, data) {
  let chart = null;
  const size = () => {
    const legend = chart ? chart.root.querySelector(".u-legend") : null;
    const extra = legend ? Math.max(0, legend.offsetHeight - LEGEND_LINE_PX) : 0;
    return { width: Math.max(200, el.clientWidth), height: Math.max(120, (el.clientHeight || 170) - extra) };
  };
  chart = new uPlot({ ...size(), ...opts }, data, el);
  // Again whenever the legend changes height (compactLegend).
  chart.fit = () => {
    const fitted = size();
    if (fitted.height !== chart.height || fitted.width !== chart.width) chart.setSize(fitted);
  };
  chart.fit();
  const resize = new ResizeObserver(() => chart.setSize(size()));
  resize.observe(el);
  // A chart rebuilt (other muscles, other signals) must not be resized after it is gone.
  const destroy = chart.destroy.bind(chart);
  chart.destroy = () => { resize.disconnect(); destroy(); };
  return chart;
}

// Each muscle's measured (solid) and commanded (dashed) pressure, in its colour, in that order
// (data columns m1, c1, m2, c2, …). The legend names each muscle once, on its measured trace;
// clicking it hides or shows both, and the panel's hint says which line is which.
export function pressureSeries(muscles, width = 1.5) {
  const series = [];
  for (const m of muscles) {
    series.push({ label: `P${m.channel} ${m.name}`, stroke: m.colour, width, points: { show: false }, value: fmt(2) });
    series.push({ label: `P${m.channel} cmd`, stroke: m.colour, width: 1, dash: [5, 4], points: { show: false }, value: fmt(2) });
  }
  const follow = (u, i) => {
    if (i % 2 === 1 && u.series[i + 1] && u.series[i + 1].show !== u.series[i].show) {
      u.setSeries(i + 1, { show: u.series[i].show });
    }
  };
  const commanded = new Set(muscles.map((m) => `P${m.channel} cmd`));
  const compactLegend = (chart) => {
    chart.root.querySelectorAll(".u-legend .u-series").forEach((row) => {
      const name = row.querySelector(".u-label")?.textContent.trim() ?? row.textContent.trim();
      if (commanded.has(name)) row.hidden = true;
    });
    if (chart.fit) chart.fit(); // the legend may be shorter now
  };
  return { series, hooks: { setSeries: [follow] }, compactLegend };
}

// Columnar buffer of the last WINDOW_S seconds.
class Window {
  constructor(nSeries) {
    this.t = [];
    this.cols = Array.from({ length: nSeries }, () => []);
  }
  push(t, values) {
    if (this.t.length && t < this.t[this.t.length - 1]) this.clear(); // server restarted: time went back
    this.t.push(t);
    values.forEach((v, i) => this.cols[i].push(v === undefined ? null : v));
    let drop = 0;
    while (drop < this.t.length && this.t[drop] < t - WINDOW_S) drop++;
    if (drop > 0) {
      this.t.splice(0, drop);
      this.cols.forEach((c) => c.splice(0, drop));
    }
  }
  clear() {
    this.t.length = 0;
    this.cols.forEach((c) => { c.length = 0; });
  }
  // x relative to the newest sample, so the axis reads −60 … 0 s and its ticks do not crawl.
  data() {
    const last = this.t.length ? this.t[this.t.length - 1] : 0;
    return [this.t.map((t) => t - last), ...this.cols];
  }
}

const xScale = { time: false, range: () => [-WINDOW_S, 0] };
const xAxis = axis("t − now [s]");
const cursor = { drag: { x: false, y: false }, points: { size: 5 } };
// Live values in the legend would flicker at 30 Hz; the status bar carries the numbers.
const legend = { live: false };

export class LiveCharts {
  constructor(els, muscles = rigMuscles(null)) {
    this.els = els;
    this.errorWin = new Window(1);
    this.residualWin = new Window(1);
    this.latestTheta = { estimate: new Array(10).fill(null), target: new Array(10).fill(null) };
    this.dirty = false;
    this.lastDraw = 0;
    this.lastSnapshot = null;

    // Log axis: the operator must see both the first second (‖e‖ ~ 3) and the approach to 0.15.
    this.stopError = null;
    this.error = makeChart(els.error, {
      // Up to the decade above the largest error: the pre-trial error (~5) is not clipped.
      scales: { x: xScale, y: { distr: 3, log: 10, range: (u, min, max) => [0.01, 10 ** Math.ceil(Math.log10(Math.max(1, (max || 0) * 1.2)))] } },
      // Decades only: minor log ticks would bury the stop line.
      axes: [xAxis, axis("rad", {
        splits: (u, i, min, max) => [0.01, 0.1, 1, 10, 100].filter((v) => v >= min * 0.999 && v <= max * 1.001),
        values: (u, splits) => splits.map((v) => String(v)),
      })],
      cursor,
      legend,
      series: [
        { label: "t" },
        { label: "‖e‖", stroke: COLORS.error, width: 1.75, value: fmt(3) },
      ],
      hooks: { draw: [(u) => this.drawStopLine(u)] },
    }, this.errorWin.data());

    this.setMuscles(muscles);

    this.theta = makeChart(els.theta, {
      scales: {
        x: { time: false, range: [0.5, 10.5] },
        y: { range: (u, min, max) => symmetricRange(min, max) },
      },
      axes: [axis("marker", { values: (u, s) => s.map((v) => (Number.isInteger(v) ? v : "")) }), axis("rad")],
      cursor,
      legend,
      series: [
        { label: "marker" },
        { label: "estimate", stroke: COLORS.estimate, width: 2, points: { show: true, size: 7, fill: COLORS.estimate }, value: fmt(3) },
        { label: "target", stroke: COLORS.target, width: 1.5, dash: [6, 4], points: { show: true, size: 7, fill: "#fff" }, value: fmt(3) },
      ],
    }, this.thetaData());

    this.residual = makeChart(els.residual, {
      scales: { x: xScale, y: { range: (u, min, max) => [0, Math.max(1e-3, (max || 0) * 1.15)] } },
      // A ratio (||l - l*|| / ||l*||, no unit); ticks with as many digits as they need, so
      // small values do not print as "0.001, 0.001, 0.001".
      axes: [xAxis, axis("ratio ‖l−l*‖/‖l*‖", { size: 56, values: (u, splits) => splits.map(tickLabel) })],
      cursor,
      legend,
      series: [{ label: "t" }, { label: "residual", stroke: COLORS.residual, width: 1.5, value: fmt(4) }],
    }, this.residualWin.data());

    const tick = (now) => {
      if (this.dirty && now - this.lastDraw >= FRAME_MS - 2) {
        this.draw();
        this.lastDraw = now;
      }
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  }

  // One measured (solid) and one commanded (dashed) trace per muscle, in its colour; rebuilt
  // when the rig's muscles are known (the two-muscle arm until /api/health answers).
  setMuscles(muscles) {
    this.muscles = muscles;
    this.pressureWin = new Window(2 * muscles.length);
    if (this.pressure) { this.pressure.destroy(); this.pressure = null; }
    this.els.pressure.innerHTML = "";
    this.els.pressure.dataset.muscles = muscles.map((m) => m.name).join(",");
    const p = pressureSeries(muscles, 1.75);
    this.pressure = makeChart(this.els.pressure, {
      scales: { x: xScale, y: { range: (u, min, max) => [0, Math.max(5, (max || 0) * 1.1)] } },
      axes: [xAxis, axis("kPa")],
      cursor,
      legend,
      series: [{ label: "t" }, ...p.series],
      hooks: p.hooks,
    }, this.pressureWin.data());
    p.compactLegend(this.pressure);
    this.dirty = true;
  }

  // The stopping criterion across the whole window, labelled, in the chart's own pixels.
  drawStopLine(u) {
    const stop = this.stopError;
    if (!(stop > 0)) return;
    const { ctx, bbox } = u;
    const y = Math.round(u.valToPos(stop, "y", true)) + 0.5;
    if (y < bbox.top || y > bbox.top + bbox.height) return;
    const dpr = window.devicePixelRatio || 1;
    ctx.save();
    ctx.strokeStyle = COLORS.stop;
    ctx.lineWidth = 1.5 * dpr;
    ctx.setLineDash([6 * dpr, 4 * dpr]);
    ctx.beginPath();
    ctx.moveTo(bbox.left, y);
    ctx.lineTo(bbox.left + bbox.width, y);
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = COLORS.stop;
    ctx.font = `${11 * dpr}px system-ui, sans-serif`;
    ctx.textBaseline = "bottom";
    // At the right end, clear of the axis and its label.
    ctx.textAlign = "right";
    ctx.fillText(`stop ${stop}`, bbox.left + bbox.width - 4 * dpr, y - 2 * dpr);
    ctx.restore();
  }

  thetaData() {
    return [[1, 2, 3, 4, 5, 6, 7, 8, 9, 10], this.latestTheta.estimate, this.latestTheta.target];
  }

  push(s) {
    this.lastSnapshot = s;
    const t = s.t;
    this.stopError = s.stop_error ?? this.stopError;
    this.errorWin.push(t, [s.error_norm]);
    const c = s.command_kpa || [];
    const m = s.measured_kpa || [];
    this.pressureWin.push(t, this.muscles.flatMap((_, i) => [m[i], c[i]]));
    this.residualWin.push(t, [s.residual]);
    this.latestTheta = {
      estimate: padTen(s.theta_markers_rad),
      target: padTen(s.target_markers_rad),
    };
    this.dirty = true;
  }

  draw() {
    this.dirty = false;
    this.error.setData(this.errorWin.data());
    this.pressure.setData(this.pressureWin.data());
    this.residual.setData(this.residualWin.data());
    this.theta.setData(this.thetaData());
  }

  // What the error chart currently plots, for tests and the status bar.
  plotted() {
    const d = this.errorWin.data();
    const vals = d[1].filter((v) => v !== null);
    return { n: d[0].length, error: d[1].slice(-1)[0] ?? null, stop: this.stopError, min: vals.length ? Math.min(...vals) : null };
  }
}

function padTen(a) {
  if (!Array.isArray(a)) return new Array(10).fill(null);
  return Array.from({ length: 10 }, (_, i) => (a[i] === undefined ? null : a[i]));
}

function symmetricRange(min, max) {
  if (min === null || max === null || !isFinite(min) || !isFinite(max)) return [-1, 1];
  const lo = Math.min(min, 0);
  const hi = Math.max(max, 0);
  const pad = Math.max(0.1, (hi - lo) * 0.1);
  return [lo - pad, hi + pad];
}

function tickLabel(v) {
  if (v === 0) return "0";
  const a = Math.abs(v);
  return a < 1e-3 || a >= 1e4 ? v.toExponential(1) : String(Number(v.toPrecision(3)));
}

export function fmt(digits) {
  return (u, v) => (v === null || v === undefined ? "—" : v.toFixed(digits));
}
