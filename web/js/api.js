// The one way the page talks to the server: the public /v1 API with the token kept in this
// tab's session storage, sent as a bearer header (never in a URL or a cookie). Errors come
// back as RFC 9457 problem documents and are thrown as ApiError with their plain words.

const TOKEN_KEY = "flyscan.token";

export function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function setToken(value) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
}

/** A failed request: `status`, the problem's `code`, `detail` and per-item `errors`. */
export class ApiError extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.code = problem.code || "";
    this.errors = problem.errors || [];
    this.problem = problem;
  }

  /** The detail and each item's problem, as lines a person reads. */
  lines() {
    return [this.message, ...this.errors.map((e) => (e.path ? `${e.path}: ${e.message}` : e.message))];
  }
}

/** Headers of an authenticated request. */
export function authHeaders(extra = {}) {
  const headers = { ...extra };
  const t = token();
  if (t) headers.Authorization = `Bearer ${t}`;
  return headers;
}

/** A raw authenticated fetch of an API path; throws ApiError on an error status. */
export async function request(path, { method = "GET", body, headers = {}, signal } = {}) {
  const init = { method, headers: authHeaders(headers), signal, cache: "no-store" };
  if (body !== undefined) {
    init.body = JSON.stringify(body);
    init.headers["Content-Type"] = "application/json";
  }
  const response = await fetch(path, init);
  if (!response.ok) {
    let problem = { title: response.statusText };
    try {
      problem = await response.json();
    } catch {
      // Not a problem document: keep the status text.
    }
    throw new ApiError(response.status, problem);
  }
  return response;
}

/** GET/POST an API path and read the JSON answer. */
export async function json(path, options) {
  const response = await request(path, options);
  return response.status === 204 ? null : response.json();
}

/** Downloads an artifact (or any API file) through fetch with the bearer header, as a Blob. */
export async function blob(path) {
  const response = await request(path);
  return response.blob();
}

/** The path of a job's artifact (names with `/` are URL-encoded as one segment). */
export function artifactPath(jobId, name) {
  return `/v1/jobs/${jobId}/artifacts/${encodeURIComponent(name)}`;
}
