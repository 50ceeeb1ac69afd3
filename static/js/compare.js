// The comparison page: 2-6 recorded trials on one time axis (GET /api/compare). One scrubber
// (or play at 0.25-4x) moves every trial's recorded camera frame, every trial's rod in the
// side view (its ghost, GET /api/trials/{id}/at) and the cursor of every plot, together; each
// trial's shift is shown and can be typed over; the settings that differ are listed beside.
// Reached from the dashboard's history with the selected trials: /static/compare.html?ids=3,5

import { download, get, getToken, initToken } from "./api.js";
import { COLORS, fmt, makeChart } from "./charts.js";
import { wireEmergencyStop } from "./estop.js";
import { MUSCLE_DASHES } from "./muscles.js";
import { Telemetry } from "./telemetry.js";
import { $, num, showError } from "./ui.js";

const PALETTE = ["#1f5fbf", "#d9711c", "#2ca02c", "#9467bd", "#8c564b", "#d62728"];
const GHOST_MIN_MS = 100; // each trial's rod is asked for at most ~10 times a second
const GHOST_RETRY_MS = 500; // a failed request for the rods is asked again after this

const state = {
  connection: "offline",
  snapshot: null,
  data: null, // the latest GET /api/compare
  error: null,
  T: 0, // the comparison's clock (aligned s)
  tMin: 0,
  tMax: 0,
  playing: false,
  speed: 1,
  views: [], // per trial: {id, colour, shift, frameTs, frames, img, frame: {...}, ghost: {...}}
  rods: { busy: false, last: 0, timer: null }, // the one request for every trial's rod
  plots: [],
  loads: 0,
};
window.softarm = state;

initToken();

function lastAtOrBefore(ts, t) {
  let lo = 0;
  let hi = ts.length - 1;
  if (hi < 0) return -1;
  if (t < ts[0]) return 0;
  while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (ts[mid] <= t + 1e-9) lo = mid; else hi = mid - 1; }
  return lo;
}

// ---------- the request ----------

function params() {
  const q = new URLSearchParams(window.location.search);
  return { ids: q.get("ids") || "", tag: q.get("tag") || "", align: q.get("align") || "start", shifts: q.get("shifts") || "" };
}

// A tag (a campaign's: campaign:<name>) as its trials' ids, oldest first; more than six is
// said, not cut short.
async function idsOfTag(tag) {
  const rows = await get(`/api/trials?${new URLSearchParams({ tag, limit: "7" })}`);
  if (rows.length > 6) throw new Error(`tag “${tag}” has more than 6 trials: tick the ones to compare in the history, or list their ids`);
  if (rows.length < 2) throw new Error(`tag “${tag}” has ${rows.length} trial${rows.length === 1 ? "" : "s"}: a comparison needs 2 to 6`);
  return rows.map((r) => r.id).sort((a, b) => a - b).join(",");
}

function query(p) {
  const q = new URLSearchParams({ ids: p.ids, align: p.align });
  if (p.shifts) q.set("shifts", p.shifts);
  return q;
}

function showForm(p) {
  $("#cmp-ids").value = p.ids;
  state.shownIds = p.ids;
  const isEvent = p.align.startsWith("event:");
  $("#cmp-align").value = isEvent ? "event" : p.align;
  $("#cmp-event-box").hidden = !isEvent;
  if (isEvent) $("#cmp-event").value = p.align.slice(6);
  $("#sb-ids").textContent = p.ids || "—";
}

function formAlign() {
  const a = $("#cmp-align").value;
  return a === "event" ? `event:${$("#cmp-event").value}` : a;
}

