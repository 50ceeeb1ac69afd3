// The experiment queue (/api/queue): what the server runs on its own, item by item. The page
// only edits and steers it; a paused queue (by a fault, an e-stop or the operator) runs again
// only when the operator presses Resume here.

import { del, get, post, put } from "./api.js";
import { controllerLabel, paramsText } from "./controllers.js";
import { $, num, showError, showOk } from "./ui.js";

const KIND_TEXT = {
  trial: (s) => `${s.name} → ${describeTarget(s.target)}${s.controller?.name ? ` · ${controllerLabel(s.controller)}` : ""}`,
  calibration: () => "calibration sweep",
  wait: (s) => `wait ${num(s.seconds, 1)} s`,
  rest: (s) => `rest (still for ${num(s.window_s, 1)} s)`,
};

function describeTarget(t) {
  if (!t) return "live target";
  if (t.from_pressure_kpa) return `${t.from_pressure_kpa.join(" / ")} kPa`;
  if (t.named) return `“${t.named}”`;
  if (t.theta_markers_rad) return "marker angles";
  return "capture";
}

export class QueuePanel {
  constructor(root, { target, controller, onChanged } = {}) {
    this.root = root;
    this.target = target;
    // The Trial panel's controller choice (null: the paper's QP), for "Add target".
    this.controller = controller || (() => null);
    this.onChanged = onChanged || (() => {});
    this.last = null;
    $("#q-start", root).addEventListener("click", () => this.act(() => post("/api/queue/start"), "queue running"));
    $("#q-pause", root).addEventListener("click", () => this.act(() => post("/api/queue/pause", { now: false }), "pausing after the current item"));
    $("#q-pause-now", root).addEventListener("click", () => this.act(() => post("/api/queue/pause", { now: true }), "paused: the trial was stopped and vented"));
    $("#q-clear", root).addEventListener("click", () => this.act(() => del("/api/queue/items?which=queued"), "queued items removed"));
    $("#q-loop", root).addEventListener("change", (e) => this.act(() => put("/api/queue/loop", { loop: e.target.checked })));
    $("#q-add-target", root).addEventListener("click", () => this.addTarget());
    $("#q-add-fig6", root).addEventListener("click", () => this.addFig6());
    $("#q-add-rest", root).addEventListener("click", () => this.act(() => post("/api/queue/items", { items: [{ kind: "rest" }] }), "rest added"));
    $("#q-table tbody", root).addEventListener("click", (e) => this.rowAction(e));
    this.load();
    setInterval(() => this.load(), 2000);
  }

  async act(fn, ok) {
    const msg = $("#q-msg", this.root);
    try {
      const q = await fn();
      if (ok) {
        showOk(msg, ok);
        // Said of the state it left the queue in: once that changes, the state says the rest
        // ("pausing after the current item" stayed beside "paused").
        this.okAt = (q && q.state) || "?";
      }
      if (q && q.items) this.render(q); else this.load();
      this.onChanged();
    } catch (e) {
      showError(this.root, e, msg);
    }
  }

  addTarget() {
    const name = $("#q-name", this.root).value.trim() || "queued trial";
    const timeout = parseFloat($("#q-timeout", this.root).value) || 60;
    const repeat = Math.max(1, Math.min(100, parseInt($("#q-repeat", this.root).value, 10) || 1));
    const target = this.target.form();
    const controller = this.controller();
    // A tracking trial (the Follow tab) ends at its trajectory's duration: no timeout.
    const items = Array.from({ length: repeat }, (_, i) => ({
      kind: "trial",
      trial: { name: repeat > 1 ? `${name} #${i + 1}` : name, target, ...(target.trajectory ? {} : { timeout_s: timeout }), ...(controller ? { controller } : {}) },
    }));
    const campaign = $("#q-campaign", this.root).value.trim() || undefined;
    this.act(() => post("/api/queue/items", { items, campaign }), `${items.length} trial(s) added`);
  }

