// Target, controller, trial and open-loop panels.

import { get, post, put } from "./api.js";
import { ControllerChoice } from "./controllers.js";
import { TARGET_COLOUR, muscleLabel, pressureInput, rigMuscles, sameMuscles } from "./muscles.js";
import { compassAngle, drawCompass, maxMagnitude } from "./rig3d.js";
import { $, $$, clearMessages, debounce, num, parseField, showError, showOk, throttle } from "./ui.js";

// ---------- target ----------

// A shape from marker angles for the preview: theta linear between the markers from the clamp
// (theta(0) = 0), integrated along s. Markers assumed evenly spaced to L = 0.3 m (the sim rig's),
// so on another rig it is a sketch, not the model's shape.
function markerShape(th) {
  if (!Array.isArray(th) || !th.every(Number.isFinite)) return null;
  const L = 0.3;
  const m = th.length;
  const s = th.map((_, i) => (L * (i + 1)) / m);
  const pts = [[0, 0]];
  const n = 60;
  let y = 0;
  let z = 0;
  for (let k = 0; k < n; k++) {
    const sm = ((k + 0.5) * L) / n;
    let t;
    if (sm <= s[0]) t = (th[0] * sm) / s[0];
    else {
      let i = 0;
      while (i < m - 1 && s[i + 1] < sm) i++;
      t = i >= m - 1 ? th[m - 1] : th[i] + ((th[i + 1] - th[i]) * (sm - s[i])) / (s[i + 1] - s[i]);
    }
    y += (L / n) * Math.sin(t);
    z += (L / n) * Math.cos(t);
    pts.push([y, z]);
  }
  return pts;
}

function describeShape(f) {
  if (f.from_pressure_kpa) return `${f.from_pressure_kpa.map((p) => num(p, 1)).join("/")} kPa`;
  if (f.named !== undefined) return `“${f.named}”`;
  if (f.bends) return describeBends(f.bends);
  return "marker angles";
}

// A bend target in words: "bend 1.5 kPa toward 90°" (one per section, "; " between).
export function describeBends(bends) {
  return `bend ${bends.map((b) => `${num(b.magnitude_kpa, 1)} kPa toward ${num(b.direction_deg, 0)}°`).join("; ")}`;
}

// A trajectory (request form or record) in words, e.g. "follow 10.0/0.0 kPa ↔ 0.0/10.0 kPa at 0.1 Hz for 30 s".
export function describeTrajectory(t) {
  const dur = t.duration_s !== undefined && t.duration_s !== null ? ` for ${num(t.duration_s, 0)} s` : " (one pass)";
  if (t.kind === "periodic") {
    return `follow ${(t.between || []).map(describeShape).join(" ↔ ")} at ${t.frequency_hz} Hz${dur}`;
  }
  const back = t.and_back ? " and back" : "";
  return `follow ${(t.targets || []).map(describeShape).join(" → ")}${back}, hold ${t.hold_s ?? "?"} s, move ${t.transition_s ?? "?"} s${dur}`;
}

export class TargetPanel {
  constructor(root, { getSnapshot }) {
    this.root = root;
    this.getSnapshot = getSnapshot;
    this.tab = "pressure";
    this.previewPoints = null;
    this.canvas = $("#shape-preview", root);

    const grid = $("#marker-grid", root);
    for (let i = 0; i < 10; i++) {
      const label = document.createElement("label");
      label.innerHTML = `θ<sub>${i + 1}</sub><input type="text" inputmode="decimal" data-marker="${i}" value="0.000" title="θ${i + 1} [rad]"> <span class="unit">rad</span>`;
      grid.appendChild(label);
    }
    grid.addEventListener("input", () => this.drawPreview());

    $$(".tab", root).forEach((b) => b.addEventListener("click", () => this.selectTab(b.dataset.tab)));
    const refresh = debounce(() => this.refreshPreview(), 150);
    $("#tp-inputs", root).addEventListener("input", refresh);
    this.setMuscles(rigMuscles(null));
    $("#target-set", root).addEventListener("click", () => this.apply());
    $("#target-save", root).addEventListener("click", () => this.save());
    $("#target-pick", root).addEventListener("change", (e) => this.pick(e.target.value));
    $("#markers-from-current", root).addEventListener("click", () => this.fillMarkers(this.getSnapshot()?.theta_markers_rad));
    $("#markers-from-target", root).addEventListener("click", () => this.fillMarkers(this.getSnapshot()?.target_markers_rad));
    this.named = [];
    // The Follow tab: a moving target (a trajectory), followed by a trial.
    $$("input[name=follow-kind]", root).forEach((el) => el.addEventListener("change", () => this.followKind(el.value)));
    $("#follow-add", root).addEventListener("click", () => { this.addShape(""); this.changed(); });
    $("#follow-remove", root).addEventListener("click", () => {
      const list = $$("#follow-shapes li", root);
      if (list.length > 2) list[list.length - 1].remove();
      this.changed();
    });
    const followRefresh = debounce(() => this.refreshFollowPreview(), 200);
    $("[data-tab-body=follow]", root).addEventListener("input", () => { followRefresh(); document.dispatchEvent(new CustomEvent("target-form-changed")); });
    this.followPreview = [];
  }

  changed() {
    document.dispatchEvent(new CustomEvent("target-form-changed"));
    this.refreshFollowPreview();
  }

  // Two shapes (periodic) or two or more (a sequence); the sequence's hold and transition, the
  // periodic's frequency.
  followKind(kind) {
    this.followKindValue = kind;
    $$("[data-follow]", this.root).forEach((el) => { el.hidden = el.dataset.follow !== kind; });
    $("#follow-add", this.root).hidden = kind !== "sequence";
    $("#follow-remove", this.root).hidden = kind !== "sequence";
    if (kind === "periodic") $$("#follow-shapes li", this.root).slice(2).forEach((li) => li.remove());
    this.changed();
  }

