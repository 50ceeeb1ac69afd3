// The model-calibration page: start a sweep (POST /api/calibrations), follow it on the telemetry
// socket, show the fit (parameters, residual per marker, measured vs modelled marker angles per
// pressure pair) and apply it to the running rig.

import { get, getToken, initToken, post, setToken } from "./api.js";
import { COLORS, fmt, makeChart } from "./charts.js";
import { wireEmergencyStop } from "./estop.js";
import { muscleLabel, rigMuscles } from "./muscles.js";
import { Telemetry } from "./telemetry.js";
import { $, $$, clearMessages, num, parseField, showError, showOk } from "./ui.js";

// The fit's free parameters for these muscles (core.calibration: one force scale and one dead
// zone per muscle, numbered by channel), in the server's order.
function freeParameters(muscles) {
  return [
    ["ej", "E·J — bending stiffness"],
    ...muscles.map((m) => [`force_scale_${m.channel}`, `${m.name} force scale`]),
    ...muscles.map((m) => [`dead_zone_${m.channel}`, `${m.name} dead-zone pressure`]),
    ["clamp_angle", "clamp angle"],
    ["camera_roll", "camera roll"],
  ];
}

// The quick sweep: vented, each muscle alone at 10 kPa, then the first at 20 with the others at
// 10 (two muscles: the four pairs it always was); enough for E·J and every force scale.
function quickSweep(n) {
  const zero = Array(n).fill(0);
  const out = [zero];
  for (let i = 0; i < n; i++) out.push(zero.map((_, j) => (j === i ? 10 : 0)));
  out.push(zero.map((_, j) => (j === 0 ? 20 : 10)));
  return out;
}

// "pairs" on the two-muscle arm, as the page always said; "vectors" of N pressures otherwise.
const word = () => (state.muscles.length === 2 ? "pair" : "vector");
const vec = (p) => `(${(p || []).map((v) => num(v, 1)).join(", ")})`;
const SETTLE_FIELDS = ["settle_timeout_s", "settle_window_s", "settle_tolerance_rad", "average_frames"];
const FINAL = new Set(["done", "refused", "aborted"]);

const state = {
  connection: "offline",
  snapshot: null,
  health: null,
  events: [],
  calibration: null, // the latest GET /api/calibrations/{id}
  id: null,
  point: 0,
  muscles: rigMuscles(null),
};
let LABEL = Object.fromEntries(freeParameters(state.muscles));
window.softarm = state;

initToken();

// ---------- form ----------

// core.calibration.antagonist_pairs: muscles (i < j) on opposite sides whose spans overlap.
function antagonistPairs(muscles) {
  const out = [];
  muscles.forEach((a, i) => muscles.forEach((b, j) => {
    if (j > i && a.side !== b.side
        && Math.min(a.span_end_m, b.span_end_m) > Math.max(a.span_start_m, b.span_start_m)) out.push([i, j]);
  }));
  return out;
}

// core.calibration.default_sweep_pressures, in kPa, each muscle capped at its maximum: each
// muscle alone at 1 … 30 kPa, vented between; then each antagonist pair together at six
// pressure pairs (the two-muscle arm: its one pair, the sweep it always had).
function defaultSweep(muscles = state.muscles) {
  const n = muscles.length;
  const max = muscles.map((m) => m.max_pressure_kpa ?? 30);
  const zero = Array(n).fill(0);
  const out = [zero];
  for (let i = 0; i < n; i++) {
    for (const p of [1, 2, 5, 10, 20, 30]) if (p <= max[i]) out.push(zero.map((_, k) => (k === i ? p : 0)));
    out.push(zero);
  }
  for (const [i, j] of antagonistPairs(muscles)) {
    for (const [a, b] of [[5, 2], [2, 5], [10, 5], [5, 10], [20, 10], [10, 20]]) {
      if (a <= max[i] && b <= max[j]) out.push(zero.map((_, k) => (k === i ? a : k === j ? b : 0)));
    }
  }
  return out;
}

