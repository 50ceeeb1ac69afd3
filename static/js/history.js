// Trial history: filtered, paged table; one trial's curves; several overlaid with mean ± 1 std.

import { download, get } from "./api.js";
import { COLORS, fmt, makeChart, pressureSeries } from "./charts.js";
import { controllerLabel, controllerText } from "./controllers.js";
import { MUSCLE_DASHES, musclesFor, rigMuscles } from "./muscles.js";
import { $, fmtShortTime, fmtTime, num, showError } from "./ui.js";

const PAGE = 10;
const PALETTE = ["#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#d62728", "#ff7f0e"];

// Sample keys as the server writes them, with the obvious alternatives.
const sT = (s) => s.t ?? s.t_s ?? s.time_s ?? s.elapsed_s;
const sErr = (s) => s.error_norm ?? s.error;
const sVec = (s, k) => s[k] ?? s[k.replace("_kpa", "")] ?? [];
// How many pressures the samples carry (the rig they were recorded on).
const nPressures = (samples) => samples.reduce((n, s) => Math.max(n, sVec(s, "command_kpa").length, sVec(s, "measured_kpa").length), 0);

// One key per distinct target: trials toward different shapes are not averaged together.
export function targetKey(trial) {
  const t = trial?.target || {};
  if (t.source === "pressure" && Array.isArray(t.pressure_kpa)) return `from ${t.pressure_kpa.map((p) => Number(p).toFixed(1)).join(" / ")} kPa`;
  if (t.source === "named" && t.name) return `named “${t.name}”`;
  const th = t.theta_markers_rad || [];
  return `θ ${th.map((v) => Number(v).toFixed(2)).join(",")}`;
}

const GROUP_COLORS = ["#1f5fbf", "#d9711c", "#2ca02c", "#9467bd", "#8c564b", "#17becf"];

export class HistoryPanel {
  constructor(root, { onView } = {}) {
    this.root = root;
    this.onView = onView;
    this.log = false;
    this.offset = 0;
    this.selected = new Set();
    this.rows = [];
    this.total = null;
    this.detail = null;
    this.detailP = null;
    this.openId = null;
    this.muscles = rigMuscles(null);

    $("#hist-filters", root).addEventListener("submit", (e) => { e.preventDefault(); this.offset = 0; this.load(); });
    this.rigs = new Set();
    for (const sel of ["#hf-status", "#hf-kind", "#hf-group", "#hf-rig"]) {
      $(sel, root).addEventListener("change", () => { this.offset = 0; this.load(); });
    }
    $("#hist-diff", root).addEventListener("click", () => this.diff([...this.selected]));
    // The comparison page (static/compare.html) in a new tab, which inherits this tab's token.
    $("#hist-compare", root)?.addEventListener("click", () => window.open(`/static/compare.html?ids=${[...this.selected].sort((a, b) => a - b).join(",")}`, "_blank"));
    $("#hist-prev", root).addEventListener("click", () => { this.offset = Math.max(0, this.offset - PAGE); this.load(); });
    $("#hist-next", root).addEventListener("click", () => { this.offset += PAGE; this.load(); });
    $("#hist-overlay", root).addEventListener("click", () => this.overlay([...this.selected]));
    const logBox = $("#detail-log", root);
    if (logBox) logBox.addEventListener("change", () => { this.log = logBox.checked; this.redraw(); });
    $("#hist-clear", root)?.addEventListener("click", () => { this.selected.clear(); this.render(); });
    $("#hist-all", root).addEventListener("change", (e) => {
      for (const r of this.rows) { if (e.target.checked) this.selected.add(r.id); else this.selected.delete(r.id); }
      this.render();
    });
  }

  // The live rig's muscles: names and colours for trials recorded with as many pressures.
  setMuscles(muscles) {
    this.muscles = muscles;
  }

  // The rig filter's choices: this server's rig first, then every rig seen in the records.
  addRigs(names, current) {
    if (current) this.currentRig = current;
    let added = false;
    for (const n of names) if (n && !this.rigs.has(n)) { this.rigs.add(n); added = true; }
    if (!added && !current) return;
    const sel = $("#hf-rig", this.root);
    const keep = sel.value;
    sel.innerHTML = '<option value="">all rigs</option>';
    const names2 = [...this.rigs].sort((a, b) => (a === this.currentRig ? -1 : b === this.currentRig ? 1 : a.localeCompare(b)));
    for (const n of names2) {
      const o = document.createElement("option");
      o.value = n;
      o.textContent = n === this.currentRig ? `${n} (this rig)` : n;
      sel.appendChild(o);
    }
    sel.value = keep;
  }