  addShape(value) {
    const list = $("#follow-shapes", this.root);
    const li = document.createElement("li");
    const input = document.createElement("input");
    input.type = "text";
    input.className = "follow-shape";
    input.size = 22;
    input.value = value;
    input.title = "pressures in kPa, one per muscle (comma-separated), or a saved target's name";
    input.setAttribute("list", "follow-named");  // the saved targets' names, offered as typed
    li.appendChild(input);
    list.appendChild(li);
    return input;
  }

  // Default shapes: muscle 1 alone at 10 kPa, then muscle 2 alone (the paper's mirrored pair on
  // the two-muscle arm).
  resetShapes() {
    const n = this.muscles.length;
    const vec = (k) => Array.from({ length: n }, (_, i) => (i === k ? 10 : 0)).join(", ");
    $("#follow-shapes", this.root).innerHTML = "";
    this.addShape(vec(0));
    this.addShape(vec(Math.min(1, n - 1)));
    $("#follow-example", this.root).textContent = vec(0);
  }

  // A shape as typed: numbers -> from_pressure_kpa; anything else -> a saved target's name.
  static shapeForm(text) {
    const t = String(text).trim();
    const parts = t.split(/[\s,;]+/).filter(Boolean);
    if (parts.length && parts.every((p) => Number.isFinite(Number(p)))) return { from_pressure_kpa: parts.map(Number) };
    return { named: t };
  }

  trajectoryForm() {
    const kind = this.followKindValue || "periodic";
    const shapes = $$(".follow-shape", this.root).map((el) => TargetPanel.shapeForm(el.value));
    const duration = parseField($("#follow-duration", this.root).value);
    const out = { kind };
    if (kind === "periodic") {
      out.between = shapes;
      out.frequency_hz = parseField($("#follow-frequency", this.root).value);
    } else {
      out.targets = shapes;
      out.hold_s = parseField($("#follow-hold", this.root).value);
      out.transition_s = parseField($("#follow-transition", this.root).value);
      if ($("#follow-and-back", this.root).checked) out.and_back = true;
    }
    if (duration !== null) out.duration_s = duration;
    return out;
  }

  // The follow tab's preview: every shape of the trajectory, dashed (the target moves among them).
  async refreshFollowPreview() {
    if (this.tab !== "follow") return;
    const forms = $$(".follow-shape", this.root).map((el) => TargetPanel.shapeForm(el.value));
    const out = [];
    for (const f of forms) {
      try {
        if (f.from_pressure_kpa) {
          const query = await this.shapeQueryFor(f.from_pressure_kpa);
          out.push((await get(`/api/shape?${query}`)).points_m);
        } else {
          const t = this.named.find((x) => x.name === f.named);
          if (t) out.push(markerShape(t.theta_markers_rad));
        }
      } catch { /* a shape the server refuses is said when the trial starts */ }
    }
    this.followPreview = out;
    this.drawPreview();
  }

  // One pressure box per muscle (#tp-p1 … #tp-pN, channel order); the first starts at 20 kPa,
  // the rest at 0, as the two-muscle panel did. Values typed so far are kept where the muscle is.
  setMuscles(muscles) {
    if (sameMuscles(this.muscles, muscles)) return;
    const old = this.pressureInputs ? this.pressureInputs.map((el) => el.value) : [];
    this.muscles = muscles;
    this.shapeQuery = null;
    const box = $("#tp-inputs", this.root);
    box.innerHTML = "";
    this.pressureInputs = muscles.map((m, i) => {
      const label = document.createElement("label");
      label.className = "pressure-input";
      const input = pressureInput(m, { id: `tp-p${m.channel}`, type: "number", step: "0.5",
                                       value: old[i] ?? (i === 0 ? "20" : "0") });
      input.title = `${m.name} [kPa], 0 to ${input.max}`;
      input.style.borderLeftColor = m.colour;
      const unit = document.createElement("span");
      unit.className = "unit";
      unit.textContent = "kPa";
      label.append(muscleLabel(m), input, unit);
      label.title = input.title;
      box.appendChild(label);
      return input;
    });
    box.dataset.muscles = String(muscles.length);
    this.resetShapes();
    document.dispatchEvent(new CustomEvent("target-form-changed"));
    // The first build happens before the server is asked anything; app.js asks for the preview.
    if (old.length) this.refreshPreview();
  }

  pressures() {
    return this.pressureInputs.map((el) => parseField(el.value));
  }

  selectTab(tab) {
    this.tab = tab;
    $$(".tab", this.root).forEach((b) => b.classList.toggle("active", b.dataset.tab === tab));
    $$(".tab-body", this.root).forEach((b) => { b.hidden = b.dataset.tabBody !== tab; });
    // A moving target is not set here: a trial follows it (Start trial).
    $("#target-set", this.root).disabled = tab === "follow";
    $("#target-set", this.root).title = tab === "follow" ? "a moving target is followed by a trial: press Start trial" : "";
    document.dispatchEvent(new CustomEvent("target-form-changed"));
    if (tab === "follow") this.refreshFollowPreview();
    else if (tab === "pressure") this.refreshPreview();  // its tip line, which Follow replaced
    else $("#preview-tip", this.root).textContent = "";
    this.drawPreview();
  }

  // The marker-angle tab's preview: theta linear between the markers from the clamp (theta(0)
  // = 0), integrated along s. Markers assumed evenly spaced to L = 0.3 m (the sim rig's), so
  // on another rig it is a sketch, not the model's shape.
  markerPreview() {
    return markerShape($$("[data-marker]", this.root).map((el) => Number(el.value)));
  }