async function load(p) {
  const msg = $("#cmp-msg");
  msg.textContent = "";
  msg.classList.remove("ok");
  // "loading" until the answer: a test (or a script) waiting for "error" or "ready" waits for
  // this request's outcome, not the one before it.
  $("#compare").dataset.state = "loading";
  if (p.tag && !p.ids) {
    try {
      p = { ...p, ids: await idsOfTag(p.tag) };
    } catch (err) {
      state.error = err.message;
      state.data = null;
      $("#compare").dataset.state = "error";
      clearViews();
      showError($("#compare"), err, msg);
      return;
    }
  }
  $("#cmp-tag").value = p.tag || "";
  showForm(p);
  const here = query(p);
  if (p.tag) here.set("tag", p.tag);
  window.history.replaceState(null, "", `${window.location.pathname}?${here}`);
  let data;
  try {
    data = await get(`/api/compare?${query(p)}`);
  } catch (err) {
    // Nothing half-drawn: the page says what was refused and shows no stale comparison.
    state.error = err.message;
    state.data = null;
    $("#compare").dataset.state = "error";
    clearViews();
    showError($("#compare"), err, msg);
    return;
  }
  state.error = null;
  state.data = data;
  state.loads += 1;
  $("#compare").dataset.state = "ready";
  render(data);
}

// ---------- drawing ----------

function clearViews() {
  pause();
  for (const p of state.plots) p.destroy();
  state.plots = [];
  state.views = [];
  $("#cmp-frames").innerHTML = "";
  $("#cmp-ghosts").innerHTML = "";
  $("#cmp-shifts tbody").innerHTML = "";
  $("#cmp-settings thead").innerHTML = "";
  $("#cmp-settings tbody").innerHTML = "";
  $("#cmp-warnings").textContent = "";
  $("#cmp-method").textContent = "";
  $("#cmp-differing").textContent = "";
}

function render(d) {
  clearViews();
  const n = d.trials.length;
  $("#cmp-title").textContent = `Compare ${n} trials`;
  $("#cmp-warnings").textContent = (d.warnings || []).join(" · ");
  const a = d.align;
  $("#cmp-method").textContent = `aligned by ${a.mode}${a.event ? ` “${a.event}”` : ""}: ${a.method}; reference #${a.reference}`;
  const shiftOf = Object.fromEntries(a.shifts.map((s) => [s.id, s]));
  state.views = d.trials.map((t, i) => ({
    id: t.id, trial: t, colour: PALETTE[i % PALETTE.length], shift: t.shift_s,
    frames: t.frames, frameTs: t.frames.map((f) => f.t_s),
    frame: { busy: false, want: null, loading: null },
    ghost: { busy: false, want: null, shown: null },
  }));
  renderShifts(shiftOf);
  renderFrames();
  renderPlots(d);
  renderSettings(d);
  const starts = d.trials.map((t) => (t.t_aligned_s.length ? t.t_aligned_s[0] : 0));
  const ends = d.trials.map((t) => Math.max(t.duration_s - t.shift_s, t.t_aligned_s[t.t_aligned_s.length - 1] ?? 0));
  state.tMin = Math.min(0, ...starts);
  state.tMax = Math.max(...ends);
  const scrub = $("#cmp-scrub");
  scrub.min = String(state.tMin);
  scrub.max = String(state.tMax);
  scrub.step = "any";
  seek(Math.min(Math.max(state.T, state.tMin), state.tMax));
}

function renderShifts(shiftOf) {
  const tbody = $("#cmp-shifts tbody");
  for (const v of state.views) {
    const t = v.trial;
    const s = shiftOf[t.id] || {};
    const tr = document.createElement("tr");
    tr.dataset.id = t.id;
    tr.innerHTML = `<td><span class="cmp-swatch"></span><span class="mono">#${t.id}</span> <span class="name"></span></td>
      <td><span class="badge" data-status="${t.status}">${t.status}</span></td><td class="rig"></td>
      <td><input type="number" step="0.001" class="shift mono" aria-label="shift of trial ${t.id} [s]"></td>
      <td class="src muted"></td><td class="mono rms"></td><td class="mono small events"></td>`;
    tr.querySelector(".cmp-swatch").style.background = v.colour;
    tr.querySelector(".name").textContent = t.name || "";
    tr.querySelector(".rig").textContent = t.rig_name || "—";
    const input = tr.querySelector(".shift");
    input.value = Number(t.shift_s).toFixed(4);
    input.dataset.computed = input.value;
    tr.querySelector(".src").textContent = s.source || "";
    tr.querySelector(".rms").textContent = s.rms_rad === null || s.rms_rad === undefined ? "—"
      : `${num(s.rms_rad, 4)} (unshifted ${num(s.rms_at_zero_rad, 4)})`;
    tr.querySelector(".events").textContent = Object.entries(t.events_aligned).map(([k, x]) => `${k} ${num(x, 2)}`).join(" · ");
    tbody.appendChild(tr);
  }
}