  query() {
    const q = new URLSearchParams({ limit: String(PAGE), offset: String(this.offset) });
    const status = $("#hf-status", this.root).value;
    const text = $("#hf-q", this.root).value.trim();
    const kind = $("#hf-kind", this.root).value;
    const since = $("#hf-since", this.root).value;
    const rig = $("#hf-rig", this.root).value;
    if (rig) q.set("rig", rig);
    if (status) q.set("status", status);
    if (text) q.set("q", text);
    if (kind) q.set("kind", kind);
    if (since) q.set("since", new Date(`${since}T00:00:00`).toISOString());
    return q.toString();
  }

  async load() {
    const msg = $("#hist-msg", this.root);
    try {
      const res = await get(`/api/trials?${this.query()}`);
      this.rows = Array.isArray(res) ? res : res.items || res.trials || [];
      this.total = Array.isArray(res) ? null : res.total ?? null;
      this.addRigs(this.rows.map((r) => r.rig_name));
      msg.textContent = "";
    } catch (e) {
      showError(this.root, e, msg);
      return;
    }
    this.render();
    this.loadGroups();
  }

  // Groups of the whole filtered selection (not just this page), each with its overlay.
  async loadGroups() {
    const by = $("#hf-group", this.root).value;
    const box = $("#hist-groups", this.root);
    box.hidden = !by;
    if (!by) return;
    const q = new URLSearchParams(this.query());
    q.delete("limit"); q.delete("offset"); q.set("by", by);
    let groups;
    try {
      groups = await get(`/api/trials/groups?${q}`);
    } catch (e) {
      showError(this.root, e, $("#hist-msg", this.root));
      return;
    }
    box.innerHTML = `<table><thead><tr><th>${by}</th><th>trials</th><th>converged</th><th>mean t<sub>conv</sub> [s]</th><th>mean final ‖e‖</th><th></th></tr></thead><tbody></tbody></table>`;
    const tbody = box.querySelector("tbody");
    for (const g of groups) {
      const tr = document.createElement("tr");
      tr.innerHTML = `<td class="key"></td><td class="mono">${g.count}</td><td class="mono">${g.converged}</td>
        <td class="mono">${num(g.mean_time_to_converge_s, 2)}</td><td class="mono">${num(g.mean_final_error, 3)}</td>
        <td><a href="#" class="ov">overlay</a></td>`;
      tr.querySelector(".key").textContent = g.key || "(untagged)";
      tr.querySelector(".ov").addEventListener("click", (e) => { e.preventDefault(); this.overlay([...g.trial_ids]); });
      tbody.appendChild(tr);
    }
    if (!groups.length) tbody.innerHTML = `<tr><td colspan="6" class="muted">no trials</td></tr>`;
  }

