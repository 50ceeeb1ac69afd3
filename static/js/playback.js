// The trial view: one timeline for a recorded trial. The scrubber (or play at 0.25–4×) moves
// the camera frame with its detections, the viser 3D view (the rod estimate and the target
// ghost at that instant, PUT /api/viz/playback) and a cursor on every plot, together.

import { del, download, get, getToken, patch, put } from "./api.js";
import { controllerText } from "./controllers.js";
import { musclesFor, rigMuscles } from "./muscles.js";
import { SignalPlot } from "./signalplot.js";
import { $, num, showError } from "./ui.js";

const VIZ_MIN_MS = 120; // the 3D view is asked for at most ~8 instants a second

function lastAtOrBefore(ts, t) {
  let lo = 0;
  let hi = ts.length - 1;
  if (hi < 0) return -1;
  if (t < ts[0]) return 0;
  while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (ts[mid] <= t + 1e-9) lo = mid; else hi = mid - 1; }
  return lo;
}

const pressureSignals = (muscles) => muscles.flatMap((m) => [`P${m.channel} cmd`, `P${m.channel} meas`]);

export class TrialView {
  constructor(root, { onClose, onSaved } = {}) {
    this.root = root;
    this.onClose = onClose;
    this.onSaved = onSaved;
    this.trial = null;
    this.samples = [];
    this.frames = [];
    this.frameTs = [];
    this.t = 0;
    this.duration = 0;
    this.speed = 1;
    this.playing = false;
    this.viz = { busy: false, want: null, last: 0, shown: null };
    this.frameLoad = { busy: false, want: null };
    this.muscles = rigMuscles(null);
    this.plots = [
      new SignalPlot($("#tv-plot-error", root), { chosen: ["‖e‖"], log: true }),
      new SignalPlot($("#tv-plot-pressure", root), { chosen: pressureSignals(this.muscles) }),
      new SignalPlot($("#tv-plot-theta", root), { chosen: ["θ10", "θ10 target", "θ5", "θ5 target"] }),
    ];
    this.shownMuscles = this.muscles;
    this.img = $("#tv-frame", root);
    this.img.addEventListener("load", () => {
      this.img.dataset.n = this.frameLoad.loading;
      this.frameLoad.busy = false;
      this.loadFrame();
    });
    // A failed frame (a busy server) is asked for again; the newest wish still wins.
    this.img.addEventListener("error", () => {
      this.frameLoad.busy = false;
      this.frameLoad.errors = (this.frameLoad.errors || 0) + 1;
      setTimeout(() => this.loadFrame(), 300);
    });
    const scrub = $("#tv-scrub", root);
    scrub.addEventListener("input", () => { this.pause(); this.seek(Number(scrub.value)); });
    $("#tv-play", root).addEventListener("click", () => (this.playing ? this.pause() : this.play()));
    $("#tv-speed", root).addEventListener("change", (e) => { this.speed = Number(e.target.value); });
    $("#tv-close", root).addEventListener("click", () => this.close());
    $("#tv-mcap", root).addEventListener("click", (e) => { e.preventDefault(); this.download("export.mcap", "mcap"); });
    $("#tv-csv", root).addEventListener("click", (e) => { e.preventDefault(); this.download("samples?format=csv", "csv"); });
    $("#tv-meta", root).addEventListener("submit", (e) => { e.preventDefault(); this.saveMeta(); });
    const away = $("#viser-away-link");
    if (away) away.addEventListener("click", (e) => { e.preventDefault(); $("#tv-viz-slot", root).scrollIntoView({ block: "nearest" }); });
    root.addEventListener("keydown", (e) => {
      if (e.target.tagName === "INPUT" && e.target.type !== "range") return;
      if (e.key === " ") { e.preventDefault(); this.playing ? this.pause() : this.play(); }
    });
  }

  // The live rig's muscles: names for trials recorded with as many pressures.
  setMuscles(muscles) {
    this.muscles = muscles;
    if (!this.trial) this.showMuscles(muscles);
  }

  // The pressure signals of these muscles in every plot; the pressure plot shows all of them.
  showMuscles(muscles) {
    const names = (ms) => ms.map((m) => m.name).join(",");
    if (names(muscles) === names(this.shownMuscles)) return;
    this.shownMuscles = muscles;
    this.plots.forEach((p, i) => p.setMuscles(muscles, i === 1 ? pressureSignals(muscles) : undefined));
  }

