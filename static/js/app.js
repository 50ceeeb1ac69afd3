// The operator's dashboard: wires the telemetry socket to the status bar, charts and panels.

import { get, getToken, initToken, post, setToken } from "./api.js";
import { LiveCharts } from "./charts.js";
import { ControllerPanel, OpenLoopPanel, TargetPanel, TrialPanel } from "./controls.js";
import { HistoryPanel } from "./history.js";
import { QueuePanel } from "./queue.js";
import { TrialView } from "./playback.js";
import { SignalPlot } from "./signalplot.js";
import { wireEmergencyStop } from "./estop.js";
import { TARGET_COLOUR, rigMuscles, sameMuscles } from "./muscles.js";
import { Telemetry } from "./telemetry.js";
import { Shape3DPanel, healthIs3D, muscleAngles, sectionsOf, snapshotIs3D } from "./rig3d.js";
import { $, fmtTime, num, showError, throttle } from "./ui.js";

const state = {
  snapshot: null,
  muscles: rigMuscles(null),
  connection: "offline",
  health: null,
  faultShown: false,
  events: [],
  consoleErrors: [],
};
// For the browser tests and for an operator poking at the console.
window.softarm = state;

const token = initToken();

const charts = new LiveCharts({
  error: $("#chart-error"),
  pressure: $("#chart-pressure"),
  theta: $("#chart-theta"),
  residual: $("#chart-residual"),
});
state.charts = charts;

const target = new TargetPanel($("#panel-target"), { getSnapshot: () => state.snapshot });
const controller = new ControllerPanel($("#panel-controller"));
const trialView = new TrialView($("#panel-trialview"), { onSaved: () => history.load() });
const history = new HistoryPanel($("#panel-history"), { onView: (id) => trialView.open(id) });
state.trialView = trialView;

// The live chosen-signal plot: the last 60 s of snapshots, redrawn at ~5 Hz.
const liveChosen = new SignalPlot($("#live-chosen"), { chosen: ["‖e‖", "residual"], log: true, xLabel: "t − now [s]", muscles: state.muscles });
const liveRows = [];
let liveDrawn = 0;
function pushLive(s) {
  liveRows.push(s);
  while (liveRows.length && liveRows[0].t < s.t - 60) liveRows.shift();
  if (liveRows.length > 1 && liveRows[liveRows.length - 2].t > s.t) liveRows.splice(0, liveRows.length - 1);
  const now = performance.now();
  if (now - liveDrawn < 200) return;
  liveDrawn = now;
  liveChosen.setRows(liveRows.map((r) => r.t - s.t), liveRows);
}
state.liveChosen = liveChosen;
const trial = new TrialPanel($("#panel-trial"), { target, onStarted: () => history.load() });
// Its items run the Trial panel's controller choice too (the paper's QP unless one is named).
const queue = new QueuePanel($("#panel-queue"), { target, controller: () => trial.controllerChoice.spec(), onChanged: () => history.load() });
state.queue = queue;
const openLoop = new OpenLoopPanel($("#panel-openloop"));
const shape3d = new Shape3DPanel($("#panel-shape3d"));
state.shape3d = shape3d;
state.rig3d = false;
state.history = history;
state.trialPanel = trial;
state.controllerPanel = controller;

// ---------- a 3D rig (issue 38) ----------

// Its muscles sit around the backbone: the Bend target, the 3D shape panel (top view, error
// per bending plane), both cameras labelled; what runs on planar rigs only is disabled with
// its reason. /api/health does not say which kind a rig is: a server that says so is read
// first, else the first snapshot with 3D fields turns it on (app/loop/snapshot.py).
function apply3D(on) {
  on = !!on;
  if (on === state.rig3d && state.rig3dMuscles === state.muscles) return;
  state.rig3d = on;
  state.rig3dMuscles = state.muscles;
  const { angles, assumed } = muscleAngles(state.muscles);
  state.muscleAngles = angles;
  state.muscleAnglesAssumed = assumed;
  document.body.classList.toggle("rig-3d", on);
  document.body.dataset.rig3d = on ? "true" : "false";
  $("#panel-shape3d").hidden = !on;
  shape3d.setMuscles(state.muscles, angles);
  target.set3D({ on, sections: sectionsOf(state.muscles), angles, assumed });
  trial.controllerChoice.set3D(on);
  $("#calibrate-link").hidden = on;
  $("#calibrate-off").hidden = !on;
  $("#theta-hint").textContent = on ? "unsigned bend angle vs target" : "estimate vs target";
  camera.layout();
}

// ---------- status bar ----------