  // Two trials' settings side by side; the differing rows first and marked.
  async diff(ids) {
    if (ids.length !== 2) return;
    ids.sort((a, b) => a - b);
    let d;
    try {
      d = await get(`/api/trials/diff?a=${ids[0]}&b=${ids[1]}`);
    } catch (e) {
      showError(this.root, e, $("#hist-msg", this.root));
      return;
    }
    this.lastView = "diff";
    this.setDetailP(null);
    if (this.detail) { this.detail.destroy(); this.detail = null; }
    $("#detail-title", this.root).textContent = `Settings of #${d.a} and #${d.b}`;
    $("#detail-info", this.root).textContent = `${d.differing} setting${d.differing === 1 ? "" : "s"} differ`;
    const el = $("#chart-detail", this.root);
    // Arrays with a space after each comma, so a long one wraps inside its cell.
    const show = (v) => (v === null || v === undefined ? "—" : typeof v === "object" ? JSON.stringify(v).replace(/,/g, ", ") : String(v));
    // Per part: what differs first, marked; the identical settings folded under one row that
    // opens them (the rig's ~90 identical parameters buried the one that differed).
    const table = document.createElement("table");
    table.className = "diff-table";
    table.innerHTML = `<thead><tr><th></th><th>setting</th><th></th><th></th></tr></thead>`;
    table.tHead.rows[0].cells[2].textContent = `#${d.a}`;
    table.tHead.rows[0].cells[3].textContent = `#${d.b}`;
    const body = document.createElement("tbody");
    const row = (cells, cls = "") => {
      const tr = document.createElement("tr");
      tr.className = cls;
      for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
      for (const td of [...tr.children].slice(1)) td.classList.add("mono");
      body.appendChild(tr);
      return tr;
    };
    for (const part of ["target", "controller", "rig"]) {
      const rows = d[part] || [];
      const differs = rows.filter((r) => !r.same);
      const same = rows.filter((r) => r.same);
      differs.forEach((r, i) => row([i ? "" : part, r.key, show(r.a), show(r.b)], "differs"));
      if (!same.length) continue;
      const fold = row([differs.length ? "" : part, "", "", ""], "diff-fold");
      fold.dataset.part = part;
      fold.children[1].colSpan = 3;
      fold.children[2].remove();
      fold.children[2].remove();
      const btn = document.createElement("button");
      btn.type = "button";
      btn.className = "btn small";
      const label = (open) => `${open ? "▾" : "▸"} ${same.length} identical setting${same.length === 1 ? "" : "s"}`;
      btn.textContent = label(false);
      fold.children[1].appendChild(btn);
      const hidden = same.map((r) => { const tr = row(["", r.key, show(r.a), show(r.b)], "same"); tr.hidden = true; tr.dataset.part = part; return tr; });
      btn.addEventListener("click", () => {
        const open = hidden[0].hidden;
        for (const tr of hidden) tr.hidden = !open;
        btn.textContent = label(open);
      });
    }
    table.appendChild(body);
    el.innerHTML = "";
    el.appendChild(table);
    this.root.dataset.differing = String(d.differing);
  }

  render() {
    const tbody = $("#hist-table tbody", this.root);
    tbody.innerHTML = "";
    // What is selected is what is ticked here: a trial that left the page (a refresh, a new
    // trial, a filter, another page) leaves the selection too. It held one you could not see
    // ("Overlay 3 selected" beside two ticks, and Diff disabled).
    const shown = new Set(this.rows.map((r) => r.id));
    for (const id of [...this.selected]) if (!shown.has(id)) this.selected.delete(id);
    for (const r of this.rows) {
      const tr = document.createElement("tr");
      tr.dataset.id = r.id;
      tr.dataset.status = r.status;
      if (r.id === this.openId) tr.classList.add("open");
      const fp = Array.isArray(r.final_pressure_kpa) ? r.final_pressure_kpa.map((p) => num(p, 1)).join(" / ") : "—";
      // The links come right after the id: the way into playback never scrolls out of sight.
      tr.innerHTML = `
        <td><input type="checkbox" ${this.selected.has(r.id) ? "checked" : ""} aria-label="select trial ${r.id}"></td>
        <td class="mono">${r.id}</td>
        <td class="links"><a href="#" class="view" title="play the trial back: frames, 3D, plots on one timeline">view</a> · <a href="#" class="csv">CSV</a></td>
        <td class="name"></td>
        <td><span class="badge" data-status="${r.status}">${r.status}</span></td>
        <td class="rig"></td>
        <td class="mono" title="${fmtTime(r.started_at)}">${fmtShortTime(r.started_at)}</td>
        <td class="mono num">${num(r.time_to_converge_s, 2)}</td>
        <td class="mono num">${num(r.final_error, 3)}</td>
        <td class="mono num pressures" title="final pressure per muscle, channel order">${fp}</td>
        <td class="mono num">${r.samples_count ?? "—"}</td>
        <td class="meta"></td>`;
      tr.querySelector(".rig").textContent = r.rig_name || "—";

      const meta = tr.querySelector(".meta");
      if (r.trajectory || r.target?.source === "trajectory") {
        // A tracking trial: how well it followed (no convergence time: it ends by duration).
        const tk = r.tracking || {};
        const t = document.createElement("span");
        t.className = "tracking";
        t.textContent = `follow · RMS ${num(tk.rms_error_after_first_cycle, 3)} · worst ${num(tk.worst_error, 3)} · lag ${num(tk.lag_s, 2)} s`;
        t.title = "RMS ‖e‖ after the first cycle, the worst ‖e‖, and the lag that best aligns measured and target";
        meta.appendChild(t);
        tr.dataset.kind = "tracking";
      }
      for (const tag of r.tags || []) {
        const t = document.createElement("span");
        t.className = "tag";
        t.textContent = tag;
        meta.appendChild(t);
      }
      if (r.note) meta.appendChild(document.createTextNode(r.note));
      meta.title = meta.title || [...(r.tags || []), r.note || ""].filter(Boolean).join(" · ");
      tr.querySelector(".view").addEventListener("click", (e) => {
        e.preventDefault();
        e.stopPropagation();
        if (this.onView) this.onView(r.id);
      });
      const nameCell = tr.querySelector(".name");
      nameCell.textContent = r.name || "";
      // Which controller ran: a named one under the name (its version; its parameters on
      // hover), the paper's QP (the default) only on hover. A table column did not fit.
      const ctlText = controllerText(r.controller);
      nameCell.title = [r.reason ? `reason: ${r.reason}` : "", ctlText].filter(Boolean).join("\n");
      if (r.controller?.name) {
        const ctl = document.createElement("span");
        ctl.className = "ctl";
        ctl.textContent = controllerLabel(r.controller);
        nameCell.appendChild(ctl);
        tr.dataset.controller = r.controller.name;
      }
      tr.querySelector("input").addEventListener("click", (e) => {
        e.stopPropagation();
        if (e.target.checked) this.selected.add(r.id); else this.selected.delete(r.id);
        this.updateButtons();
      });
      tr.querySelector(".csv").addEventListener("click", async (e) => {
        e.preventDefault();
        e.stopPropagation();
        try {
          await download(`/api/trials/${r.id}/samples?format=csv`, `trial-${r.id}.csv`);
        } catch (err) {
          showError(this.root, err, $("#hist-msg", this.root));
        }
      });
      tr.addEventListener("click", () => this.open(r.id));
      tbody.appendChild(tr);
    }
    if (!this.rows.length) {
      tbody.innerHTML = `<tr class="empty"><td colspan="12">no trials${this.offset ? " on this page" : " yet"}</td></tr>`;
    }
    const page = Math.floor(this.offset / PAGE) + 1;
    const pages = this.total !== null ? Math.max(1, Math.ceil(this.total / PAGE)) : null;
    $("#hist-page", this.root).textContent = pages ? `${page} / ${pages}` : String(page);
    $("#hist-prev", this.root).disabled = this.offset === 0;
    $("#hist-next", this.root).disabled = pages ? page >= pages : this.rows.length < PAGE;
    this.updateButtons();
  }