  async download(path, ext) {
    if (!this.trial) return;
    try {
      await download(`/api/trials/${this.trial.id}/${path}`, `trial-${this.trial.id}.${ext}`);
    } catch (err) {
      showError(this.root, err, $("#tv-msg", this.root));
    }
  }

  async saveMeta() {
    if (!this.trial) return;
    const msg = $("#tv-msg", this.root);
    const tags = $("#tv-tags", this.root).value.split(",").map((t) => t.trim()).filter(Boolean);
    try {
      this.trial = await patch(`/api/trials/${this.trial.id}`, { tags, note: $("#tv-note", this.root).value.trim() });
      msg.textContent = "saved";
      msg.classList.add("ok");
      if (this.onSaved) this.onSaved(this.trial);
    } catch (err) {
      msg.classList.remove("ok");
      showError(this.root, err, msg);
    }
  }

  async open(id) {
    const msg = $("#tv-msg", this.root);
    msg.textContent = "";
    let trial;
    let samples;
    let frames;
    try {
      [trial, samples, frames] = await Promise.all([
        get(`/api/trials/${id}`), get(`/api/trials/${id}/samples`), get(`/api/trials/${id}/frames`)]);
    } catch (err) {
      showError(this.root, err, msg);
      return;
    }
    this.pause();
    this.trial = trial;
    const target = trial.target?.theta_markers_rad || null;
    // Each sample's own target (a tracking trial's moves), else the trial's.
    this.samples = (samples.samples || []).map((s) => ({ ...s, target_markers_rad: s.target_theta_markers_rad || target }));
    this.frames = frames.frames || [];
    this.frameTs = this.frames.map((f) => f.t_s);
    this.sampleTs = this.samples.map((s) => s.t_s);
    const n = this.samples.reduce((k, s) => Math.max(k, (s.command_kpa || []).length), 0);
    this.showMuscles(musclesFor(n || this.muscles.length, this.muscles));
    this.root.dataset.muscles = String(this.shownMuscles.length);
    this.duration = Math.max(frames.duration_s || 0, this.sampleTs[this.sampleTs.length - 1] || 0);
    this.root.hidden = false;
    this.root.dataset.trial = String(id);
    $("#tv-tags", this.root).value = (trial.tags || []).join(", ");
    $("#tv-note", this.root).value = trial.note || "";
    $("#tv-title", this.root).textContent = `Trial #${trial.id} — ${trial.name || ""}`;
    const tags = (trial.tags || []).length ? ` · tags ${trial.tags.join(", ")}` : "";
    const tk = trial.tracking;
    const ctl = controllerText(trial.controller);
    const perCycle = tk && Array.isArray(tk.cycle_rms) && tk.cycle_rms.length
      ? ` · RMS per cycle ${tk.cycle_rms.map((v) => num(v, 3)).join(" → ")}` : "";
    const tracking = tk ? ` · RMS ‖e‖ after the first cycle ${num(tk.rms_error_after_first_cycle, 3)} · worst ${num(tk.worst_error, 3)} · lag ${num(tk.lag_s, 2)} s${perCycle}` : "";
    $("#tv-info", this.root).textContent =
      `${trial.status}${trial.reason ? ` (${trial.reason})` : ""} · ${this.samples.length} samples · ${this.frames.length} frames${ctl ? ` · ${ctl}` : ""}${tracking}${tags}`;
    $("#tv-frame-info", this.root).textContent = this.frames.length ? "" : "no frames recorded for this trial (truth state source, or frames off)";
    this.img.hidden = !this.frames.length;
    const scrub = $("#tv-scrub", this.root);
    scrub.max = String(this.duration);
    scrub.step = String(Math.max(this.duration / 1000, 0.001));
    for (const p of this.plots) p.setRows(this.sampleTs, this.samples);
    this.dock3d();
    this.seek(0);
    this.root.scrollIntoView({ block: "nearest" });
  }

  // The one 3D view (viser shows one scene) is shown beside the recorded frame while a trial is
  // played back, and back in its live panel on close; the live panel says where it went.
  // It is not moved in the document: moving an iframe reloads it, and on a loaded box viser's
  // client then took tens of seconds to draw again, while the caption already named the
  // instant. It stays where it is and is laid over the playback's slot (position: absolute,
  // following the slot's place as the page reflows).
  dock3d() {
    const box = $("#viser-box");
    const slot = $("#tv-viz-slot", this.root);
    if (!box || !slot) return;
    box.classList.add("docked");
    $("#viser-away").hidden = false;
    this.root.dataset.viz = "docked";
    this.placeDocked();
    if (!this.dockWatch) {
      const place = () => this.placeDocked();
      this.dockWatch = new ResizeObserver(place);
      this.dockWatch.observe(slot);
      this.dockWatch.observe(document.body);
      window.addEventListener("resize", place);
    }
  }