function renderFrames() {
  const box = $("#cmp-frames");
  box.style.setProperty("--n", String(Math.min(state.views.length, 3)));
  for (const v of state.views) {
    const fig = document.createElement("figure");
    fig.className = "cmp-frame";
    fig.dataset.id = v.id;
    const cap = document.createElement("figcaption");
    cap.style.borderTop = `3px solid ${v.colour}`;
    if (v.frames.length) {
      const img = document.createElement("img");
      img.alt = `trial ${v.id}'s camera frame`;
      img.addEventListener("load", () => {
        img.dataset.n = String(v.frame.loading);
        v.frame.busy = false;
        loadFrame(v);
      });
      img.addEventListener("error", () => { v.frame.busy = false; setTimeout(() => loadFrame(v), 300); });
      fig.appendChild(img);
      v.img = img;
    } else {
      const none = document.createElement("div");
      none.className = "none";
      none.textContent = "no frames recorded";
      fig.appendChild(none);
    }
    fig.appendChild(cap);
    v.caption = cap;
    box.appendChild(fig);
  }
}

// The cursor on every plot at the comparison's clock: a line over the plot area, moved
// without redrawing the plot (six trials' series on one axis are thousands of points).
function cursorPlugin(el) {
  const place = (u) => {
    let line = u.over.querySelector(".cmp-cursor");
    if (!line) {
      line = document.createElement("div");
      line.className = "cmp-cursor";
      line.style.cssText = "position:absolute;top:0;bottom:0;width:0;border-left:1.5px solid #c62828;pointer-events:none";
      u.over.appendChild(line);
    }
    line.style.left = `${u.valToPos(state.T, "x")}px`;
    el.dataset.cursorT = String(state.T);
  };
  return { hooks: { ready: [place], setSize: [place], setScale: [(u, key) => { if (key === "x") place(u); }] }, place };
}

function axes(yLabel) {
  const a = (label) => ({ label, stroke: COLORS.axis, grid: { stroke: COLORS.grid }, ticks: { stroke: COLORS.grid },
    font: "11px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif", size: 42, labelSize: 16 });
  return [a("aligned t [s]"), a(yLabel)];
}

// One x for every trial: the union of their aligned instants, each trial's series null where
// it has no sample (uPlot draws across the gaps).
function union(trials) {
  const xs = [...new Set(trials.flatMap((t) => t.t_aligned_s))].sort((p, q) => p - q);
  const at = new Map(xs.map((x, i) => [x, i]));
  const column = (t, pick) => {
    const out = new Array(xs.length).fill(null);
    t.t_aligned_s.forEach((x, i) => { out[at.get(x)] = pick(i); });
    return out;
  };
  return { xs, column };
}