  updateButtons() {
    const n = this.selected.size;
    const clear = $("#hist-clear", this.root);
    if (clear) {
      clear.disabled = n === 0;
      clear.textContent = n ? `Clear selection (${n})` : "Clear selection";
    }
    const all = $("#hist-all", this.root);
    if (all) all.checked = this.rows.length > 0 && this.rows.every((r) => this.selected.has(r.id));
    $("#hist-diff", this.root).disabled = n !== 2;
    const cmp = $("#hist-compare", this.root);
    if (cmp) cmp.disabled = n < 2 || n > 6;
    const b = $("#hist-overlay", this.root);
    b.disabled = n < 2;
    b.textContent = n >= 2 ? `Overlay ${n} selected (mean ± 1σ)` : "Overlay selected (mean ± 1σ)";
  }

  async samples(id) {
    const s = await get(`/api/trials/${id}/samples?format=json`);
    return Array.isArray(s) ? s : s.samples || s.items || [];
  }

  redraw() {
    if (this.lastView === "overlay" && this.lastOverlay) this.overlay(this.lastOverlay);
    else if (this.openId !== null) this.open(this.openId);
  }

  yError() {
    return this.log
      ? { distr: 3, log: 10, range: (u, min, max) => [Math.max(1e-3, (min || 0.01) * 0.8), Math.max(1, (max || 0) * 1.3)] }
      : { range: (u, min, max) => [0, Math.max(0.3, (max || 0) * 1.05)] };
  }