// The rig's muscles: the table's columns, the free parameters, the default sweep.
function applyMuscles(muscles) {
  state.muscles = muscles;
  const free = freeParameters(muscles);
  LABEL = Object.fromEntries(free);
  const head = $("#pairs-head");
  head.innerHTML = "<span>#</span>";
  head.style.gridTemplateColumns = pairColumns(muscles.length);
  for (const m of muscles) head.appendChild(muscleLabel(m));
  head.appendChild(document.createElement("span"));
  head.dataset.muscles = String(muscles.length);
  $("#pairs-title").textContent = `Pressure ${word()}s [kPa]`;
  $$(".w-pair").forEach((el) => { el.textContent = word(); });
  $("#preset-quick").textContent = `Quick (${muscles.length + 2} ${word()}s)`;
  $("#preset-quick").title = `${muscles.length + 2} ${word()}s: enough for E·J and every force scale (frees those and the clamp angle only)`;
  $("#sb-pressure-label").innerHTML = `${muscles.map((m) => `P<sub>${m.channel}</sub>`).join(" / ")} measured`;
  buildFreeList(free);
  setPairs(defaultSweep(muscles));
}

// As the two-column table always was, one column per muscle.
function pairColumns(n) {
  return `26px repeat(${n}, minmax(0, 1fr)) 28px`;
}

function setPairs(pairs) {
  const ol = $("#pairs");
  ol.innerHTML = "";
  pairs.forEach((p) => addPair(p));
  renumber();
}

// One row: a pressure per muscle (inputs .p1 … .pN, channel order).
function addPair(values = []) {
  const li = document.createElement("li");
  li.className = "pair";
  li.style.gridTemplateColumns = pairColumns(state.muscles.length);
  li.innerHTML = `<span class="pair-n mono"></span>`;
  for (const m of state.muscles) {
    const input = document.createElement("input");
    input.type = "text";
    input.inputMode = "decimal";
    input.className = `p${m.channel}`;
    input.setAttribute("aria-label", `P${m.channel} (${m.name}) kPa`);
    input.style.borderLeftColor = m.colour;
    input.value = values[m.index] ?? 0;
    li.appendChild(input);
  }
  li.insertAdjacentHTML("beforeend", `<button type="button" class="btn small pair-del" title="remove this ${word()}">×</button>
    <span class="field-msg pair-msg"></span>`);
  li.querySelector(".pair-del").addEventListener("click", () => { li.remove(); renumber(); });
  li.addEventListener("input", estimate);
  $("#pairs").appendChild(li);
}

function renumber() {
  $$("#pairs .pair").forEach((li, i) => { li.querySelector(".pair-n").textContent = i + 1; });
  estimate();
}

function readPairs() {
  return $$("#pairs .pair").map((li) => state.muscles.map((m) => parseField(li.querySelector(`.p${m.channel}`).value)));
}

function settleValue(name) {
  return parseField($(`#cal-form input[name=${name}]`).value);
}

function body() {
  const b = { pressures_kpa: readPairs(), free: $$("#free-list input:checked").map((c) => c.value) };
  for (const f of SETTLE_FIELDS) {
    const v = settleValue(f);
    if (v !== null) b[f] = v;
  }
  return b;
}

// An upper bound, as the server computes the trial's timeout; a sim arm settles in a second or two.
function estimate() {
  const n = $$("#pairs .pair").length;
  const t = Number(settleValue("settle_timeout_s")) || 20;
  const frames = Number(settleValue("average_frames")) || 15;
  const window_ = Number(settleValue("settle_window_s")) || 1;
  const typical = n * (window_ + 1 + frames / 30);
  $("#cal-estimate").textContent = `${n} ${word()}${n === 1 ? "" : "s"} · about ${Math.ceil(typical)} s if each settles quickly, at most ${Math.ceil(n * (t + frames / 30 + 1))} s`;
  $("#new-summary").textContent = `${n} ${word()}s`;
}

function buildFreeList(free) {
  const box = $("#free-list");
  box.innerHTML = "";
  for (const [key, label] of free) {
    const l = document.createElement("label");
    l.className = "check";
    l.innerHTML = `<input type="checkbox" value="${key}" checked> <span></span> <code class="muted"></code>`;
    l.querySelector("span").textContent = label;
    l.querySelector("code").textContent = key;
    box.appendChild(l);
  }
}