function renderPlots(d) {
  const { xs, column } = union(d.trials);
  const plain = { show: false };
  const mk = (sel, yLabel, series, data, y) => {
    const el = $(sel);
    el.innerHTML = "";
    const cursor = cursorPlugin(el);
    const chart = makeChart(el, { scales: { x: { time: false }, y }, axes: axes(yLabel), series: [{ label: "t" }, ...series],
      // The colours are the trials' (the table above names them): no legend under each plot.
      legend: { show: false }, plugins: [cursor], cursor: { drag: { x: true, y: false } } }, [xs, ...data]);
    chart.placeCursor = () => cursor.place(chart);
    state.plots.push(chart);
  };
  const errS = [];
  const errD = [];
  const pS = [];
  const pD = [];
  const thS = [];
  const thD = [];
  state.views.forEach((v) => {
    const t = v.trial;
    errS.push({ label: `#${t.id}`, stroke: v.colour, width: 1.5, points: plain, spanGaps: true, value: fmt(3) });
    errD.push(column(t, (i) => (t.error_norm[i] > 0 ? t.error_norm[i] : null)));
    const nP = t.measured_kpa.length ? t.measured_kpa[0].length : 0;
    for (let k = 0; k < nP; k++) {
      pS.push({ label: `#${t.id} P${k + 1}`, stroke: v.colour, width: 1.25, dash: MUSCLE_DASHES[k % MUSCLE_DASHES.length], points: plain, spanGaps: true, value: fmt(2) });
      pD.push(column(t, (i) => t.measured_kpa[i][k]));
    }
    const m = t.theta_rad.length ? t.theta_rad[0].length - 1 : 0;
    thS.push({ label: `#${t.id} θ${m + 1}`, stroke: v.colour, width: 1.5, points: plain, spanGaps: true, value: fmt(3) });
    thD.push(column(t, (i) => t.theta_rad[i][m]));
    thS.push({ label: `#${t.id} target`, stroke: `${v.colour}99`, width: 1, dash: [5, 4], points: plain, spanGaps: true, value: fmt(3) });
    thD.push(column(t, (i) => t.target_theta_rad[i][m]));
  });
  mk("#cmp-plot-error", "‖e‖ [rad]", errS, errD, { distr: 3, log: 10 });
  mk("#cmp-plot-pressure", "kPa", pS, pD, { range: (u, lo, hi) => [0, Math.max(5, (hi || 0) * 1.05)] });
  mk("#cmp-plot-theta", "rad", thS, thD, {});
}

function renderSettings(d) {
  const all = $("#cmp-all-settings").checked;
  const head = $("#cmp-settings thead");
  const body = $("#cmp-settings tbody");
  head.innerHTML = "";
  body.innerHTML = "";
  const hr = document.createElement("tr");
  hr.innerHTML = "<th></th><th>setting</th>";
  for (const v of state.views) {
    const th = document.createElement("th");
    th.innerHTML = `<span class="cmp-swatch"></span>#${v.id}`;
    th.querySelector(".cmp-swatch").style.background = v.colour;
    hr.appendChild(th);
  }
  head.appendChild(hr);
  // Values as text, never as HTML (names and notes come from users).
  const show = (x) => (x === null || x === undefined ? "—" : typeof x === "object" ? JSON.stringify(x).replace(/,/g, ", ") : String(x));
  let shown = 0;
  for (const [part, rows] of Object.entries(d.settings)) {
    const pick = rows.filter((r) => all || !r.same);
    pick.forEach((r, i) => {
      const tr = document.createElement("tr");
      if (!r.same) tr.className = "differs";
      tr.dataset.key = `${part}.${r.key}`;
      const cells = [i ? "" : part, r.key, ...r.values.map(show)];
      for (const c of cells) {
        const td = document.createElement("td");
        td.className = "mono";
        td.textContent = c;
        tr.appendChild(td);
      }
      body.appendChild(tr);
      shown += 1;
    });
  }
  if (!shown) body.innerHTML = `<tr><td colspan="${state.views.length + 2}" class="muted">every setting is the same</td></tr>`;
  $("#cmp-differing").textContent = `${d.differing} setting${d.differing === 1 ? "" : "s"} differ`;
  $("#compare").dataset.differing = String(d.differing);
}

// ---------- one clock ----------

function seek(T) {
  state.T = Math.min(Math.max(state.tMin, T), state.tMax);
  $("#cmp-scrub").value = String(state.T);
  $("#cmp-time").textContent = `${num(state.T, 2)} s of ${num(state.tMin, 2)}…${num(state.tMax, 2)}`;
  $("#compare").dataset.t = String(state.T);
  for (const p of state.plots) p.placeCursor();
  for (const v of state.views) {
    const own = state.T + v.shift; // the trial's own time at this instant
    const t = v.trial;
    const i = lastAtOrBefore(t.t_s, own);
    const e = i >= 0 ? t.error_norm[i] : null;
    const before = own < 0 ? " · before its start" : own > t.duration_s ? " · after its end" : "";
    v.caption.textContent = `#${t.id} ${t.name || ""} · ${num(own, 2)} s · ‖e‖ ${num(e, 3)}${before}`;
    if (v.frames.length) {
      v.frame.want = v.frames[lastAtOrBefore(v.frameTs, own)].n;
      loadFrame(v);
    }
    v.ghost.want = Math.min(Math.max(own, 0), t.duration_s);
  }
  sendGhosts();
}

