// The only module that talks HTTP. Browser sessions are an HttpOnly cookie the page
// never sees; unsafe methods echo the readable CSRF cookie in X-CSRF-Token (double
// submit). Errors arrive as application/problem+json and become ApiError.

export const BASE = "/api/v1";
const UNSAFE = new Set(["POST", "PUT", "PATCH", "DELETE"]);

export class ApiError extends Error {
  constructor(status, problem, fallback) {
    const detail = problem?.detail || problem?.title || fallback || `HTTP ${status}`;
    super(typeof detail === "string" ? detail : JSON.stringify(detail));
    this.status = status;
    this.problem = problem || {};
  }
}

export function csrfToken() {
  for (const part of document.cookie.split(";")) {
    const [rawKey, ...rest] = part.trim().split("=");
    if (/csrf/i.test(rawKey)) return decodeURIComponent(rest.join("="));
  }
  return "";
}

let onUnauthorized = () => {};
export function setUnauthorizedHandler(fn) {
  onUnauthorized = fn;
}

export function qs(params) {
  const usp = new URLSearchParams();
  for (const [k, v] of Object.entries(params || {})) {
    if (v === undefined || v === null || v === "") continue;
    if (Array.isArray(v)) for (const item of v) usp.append(k, String(item));
    else usp.append(k, String(v));
  }
  const s = usp.toString();
  return s ? `?${s}` : "";
}

export async function request(method, path, { json, body, query, signal, headers = {}, raw = false } = {}) {
  const h = { Accept: "application/json, application/problem+json", ...headers };
  if (UNSAFE.has(method)) {
    const token = csrfToken();
    if (token) h["X-CSRF-Token"] = token;
  }
  let payload = body;
  if (json !== undefined) {
    h["Content-Type"] = "application/json";
    payload = JSON.stringify(json);
  }
  const url = path.startsWith("/api") || path.startsWith("http") ? path + qs(query) : `${BASE}${path}${qs(query)}`;
  const res = await fetch(url, { method, headers: h, body: payload, credentials: "same-origin", signal });
  if (raw) return res;
  const type = res.headers.get("content-type") || "";
  const data = res.status === 204 ? null : type.includes("json") ? await res.json().catch(() => null) : await res.text();
  if (!res.ok) {
    if (res.status === 401 && !path.startsWith("/auth/login")) onUnauthorized();
    throw new ApiError(res.status, typeof data === "object" ? data : null, typeof data === "string" ? data.slice(0, 200) : "");
  }
  return data;
}

export const api = {
  get: (path, opts) => request("GET", path, opts),
  post: (path, json, opts = {}) => request("POST", path, { ...opts, json }),
  put: (path, json, opts = {}) => request("PUT", path, { ...opts, json }),
  patch: (path, json, opts = {}) => request("PATCH", path, { ...opts, json }),
  del: (path, opts) => request("DELETE", path, opts),
};

/** A list endpoint may answer a bare array or {items, next_cursor, total}. */
export function page(data) {
  if (Array.isArray(data)) return { items: data, next: null, total: data.length };
  const items = data?.items ?? data?.results ?? data?.data ?? [];
  const next = data?.next_cursor ?? data?.next ?? data?.cursor ?? null;
  const total = data?.total ?? data?.count ?? null;
  return { items, next, total };
}

/** Upload a batch of files with XMLHttpRequest so the browser reports upload progress. */
export function uploadBatch(path, formData, onProgress, signal) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("POST", `${BASE}${path}`);
    xhr.withCredentials = true;
    xhr.setRequestHeader("Accept", "application/json");
    const token = csrfToken();
    if (token) xhr.setRequestHeader("X-CSRF-Token", token);
    xhr.upload.addEventListener("progress", (e) => {
      if (e.lengthComputable) onProgress(e.loaded, e.total);
    });
    xhr.addEventListener("load", () => {
      let data = null;
      try {
        data = JSON.parse(xhr.responseText);
      } catch {
        data = null;
      }
      if (xhr.status >= 200 && xhr.status < 300) resolve(data);
      else reject(new ApiError(xhr.status, data, xhr.statusText));
    });
    xhr.addEventListener("error", () => reject(new ApiError(0, null, "network error: the upload did not reach the server")));
    xhr.addEventListener("abort", () => reject(new ApiError(0, null, "upload cancelled")));
    signal?.addEventListener("abort", () => xhr.abort());
    xhr.send(formData);
  });
}