// The server's 422: "pressures_kpa[i][j]" goes next to pair i (input j marked); a model-level
// error arrives as field "body" with the field's name in its message.
function show422(err) {
  const items = typeof err.items === "function" ? err.items() : [];
  const rest = [];
  const rows = $$("#pairs .pair");
  for (const { path, msg } of items) {
    const clean = msg.replace(/^Value error, /, "");
    const m = /^pressures_kpa\[(\d+)\](?:\[(\d+)\])?/.exec(path);
    if (m && rows[Number(m[1])]) {
      const li = rows[Number(m[1])];
      const slot = li.querySelector(".pair-msg");
      slot.textContent = slot.textContent ? `${slot.textContent}; ${clean}` : clean;
      const inputs = m[2] !== undefined ? [li.querySelectorAll("input")[Number(m[2])]] : li.querySelectorAll("input");
      inputs.forEach((i) => i && i.classList.add("invalid"));
      continue;
    }
    let field = path.replace(/\[\d+\].*$/, "");
    if (field === "body" || field === "") {
      const named = ["pressures_kpa", "free", ...SETTLE_FIELDS].find((f) => clean.includes(f));
      if (named) field = named;
    }
    const slot = $(`#cal-form .field-msg[data-field="${field}"]`);
    if (slot) {
      slot.textContent = slot.textContent ? `${slot.textContent}; ${clean}` : clean;
      slot.closest(".field")?.querySelector("input")?.classList.add("invalid");
    } else {
      rest.push(path && path !== "body" ? `${path}: ${clean}` : clean);
    }
  }
  if (!items.length) rest.push(err.message);
  $("#cal-msg").textContent = rest.join(" · ");
}

async function start(e) {
  e.preventDefault();
  const form = $("#cal-form");
  clearMessages(form);
  const btn = $("#cal-start");
  btn.disabled = true;
  try {
    const res = await post("/api/calibrations", body());
    state.calibration = null;
    open(res.id, { total: res.total });
  } catch (err) {
    if (err.status === 422) show422(err);
    else $("#cal-msg").textContent = err.message;
  } finally {
    btn.disabled = false;
  }
}

// ---------- progress ----------

function open(id, { total } = {}) {
  state.id = id;
  state.point = 0;
  history.replaceState(null, "", `${location.pathname}${location.search}#${id}`);
  $("#open-id").value = id;
  $("#panel-fit").hidden = true;
  $("#panel-shapes").hidden = true;
  $("#apply-msg").textContent = "";
  $("#apply-msg").classList.remove("ok");
  if (total) renderProgress({ id, fit_status: "sweeping", status: "running", progress: { done: 0, total } });
  refresh();
}

let pollTimer = null;
async function refresh() {
  clearTimeout(pollTimer);
  const id = state.id;
  if (!id) return;
  let c;
  try {
    c = await get(`/api/calibrations/${id}`);
  } catch (err) {
    if (id !== state.id) return;
    $("#prog-title").textContent = `Calibration #${id}`;
    $("#prog-detail").textContent = err.message;
    return;
  }
  if (id !== state.id) return;
  state.calibration = c;
  renderProgress(c);
  if (c.fit) renderFit(c);
  // The socket drives the updates; a slow poll covers a missed event or a dropped socket.
  if (!FINAL.has(c.fit_status)) pollTimer = setTimeout(refresh, 1500);
}

const STATUS_TEXT = {
  sweeping: "sweeping",
  fitting: "fitting",
  done: "fit done",
  refused: "refused",
  aborted: "aborted",
};

function renderProgress(c) {
  const { done = 0, total = 0 } = c.progress || {};
  const status = c.fit_status;
  $("#prog-title").textContent = `Calibration #${c.id}`;
  $("#panel-progress .progress").hidden = false;
  const badge = $("#prog-status");
  badge.dataset.status = { sweeping: "running", fitting: "running", done: "converged", refused: "timeout", aborted: "aborted" }[status] || status;
  badge.textContent = STATUS_TEXT[status] || status;
  const frac = total ? done / total : 0;
  $("#prog-bar").style.width = `${(status === "done" ? 1 : frac) * 100}%`;
  $("#prog-bar").dataset.status = status;
  $("#prog-text").textContent = `${done} / ${total} ${word()}s settled`;
  const pairs = c.pressures_kpa || [];
  let detail = "";
  if (status === "sweeping") {
    const next = pairs[done];
    const m = state.snapshot?.measured_kpa;
    detail = next ? `settling at ${word()} ${done + 1}: P = ${vec(next)} kPa` : "settling…";
    if (m) detail += ` · measured ${vec(m)} kPa`;
  } else if (status === "fitting") {
    detail = "sweep complete — fitting the model (a few seconds)…";
  } else if (status === "done") {
    detail = `${total} ${word()}s · started ${c.started_at ? new Date(c.started_at).toLocaleTimeString() : "—"} · ${c.applied ? "applied to the rig" : "not applied yet"}`;
  } else {
    detail = `trial ${c.status}`;
  }
  $("#prog-detail").textContent = detail;
  $("#cal-stop").hidden = status !== "sweeping";
  const reason = $("#prog-reason");
  const why = c.reason || c.trial_reason;
  reason.hidden = !(status === "refused" || status === "aborted");
  if (!reason.hidden) {
    reason.textContent = `${status === "refused" ? "Fit refused — nothing applied" : "Sweep aborted — nothing fitted"}: ${why || "no reason given"}`;
  }
  $("#cal-start").disabled = status === "sweeping" || status === "fitting";
}