// One frame request in flight per trial; the newest wish wins.
function loadFrame(v) {
  const f = v.frame;
  if (!v.img || f.busy || f.want === null || String(f.want) === v.img.dataset.n) return;
  f.busy = true;
  f.loading = f.want;
  const overlay = $("#cmp-overlay").checked ? "true" : "false";
  v.img.src = `/api/trials/${v.id}/frames/${f.want}.jpg?overlay=${overlay}&token=${encodeURIComponent(getToken())}`;
}

// Every trial's rod at its own time in one request (GET /api/compare/at), at most ~10 a
// second; one in flight, the newest wish wins.
async function sendGhosts() {
  const r = state.rods;
  const views = state.views;
  if (r.busy || !views.length || views.every((v) => v.ghost.want === null)) return;
  const wait = GHOST_MIN_MS - (performance.now() - r.last);
  if (wait > 0) { clearTimeout(r.timer); r.timer = setTimeout(sendGhosts, wait); return; }
  const asked = views.map((v) => [v, v.ghost.want ?? v.ghost.shown?.t_s ?? 0]);
  for (const v of views) { v.ghost.want = null; v.ghost.busy = true; }
  r.busy = true;
  r.last = performance.now();
  try {
    const at = asked.map(([v, t]) => `${v.id}:${t.toFixed(4)}`).join(",");
    const res = await get(`/api/compare/at?at=${at}`);
    const byId = Object.fromEntries(res.rods.map((x) => [x.trial_id, x]));
    for (const v of views) v.ghost.shown = byId[v.id] || v.ghost.shown;
    if (views === state.views) drawGhosts();
  } catch (err) {
    $("#cmp-msg").textContent = `the rods: ${err.message}`;
    // Asked again, unless a newer wish came: a failed request (a loaded server) must not
    // leave the rods unshown for good.
    for (const [v, t] of asked) if (v.ghost.want === null) v.ghost.want = t;
    r.last = performance.now() + GHOST_RETRY_MS - GHOST_MIN_MS; // the throttle then waits RETRY
  } finally {
    for (const v of views) v.ghost.busy = false;
    r.busy = false;
    // The views now shown, which a re-alignment may have replaced while this was in flight
    // (their wishes were held back by ``busy``: CI once waited for them for good).
    if (state.views.some((v) => v.ghost.want !== null)) sendGhosts();
  }
}

// Every trial's rod in one side view (y across, z down from the clamp), each in its colour.
function drawGhosts() {
  const svg = $("#cmp-ghosts");
  const ns = "http://www.w3.org/2000/svg";
  svg.innerHTML = "";
  const clamp = document.createElementNS(ns, "rect");
  clamp.setAttribute("x", "-0.03"); clamp.setAttribute("y", "-0.015");
  clamp.setAttribute("width", "0.06"); clamp.setAttribute("height", "0.015");
  clamp.setAttribute("fill", "#6b7280");
  svg.appendChild(clamp);
  for (const v of state.views) {
    const shown = v.ghost.shown;
    if (shown && shown.target_points_m) {
      const target = document.createElementNS(ns, "polyline");
      target.setAttribute("points", shown.target_points_m.map(([y, z]) => `${y},${z}`).join(" "));
      target.setAttribute("fill", "none");
      target.setAttribute("stroke", v.colour);
      target.setAttribute("stroke-width", "0.002");
      target.setAttribute("stroke-dasharray", "0.008 0.006");
      target.setAttribute("opacity", "0.7");
      target.classList.add("target");
      svg.appendChild(target);
    }
    if (!shown || !shown.points_m) continue;
    const line = document.createElementNS(ns, "polyline");
    line.setAttribute("points", shown.points_m.map(([y, z]) => `${y},${z}`).join(" "));
    line.setAttribute("fill", "none");
    line.setAttribute("stroke", v.colour);
    line.setAttribute("stroke-width", "0.006");
    line.setAttribute("stroke-linecap", "round");
    line.setAttribute("opacity", "0.8");
    line.classList.add("rod");
    line.dataset.id = String(v.id);
    line.dataset.t = String(shown.t_s);
    svg.appendChild(line);
  }
}

