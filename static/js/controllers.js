// Named controllers (issue 37): the trial form's choice (GET /api/controllers: a select, and a
// small form of the chosen one's parameters, typed, defaults shown), and how the history, the
// trial detail, playback and the queue name the controller a trial ran.

import { get } from "./api.js";
import { $, num, parseField } from "./ui.js";

// Whether a catalogue entry controls a 3D rig: its ``dimensions`` (GET /api/controllers lists
// the rigs each controller controls: 2 planar, 3 around the backbone); an entry without them
// (an older server) is judged by its name.
function controls3D(c) {
  if (Array.isArray(c.dimensions)) return c.dimensions.includes(3);
  return !(c.source === "built-in" && !/3d/i.test(c.name));
}

// A parameter value as the form shows it (the server's JSON default).
function shown(v) {
  if (v === null || v === undefined) return "";
  if (typeof v === "number") return String(v);
  if (typeof v === "string") return v;
  return JSON.stringify(v);
}

// The bounds a field declares, "(0, ∞)" or "[1, 9]"; "" when it declares none.
export function rangeText(p) {
  if (p.minimum == null && p.maximum == null) return "";
  const lo = p.minimum == null ? "(−∞" : `${p.exclusive_minimum ? "(" : "["}${p.minimum}`;
  const hi = p.maximum == null ? "∞)" : `${p.maximum}${p.exclusive_maximum ? ")" : "]"}`;
  return `${lo}, ${hi}`;
}

// A trial's record's controller, short: "tip-p 0.1.0", or the paper's QP by its mode.
export function controllerLabel(ctl) {
  if (!ctl || typeof ctl !== "object") return "—";
  if (ctl.name) return ctl.version ? `${ctl.name} ${ctl.version}` : String(ctl.name);
  if (ctl.mode) return `QP · ${String(ctl.mode).toUpperCase()}`;
  return "—";
}

// Its parameters in words: "gain_pa_per_rad 30000 · feedforward true".
export function paramsText(params) {
  const entries = Object.entries(params || {});
  return entries.map(([k, v]) => `${k} ${typeof v === "number" ? String(v) : shown(v)}`).join(" · ");
}

// The long form, for the trial detail and playback: name, version and parameters ("" for a
// record without a controller, e.g. a calibration's).
export function controllerText(ctl) {
  if (!ctl || typeof ctl !== "object") return "";
  if (ctl.name) {
    const p = paramsText(ctl.params);
    return `controller ${controllerLabel(ctl)}${p ? ` (${p})` : " (no parameters)"}`;
  }
  if (ctl.mode) return `controller: the paper's QP, ${String(ctl.mode).toUpperCase()} form (k̄ ${num(ctl.gain_lower_bound, 0)}, stop ${ctl.stop_error})`;
  return "";
}

export class ControllerChoice {
  // root: the Trial panel. Its elements: #trial-controller (select), #trial-ctl-about,
  // #trial-ctl-params (the parameters' form) and #trial-ctl-msg (the server's refusals).
  constructor(root) {
    this.root = root;
    this.select = $("#trial-controller", root);
    this.about = $("#trial-ctl-about", root);
    this.box = $("#trial-ctl-params", root);
    this.msg = $("#trial-ctl-msg", root);
    this.list = [];
    this.select.addEventListener("change", () => { this.clear(); this.render(); });
    this.render();
  }

  async load() {
    let list;
    try {
      list = await get("/api/controllers");
    } catch (e) {
      this.msg.textContent = `controllers: ${e.message}`;
      return;
    }
    this.list = Array.isArray(list) ? list : [];
    const keep = this.select.value;
    this.select.innerHTML = "";
    const qp = document.createElement("option");
    qp.value = "";
    qp.textContent = this.threeD ? "paper's QP in 3D (paper3d; Controller panel)" : "paper's QP (Controller panel)";
    this.select.appendChild(qp);
    for (const c of this.list) {
      const o = document.createElement("option");
      o.value = c.name;
      // On a 3D rig the planar controllers are refused (409): offered disabled, with
      // why. (/api/controllers does not say which rigs a controller runs on; a plug-in's
      // refusal is the server's to say.)
      const planarOnly = this.threeD && !controls3D(c);
      o.textContent = c.error ? `${c.name} (does not load)` : planarOnly ? `${c.name} ${c.version} (planar rigs only)` : `${c.name} ${c.version}`;
      o.disabled = !!c.error || planarOnly;
      o.title = c.error || (planarOnly ? "controls planar rigs only; this rig's muscles sit around the backbone: use paper3d or paper3d_pd" : c.description || "");
      this.select.appendChild(o);
    }
    this.select.value = this.list.some((c) => c.name === keep && !c.error && !(this.threeD && !controls3D(c))) ? keep : "";
    this.render();
  }

  // A 3D rig (issue 38): the planar built-ins offered disabled, the QP named as its 3D form.
  set3D(on) {
    if (!!on === !!this.threeD) return;
    this.threeD = !!on;
    if (this.list.length) this.load();
  }

  chosen() {
    return this.list.find((c) => c.name === this.select.value) || null;
  }