$("#cal-stop").addEventListener("click", async () => {
  if (!state.id) return;
  try {
    await post(`/api/trials/${state.id}/stop`);
  } catch (err) {
    $("#prog-detail").textContent = err.message;
  }
  refresh();
});

// ---------- fit ----------

// SI from the server; the operator reads kPa and degrees.
function display(p) {
  if (p.unit === "Pa") return { unit: "kPa", f: (v) => v / 1e3, digits: 2 };
  if (p.unit === "rad") return { unit: "°", f: (v) => (v * 180) / Math.PI, digits: 2 };
  if (p.unit === "N m^2") return { unit: "N·m²", f: (v) => v, exp: true };
  return { unit: p.unit === "-" ? "—" : p.unit, f: (v) => v, digits: 3 };
}

function fmtVal(d, v) {
  if (v === null || v === undefined || !isFinite(v)) return "—";
  const x = d.f(v);
  return d.exp ? x.toExponential(3) : x.toFixed(d.digits);
}

// "1× better" said nothing for a fit 1.4× better; and a worse fit must say worse.
function ratioText(better) {
  if (better >= 1) return `${better >= 10 ? num(better, 0) : num(better, 2)}× better than the rig file`;
  return `${num(1 / better, 2)}× worse than the rig file`;
}

function renderFit(c) {
  const fit = c.fit;
  $("#panel-fit").hidden = false;
  const better = fit.nominal_rms_rad > 0 ? fit.nominal_rms_rad / fit.rms_rad : null;
  $("#fit-summary").textContent = `fit residual on the ${fit.observable === "chords" ? "chord angles" : "marker angles"}: `
    + `${num(fit.rms_rad * 1e3, 2)} mrad rms, rig file ${num(fit.nominal_rms_rad * 1e3, 2)} mrad`
    + `${better ? ` (${ratioText(better)})` : ""} · condition number ${num(fit.condition_number, 0)}`;
  const tbody = $("#fit-table tbody");
  tbody.innerHTML = "";
  for (const p of fit.parameters) {
    const d = display(p);
    const tr = document.createElement("tr");
    tr.dataset.param = p.name;
    let change = "—";
    if (p.nominal) change = `${p.fitted >= p.nominal ? "+" : ""}${num(((p.fitted - p.nominal) / Math.abs(p.nominal)) * 100, 1)} %`;
    else if (d.unit === "°" || d.unit === "kPa") change = `${p.fitted >= 0 ? "+" : ""}${fmtVal(d, p.fitted)} ${d.unit}`;
    tr.innerHTML = `<td></td><td class="muted"></td><td class="mono num"></td><td class="mono num strong"></td><td class="mono num"></td><td class="mono num"></td>`;
    const cells = tr.children;
    cells[0].textContent = LABEL[p.name] || p.name;
    cells[0].title = p.name;
    cells[1].textContent = d.unit;
    cells[2].textContent = fmtVal(d, p.nominal);
    cells[3].textContent = fmtVal(d, p.fitted);
    cells[4].textContent = p.sigma === null || p.sigma === undefined ? "—" : `± ${d.exp ? d.f(p.sigma).toExponential(1) : d.f(p.sigma).toFixed(Math.max(d.digits, 3))}`;
    cells[5].textContent = change;
    tbody.appendChild(tr);
  }

  const res = fit.residual_per_marker_rad || [];
  const head = $("#resid-table thead tr");
  const row = $("#resid-table tbody tr");
  head.innerHTML = "<th>marker</th>";
  row.innerHTML = "<td>mrad</td>";
  const max = Math.max(...res.filter(isFinite), 1e-9);
  res.forEach((r, i) => {
    const th = document.createElement("th");
    th.textContent = String(i + 1);
    head.appendChild(th);
    const td = document.createElement("td");
    td.className = "mono";
    td.innerHTML = `<div class="rbar"><div></div></div><span></span>`;
    td.querySelector(".rbar div").style.height = `${(r / max) * 100}%`;
    td.querySelector("span").textContent = num(r * 1e3, 1);
    row.appendChild(td);
  });

  const apply = $("#cal-apply");
  apply.disabled = c.fit_status !== "done" || !!c.applied;
  apply.textContent = c.applied ? "Applied ✓" : "Apply to the running rig";
  if (c.applied && !$("#apply-msg").textContent) showOk($("#apply-msg"), "this calibration is the rig's model now");

  renderShapes(c);
}

