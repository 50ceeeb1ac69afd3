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
  constructor(status, detail, body) {
    super(ApiError.describe(status, detail));
    this.status = status;
    this.detail = detail;
    this.body = body;
  }

  // FastAPI: {"detail": "text"} or {"detail": [{loc, msg}, ...]}; this server's 422 adds
  // {"errors": [{field, message}]} and words its detail "field: message; field: message".
  static describe(status, detail) {
    if (Array.isArray(detail)) return detail.map((d) => d.msg || JSON.stringify(d)).join("; ");
    if (typeof detail === "string") return detail;
    if (detail && typeof detail === "object") return detail.msg || detail.message || JSON.stringify(detail);
    return `HTTP ${status}`;
  }

  // [{path: "target.from_pressure_kpa[0]", msg}], whichever of the three shapes came back.
  items() {
    const body = this.body && typeof this.body === "object" ? this.body : {};
    if (Array.isArray(body.errors)) return body.errors.map((e) => ({ path: String(e.field ?? ""), msg: e.message ?? e.msg ?? "" }));
    if (Array.isArray(this.detail)) {
      return this.detail.map((d) => ({
        path: (d.loc || []).filter((p) => p !== "body" && p !== "query" && p !== "path")
          .map((p, i) => (typeof p === "number" ? `[${p}]` : i ? `.${p}` : p)).join(""),
        msg: d.msg || "invalid",
      }));
    }
    if (this.status === 422 && typeof this.detail === "string") {
      return this.detail.split("; ").map((part) => {
        const m = /^([A-Za-z_][\w.[\]]*): (.*)$/s.exec(part);
        return m ? { path: m[1], msg: m[2] } : { path: "", msg: part };
      });
    }
    return [];
  }
}

// "target.from_pressure_kpa[0]" -> the keys a page may have a message slot for, most specific first.
export function fieldKeys(path) {
  const keys = [path];
  const noIndex = path.replace(/\[\d+\]/g, "");
  keys.push(noIndex);
  const parts = noIndex.split(".").filter(Boolean);
  for (let i = parts.length - 1; i >= 0; i--) keys.push(parts[i]);
  return [...new Set(keys.filter(Boolean))];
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
  if (!res.ok) throw new ApiError(res.status, data && data.detail !== undefined ? data.detail : data || res.statusText, data);
  return data;
}

export const get = (p) => api("GET", p);
export const put = (p, b) => api("PUT", p, b);
export const post = (p, b) => api("POST", p, b);
export const patch = (p, b) => api("PATCH", p, b);
export const del = (p) => api("DELETE", p);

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
