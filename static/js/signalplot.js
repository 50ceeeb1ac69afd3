// PlotJuggler-style plots: the operator picks any recorded signal(s), a log or linear axis,
// zooms (drag a box, or the wheel) and pans (shift + wheel); double-click resets. A vertical
// cursor marks the timeline's instant (trial view). Used by the live view and the trial view.

import { COLORS, fmt, makeChart } from "./charts.js";
import { rigMuscles } from "./muscles.js";

const PALETTE = ["#1f5fbf", "#d9711c", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#d62728"];

// Signals by name: how to read each from a sample (the API's JSON) or a live snapshot. A
// muscle's pressures are "P<channel> cmd" / "P<channel> meas", drawn in the muscle's colour.
export function signalCatalogue(nMarkers = 10, muscles = rigMuscles(null)) {
  const pick = (k, i) => (s) => (s[k] ? s[k][i] : null);
  const cat = [
    { name: "‖e‖", unit: "rad", get: (s) => s.error_norm, positive: true },
    { name: "residual", unit: "", get: (s) => s.residual, positive: true },
  ];
  for (const m of muscles) {
    const i = m.index ?? m.channel - 1;
    cat.push({ name: `P${m.channel} cmd`, unit: "kPa", get: pick("command_kpa", i), colour: m.colour, dash: [5, 4], muscle: m.name });
    cat.push({ name: `P${m.channel} meas`, unit: "kPa", get: pick("measured_kpa", i), colour: m.colour, muscle: m.name });
  }
  cat.push({ name: "markers found", unit: "", get: (s) => s.markers_found });
  for (let i = 0; i < nMarkers; i++) {
    cat.push({ name: `θ${i + 1}`, unit: "rad", get: (s) => (s.theta_markers_rad ? s.theta_markers_rad[i] : null) });
    cat.push({ name: `θ${i + 1} target`, unit: "rad", get: (s) => (s.target_markers_rad ? s.target_markers_rad[i] : null), dash: [5, 4] });
  }
  return cat;
}

function rgb(hex) {
  const v = parseInt(hex.slice(1), 16);
  return [(v >> 16) & 255, (v >> 8) & 255, v & 255];
}

// Two colours an operator would mistake for each other on a plot.
function near(a, b) {
  const [x, y] = [rgb(a), rgb(b)];
  return Math.hypot(x[0] - y[0], x[1] - y[1], x[2] - y[2]) < 80;
}

export class SignalPlot {
  // el: a container; opts: { chosen: [names], log: bool, xLabel, cursor: bool }
  constructor(el, opts = {}) {
    this.el = el;
    this.catalogue = opts.catalogue || signalCatalogue(10, opts.muscles);
    this.chosen = new Set(opts.chosen || ["‖e‖"]);
    this.log = !!opts.log;
    this.xLabel = opts.xLabel || "t [s]";
    this.cursorT = null;
    this.t = [];
    this.cols = new Map(); // name -> values
    this.chart = null;
    this.zoomed = false;
    el.classList.add("signal-plot");
    el.innerHTML = `
      <div class="sp-bar">
        <details class="sp-pick"><summary>signals…</summary><div class="sp-list"></div></details>
        <label class="sp-log"><input type="checkbox"> log</label>
        <span class="hint">drag: zoom · wheel: zoom · shift+wheel: pan · double-click: reset</span>
      </div>
      <div class="chart sp-chart"></div>`;
    this.chartEl = el.querySelector(".sp-chart");
    this.buildList();
    const logBox = el.querySelector(".sp-log input");
    logBox.checked = this.log;
    logBox.addEventListener("change", () => { this.log = logBox.checked; this.rebuild(); });
    this.chartEl.addEventListener("wheel", (e) => this.wheel(e), { passive: false });
    this.chartEl.addEventListener("dblclick", () => { this.zoomed = false; this.rebuild(); });
  }

  buildList() {
    const list = this.el.querySelector(".sp-list");
    list.innerHTML = "";
    for (const sig of this.catalogue) {
      const lab = document.createElement("label");
      lab.innerHTML = `<input type="checkbox"> <span></span>`;
      const box = lab.querySelector("input");
      box.value = sig.name;
      lab.querySelector("span").textContent = `${sig.name}${sig.unit ? ` [${sig.unit}]` : ""}${sig.muscle ? ` · ${sig.muscle}` : ""}`;
      if (sig.colour) lab.style.color = sig.colour;
      box.checked = this.chosen.has(sig.name);
      box.addEventListener("change", () => {
        if (box.checked) this.chosen.add(sig.name); else this.chosen.delete(sig.name);
        this.rebuild();
      });
      list.appendChild(lab);
    }
  }

  // Another rig (or a trial recorded on one): its muscles' pressure signals. `chosen`, when
  // given, replaces the choice; else the choice keeps what still exists.
  setMuscles(muscles, chosen) {
    const names = (this.catalogue || []).map((s) => s.name).join("|");
    this.catalogue = signalCatalogue(10, muscles);
    if (chosen) this.chosen = new Set(chosen);
    const known = new Set(this.catalogue.map((s) => s.name));
    this.chosen = new Set([...this.chosen].filter((n) => known.has(n)));
    const same = this.catalogue.map((s) => s.name).join("|") === names;
    this.buildList();
    if (!same || chosen) { this.cols = new Map(); this.t = []; this.rebuild(); }
  }

  setChosen(names) {
    this.chosen = new Set(names);
    this.el.querySelectorAll(".sp-list input").forEach((b) => { b.checked = this.chosen.has(b.value); });
    this.rebuild();
  }

  // rows: samples or snapshots; t: their times (same length).
  setRows(t, rows) {
    this.t = t;
    this.cols = new Map(this.catalogue.map((sig) => [sig.name, rows.map((r) => {
      const v = sig.get(r);
      return v === undefined ? null : v;
    })]));
    if (this.chart && this.sameSeries()) this.chart.setData(this.data(), !this.zoomed);
    else this.rebuild();
  }

  sameSeries() {
    return this.builtFor === [...this.chosen].join("|") + (this.log ? "/log" : "/lin");
  }

  selected() {
    return this.catalogue.filter((s) => this.chosen.has(s.name));
  }

  data() {
    // A log axis cannot show zero or negative values: they become gaps.
    const clean = (vs) => (this.log ? vs.map((v) => (v !== null && v > 0 ? v : null)) : vs);
    return [this.t, ...this.selected().map((s) => clean(this.cols.get(s.name) || []))];
  }

  rebuild() {
    if (this.chart) { this.chart.destroy(); this.chart = null; }
    this.chartEl.innerHTML = "";
    const sel = this.selected();
    const units = [...new Set(sel.map((s) => s.unit).filter(Boolean))];
    // ``space``: the least room between ticks; uPlot's 30 px left a 1280-px playback plot, its
    // area shrunk by a wrapped legend, one y tick ("0").
    const axis = (label, size) => ({ label, stroke: COLORS.axis, grid: { stroke: COLORS.grid }, ticks: { stroke: COLORS.grid },
      font: "11px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif", size, labelSize: 16, space: 18 });
    const y = this.log ? { distr: 3, log: 10 } : {};
    this.builtFor = [...this.chosen].join("|") + (this.log ? "/log" : "/lin");
    this.chart = makeChart(this.chartEl, {
      scales: { x: { time: false }, y },
      axes: [axis(this.xLabel, 34), axis(units.join(", ") || "value", 50)],
      cursor: { drag: { x: true, y: false, setScale: true }, points: { size: 5 } },
      series: [{ label: "t" }, ...this.strokes(sel).map(([s, stroke]) => ({ label: s.name, stroke, width: 1.5, dash: s.dash, points: { show: false }, value: fmt(3) }))],
      hooks: {
        draw: [(u) => this.drawCursor(u)],
        // Off the plot, the readouts say the scrubber's instant (they said "—" unless hovered).
        setCursor: [(u) => { if (u.cursor.left === undefined || u.cursor.left < 0) this.showCursorValues(); }],
        setSelect: [() => { this.zoomed = true; }],
      },
    }, this.data());
    this.el.dataset.signals = sel.map((s) => s.name).join(",");
    this.el.dataset.scale = this.log ? "log" : "linear";
    this.showCursorValues();
  }

  // A muscle's pressure in its own colour; every other signal the next palette colour not
  // already taken by a muscle shown in this plot.
  strokes(sel) {
    const taken = sel.map((s) => s.colour).filter(Boolean);
    const free = PALETTE.filter((c) => !taken.some((t) => near(c, t)));
    let k = 0;
    return sel.map((s) => [s, s.colour || free[k++ % free.length] || PALETTE[0]]);
  }

  setCursor(t) {
    this.cursorT = t;
    if (this.chart) {
      this.chart.redraw(false, false);
      const c = this.chart.cursor;
      if (c.left === undefined || c.left < 0) this.showCursorValues();
    }
  }

  // The legend's values at the scrubber's instant: the last row at or before it.
  showCursorValues() {
    const t = this.cursorT;
    if (!this.chart || t === null || t === undefined || !this.t.length) return;
    let lo = 0;
    let hi = this.t.length - 1;
    if (t < this.t[0]) hi = 0;
    while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (this.t[mid] <= t + 1e-9) lo = mid; else hi = mid - 1; }
    if (this.chart.legend.idx === lo) return;
    this.chart.setLegend({ idx: lo });
    this.el.dataset.readoutIdx = String(lo);
  }

  drawCursor(u) {
    const t = this.cursorT;
    if (t === null || t === undefined) return;
    const x = Math.round(u.valToPos(t, "x", true)) + 0.5;
    const { ctx, bbox } = u;
    if (x >= bbox.left && x <= bbox.left + bbox.width) {
      const dpr = window.devicePixelRatio || 1;
      ctx.save();
      ctx.strokeStyle = COLORS.stop;
      ctx.lineWidth = 1.5 * dpr;
      ctx.beginPath();
      ctx.moveTo(x, bbox.top);
      ctx.lineTo(x, bbox.top + bbox.height);
      ctx.stroke();
      ctx.restore();
    }
    // What this plot last drew its cursor at (the browser test reads it).
    this.el.dataset.cursorT = String(t);
  }

  wheel(e) {
    const u = this.chart;
    if (!u || !this.t.length) return;
    e.preventDefault();
    const { min, max } = u.scales.x;
    const span = max - min;
    let lo;
    let hi;
    if (e.shiftKey) {
      const shift = span * 0.1 * Math.sign(e.deltaY || e.deltaX);
      lo = min + shift; hi = max + shift;
    } else {
      const rect = u.over.getBoundingClientRect();
      const at = u.posToVal(e.clientX - rect.left, "x");
      const k = e.deltaY > 0 ? 1.25 : 0.8;
      lo = at - (at - min) * k; hi = at + (max - at) * k;
    }
    this.zoomed = true;
    u.setScale("x", { min: lo, max: hi });
  }
}