let shapeChart = null;

function renderShapes(c) {
  const pts = c.fit.points || [];
  if (!pts.length) return;
  $("#panel-shapes").hidden = false;
  const pick = $("#pt-pick");
  pick.innerHTML = "";
  pts.forEach((p, i) => {
    const o = document.createElement("option");
    o.value = i;
    o.textContent = `${word()} ${i + 1} of ${pts.length}: P = ${vec(p.pressure_kpa)} kPa`;
    pick.appendChild(o);
  });
  state.point = Math.min(state.point, pts.length - 1);
  pick.value = state.point;
  if (!shapeChart) {
    const axis = (label, extra = {}) => ({ label, stroke: COLORS.axis, grid: { stroke: COLORS.grid }, ticks: { stroke: COLORS.grid },
      font: "11px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif", size: 46, labelSize: 16, ...extra });
    shapeChart = makeChart($("#chart-shape"), {
      scales: { x: { time: false, range: [0.5, 10.5] }, y: { range: (u, min, max) => padRange(min, max) } },
      axes: [axis("marker", { values: (u, s) => s.map((v) => (Number.isInteger(v) ? v : "")) }), axis("θ [rad]")],
      cursor: { drag: { x: false, y: false }, points: { size: 6 } },
      legend: { live: false },
      series: [
        { label: "marker" },
        { label: "measured", stroke: "#1c2430", width: 0, paths: () => null, points: { show: true, size: 9, fill: "#1c2430", stroke: "#1c2430" }, value: fmt(4) },
        { label: "fitted model", stroke: COLORS.estimate, width: 2, points: { show: true, size: 5, fill: COLORS.estimate }, value: fmt(4) },
        { label: "rig-file model", stroke: COLORS.target, width: 1.5, dash: [6, 4], points: { show: true, size: 5, fill: "#fff" }, value: fmt(4) },
      ],
    }, shapeData(pts[state.point]));
  }
  showPoint(state.point);
}

function shapeData(p) {
  const n = (p.measured_rad || []).length || 10;
  const x = Array.from({ length: n }, (_, i) => i + 1);
  return [x, p.measured_rad, p.model_rad, p.nominal_rad];
}

function rms(a, b) {
  if (!a || !b || !a.length) return null;
  return Math.sqrt(a.reduce((s, v, i) => s + (v - b[i]) ** 2, 0) / a.length);
}

function showPoint(i) {
  const pts = state.calibration?.fit?.points || [];
  if (!pts.length) return;
  state.point = (i + pts.length) % pts.length;
  const p = pts[state.point];
  $("#pt-pick").value = state.point;
  if (shapeChart) shapeChart.setData(shapeData(p));
  $("#pt-info").textContent = `at P = ${vec(p.pressure_kpa)} kPa — rms fitted − measured ${num(rms(p.model_rad, p.measured_rad) * 1e3, 2)} mrad · rig file − measured ${num(rms(p.nominal_rad, p.measured_rad) * 1e3, 2)} mrad`;
}

function padRange(min, max) {
  if (min === null || max === null || !isFinite(min) || !isFinite(max)) return [-1, 1];
  const lo = Math.min(min, 0);
  const hi = Math.max(max, 0);
  const pad = Math.max(0.05, (hi - lo) * 0.08);
  return [lo - pad, hi + pad];
}

$("#pt-pick").addEventListener("change", (e) => showPoint(Number(e.target.value)));
$("#pt-prev").addEventListener("click", () => showPoint(state.point - 1));
$("#pt-next").addEventListener("click", () => showPoint(state.point + 1));

$("#cal-apply").addEventListener("click", async () => {
  const msg = $("#apply-msg");
  msg.textContent = "";
  msg.classList.remove("ok");
  const b = $("#cal-apply");
  b.disabled = true;
  try {
    const r = await post(`/api/calibrations/${state.id}/apply`);
    showOk(msg, `applied — rig config #${r.rig_config_id}: the controller, target preview and estimator use the calibrated model now`);
    await refresh();
  } catch (err) {
    msg.textContent = err.status === 409 ? `not applied: ${err.message}` : err.message;
    b.disabled = false;
  }
});

