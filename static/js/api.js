// REST access: the token from the URL (kept in sessionStorage), Bearer auth, FastAPI error decoding.

const TOKEN_KEY = "softarm.token";

export function initToken() {
  const url = new URL(window.location.href);
  const fromUrl = url.searchParams.get("token");
  if (fromUrl) {
    sessionStorage.setItem(TOKEN_KEY, fromUrl);
    // Keep the token out of the address bar, screenshots and browser history.
    url.searchParams.delete("token");
    window.history.replaceState(null, "", url.pathname + url.search + url.hash);
  }
  return getToken();
}

export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(token) {
  sessionStorage.setItem(TOKEN_KEY, token);
}

export class ApiError extends Error {
  constructor(status, detail) {
    super(ApiError.describe(status, detail));
    this.status = status;
    this.detail = detail;
  }

  // FastAPI: {"detail": "text"} or, for 422, {"detail": [{loc, msg, type}, ...]}.
  static describe(status, detail) {
    if (Array.isArray(detail)) return detail.map((d) => d.msg || JSON.stringify(d)).join("; ");
    if (typeof detail === "string") return detail;
    if (detail && typeof detail === "object") return detail.msg || detail.message || JSON.stringify(detail);
    return `HTTP ${status}`;
  }

  // Map each 422 item to the field it names: loc is ["body", "field", ...] or ["query", "field"].
  fieldErrors() {
    const out = {};
    if (!Array.isArray(this.detail)) return out;
    for (const d of this.detail) {
      const loc = (d.loc || []).filter((p) => p !== "body" && p !== "query" && typeof p === "string");
      const key = loc.length ? loc[0] : "_";
      const msg = d.msg || "invalid";
      // A nested loc like ["target", "from_pressure_kpa", 0] reads better with its path and index.
      const where = (d.loc || []).slice(1).join(".");
      (out[key] = out[key] || []).push(loc.length > 1 || typeof (d.loc || [])[2] === "number" ? `${msg} (${where})` : msg);
    }
    return out;
  }
}

export async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  const token = getToken();
  if (token) headers.Authorization = `Bearer ${token}`;
  const init = { method, headers };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let res;
  try {
    res = await fetch(path, init);
  } catch (e) {
    throw new ApiError(0, "server unreachable");
  }
  const text = await res.text();
  let data = null;
  if (text) {
    try { data = JSON.parse(text); } catch { data = text; }
  }
  if (!res.ok) throw new ApiError(res.status, data && data.detail !== undefined ? data.detail : data || res.statusText);
  return data;
}

export const get = (p) => api("GET", p);
export const put = (p, b) => api("PUT", p, b);
export const post = (p, b) => api("POST", p, b);

// A download that needs the Authorization header: fetch, then hand the blob to an <a download>.
export async function download(path, filename) {
  const res = await fetch(path, { headers: { Authorization: `Bearer ${getToken()}` } });
  if (!res.ok) {
    let detail = res.statusText;
    try { detail = (await res.json()).detail; } catch { /* not JSON */ }
    throw new ApiError(res.status, detail);
  }
  const blob = await res.blob();
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = filename;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}