  async open(id) {
    this.lastView = "trial";
    this.openId = id;
    this.render();
    let trial;
    let samples;
    try {
      [trial, samples] = await Promise.all([get(`/api/trials/${id}`), this.samples(id)]);
    } catch (e) {
      showError(this.root, e, $("#hist-msg", this.root));
      return;
    }
    const t0 = samples.length ? sT(samples[0]) : 0;
    const t = samples.map((s) => sT(s) - t0);
    const stop = trial.controller?.stop_error ?? 0.15;
    $("#detail-title", this.root).textContent = `Trial #${trial.id} — ${trial.name || ""}`;
    const tk = trial.tracking;
    $("#detail-info", this.root).textContent =
      `${trial.status}${trial.reason ? ` (${trial.reason})` : ""} · ${samples.length} samples · ` + (tk
        ? `RMS ‖e‖ after the first cycle ${num(tk.rms_error_after_first_cycle, 3)} · worst ${num(tk.worst_error, 3)} · lag ${num(tk.lag_s, 2)} s`
        : `t_conv ${num(trial.time_to_converge_s, 2)} s · final ‖e‖ ${num(trial.final_error, 3)}`);
    const ctlLine = $("#detail-ctl", this.root);
    if (ctlLine) {
      ctlLine.textContent = controllerText(trial.controller);
      ctlLine.dataset.controller = trial.controller?.name || "";
    }
    this.setDetail({
      scales: { x: { time: false }, y: this.yError() },
      axes: axes("t [s]", "‖e‖ [rad]"),
      series: [{ label: "t" }, { label: "‖e‖", stroke: COLORS.error, width: 1.75, value: fmt(3) },
        { label: "stop", stroke: COLORS.stop, dash: [6, 4], width: 1.25, points: { show: false }, value: fmt(3) }],
    }, [t, samples.map(sErr), t.map(() => stop)]);
    const cmd = samples.map((s) => sVec(s, "command_kpa"));
    const meas = samples.map((s) => sVec(s, "measured_kpa"));
    const muscles = musclesFor(nPressures(samples) || this.muscles.length, this.muscles);
    const p = pressureSeries(muscles);
    const data = [t, ...muscles.flatMap((m) => [meas.map((v) => v[m.index] ?? null), cmd.map((v) => v[m.index] ?? null)])];
    this.setDetailP({
      scales: { x: { time: false }, y: { range: (u, min, max) => [0, Math.max(5, (max || 0) * 1.05)] } },
      axes: axes("t [s]", "kPa"),
      series: [{ label: "t" }, ...p.series],
      hooks: p.hooks,
    }, data);
    p.compactLegend(this.detailP);
    $("#chart-detail-p", this.root).dataset.muscles = muscles.map((m) => m.name).join(",");
  }