function play() {
  if (!state.data) return;
  if (state.T >= state.tMax - 1e-6) seek(state.tMin);
  state.playing = true;
  $("#cmp-play").textContent = "❚❚ Pause";
  let last = performance.now();
  const step = (now) => {
    if (!state.playing) return;
    seek(state.T + ((now - last) / 1000) * state.speed);
    last = now;
    if (state.T >= state.tMax) { pause(); return; }
    requestAnimationFrame(step);
  };
  requestAnimationFrame(step);
}

function pause() {
  state.playing = false;
  $("#cmp-play").textContent = "▶ Play";
}

// ---------- wiring ----------

$("#cmp-form").addEventListener("submit", (e) => {
  e.preventDefault();
  const tag = $("#cmp-tag").value.trim();
  const ids = $("#cmp-ids").value.trim().replace(/\s+/g, "");
  // A tag typed with the ids left as they were: the tag's trials.
  const fromTag = tag && (!ids || ids === state.shownIds);
  load({ ids: fromTag ? "" : ids, tag: fromTag ? tag : "", align: formAlign(), shifts: "" });
});
$("#cmp-align").addEventListener("change", () => { $("#cmp-event-box").hidden = $("#cmp-align").value !== "event"; });
$("#cmp-apply-shifts").addEventListener("click", () => {
  const typed = [...document.querySelectorAll("#cmp-shifts tbody tr")].map((tr) => {
    const input = tr.querySelector(".shift");
    return { id: tr.dataset.id, value: input.value.trim(), changed: input.value.trim() !== input.dataset.computed };
  });
  const p = params();
  // A shift typed over replaces the computed one; those kept from an earlier override stay.
  const keep = new Map((p.shifts ? p.shifts.split(",") : []).map((s) => s.split(":")));
  for (const t of typed) if (t.changed) keep.set(t.id, t.value);
  load({ ...p, shifts: [...keep].map(([id, v]) => `${id}:${v}`).join(",") });
});
$("#cmp-scrub").addEventListener("input", () => { pause(); seek(Number($("#cmp-scrub").value)); });
$("#cmp-play").addEventListener("click", () => (state.playing ? pause() : play()));
$("#cmp-speed").addEventListener("change", (e) => { state.speed = Number(e.target.value); });
$("#cmp-overlay").addEventListener("change", () => {
  for (const v of state.views) if (v.img) { delete v.img.dataset.n; loadFrame(v); }
});
$("#cmp-all-settings").addEventListener("change", () => { if (state.data) renderSettings(state.data); });
$("#cmp-csv").addEventListener("click", async () => {
  const p = params();
  try {
    await download(`/api/compare?${query(p)}&format=csv`, `compare-${p.ids.replace(/,/g, "-")}.csv`);
  } catch (err) { showError($("#compare"), err, $("#cmp-msg")); }
});
$("#cmp-mcap").addEventListener("click", async () => {
  const p = params();
  try {
    await download(`/api/compare/export.mcap?${query(p)}`, `compare-${p.ids.replace(/,/g, "-")}.mcap`);
  } catch (err) { showError($("#compare"), err, $("#cmp-msg")); }
});

wireEmergencyStop();

function onSnapshot(s) {
  state.snapshot = s;
  const latched = s.state === "fault" || s.state === "estop";
  $("#fault-banner").hidden = !latched;
  if (latched) {
    $("#fault-title").textContent = s.state === "estop" ? "EMERGENCY STOP — vented" : "FAULT — vented";
    $("#fault-reason").textContent = s.fault?.reason || (s.state === "estop" ? "e-stop pressed" : "unknown reason");
  }
}

let telemetry = null;
function startTelemetry() {
  telemetry = new Telemetry({
    token: getToken(),
    onStatus: (status) => { state.connection = status; },
    onSnapshot,
    onEvent: () => {},
  });
  telemetry.connect();
}
startTelemetry();
load(params());