  // 422s about one marker angle: the box is marked and the message counts from 1, as the
  // labels do (the API's path counts from 0). True when it handled them.
  showMarkerErrors(err, msg) {
    const items = typeof err.items === "function" ? err.items() : [];
    const lines = [];
    for (const it of items) {
      const m = /(?:^|\.)theta_markers_rad\[(\d+)\]/.exec(it.path);
      if (!m || /trajectory/.test(it.path)) continue;
      const box = $(`[data-marker="${m[1]}"]`, this.root);
      if (box) box.classList.add("invalid");
      lines.push(`θ${Number(m[1]) + 1}: ${it.msg}`);
    }
    if (!lines.length) return false;
    (msg || $("[data-field=theta_markers_rad]", this.root)).textContent = lines.join("; ");
    return true;
  }

  // 422s about the trajectory: each next to its field in the Follow tab (a shape's by its
  // number, counting from 1 as the list does). True when it handled them all.
  showTrajectoryErrors(err) {
    const items = typeof err.items === "function" ? err.items() : [];
    const mine = items.filter((it) => /(^|\.)trajectory(\.|$)/.test(it.path || ""));
    if (!mine.length || mine.length !== items.length) return false;
    const slots = new Map();
    for (const it of mine) {
      const rest = it.path.replace(/^.*?trajectory\.?/, "");
      const m = /^(between|targets)\[(\d+)\](.*)$/.exec(rest);
      let key = rest.split(/[.[]/)[0] || "trajectory";
      let text = it.msg;
      if (m) {
        key = m[1];
        text = `shape ${Number(m[2]) + 1}${m[3] ? ` (${m[3].replace(/^\./, "")})` : ""}: ${it.msg}`;
        const box = $$(".follow-shape", this.root)[Number(m[2])];
        if (box) box.classList.add("invalid");
      }
      const slot = $(`[data-tab-body=follow] .field-msg[data-field="${key}"]`, this.root)
        || $("[data-tab-body=follow] .field-msg[data-field=trajectory]", this.root);
      (slots.get(slot) || slots.set(slot, []).get(slot)).push(text);
    }
    for (const [slot, msgs] of slots) slot.textContent = msgs.join("; ");
    return true;
  }

  // The target as the API's one-of form, from whichever tab is showing.
  form() {
    if (this.tab === "pressure") return { from_pressure_kpa: this.pressures() };
    if (this.tab === "markers") return { theta_markers_rad: $$("[data-marker]", this.root).map((el) => parseField(el.value)) };
    if (this.tab === "follow") return { trajectory: this.trajectoryForm() };
    if (this.tab === "bend") return { bends: this.bendsForm() };
    return { capture: true };
  }

  describe() {
    const f = this.form();
    if (f.from_pressure_kpa) return `static shape at ${f.from_pressure_kpa.map((p) => num(p, 1)).join(" / ")} kPa`;
    if (f.theta_markers_rad) return "the 10 marker angles in the Target panel";
    if (f.trajectory) return describeTrajectory(f.trajectory);
    if (f.bends) return describeBends(f.bends);
    return "the current shape (capture)";
  }

  fillMarkers(values) {
    if (!Array.isArray(values)) return;
    $$("[data-marker]", this.root).forEach((el, i) => { el.value = num(values[i], 3); });
  }

  async apply() {
    clearMessages(this.root);
    const msg = $("#target-msg", this.root);
    if (this.tab === "follow") {
      msg.textContent = "a moving target is followed by a trial: press Start trial";
      return;
    }
    const warn = $("#target-warn", this.root);
    // A target not made from pressures may need the nearest-shape search (a fraction of a second).
    warn.textContent = this.tab === "pressure" || this.tab === "bend" ? "" : "checking whether the arm can reach this target…";
    try {
      const res = await put("/api/target", this.form());
      const warnings = res?.reach?.warnings || [];
      // Set but not reachable is not good news: one amber line says both, no green "target
      // set" beside the amber warning.
      if (!warnings.length) showOk(msg, "target set");
      $("#target-summary", this.root).textContent = this.describe();
      if (res && Array.isArray(res.theta_markers_rad)) this.fillMarkers(res.theta_markers_rad);
      // Its reach under the current controller settings: said here, before any trial runs.
      warn.textContent = warnings.length ? ["target set", ...warnings].join(" · ") : "";
    } catch (e) {
      warn.textContent = "";
      if (!this.showBendErrors(e, msg) && !this.showMarkerErrors(e, msg)) showError(this.root, e, msg);
    }
  }

  // ---------- a 3D rig (issue 38) ----------

  // On a 3D rig: the Bend tab (one direction and magnitude per section, with a compass of the
  // section's muscles), Marker angles and Follow disabled with their reason; off: as before.
  set3D({ on, sections = [], angles = [], assumed = false }) {
    const was = !!this.threeD;
    this.threeD = !!on;
    this.sections = sections;
    this.angles = angles;
    const bendTab = $(".tab[data-tab=bend]", this.root);
    bendTab.hidden = !on;
    for (const t of ["markers", "follow"]) {
      const b = $(`.tab[data-tab=${t}]`, this.root);
      if (b.dataset.title0 === undefined) b.dataset.title0 = b.title;
      b.disabled = !!on;
      b.title = on ? (t === "markers" ? "planar rigs only: a 3D rig's marker angles do not say which way it bends"
        : "planar rigs only: tracking does not run on a 3D rig yet") : b.dataset.title0;
    }
    $("#planar-only-target", this.root).hidden = !on;
    this.root.dataset.rig3d = on ? "true" : "false";
    if (!on) {
      if (this.tab === "bend") this.selectTab("pressure");
      if (was) this.refreshPreview();
      return;
    }
    this.buildBends(assumed);
    if (!was || this.tab === "markers" || this.tab === "follow") this.selectTab("bend");
    this.refreshPreview();
  }

  buildBends(assumed) {
    const box = $("#bend-sections", this.root);
    const old = $$(".bend-section", box).map((el) => [el.querySelector(".bend-dir").value, el.querySelector(".bend-mag").value]);
    box.innerHTML = "";
    this.sections.forEach((sec, i) => {
      const row = document.createElement("div");
      row.className = "bend-section";
      row.dataset.section = String(i);
      const canvas = document.createElement("canvas");
      canvas.className = "bend-compass";
      canvas.width = 120;
      canvas.height = 120;
      canvas.title = `section ${i + 1} (${num(sec.start * 100, 0)}–${num(sec.end * 100, 0)} cm) seen from above: its muscles at their angles${assumed ? " (assumed: the server does not list them)" : ""}; click to choose the direction`;
      const fields = document.createElement("div");
      fields.className = "bend-fields";
      const first = sec.muscles[0];
      const dir0 = old[i]?.[0] ?? String(num(this.angles[first.index] ?? 90, 0));
      const mag0 = old[i]?.[1] ?? "1.5";
      fields.innerHTML = `<div class="small"><b>section ${i + 1}</b> <span class="muted">${num(sec.start * 100, 0)}–${num(sec.end * 100, 0)} cm · ${sec.muscles.map((m) => `${m.name} ${num(this.angles[m.index], 0)}°`).join(", ")}${assumed ? " (angles assumed)" : ""}</span></div>
        <label>direction [deg] <input class="bend-dir" type="number" step="1" min="-360" max="360" inputmode="decimal"></label>
        <label>magnitude [kPa] <input class="bend-mag" type="number" step="0.1" min="0" inputmode="decimal"></label>
        <div class="bend-limit"></div>
        <div class="field-msg bend-msg"></div>`;
      const dir = fields.querySelector(".bend-dir");
      const mag = fields.querySelector(".bend-mag");
      dir.id = `bend-dir-${i + 1}`;
      mag.id = `bend-mag-${i + 1}`;
      dir.value = dir0;
      mag.value = mag0;
      const redraw = () => {
        const d = Number(dir.value);
        const top = Number.isFinite(d) ? maxMagnitude(sec.muscles, this.angles, d) : null;
        const m = Number(mag.value);
        drawCompass(canvas, sec.muscles, this.angles, Number.isFinite(d) ? d : NaN, top ? m / top : 0.5);
        const lim = fields.querySelector(".bend-limit");
        lim.textContent = top === null ? "out of this section's reach" : `at most ${num(top, 1)} kPa toward ${num(((d % 360) + 360) % 360, 0)}°`;
        lim.dataset.max = top === null ? "" : String(top);
        document.dispatchEvent(new CustomEvent("target-form-changed"));
      };
      canvas.addEventListener("click", (e) => {
        const r = canvas.getBoundingClientRect();
        dir.value = String(Math.round(compassAngle(canvas, e.clientX - r.left, e.clientY - r.top)));
        redraw();
      });
      dir.addEventListener("input", redraw);
      mag.addEventListener("input", redraw);
      row.append(canvas, fields);
      box.appendChild(row);
      requestAnimationFrame(redraw);
    });
  }

  bendsForm() {
    return $$(".bend-section", this.root).map((el) => ({
      direction_deg: parseField(el.querySelector(".bend-dir").value),
      magnitude_kpa: parseField(el.querySelector(".bend-mag").value),
    }));
  }

  // 422s about a bend ("target.bends[0]": "… at most 26 kPa that way"): the server's words
  // under that section's fields, its magnitude box marked. True when it handled them all.
  showBendErrors(err, msg) {
    const items = typeof err.items === "function" ? err.items() : [];
    const mine = items.filter((it) => /(?:^|\.)bends(\[|$|\.)/.test(it.path || ""));
    if (!mine.length) return false;
    const rows = $$(".bend-section", this.root);
    for (const it of mine) {
      const m = /bends\[(\d+)\]/.exec(it.path);
      const row = m ? rows[Number(m[1])] : null;
      if (row) {
        const slot = row.querySelector(".bend-msg");
        slot.textContent = slot.textContent ? `${slot.textContent}; ${it.msg}` : it.msg;
        const which = /direction/.test(it.msg + it.path) && !/magnitude/.test(it.msg + it.path) ? ".bend-dir" : ".bend-mag";
        row.querySelector(which).classList.add("invalid");
      } else {
        const slot = $("[data-tab-body=bend] .field-msg[data-field=bends]", this.root);
        slot.textContent = it.msg;
      }
    }
    if (msg) msg.textContent = "not set: see the bend above";
    return mine.length === items.length;
  }

  // After a reload: the live target the server holds (the panel said "none set").
  async loadLive() {
    try {
      const t = await get("/api/target");
      const el = $("#target-summary", this.root);
      if (!t) { el.textContent = "none set"; return; }
      el.textContent = t.source === "pressure" && Array.isArray(t.pressure_kpa)
        ? `static shape at ${t.pressure_kpa.map((p) => num(p, 1)).join(" / ")} kPa`
        : t.source === "named" ? `named “${t.name}”`
          : t.source === "direction" ? (Array.isArray(t.bends) ? describeBends(t.bends)
            : `a bend (${(t.pressure_kpa || []).map((p) => num(p, 1)).join(" / ")} kPa)`) : `${t.source} (10 marker angles)`;
    } catch { /* the socket's status says why */ }
  }

  async save() {
    clearMessages(this.root);
    const msg = $("#target-save-msg", this.root);
    const name = $("#target-name", this.root).value.trim();
    try {
      await post("/api/targets", { name, ...this.form() });
      showOk(msg, `saved "${name}"`);
      await this.loadNamed(name);
    } catch (e) {
      showError(this.root, e, msg);
    }
  }

  async loadNamed(select) {
    try {
      const list = await get("/api/targets");
      this.named = Array.isArray(list) ? list : list.items || [];
    } catch {
      return;
    }
    const names = $("#follow-named", this.root);
    names.innerHTML = "";
    for (const t of this.named) {
      const o = document.createElement("option");
      o.value = t.name;
      names.appendChild(o);
    }
    const sel = $("#target-pick", this.root);
    sel.innerHTML = '<option value="">saved targets…</option>';
    for (const t of this.named) {
      const o = document.createElement("option");
      o.value = String(t.id);
      o.textContent = t.name;
      if (select && t.name === select) o.selected = true;
      sel.appendChild(o);
    }
  }

  pick(id) {
    const t = this.named.find((x) => String(x.id) === id);
    if (!t) return;
    if (this.threeD) {
      // A 3D rig makes a saved target again from its pressures (marker angles are planar).
      const msg = $("#target-save-msg", this.root);
      $("#target-name", this.root).value = t.name;
      if (Array.isArray(t.pressure_kpa) && t.pressure_kpa.length === this.pressureInputs.length) {
        this.pressureInputs.forEach((el, i) => { el.value = String(t.pressure_kpa[i]); });
        msg.textContent = "";
        this.selectTab("pressure");
      } else {
        msg.textContent = `“${t.name}” has no pressures for this rig's ${this.pressureInputs.length} muscles: a 3D rig makes a saved target from its pressures`;
      }
      return;
    }
    this.fillMarkers(t.theta_markers_rad);
    $("#target-name", this.root).value = t.name;
    this.selectTab("markers");
  }

  // The model's static shape at the typed pressures. Two muscles: ?p1_kpa=&p2_kpa= (as
  // before); more: the form the server's own OpenAPI schema gives /api/shape (shapeQuery).
  async refreshPreview() {
    if (!this.pressureInputs) return;
    const ps = this.pressureInputs.map((el) => Number(el.value));
    const tip = $("#preview-tip", this.root);
    if (this.threeD) {
      // GET /api/shape solves the planar model: on a 3D rig it would draw a wrong bend.
      this.previewPoints = null;
      tip.textContent = "target: the one set (no preview before it is set on a 3D rig)";
      this.drawPreview();
      return;
    }
    if (!ps.every(Number.isFinite)) return;
    try {
      const query = await this.shapeQueryFor(ps);
      const shape = await get(`/api/shape?${query}`);
      if (this.threeD) return;  // a 3D rig became known meanwhile: its planar shape is no preview
      this.previewPoints = shape.points_m;
      const t = shape.tip_m || (shape.points_m && shape.points_m[shape.points_m.length - 1]);
      tip.textContent = t ? `tip y ${num(t[0] * 100, 1)} cm, z ${num(t[1] * 100, 1)} cm` : "";
      $(".field-msg[data-field=from_pressure_kpa]", this.root).textContent = "";
    } catch (e) {
      this.previewPoints = null;
      tip.textContent = "";
      showError(this.root, e, $(".field-msg[data-field=from_pressure_kpa]", this.root));
    }
    this.drawPreview();
  }

  async shapeQueryFor(ps) {
    if (!this.shapeQuery) this.shapeQuery = await shapeQueryStyle(ps.length);
    return this.shapeQuery(ps);
  }
  // Rod frame: y to the right, z down, clamp at the top centre.
  drawPreview() {
    const c = this.canvas;
    const ctx = c.getContext("2d");
    const dpr = window.devicePixelRatio || 1;
    const w = c.clientWidth || 220;
    const h = c.clientHeight || 200;
    if (c.width !== w * dpr) { c.width = w * dpr; c.height = h * dpr; }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const L = 0.32;
    const scale = Math.min(w / (2 * L), (h - 14) / L);
    const ox = w / 2;
    const oy = 10;
    const toPx = ([y, z]) => [ox + y * scale, oy + z * scale];

    ctx.strokeStyle = "#e3e7ec";
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let cm = -30; cm <= 30; cm += 10) { const [x] = toPx([cm / 100, 0]); ctx.moveTo(x, oy); ctx.lineTo(x, h); }
    for (let cm = 10; cm <= 30; cm += 10) { const [, y] = toPx([0, cm / 100]); ctx.moveTo(0, y); ctx.lineTo(w, y); }
    ctx.stroke();

    ctx.fillStyle = "#4a5563";
    ctx.fillRect(ox - 22, oy - 8, 44, 8);

    const line = (pts, color, width, dash) => {
      if (!Array.isArray(pts) || pts.length < 2) return;
      ctx.strokeStyle = color;
      ctx.lineWidth = width;
      ctx.setLineDash(dash || []);
      ctx.beginPath();
      pts.forEach((p, i) => { const [x, y] = toPx(p); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
      ctx.stroke();
      ctx.setLineDash([]);
      const [tx, ty] = toPx(pts[pts.length - 1]);
      ctx.fillStyle = color;
      ctx.beginPath();
      ctx.arc(tx, ty, 3, 0, 2 * Math.PI);
      ctx.fill();
    };
    const snap = this.getSnapshot();
    line(snap && snap.points_m, "#1f5fbf", 2.5);
    const tip = $("#preview-tip", this.root);
    if (this.tab === "follow") {
      tip.textContent = `${(this.followPreview || []).length} shapes: the target moves among them (black: where it starts)`;
      // Every shape the target moves among; the first one darker (where it starts).
      (this.followPreview || []).forEach((pts, i) => line(pts, i ? "#8a8f96" : TARGET_COLOUR, 2, [6, 4]));
      return;
    }
    const target3d = snap && Array.isArray(snap.target_points3d_m) ? snap.target_points3d_m.map((p) => [p[1], p[2]]) : null;
    const target = this.threeD ? (this.tab === "capture" ? snap && snap.points_m : target3d)
      : this.tab === "markers" ? this.markerPreview()
        : this.tab === "capture" ? snap && snap.points_m : this.previewPoints;
    line(target, TARGET_COLOUR, 2, [6, 4]);
  }
}

// How GET /api/shape takes n pressures, read once from /openapi.json: one query parameter
// holding a list (repeated: ?pressure_kpa=1&pressure_kpa=2), or p1_kpa … pn_kpa.
async function shapeQueryStyle(n) {
  const numbered = (ps) => ps.map((p, i) => `p${i + 1}_kpa=${encodeURIComponent(p)}`).join("&");
  let params = [];
  try {
    const spec = await get("/openapi.json");
    params = spec?.paths?.["/api/shape"]?.get?.parameters || [];
  } catch {
    return numbered;
  }
  const isList = (p) => {
    const s = p.schema || {};
    return s.type === "array" || (Array.isArray(s.anyOf) && s.anyOf.some((x) => x.type === "array"));
  };
  const list = params.find((p) => p.in === "query" && isList(p));
  if (list) {
    return (ps) => ps.map((p) => `${encodeURIComponent(list.name)}=${encodeURIComponent(p)}`).join("&");
  }
  // A comma-separated vector in one string parameter ("pressures_kpa=0,15,15,0").
  const names = params.filter((p) => p.in === "query").map((p) => p.name);
  if (n !== 2 || !names.includes("p1_kpa")) {
    const one = names.find((x) => /pressure/.test(x));
    if (one) return (ps) => `${encodeURIComponent(one)}=${ps.map(encodeURIComponent).join(",")}`;
  }
  if (Array.from({ length: n }, (_, i) => `p${i + 1}_kpa`).every((x) => names.includes(x))) return numbered;
  // Better no preview than one that silently dropped some of the pressures.
  return () => { throw new Error(`the server's shape preview does not take ${n} pressures`); };
}

// ---------- controller ----------

const CONTROLLER_FIELDS = ["gain_lower_bound", "p_max_kpa", "stop_error"];

export class ControllerPanel {
  constructor(root) {
    this.root = root;
    this.form = $("#ctl-form", root);
    this.form.addEventListener("submit", (e) => { e.preventDefault(); this.apply(); });
    $("#ctl-reload", root).addEventListener("click", () => this.load());
    $("#ctl-defaults", root).addEventListener("click", () => this.resetToDefaults());
    this.current = null;
  }

  // Every setting back to the rig file's (not only the fields this panel shows: a script's
  // k_theta or hold would otherwise stay).
  async resetToDefaults() {
    clearMessages(this.root);
    try {
      const defaults = await get("/api/controller/defaults");
      const { rate_hz: _rate, ...body } = defaults;
      this.current = await put("/api/controller", body);
      this.fill(this.current);
      $("#ctl-status", this.root).textContent = this.summary(this.current);
      showOk($("#ctl-msg", this.root), "rig defaults applied");
    } catch (e) {
      showError(this.root, e, $("#ctl-msg", this.root));
    }
  }

  async load() {
    try {
      this.current = await get("/api/controller");
      this.fill(this.current);
      $("#ctl-status", this.root).textContent = this.summary(this.current);
    } catch (e) {
      showError(this.root, e, $("#ctl-msg", this.root));
    }
  }

  fill(c) {
    $("#ctl-mode", this.root).value = c.mode;
    $("#ctl-gain", this.root).value = c.gain_lower_bound !== undefined ? Number(c.gain_lower_bound).toExponential(2).replace("e+", "e") : "";
    $("#ctl-pmax", this.root).value = c.p_max_kpa ?? "";
    $("#ctl-stop", this.root).value = c.stop_error ?? "";
  }

  summary(c) {
    return `${String(c.mode).toUpperCase()} · k̄ ${Number(c.gain_lower_bound).toExponential(0)} · stop ${c.stop_error}`;
  }

  async apply() {
    clearMessages(this.root);
    // A partial update: only the fields this panel edits (the server keeps the rest).
    const body = { mode: $("#ctl-mode", this.root).value };
    body.gain_lower_bound = parseField($("#ctl-gain", this.root).value);
    body.p_max_kpa = parseField($("#ctl-pmax", this.root).value);
    body.stop_error = parseField($("#ctl-stop", this.root).value);
    try {
      this.current = await put("/api/controller", body);
      if (!this.current || typeof this.current !== "object") this.current = body;
      this.fill(this.current);
      $("#ctl-status", this.root).textContent = this.summary(this.current);
      showOk($("#ctl-msg", this.root), "applied");
    } catch (e) {
      showError(this.root, e, $("#ctl-msg", this.root));
    }
  }

  // The ranges the server enforces, read from its own OpenAPI schema so the page cannot drift.
  async loadRanges() {
    let spec;
    try { spec = await get("/openapi.json"); } catch { return; }
    const op = spec?.paths?.["/api/controller"]?.put;
    let schema = op?.requestBody?.content?.["application/json"]?.schema;
    const deref = (s) => {
      if (s && s.$ref) return spec.components?.schemas?.[s.$ref.split("/").pop()];
      if (s && Array.isArray(s.anyOf)) return deref(s.anyOf.find((x) => x.type !== "null")) || s;
      if (s && Array.isArray(s.allOf) && s.allOf.length === 1) return deref(s.allOf[0]);
      return s;
    };
    schema = deref(schema);
    if (!schema || !schema.properties) return;
    for (const f of CONTROLLER_FIELDS) {
      const p = deref(schema.properties[f]);
      const el = $(`.range[data-range="${f}"]`, this.root);
      if (!p || !el) continue;
      const lo = p.exclusiveMinimum !== undefined ? `(${p.exclusiveMinimum}` : p.minimum !== undefined ? `[${p.minimum}` : "(−∞";
      const hi = p.exclusiveMaximum !== undefined ? `${p.exclusiveMaximum})` : p.maximum !== undefined ? `${p.maximum}]` : "∞)";
      el.textContent = `${lo}, ${hi}`;
      const input = this.form.querySelector(`[name="${f}"]`);
      if (input) input.title = `allowed ${lo}, ${hi}`;
    }
  }
}

// ---------- trial ----------

export class TrialPanel {
  constructor(root, { target, onStarted }) {
    this.root = root;
    this.target = target;
    this.onStarted = onStarted;
    this.running = null;
    this.timeouts = {};
    // The trial whose "running" the message shows, and the trials known to have ended: the
    // message must not say "running" after the end (a late start answer, a missed event).
    this.shownRunning = null;
    this.endedIds = new Set();
    // The controller this trial runs: the paper's QP (as before) or a named one (issue 37).
    this.controllerChoice = new ControllerChoice(root);
    $("#trial-start", root).addEventListener("click", () => this.start());
    $("#trial-stop", root).addEventListener("click", () => this.stop());
    const describe = () => {
      $("#trial-target", root).textContent = this.target.describe();
      // A tracking trial ends at its trajectory's duration: the timeout does not apply.
      const follow = this.target.tab === "follow";
      const timeout = $("#trial-timeout", root);
      timeout.disabled = follow;
      timeout.title = follow ? "a tracking trial ends at its duration (Follow tab)" : "";
    };
    document.addEventListener("target-form-changed", describe);
    $("#tp-inputs").addEventListener("input", describe);
    describe();
  }

  async start() {
    clearMessages(this.root);
    clearMessages(this.target.root);
    const msg = $("#trial-msg", this.root);
    const body = {
      name: $("#trial-name", this.root).value.trim(),
      target: this.target.form(),
      timeout_s: parseField($("#trial-timeout", this.root).value),
    };
    // A tracking trial ends at its trajectory's duration: it takes no timeout.
    const tracking = !!body.target.trajectory;
    if (tracking) delete body.timeout_s;
    const tags = $("#trial-tags", this.root).value.split(",").map((t) => t.trim()).filter(Boolean);
    if (tags.length) body.tags = tags;
    const note = $("#trial-note", this.root).value.trim();
    if (note) body.note = note;
    const controller = this.controllerChoice.spec();
    if (controller) body.controller = controller;
    this.controllerChoice.clear();
    const warn = $("#trial-warn", this.root);
    warn.textContent = "";
    try {
      const res = await post("/api/trials", body);
      this.timeouts[res.id] = tracking ? body.target.trajectory.duration_s ?? null : body.timeout_s;
      // Its end may have come over the socket before this answer: then that message stays.
      if (!this.endedIds.has(res.id)) {
        showOk(msg, `trial #${res.id} running`);
        this.shownRunning = res.id;
      }
      // The reach search runs after the answer; its verdict comes as a target_reach event.
      warn.textContent = res.reach === "searching" ? "checking whether the arm can reach this target…" : "";
      this.reachPending = res.reach === "searching" ? res.id : null;
      // Its verdict may have come over the socket before this answer (a busy machine).
      const early = (this.reachEarly || {})[res.id];
      if (early && this.reachPending === res.id) this.reach(early);
      if (res.status !== "running") this.ended({ event: `trial_${res.status}`, trial_id: res.id });
      this.onStarted(res.id);
    } catch (e) {
      // A bad target is reported next to the Target panel's field, the rest here.
      if (tracking && this.target.showTrajectoryErrors(e)) {
        msg.textContent = "not started: see the Follow tab";
      } else if (this.target.threeD && this.target.showBendErrors(e)) {
        msg.textContent = "not started: see the bend in the Target panel";
      } else if (this.controllerChoice.showError(e)) {
        msg.textContent = "not started: the controller refused (see above)";
      } else if (!this.target.showMarkerErrors(e)) showError([this.root, this.target.root], e, msg);
    }
  }

  async stop() {
    if (!this.running) return;
    const msg = $("#trial-msg", this.root);
    try {
      await post(`/api/trials/${this.running.id}/stop`);
      showOk(msg, `trial #${this.running.id} stopped`);
    } catch (e) {
      showError(this.root, e, msg);
    }
  }

  update(snap) {
    const tr = snap.trial && (!snap.trial.status || snap.trial.status === "running") ? snap.trial : null;
    this.running = tr;
    // The loop no longer runs the trial the message calls running, and no end event came
    // (the socket was down, or it is on its way): ask the record how it ended.
    if (this.shownRunning !== null && (!tr || tr.id !== this.shownRunning)) this.checkEnded(this.shownRunning);
    $("#trial-start", this.root).disabled = !!tr || snap.state === "fault" || snap.state === "estop";
    $("#trial-stop", this.root).disabled = !tr;
    $("#trial-state", this.root).textContent = tr ? `#${tr.id} ${tr.kind === "tracking" ? "following its trajectory" : "running"}` : snap.state;
    if (tr && !(tr.id in this.timeouts)) {
      // Started elsewhere (a script, another tab): read its timeout once.
      this.timeouts[tr.id] = null;
      get(`/api/trials/${tr.id}`).then((t) => { this.timeouts[tr.id] = t.timeout_s; }).catch(() => {});
    }
    const of = tr && this.timeouts[tr.id] ? ` of ${num(this.timeouts[tr.id], 0)} s` : " s";
    $("#trial-elapsed", this.root).textContent = tr ? `${tr.name || "trial"} · ${num(tr.elapsed_s, 1)}${of} · ‖e‖ ${num(snap.error_norm, 3)}` : "";
    // A controller that keeps a per-cycle RMS (the ilc) shows it live: each cycle's miss,
    // which a learning controller should shrink cycle by cycle.
    const rec = tr && tr.controller;
    const cycles = $("#trial-cycles", this.root);
    const rms = rec && Array.isArray(rec.cycle_rms) ? rec.cycle_rms : null;
    cycles.hidden = !rms;
    if (rms) {
      const shown = rms.slice(-6).map((v) => num(v, 3)).join(" → ");
      cycles.textContent = `cycle ${rec.cycle ?? rms.length} · RMS per cycle ${rms.length > 6 ? "… → " : ""}${shown || "—"}${rec.fallback ? ` · fell back: ${rec.fallback}` : ""}`;
    }
  }

  // The target's reach, searched after the start (the target_reach event).
  reach(ev) {
    if (ev.trial_id !== this.reachPending) {
      this.reachEarly = { [ev.trial_id]: ev };  // the newest only: kept for a start not yet answered
      return;
    }
    this.reachPending = null;
    $("#trial-warn", this.root).textContent = (ev.warnings || []).join(" · ");
  }

  async checkEnded(id) {
    // At most twice a second: the snapshots just after the start may predate the trial.
    if (this.checking === id || performance.now() - (this.checkedAt || 0) < 500) return;
    this.checking = id;
    this.checkedAt = performance.now();
    try {
      const t = await get(`/api/trials/${id}`);
      if (t.status !== "running" && this.shownRunning === id) this.ended({ event: `trial_${t.status}`, trial_id: id, reason: t.reason });
    } catch { /* the next snapshot asks again */ }
    this.checking = null;
  }

  // A trial's end (from the socket's events): the message says how it ended, not "running".
  ended(ev) {
    this.endedIds.add(ev.trial_id);
    // Another trial's end (a script's) leaves the message about this panel's trial alone.
    if (this.shownRunning !== null && this.shownRunning !== ev.trial_id) return;
    this.shownRunning = null;
    const msg = $("#trial-msg", this.root);
    const how = ev.event.replace("trial_", "");
    msg.classList.toggle("ok", how === "converged" || how === "completed");
    msg.textContent = `trial #${ev.trial_id} ${how}${ev.reason ? ` — ${ev.reason}` : ""}`;
  }
}

// ---------- open loop ----------

export class OpenLoopPanel {
  constructor(root) {
    this.root = root;
    this.touchedAt = 0;
    this.enabled = true;
    this.sliders = [];
    this.outs = [];
    this.sendSoon = throttle(() => this.send(), 120);
    $("#ol-vent", root).addEventListener("click", () => {
      this.sliders.forEach((s, i) => { s.value = 0; this.outs[i].textContent = "0.0"; });
      this.touchedAt = performance.now();
      this.send();
    });
    this.setMuscles(rigMuscles(null));
  }

  // One slider per muscle (#ol-p1 … #ol-pN), 0 to its maximum, in its colour.
  setMuscles(muscles) {
    if (sameMuscles(this.muscles, muscles)) return;
    this.muscles = muscles;
    const box = $("#ol-sliders", this.root);
    box.innerHTML = "";
    this.sliders = [];
    this.outs = [];
    for (const m of muscles) {
      const label = document.createElement("label");
      label.className = "slider";
      const input = pressureInput(m, { id: `ol-p${m.channel}`, type: "range", step: "0.1",
                                       value: "0" });
      input.style.accentColor = m.colour;
      input.title = `${m.name}: 0 to ${input.max} kPa`;
      const out = document.createElement("output");
      out.id = `ol-p${m.channel}-out`;
      out.className = "mono";
      out.textContent = "0.0";
      const unit = document.createElement("span");
      unit.textContent = "kPa";
      label.append(muscleLabel(m), input, out, unit);
      const i = this.sliders.length;
      input.addEventListener("input", () => {
        this.touchedAt = performance.now();
        out.textContent = Number(input.value).toFixed(1);
        this.sendSoon();
      });
      this.sliders.push(input);
      this.outs[i] = out;
      box.appendChild(label);
    }
    box.dataset.muscles = String(muscles.length);
    $("#ol-vent", this.root).textContent = `Vent (${muscles.map(() => "0").join(", ")})`;
    if (this.lastSnap) this.update(this.lastSnap);
  }

  async send() {
    const msg = $("#ol-msg", this.root);
    msg.textContent = "";
    msg.classList.remove("ok");
    try {
      await post("/api/pressure", { pressure_kpa: this.sliders.map((s) => Number(s.value)) });
    } catch (e) {
      showError(this.root, e, msg);
    }
  }

  update(snap) {
    this.lastSnap = snap;
    const busy = snap.state === "running" || (snap.trial && snap.trial.status === "running");
    const latched = snap.state === "fault" || snap.state === "estop";
    const enabled = !busy && !latched;
    this.sliders.forEach((s) => { s.disabled = !enabled; });
    $("#ol-vent", this.root).disabled = !enabled;
    $("#ol-state", this.root).textContent = busy ? "disabled: trial running" : latched ? "disabled: fault latched" : "enabled";
    // Follow the commanded pressures unless the operator is dragging (or just let go).
    if (performance.now() - this.touchedAt > 1500 && Array.isArray(snap.command_kpa)) {
      this.sliders.forEach((s, i) => {
        const v = snap.command_kpa[i];
        if (v === undefined || v === null) return;
        s.value = v;
        this.outs[i].textContent = num(v, 1);
      });
    }
  }
}