  placeDocked() {
    const box = $("#viser-box");
    const slot = $("#tv-viz-slot", this.root);
    if (!box || !slot || !box.classList.contains("docked")) return;
    const base = box.offsetParent || document.body;
    const b = base.getBoundingClientRect();
    const r = slot.getBoundingClientRect();
    box.style.left = `${r.left - b.left - base.clientLeft}px`;
    box.style.top = `${r.top - b.top - base.clientTop}px`;
    box.style.width = `${r.width}px`;
  }

  undock3d() {
    const box = $("#viser-box");
    if (!box || !box.classList.contains("docked")) return;
    box.classList.remove("docked");
    for (const k of ["left", "top", "width"]) box.style[k] = "";
    $("#viser-away").hidden = true;
    this.root.dataset.viz = "home";
  }

  async close() {
    this.pause();
    this.root.hidden = true;
    this.undock3d();
    this.trial = null;
    try { await del("/api/viz/playback"); } catch { /* the 3D view goes back to live by itself */ }
    if (this.onClose) this.onClose();
  }

  seek(t) {
    this.t = Math.min(Math.max(0, t), this.duration);
    $("#tv-scrub", this.root).value = String(this.t);
    const i = lastAtOrBefore(this.sampleTs, this.t);
    const s = i >= 0 ? this.samples[i] : null;
    $("#tv-time", this.root).textContent = `${num(this.t, 2)} / ${num(this.duration, 2)} s` +
      (s ? ` · k ${s.k} · ‖e‖ ${num(s.error_norm, 3)} · P ${(s.command_kpa || []).map((p) => num(p, 1)).join(" / ")} kPa` : "");
    this.root.dataset.t = String(this.t);
    for (const p of this.plots) p.setCursor(this.t);
    if (this.frames.length) {
      this.frameLoad.want = this.frames[lastAtOrBefore(this.frameTs, this.t)].n;
      this.loadFrame();
    }
    this.viz.want = this.t;
    this.sendViz();
  }

  // One frame request in flight; the newest wish wins.
  loadFrame() {
    const f = this.frameLoad;
    if (f.busy || f.want === null || String(f.want) === this.img.dataset.n) return;
    f.busy = true;
    f.loading = f.want;
    this.img.src = `/api/trials/${this.trial.id}/frames/${f.want}.jpg?token=${encodeURIComponent(getToken())}`;
  }

  async sendViz() {
    const v = this.viz;
    if (v.busy || v.want === null || !this.trial) return;
    const wait = VIZ_MIN_MS - (performance.now() - v.last);
    if (wait > 0) { clearTimeout(v.timer); v.timer = setTimeout(() => this.sendViz(), wait); return; }
    const t = v.want;
    v.want = null;
    v.busy = true;
    v.last = performance.now();
    try {
      v.shown = await put("/api/viz/playback", { trial_id: this.trial.id, t_s: t });
      this.root.dataset.vizK = String(v.shown.k);
      const none = v.shown.points_m ? "" : " · no shape estimate at this instant (the arm is hidden)";
      $("#tv-viz", this.root).textContent = `3D view: this trial at ${num(v.shown.t_s, 2)} s (k ${v.shown.k})${none}`;
    } catch (err) {
      $("#tv-viz", this.root).textContent = `3D view: ${err.message}`;
    } finally {
      v.busy = false;
      if (v.want !== null) this.sendViz();
    }
  }

  play() {
    if (!this.trial) return;
    if (this.t >= this.duration - 1e-6) this.seek(0);
    this.playing = true;
    $("#tv-play", this.root).textContent = "❚❚ Pause";
    let last = performance.now();
    const step = (now) => {
      if (!this.playing) return;
      this.seek(this.t + ((now - last) / 1000) * this.speed);
      last = now;
      if (this.t >= this.duration) { this.pause(); return; }
      requestAnimationFrame(step);
    };
    requestAnimationFrame(step);
  }

  pause() {
    this.playing = false;
    $("#tv-play", this.root).textContent = "▶ Play";
  }
}