// Off the socket, the last numbers are stale: the bar greys them and the pill says so, until the
// next snapshot repaints it.
function setConnection(status) {
  state.connection = status;
  const el = $("#sb-conn");
  el.dataset.conn = status;
  $("#sb-conn-text").textContent = status;
  const off = status !== "connected";
  $("#statusbar").classList.toggle("stale", off);
  if (off) {
    // The rig's state is unknown while the link is down: say what the link says.
    const pill = $("#sb-state");
    pill.dataset.state = "disconnected";
    pill.textContent = String(status).toUpperCase();
  }
}

// The rig by its name and muscle count (the two-section arm is not just "sim"); its kind on hover.
function showRig() {
  const h = state.health;
  const el = $("#sb-rig");
  if (!h) { el.textContent = state.snapshot?.rig || "—"; return; }
  const n = h.n_muscles ?? state.muscles.length;
  el.textContent = `${h.rig_name || h.rig} · ${n} muscle${n === 1 ? "" : "s"}`;
  el.title = `rig ${h.rig_name || "?"}: ${h.rig} rig, ${n} muscles, ${h.n_markers ?? "?"} markers, state from ${h.state_source || "?"}`;
}

function setStatusBar(s) {
  $("#statusbar").classList.remove("stale");
  showRig();
  const pill = $("#sb-state");
  pill.dataset.state = s.state;
  pill.textContent = String(s.state).toUpperCase();
  const loop = s.loop || {};
  // The loop's health now: missed periods over the last minute; the total since start on hover.
  // The rate the loop kept (not the nominal one: 1300 missed periods a minute at 30 Hz is ~8 Hz).
  const recent = loop.missed_last_minute ?? loop.missed;
  const kept = loop.rate_hz;  // achieved over the last seconds (nominal_hz is the asked-for one)
  $("#sb-loop").textContent = `${num(kept, 1)} Hz${recent ? ` · ${recent} missed/min` : ""}`;
  $("#sb-loop").title = `achieved ${num(kept, 1)} Hz of ${num(loop.nominal_hz, 1)} Hz nominal; missed periods: ${recent ?? 0} in the last minute, ${loop.missed ?? 0} since start`;
  $("#sb-loop").classList.toggle("warn", !!recent);
  $("#sb-step").textContent = `${num(loop.step_p50_ms, 1)} / ${num(loop.step_p99_ms, 1)} ms`;
  const err = $("#sb-error");
  err.textContent = num(s.error_norm, 3);
  err.classList.toggle("good", s.error_norm !== null && s.error_norm !== undefined && s.error_norm < s.stop_error);
  $("#sb-markers").textContent = s.markers_found ?? "—";
  const tr = s.trial;
  const sbTrial = $("#sb-trial");
  if (tr) {
    sbTrial.innerHTML = "";
    const name = document.createElement("span");
    name.textContent = `#${tr.id} ${tr.name || ""} `;
    const badge = document.createElement("span");
    badge.className = "badge";
    badge.dataset.status = tr.status;
    badge.textContent = tr.status;
    const el = document.createElement("span");
    el.className = "mono";
    el.textContent = ` ${num(tr.elapsed_s, 1)} s`;
    sbTrial.append(name, badge, el);
  } else {
    sbTrial.textContent = "none";
  }
}

// ---------- faults ----------

function setFault(s) {
  const latched = s.state === "fault" || s.state === "estop";
  const banner = $("#fault-banner");
  banner.hidden = !latched;
  document.body.classList.toggle("faulted", latched);
  if (!latched) { state.faultShown = false; return; }
  state.faultShown = true;
  $("#fault-title").textContent = s.state === "estop" ? "EMERGENCY STOP — vented" : "FAULT — vented";
  $("#fault-reason").textContent = s.fault?.reason || (s.state === "estop" ? "e-stop pressed" : "unknown reason");
  $("#fault-at").textContent = s.fault?.at ? `at ${fmtTime(s.fault.at)}` : "";
}

wireEmergencyStop();


// ---------- events ----------

function logEvent(ev) {
  const li = document.createElement("li");
  li.dataset.event = ev.event;
  const when = new Date().toLocaleTimeString();
  li.textContent = `${when}  ${ev.event.replace("_", " ")}${ev.trial_id !== undefined && ev.trial_id !== null ? ` #${ev.trial_id}` : ""}${ev.reason ? ` — ${ev.reason}` : ""}`;
  const log = $("#event-log");
  log.prepend(li);
  while (log.children.length > 30) log.lastChild.remove();
}

const reloadHistory = throttle(() => history.load(), 500);

// ---------- camera ----------

