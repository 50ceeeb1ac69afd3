// Small DOM helpers shared by the panels.

import { fieldKeys } from "./api.js";

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

export function clearMessages(root) {
  $$(".field-msg", root).forEach((el) => { el.textContent = ""; el.classList.remove("ok"); });
  $$(".invalid", root).forEach((el) => el.classList.remove("invalid"));
}

// Show an ApiError: each 422 item next to the field its path names, the rest in `general`.
export function showError(rootOrRoots, err, general) {
  const roots = Array.isArray(rootOrRoots) ? rootOrRoots : [rootOrRoots];
  const slotFor = (k) => roots.map((r) => r.querySelector(`.field-msg[data-field="${k}"]`)).find(Boolean);
  const items = typeof err.items === "function" ? err.items() : [];
  const leftovers = [];
  if (!items.length) leftovers.push(err.message || String(err));
  const slots = new Map();
  for (const { path, msg } of items) {
    const key = fieldKeys(path).find((k) => slotFor(k));
    if (!key) { leftovers.push(path ? `${path}: ${msg}` : msg); continue; }
    const where = path !== key && !path.endsWith(`.${key}`) ? ` (${path})` : "";
    const slot = slotFor(key);
    (slots.get(slot) || slots.set(slot, []).get(slot)).push(msg + where);
    const input = slot.closest(".field")?.querySelector("input, select");
    if (input) input.classList.add("invalid");
  }
  for (const [slot, msgs] of slots) slot.textContent = msgs.join("; ");
  if (general && leftovers.length) general.textContent = leftovers.join(" · ");
}

export function showOk(el, text) {
  el.textContent = text;
  el.classList.add("ok");
}

export function num(v, digits = 2) {
  return v === null || v === undefined || !isFinite(v) ? "—" : Number(v).toFixed(digits);
}

// Numbers as typed; what does not parse goes to the server as typed, so its 422 message names it.
export function parseField(raw) {
  const s = String(raw).trim();
  if (s === "") return null;
  const v = Number(s);
  return Number.isFinite(v) ? v : s;
}

export function fmtTime(iso) {
  if (!iso) return "—";
  const d = new Date(typeof iso === "number" ? iso * 1000 : iso);
  if (isNaN(d)) return String(iso);
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
}

// A table's start time: the time alone when it is today, else the date without the year (the
// full time on hover, fmtTime).
export function fmtShortTime(iso) {
  if (!iso) return "—";
  const d = new Date(typeof iso === "number" ? iso * 1000 : iso);
  if (isNaN(d)) return String(iso);
  const p = (n) => String(n).padStart(2, "0");
  const now = new Date();
  const time = `${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
  if (d.toDateString() === now.toDateString()) return time;
  return `${d.getFullYear() === now.getFullYear() ? "" : `${d.getFullYear()}-`}${p(d.getMonth() + 1)}-${p(d.getDate())} ${time.slice(0, 5)}`;
}

export function throttle(fn, ms) {
  let last = 0;
  let timer = null;
  let pending = null;
  return (...args) => {
    pending = args;
    const now = performance.now();
    const run = () => { last = performance.now(); timer = null; fn(...pending); };
    if (now - last >= ms) run();
    else if (!timer) timer = setTimeout(run, ms - (now - last));
  };
}

export function debounce(fn, ms) {
  let timer = null;
  return (...args) => {
    clearTimeout(timer);
    timer = setTimeout(() => fn(...args), ms);
  };
}