// ---------- status bar, faults, e-stop ----------

function setConnection(status) {
  state.connection = status;
  $("#sb-conn").dataset.conn = status;
  $("#sb-conn-text").textContent = status;
}

function onSnapshot(s) {
  state.snapshot = s;
  $("#sb-rig").textContent = state.health?.rig_name || s.rig || "—";
  const pill = $("#sb-state");
  pill.dataset.state = s.state;
  pill.textContent = String(s.state).toUpperCase();
  const m = s.measured_kpa || [];
  $("#sb-pressure").textContent = `${state.muscles.map((_, i) => num(m[i], 1)).join(" / ")} kPa`;
  const tr = s.trial;
  $("#sb-trial").textContent = tr ? `#${tr.id} ${tr.name || ""} · ${num(tr.elapsed_s, 1)} s` : "none";
  const latched = s.state === "fault" || s.state === "estop";
  $("#fault-banner").hidden = !latched;
  if (latched) {
    $("#fault-title").textContent = s.state === "estop" ? "EMERGENCY STOP — vented" : "FAULT — vented";
    $("#fault-reason").textContent = s.fault?.reason || (s.state === "estop" ? "e-stop pressed" : "unknown reason");
  }
  if (state.calibration?.fit_status === "sweeping") renderProgress(state.calibration);
}

function onEvent(ev) {
  state.events.push(ev);
  if (ev.trial_id !== state.id) return;
  if (ev.event === "calibration_progress" && state.calibration) {
    state.calibration = { ...state.calibration, progress: { done: ev.done, total: ev.total } };
    renderProgress(state.calibration);
  }
  if (ev.event.startsWith("calibration_") || ev.event.startsWith("trial_")) refresh();
}

wireEmergencyStop();


// ---------- start ----------

let telemetry = null;
function startTelemetry() {
  telemetry = new Telemetry({
    token: getToken(),
    onStatus: (status) => {
      setConnection(status);
      if (status === "unauthorized") $("#token-prompt").hidden = false;
      if (status === "connected") { $("#token-prompt").hidden = true; refresh(); }
    },
    onSnapshot,
    onEvent,
  });
  telemetry.connect();
}

$("#token-save").addEventListener("click", () => {
  const v = $("#token-input").value.trim();
  if (!v) return;
  setToken(v);
  if (telemetry) telemetry.close();
  startTelemetry();
});

$("#cal-form").addEventListener("submit", start);
$("#cal-form").addEventListener("input", (e) => { if (e.target.name) estimate(); });
$("#preset-default").addEventListener("click", () => setPairs(defaultSweep()));
// N + 2 shapes cannot identify every parameter (the server refuses them as unidentifiable):
// the quick preset frees only what it can fit.
const quickFree = (key) => key === "ej" || key === "clamp_angle" || key.startsWith("force_scale_");
$("#preset-quick").addEventListener("click", () => {
  setPairs(quickSweep(state.muscles.length));
  $$("#free-list input").forEach((c) => { c.checked = quickFree(c.value); });
});

// The calibrations on record, newest first, to open one.
async function loadCalibrationList() {
  const sel = $("#open-list");
  if (!sel) return;
  let rows = [];
  try { rows = await get("/api/trials?kind=calibration&limit=50"); } catch { return; }
  sel.innerHTML = `<option value="">${rows.length ? "calibrations on record…" : "no calibrations yet"}</option>`;
  for (const r of rows) {
    const o = document.createElement("option");
    o.value = String(r.id);
    o.textContent = `#${r.id} · ${r.status} · ${new Date(r.started_at).toLocaleString()}`;
    sel.appendChild(o);
  }
}
$("#open-list").addEventListener("change", (e) => { const id = Number(e.target.value); if (id > 0) open(id); });
loadCalibrationList();
$("#pair-add").addEventListener("click", () => { addPair(); renumber(); });
$("#open-btn").addEventListener("click", () => { const id = Number($("#open-id").value); if (id > 0) open(id); });

applyMuscles(state.muscles);

(async () => {
  try {
    state.health = await get("/api/health");
    $("#sb-rig").textContent = state.health.rig_name || state.health.rig || "—";
    applyMuscles(rigMuscles(state.health));
  } catch { /* the socket's status tells */ }
  const fromHash = Number(location.hash.slice(1));
  if (fromHash > 0) open(fromHash);
  if (!getToken()) {
    $("#token-prompt").hidden = false;
    setConnection("no token");
    return;
  }
  startTelemetry();
})();