class Camera {
  constructor(img, overlay, info) {
    this.img = img;
    this.overlay = overlay;
    this.info = info;
    this.n = 0;
    this.frames = 0;
    this.total = 0;
    this.rateT0 = performance.now();
    img.addEventListener("load", () => {
      this.overlay.hidden = true;
      if (img.naturalWidth !== this.naturalWidth || img.naturalHeight !== this.naturalHeight) {
        this.naturalWidth = img.naturalWidth;
        this.naturalHeight = img.naturalHeight;
        this.layout();
      }
      this.errorDelay = 0;
      this.frames += 1;
      this.total += 1;
      // ~10 Hz: the request time counts toward the period.
      this.schedule(Math.max(0, 100 - (performance.now() - this.askedAt)));
    });
    img.addEventListener("error", () => {
      this.overlay.hidden = false;
      this.overlay.textContent = "no camera frame (retrying)";
      // Back off: a server on the truth state source has no camera at all.
      this.errorDelay = Math.min((this.errorDelay || 500) * 2, 8000);
      this.schedule(this.errorDelay);
    });
    setInterval(() => {
      const dt = (performance.now() - this.rateT0) / 1000;
      this.info.textContent = `${num(this.frames / dt, 1)} fps shown`;
      this.frames = 0;
      this.rateT0 = performance.now();
    }, 2000);
  }
  // A 3D rig's frame holds both cameras side by side (camera 1 left): the box takes the
  // frame's shape (no letterbox) and each half is labelled. A planar rig's box is as before.
  layout() {
    const two = !!state.rig3d;
    const box = this.img.parentElement;
    box.classList.toggle("two-views", two);
    box.style.aspectRatio = two && this.naturalWidth ? `${this.naturalWidth} / ${this.naturalHeight}` : "";
    const labels = $("#cam-labels");
    labels.hidden = !two;
  }

  // The next frame is asked for only once the last one arrived, so a slow link never piles requests.
  schedule(ms) {
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.next(), ms);
  }
  next() {
    if (document.hidden) { this.schedule(500); return; }
    this.n += 1;
    this.askedAt = performance.now();
    this.img.src = `/api/camera.jpg?token=${encodeURIComponent(getToken())}&n=${this.n}`;
  }
}

// ---------- viser ----------

function viserUrl() {
  const h = state.health || {};
  if (h.viser_url) {
    try {
      const u = new URL(h.viser_url, window.location.href);
      // A server bound to 0.0.0.0 reports that; the browser must use the host it reached us at.
      if (u.hostname === "0.0.0.0" || u.hostname === "::") u.hostname = window.location.hostname;
      return u.toString();
    } catch { /* fall through */ }
  }
  const port = h.viser_port || 8080;
  return `${window.location.protocol}//${window.location.hostname}:${port}/`;
}

// A cross-origin iframe cannot tell us it failed, so probe the viser server first (opaque no-cors
// fetch: it resolves when something answers and rejects when nothing listens).
// ``keep``: a telemetry reconnect: viser's own client reconnects by itself, and reloading the
// iframe left it blank or "Inactive"; it is loaded only if it never was (or its address moved).
async function loadViser({ keep = false } = {}) {
  const url = viserUrl();
  const frame = $("#viser");
  const overlay = $("#viser-overlay");
  $("#viser-link").href = url;
  try {
    await fetch(url, { mode: "no-cors", cache: "no-store" });
  } catch {
    overlay.textContent = `3D view not reachable at ${url} — retrying`;
    overlay.hidden = false;
    clearTimeout(loadViser.retry);
    loadViser.retry = setTimeout(loadViser, 3000);
    return;
  }
  if (!keep || !frame.src || new URL(frame.src, window.location.href).href !== new URL(url, window.location.href).href) frame.src = url;
  overlay.hidden = true;
}

// ---------- start ----------

// The 3D view's legend, as viser draws the scene (app/server/viz.py): the rod estimate, the
// target ghost, one line per muscle in its colour (pale when vented), the markers' axes.
function renderLegend(muscles) {
  const box = $("#viser-legend");
  box.innerHTML = "";
  const row = (swatch, text, cls = "lg-line") => {
    const r = document.createElement("div");
    r.className = "lg-row";
    const sw = document.createElement("span");
    sw.className = cls;
    if (cls.startsWith("lg-line")) sw.style.borderTopColor = swatch; else sw.textContent = swatch;
    const label = document.createElement("span");
    label.textContent = text;
    r.append(sw, label);
    box.appendChild(r);
  };
  row(TARGET_COLOUR, "target (thin)");
  row("#8c8c8c", "rod (estimate)"); // app/server/viz.py BACKBONE_COLOUR
  // The muscles on one (wrapping) line: each in its colour, full at its maximum pressure.
  const ms = document.createElement("div");
  ms.className = "lg-row lg-muscles";
  for (const m of muscles) {
    const item = document.createElement("span");
    item.className = "lg-muscle";
    const sw = document.createElement("span");
    sw.className = "lg-line";
    sw.style.borderTopColor = m.colour;
    item.append(sw, document.createTextNode(` ${m.name}`));
    ms.appendChild(item);
  }
  ms.title = "each muscle in its colour: pale when vented, full at its maximum pressure";
  box.appendChild(ms);
  row("xyz", "markers", "lg-axes");
  box.dataset.muscles = String(muscles.length);
}
renderLegend(state.muscles);

