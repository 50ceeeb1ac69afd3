// Small DOM helpers shared by the panels.

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

export function clearMessages(root) {
  $$(".field-msg", root).forEach((el) => { el.textContent = ""; el.classList.remove("ok"); });
  $$(".invalid", root).forEach((el) => el.classList.remove("invalid"));
}

// Show an ApiError: 422 items next to the field their loc names, anything else in `general`.
export function showError(root, err, general) {
  const byField = typeof err.fieldErrors === "function" ? err.fieldErrors() : {};
  const leftovers = [];
  const keys = Object.keys(byField);
  if (!keys.length) leftovers.push(err.message || String(err));
  for (const key of keys) {
    const el = root.querySelector(`.field-msg[data-field="${key}"]`);
    if (el) {
      el.textContent = byField[key].join("; ");
      const input = root.querySelector(`[name="${key}"]`);
      if (input) input.classList.add("invalid");
    } else {
      leftovers.push(`${key}: ${byField[key].join("; ")}`);
    }
  }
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