  // Fig. 6 of the paper: trials grouped by target (different targets are never averaged
  // together); per group each trial's ‖e‖(t) thin, the mean bold with a ±1 std band; the
  // pressures' group means below.
  async overlay(ids) {
    ids.sort((a, b) => a - b);
    this.lastView = "overlay";
    this.lastOverlay = ids;
    let all;
    let trials;
    try {
      [all, trials] = await Promise.all([Promise.all(ids.map((id) => this.samples(id))),
        Promise.all(ids.map((id) => get(`/api/trials/${id}`)))]);
    } catch (e) {
      showError(this.root, e, $("#hist-msg", this.root));
      return;
    }
    const curves = all.map((s, i) => {
      const t0 = s.length ? sT(s[0]) : 0;
      const n = nPressures(s);
      return { id: ids[i], key: targetKey(trials[i]), t: s.map((x) => sT(x) - t0), e: s.map(sErr),
        p: Array.from({ length: n }, (_, k) => s.map((x) => sVec(x, "measured_kpa")[k] ?? null)) };
    }).filter((c) => c.t.length > 1);
    if (!curves.length) return;
    const groups = new Map();
    for (const c of curves) (groups.get(c.key) || groups.set(c.key, []).get(c.key)).push(c);
    const tMax = Math.max(...curves.map((c) => c.t[c.t.length - 1]));
    const dt = Math.max(tMax / 600, 1 / 30);
    const grid = [];
    for (let x = 0; x <= tMax + 1e-9; x += dt) grid.push(x);
    const floor = this.log ? 1e-4 : 0;
    const stats = (rows) => {
      const mean = []; const lo = []; const hi = [];
      grid.forEach((_, k) => {
        const v = rows.map((r) => r[k]).filter((y) => y !== null);
        if (!v.length) { mean.push(null); lo.push(null); hi.push(null); return; }
        const m = v.reduce((a, b) => a + b, 0) / v.length;
        const sd = v.length > 1 ? Math.sqrt(v.reduce((a, b) => a + (b - m) ** 2, 0) / (v.length - 1)) : 0;
        mean.push(m); lo.push(Math.max(floor, m - sd)); hi.push(m + sd);
      });
      return { mean, lo, hi };
    };
    const plain = { show: false };
    const series = [{ label: "t" }];
    const data = [grid];
    const bands = [];
    const pSeries = [{ label: "t" }];
    const pData = [grid];
    const stop = trials[0]?.controller?.stop_error ?? 0.15;
    [...groups.entries()].forEach(([key, cs], g) => {
      const colour = GROUP_COLORS[g % GROUP_COLORS.length];
      const rows = cs.map((c) => grid.map((x) => interp(c.t, c.e, x)));
      rows.forEach((r, i) => { series.push({ label: `#${cs[i].id}`, stroke: `${colour}66`, width: 1, points: plain, value: fmt(3) }); data.push(r); });
      const st = stats(rows);
      series.push({ label: `+1σ ${key}`, stroke: `${colour}55`, width: 0.5, points: plain, value: fmt(3) }); data.push(st.hi);
      series.push({ label: `−1σ ${key}`, stroke: `${colour}55`, width: 0.5, points: plain, value: fmt(3) }); data.push(st.lo);
      bands.push({ series: [data.length - 2, data.length - 1], fill: `${colour}26` });
      series.push({ label: `mean ${key} (n=${cs.length})`, stroke: colour, width: 2.5, points: plain, value: fmt(3) }); data.push(st.mean);
      // Colour is the group here, so each muscle is told by its dash (P1 solid, P2 dashed, …).
      const n = Math.max(...cs.map((c) => c.p.length));
      for (let k = 0; k < n; k++) {
        pSeries.push({ label: `P${k + 1} ${key}`, stroke: colour, width: 1.5, dash: MUSCLE_DASHES[k % MUSCLE_DASHES.length], points: plain, value: fmt(2) });
        pData.push(stats(cs.filter((c) => c.p[k]).map((c) => grid.map((x) => interp(c.t, c.p[k], x)))).mean);
      }
    });
    series.push({ label: "stop", stroke: COLORS.stop, dash: [6, 4], width: 1.25, points: plain, value: fmt(3) });
    data.push(grid.map(() => stop));
    this.openId = null;
    this.render();
    const n = curves.length;
    $("#detail-title", this.root).textContent = `Overlay of ${n} trials, grouped by target (${groups.size} group${groups.size > 1 ? "s" : ""})`;
    $("#detail-info", this.root).textContent = "thin: each trial · bold: group mean · band: ±1 std";
    $("#detail-info", this.root).title = [...groups.keys()].join(" · ");
    this.root.dataset.groups = String(groups.size);
    this.setDetail({ scales: { x: { time: false }, y: this.yError() }, axes: axes("t from trial start [s]", "‖e‖ [rad]"), series, bands }, data);
    this.setDetailP({
      scales: { x: { time: false }, y: { range: (u, min, max) => [0, Math.max(5, (max || 0) * 1.05)] } },
      axes: axes("t from trial start [s]", "measured P, group mean [kPa]"),
      series: pSeries,
    }, pData);
  }

  setDetail(opts, data) {
    if (this.detail) this.detail.destroy();
    const el = $("#chart-detail", this.root);
    el.innerHTML = "";
    this.detail = makeChart(el, { cursor: { drag: { x: true, y: false } }, ...opts }, data);
  }

  setDetailP(opts, data) {
    if (this.detailP) { this.detailP.destroy(); this.detailP = null; }
    const el = $("#chart-detail-p", this.root);
    el.hidden = !opts;
    if (opts) this.detailP = makeChart(el, { cursor: { drag: { x: true, y: false } }, ...opts }, data);
  }
}

function axes(xLabel, yLabel) {
  const a = (label) => ({ label, stroke: COLORS.axis, grid: { stroke: COLORS.grid }, ticks: { stroke: COLORS.grid },
    font: "11px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif", size: 42, labelSize: 16 });
  return [a(xLabel), a(yLabel)];
}

function interp(ts, ys, x) {
  if (!ts.length || x < ts[0] || x > ts[ts.length - 1]) return null;
  let lo = 0;
  let hi = ts.length - 1;
  while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (ts[mid] <= x) lo = mid; else hi = mid; }
  const a = ys[lo];
  const b = ys[hi];
  if (a === null || a === undefined) return b ?? null;
  if (b === null || b === undefined || ts[hi] === ts[lo]) return a;
  return a + ((b - a) * (x - ts[lo])) / (ts[hi] - ts[lo]);
}