  // The paper's Fig. 6: targets made at 10, 20 and 30 kPa on muscle 1, five trials each.
  async addFig6() {
    let muscles = 2;
    try { muscles = ((await get("/api/health")).muscles || []).length || 2; } catch { /* keep 2 */ }
    const items = [];
    for (const p of [10, 20, 30]) {
      for (let i = 1; i <= 5; i++) {
        const kpa = Array.from({ length: muscles }, (_, k) => (k === 0 ? p : 0));
        items.push({ kind: "trial", trial: { name: `Fig6 ${p} kPa #${i}`, target: { from_pressure_kpa: kpa }, timeout_s: 60, tags: ["fig6", `${p}kPa`] } });
      }
    }
    this.act(() => post("/api/queue/items", { items, campaign: "fig6" }), "Fig. 6 queued (15 trials)");
  }

  async rowAction(e) {
    const btn = e.target.closest("button[data-act]");
    if (!btn) return;
    const id = btn.dataset.id;
    const act = btn.dataset.act;
    if (act === "up" || act === "down") {
      const pos = Number(btn.dataset.pos) + (act === "up" ? -1 : 1);
      this.act(() => post(`/api/queue/items/${id}/move`, { position: Math.max(0, pos) }));
    } else if (act === "remove") {
      this.act(() => del(`/api/queue/items/${id}`));
    } else if (act === "requeue") {
      this.act(() => post(`/api/queue/items/${id}/requeue`));
    }
  }

  async load() {
    try {
      this.render(await get("/api/queue"));
    } catch (e) {
      $("#q-state", this.root).textContent = e.status === 503 ? "queue not running" : `queue: ${e.message}`;
    }
  }

  render(q) {
    this.last = q;
    if (this.okAt === "?") this.okAt = q.state;
    else if (this.okAt !== undefined && q.state !== this.okAt) {
      const msg = $("#q-msg", this.root);
      msg.textContent = "";
      msg.classList.remove("ok");
      this.okAt = undefined;
    }
    const state = $("#q-state", this.root);
    state.textContent = q.state;
    state.dataset.state = q.state;
    const left = q.time_left_s != null ? ` · ~${num(q.time_left_s / 60, 1)} min left` : "";
    $("#q-progress", this.root).textContent = `${q.done} of ${q.total} ended · ${q.queued} queued${left}`;
    $("#q-reason", this.root).textContent = q.reason || "";
    $("#q-loop", this.root).checked = !!q.loop;
    $("#q-start", this.root).textContent = q.state === "paused" ? "Resume" : "Start";
    const body = $("#q-table tbody", this.root);
    body.replaceChildren(...q.items.map((it) => this.row(it)));
  }

  row(it) {
    const tr = document.createElement("tr");
    tr.dataset.status = it.status;
    const cells = [
      it.position + 1,
      (KIND_TEXT[it.kind] || (() => it.kind))(it.spec),
      it.status + (it.outcome ? ` (${it.outcome})` : ""),
      it.trial_id != null ? `#${it.trial_id}` : "",
      it.message || "",
    ];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.append(td);
    }
    const ctl = it.kind === "trial" ? it.spec?.controller : null;
    if (ctl?.name) {
      tr.dataset.controller = ctl.name;
      tr.children[1].title = `controller ${controllerLabel(ctl)}${ctl.params ? ` (${paramsText(ctl.params)})` : ""}`;
    }
    const td = document.createElement("td");
    const mk = (act, text, title) => {
      const b = document.createElement("button");
      b.className = "btn small";
      b.dataset.act = act;
      b.dataset.id = it.id;
      b.dataset.pos = it.position;
      b.textContent = text;
      b.title = title;
      return b;
    };
    if (it.status === "queued") td.append(mk("up", "↑", "move up"), mk("down", "↓", "move down"), mk("remove", "✕", "remove"));
    else if (it.status !== "running") td.append(mk("requeue", "↻", "queue again"));
    tr.append(td);
    return tr;
  }
}