  render() {
    const c = this.chosen();
    this.box.innerHTML = "";
    this.root.dataset.controller = c ? c.name : "";
    if (!c) {
      this.about.textContent = this.threeD
        ? "the QP in 3D (paper3d, or paper3d_pd in PD mode) with the Controller panel's mode, gains and stop error"
        : "the QP with the Controller panel's mode, gains and stop error, as before";
      this.box.hidden = true;
      return;
    }
    // Its docstring's line (without a leading "name: ", which the select shows), and where
    // it comes from on a line of its own.
    const prefix = `${c.name}:`;
    const described = c.description || "";
    const doc = described.startsWith(prefix) ? described.slice(prefix.length).trim() : described;
    const from = c.source === "built-in" ? "built in" : `package ${c.package || "?"}${c.package_version ? ` ${c.package_version}` : ""} · ${c.entry_point}`;
    this.about.replaceChildren(document.createTextNode(doc ? doc.charAt(0).toUpperCase() + doc.slice(1) : c.name));
    const origin = document.createElement("span");
    origin.className = "ctl-origin";
    origin.textContent = from;
    this.about.appendChild(origin);
    this.about.title = `${c.description} (${from})`;
    this.box.hidden = false;
    if (!c.params.length) {
      const none = document.createElement("div");
      none.className = "muted small";
      none.textContent = "no parameters of its own; the Controller panel's stop error and P_max apply";
      this.box.appendChild(none);
      return;
    }
    for (const p of c.params) this.box.appendChild(this.field(p));
  }

  // One parameter: its name, a typed input holding the default, the default and the declared
  // range beside it, and its description.
  field(p) {
    const label = document.createElement("label");
    label.className = "field ctl-param";
    const name = document.createElement("span");
    name.className = "mono ctl-param-name";
    name.textContent = p.name;
    const input = document.createElement("input");
    input.id = `ctl-param-${p.name}`;
    input.dataset.param = p.name;
    input.dataset.type = p.type;
    const range = rangeText(p);
    const hint = document.createElement("span");
    hint.className = "ctl-param-hint";
    if (Array.isArray(p.choices) && p.choices.length) {
      // One of a Literal's values: a select (each value as JSON, so that its type travels).
      const select = document.createElement("select");
      select.id = input.id;
      select.dataset.param = p.name;
      select.dataset.type = "choice";
      for (const c of p.choices) {
        const o = document.createElement("option");
        o.value = JSON.stringify(c);
        o.textContent = shown(c);
        select.appendChild(o);
      }
      select.value = JSON.stringify(p.default ?? p.choices[0]);
      hint.textContent = p.default !== null && p.default !== undefined ? `default ${shown(p.default)}` : "";
      label.append(name, select, hint);
    } else if (p.type === "boolean") {
      input.type = "checkbox";
      input.checked = p.default === true;
      label.classList.add("ctl-bool");
      hint.textContent = p.default !== null && p.default !== undefined ? `default ${shown(p.default)}` : "";
      label.append(name, input, hint);
    } else {
      input.type = "text";
      if (p.type === "number") input.inputMode = "decimal";
      if (p.type === "integer") input.inputMode = "numeric";
      input.value = shown(p.default);
      input.placeholder = p.required ? "required" : shown(p.default);
      input.autocomplete = "off";
      hint.textContent = [p.required ? "required" : `default ${shown(p.default) || "—"}`, p.type === "integer" ? "integer" : p.type === "other" ? "JSON" : "",
        range ? `allowed ${range}` : ""].filter(Boolean).join(" · ");
      label.append(name, input, hint);
    }
    label.title = [p.description, hint.textContent].filter(Boolean).join(" · ");
    if (p.description) {
      const d = document.createElement("span");
      d.className = "ctl-param-doc";
      d.textContent = p.description;
      label.appendChild(d);
    }
    return label;
  }

  // The trial body's controller (name and parameters as typed), or null for the paper's QP.
  // A number that does not parse goes as typed, so that the server's 409 names it.
  spec() {
    const c = this.chosen();
    if (!c) return null;
    const params = {};
    for (const input of this.box.querySelectorAll("[data-param]")) {
      const k = input.dataset.param;
      if (input.dataset.type === "boolean") { params[k] = input.checked; continue; }
      if (input.dataset.type === "choice") { params[k] = JSON.parse(input.value); continue; }
      const raw = input.value.trim();
      if (raw === "") continue;  // the default
      if (input.dataset.type === "number" || input.dataset.type === "integer") params[k] = parseField(raw);
      else if (input.dataset.type === "string") params[k] = raw;
      else { try { params[k] = JSON.parse(raw); } catch { params[k] = raw; } }
    }
    return Object.keys(params).length ? { name: c.name, params } : { name: c.name };
  }

  clear() {
    this.msg.textContent = "";
    this.box.querySelectorAll(".invalid").forEach((el) => el.classList.remove("invalid"));
  }

  // The server's refusal of the choice (404: no such controller; 409: parameters it refuses,
  // or a package that does not load; 422 about controller.name or controller.params), shown
  // here with the parameter it names marked. True when it was about the controller.
  showError(err) {
    const text = err && err.message ? String(err.message) : "";
    if (!/^controller(\.name|\.params|:)/.test(text)) return false;
    this.msg.textContent = text;
    const m = /^controller\.params\.(\w+)/.exec(text) || /^controller\.params: [^:]+: (\w+):/.exec(text);
    const input = m && this.box.querySelector(`[data-param="${m[1]}"]`);
    if (input) input.classList.add("invalid");
    if (err.status === 404) this.load();  // the server's list changed since it was read
    return true;
  }
}