// The rig's muscles (from /api/health) set the number of traces, sliders and pressure boxes.
function applyMuscles(muscles) {
  if (sameMuscles(state.muscles, muscles)) return;
  state.muscles = muscles;
  renderLegend(muscles);
  charts.setMuscles(muscles);
  target.setMuscles(muscles);
  openLoop.setMuscles(muscles);
  history.setMuscles(muscles);
  trialView.setMuscles(muscles);
  liveChosen.setMuscles(muscles);
}

async function loadHealth() {
  try {
    const before = state.health;
    state.health = await get("/api/health");
    applyMuscles(rigMuscles(state.health));
    const said = healthIs3D(state.health);
    // Another rig behind the same address (a restart): its first snapshot says again.
    const other = before && (before.rig_name !== state.health.rig_name || before.n_muscles !== state.health.n_muscles);
    if (said !== null) apply3D(said);
    else if (other || state.rig3d) apply3D(other ? false : state.rig3d);
    showRig();
    history.addRigs([], state.health.rig_name);
    return true;
  } catch {
    return false;
  }
}

let telemetry = null;
let lastPreviewDraw = 0;

function startTelemetry() {
  telemetry = new Telemetry({
    token: getToken(),
    onStatus: async (status, detail) => {
      setConnection(status);
      if (status === "unauthorized") $("#token-prompt").hidden = false;
      if (status === "connected") {
        $("#token-prompt").hidden = true;
        // (Re)connected: the server may have restarted, so reread what it owns and bring viser back.
        await loadHealth();
        controller.load();
        controller.loadRanges();
        trial.controllerChoice.load();
        target.loadNamed();
        target.loadLive();
        history.load();
      }
      if (status === "reconnecting" || status === "offline") {
        $("#viser-overlay").hidden = false;
        // The first snapshot after the link is back tells a restarted server (its sequence
        // starts again) from a dropped link to the same one: only the former's viser needs
        // a reload (viser's own client reconnects to the same server by itself).
        if (state.lastSeq !== undefined) state.reconnectPending = true;
      }
    },
    onSnapshot: (s) => {
      if (state.reconnectPending) {
        state.reconnectPending = false;
        loadViser({ keep: !(s.seq < (state.lastSeq ?? 0)) });
      }
      state.lastSeq = s.seq;
      state.snapshot = s;
      if (!state.rig3d && snapshotIs3D(s) && healthIs3D(state.health) !== false) apply3D(true);
      if (state.rig3d) shape3d.push(s);
      charts.push(s);
      pushLive(s);
      setStatusBar(s);
      setFault(s);
      trial.update(s);
      openLoop.update(s);
      const now = performance.now();
      if (now - lastPreviewDraw > 200) { target.drawPreview(); lastPreviewDraw = now; }
    },
    onEvent: (ev) => {
      state.events.push(ev);
      logEvent(ev);
      if (ev.event.startsWith("trial_") || ev.event === "estop" || ev.event === "fault") reloadHistory();
      if (ev.event.startsWith("trial_") && ev.event !== "trial_started") trial.ended(ev);
      if (ev.event === "target_reach") trial.reach(ev);
      if (ev.event === "queue_item") queue.load();
    },
  });
  telemetry.connect();
}

$("#token-save").addEventListener("click", () => {
  const v = $("#token-input").value.trim();
  if (!v) return;
  setToken(v);
  if (telemetry) telemetry.close();
  startTelemetry();
  camera.schedule(0);
});

const camera = new Camera($("#camera"), $("#cam-overlay"), $("#cam-info"));
state.camera = camera;
state.setStatusBar = setStatusBar; // the browser tests feed it snapshots the sim cannot make
state.reloadViser = loadViser;

(async () => {
  await loadHealth();
  loadViser();
  target.refreshPreview();
  if (!token) {
    $("#token-prompt").hidden = false;
    setConnection("no token");
    return;
  }
  startTelemetry();
  camera.schedule(0);
})();
