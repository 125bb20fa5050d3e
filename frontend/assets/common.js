/**
 * common.js — what every casog page shares (ES module, no dependencies, nothing from a CDN).
 *
 * Exports
 *   API_PREFIX                       "/api/v1"
 *   api(path, opts)                  fetch under /api/v1 with the stored bearer token; parses the answer.
 *                                    opts: {method="GET", json, body, headers, query, as}
 *                                      json   → sent as JSON (Content-Type set)
 *                                      query  → object appended as ?a=1&b=2 (null/undefined/"" skipped)
 *                                      as     → "json" | "text" | "blob" | "response" (default: by Content-Type)
 *                                    Resolves to the parsed body (null for 204). Rejects with an ApiError whose
 *                                    message is the server's readable `error.message` (+ field/file), or a
 *                                    "cannot reach the server" message on a network failure.
 *   ApiError                         Error with .status (0 = network), .code, .field, .file, .path
 *   uploadForm(path, formData, {onProgress, method="POST"})
 *                                    send a multipart form with the token by XMLHttpRequest (fetch reports no
 *                                    upload progress): onProgress(sentBytes, totalBytes) as it goes; resolves to
 *                                    the parsed JSON answer, rejects with an ApiError as api() does
 *   linkToken                        the token of a sign-in link (any page#token=casog_…, as `casog serve` prints
 *                                    it), or null. On load the token is kept for this tab (as setToken(t)) and
 *                                    taken out of the address bar and the history; the fragment never reaches
 *                                    the server, so it is in no access log. A wrong one fails like any token.
 *   linkInvite                       the secret of a person's sign-in link (signin.html#invite=casog_…, from the
 *                                    People page or `casog token create`), taken out of the address bar and the
 *                                    history on load like linkToken; signin.js redeems it (POST /auth/redeem, once)
 *                                    for a browser session token. null without one.
 *   signOutEverywhere()              POST /auth/sign-out-everywhere (every session, link and token of the signed-in
 *                                    person), then signOut()
 *   getToken() / setToken(t, {remember}) / signOut()
 *                                    The token lives in sessionStorage (this tab only, gone when it closes —
 *                                    the default on shared clinical workstations); setToken(t, {remember:true})
 *                                    keeps it in localStorage instead (every tab, until sign-out).
 *                                    signOut() forgets it everywhere (a browser session from a person's sign-in
 *                                    link is revoked on the server too) and goes to the sign-in page.
 *   whoami({force})                  GET /auth/whoami, cached per page: {name, scopes, auth_required, person_id, role, kind}
 *   requireSignIn()                  resolves to whoami; when a token is needed and there is no valid one it
 *                                    redirects to signin.html?next=<this page> (and never resolves)
 *   hasScope(who, scope)             true when `who` carries the scope or admin
 *   renderNav(active)                the top bar with links to every page (active = "episodes", "operators",
 *                                    "datasets", "jobs", "models", "teleop", "demonstrate", "phantoms",
 *                                    "signin"), the signed-in name and a sign-out button; inserted at the top of <body> (or into #nav)
 *   showError(err, {retry}) / clearError()
 *                                    the error banner (role="alert") at the top of <main>: a readable message
 *                                    for an ApiError or any Error/string; a 401 offers a sign-in link
 *   showNotice(msg)                  a short confirmation (role="status") that fades after a few seconds
 *   el(tag, attrs, ...children)      create an element: attrs {class, text, html: never, on: {click: fn},
 *                                    dataset: {...}, style: {...}, props like value/checked/disabled,
 *                                    anything else as an attribute}; children: nodes, strings, arrays, null
 *   clear(node, ...children)         empty a node (and append children)
 *   blobUrl(path, previous)          GET a binary resource with the token (an <img src> cannot send it) →
 *                                    object URL; revokes `previous`
 *   download(path, filename, query) GET a resource with the token and save it as `filename` (a plain link
 *                                    cannot send the token)
 *   param(name) / setParams(obj)     read the page's query string / replace it (history.replaceState)
 *   formValues(form)                 {name: trimmed value} of a form's named fields ("" → omitted)
 *   enterSubmits(form)               Enter in a <select>/checkbox/radio submits the form as in a text field
 *   pageReady()                      marks <html data-ready="true"> once a page has its handlers and first data
 *                                    (tests wait for it before they type)
 *   fmtNum(x, digits=1)  fmtInt(x)  fmtPct(x, digits=0)  fmtMeanStd(mean, std, digits=1)
 *   fmtDate(iso)  fmtDateTime(iso)  fmtHours(h)  fmtAgo(iso)   formatting ("—" for null)
 *   PAGES                            [{key, href, label}] of the nav
 */

export const API_PREFIX = "/api/v1";
const TOKEN_KEY = "casog.token";

export const PAGES = [
  { key: "episodes", href: "episodes.html", label: "Episodes" },
  { key: "operators", href: "operators.html", label: "Operators" },
  { key: "datasets", href: "datasets.html", label: "Datasets" },
  { key: "jobs", href: "jobs.html", label: "Jobs" },
  { key: "models", href: "models.html", label: "Models" },
  { key: "teleop", href: "teleop.html", label: "Teleoperation" },
  { key: "demonstrate", href: "demonstrate.html", label: "Demonstrate" },
  { key: "phantoms", href: "phantoms.html", label: "Phantoms" },
  { key: "people", href: "people.html", label: "People" },
];

// ----------------------------------------------------------------------------- errors and requests
export class ApiError extends Error {
  constructor(message, { status = 0, code = "error", field = null, file = null, path = null } = {}) {
    super(message);
    this.name = "ApiError";
    Object.assign(this, { status, code, field, file, path });
  }
}

function apiUrl(path, query) {
  let url = /^https?:\/\//.test(path) || path.startsWith(API_PREFIX + "/") ? path
    : API_PREFIX + (path.startsWith("/") ? path : "/" + path);
  if (query) {
    const qs = new URLSearchParams();
    for (const [k, v] of Object.entries(query)) {
      if (v === null || v === undefined || v === "") continue;
      qs.append(k, String(v));
    }
    const s = qs.toString();
    if (s) url += (url.includes("?") ? "&" : "?") + s;
  }
  return url;
}

/** The readable sentence for a failed answer: the server's error.message, and where it points. */
async function errorFrom(resp, method, url) {
  let body = null;
  try { body = await resp.json(); } catch { /* not JSON: a proxy page or an empty body */ }
  return errorOf(body, resp, method, url);
}

function errorOf(body, resp, method, url) {
  const e = body && body.error;
  if (e && e.message) {
    const field = e.field ? String(e.field).replace(/^(body|query|path)\./, "") : null; // "body.name" → "name"
    const where = [e.file && `file ${e.file}`, field && `field ${field}`].filter(Boolean).join(", ");
    return new ApiError(where ? `${e.message} (${where})` : e.message,
      { status: resp.status, code: e.code, field: e.field ?? null, file: e.file ?? null, path: url });
  }
  const detail = body && typeof body.detail === "string" ? body.detail : resp.statusText;
  return new ApiError(`${method} ${url} failed: HTTP ${resp.status}${detail ? " " + detail : ""}`,
    { status: resp.status, path: url });
}

export async function api(path, { method = "GET", json, body, headers = {}, query, as, token } = {}) {
  const url = apiUrl(path, query);
  const h = new Headers(headers);
  const t = token === undefined ? getToken() : token;
  if (t) h.set("Authorization", `Bearer ${t}`);
  if (json !== undefined) {
    h.set("Content-Type", "application/json");
    body = JSON.stringify(json);
  }
  let resp;
  try {
    resp = await fetch(url, { method, headers: h, body });
  } catch (err) {
    throw new ApiError(`Cannot reach the server (${method} ${url}): ${err.message || err}. `
      + "Check that casog serve is running and the network is up.", { status: 0, code: "network", path: url });
  }
  if (!resp.ok) throw await errorFrom(resp, method, url);
  if (as === "response") return resp;
  if (resp.status === 204) return null;
  const ctype = resp.headers.get("content-type") || "";
  const kind = as || (ctype.includes("json") ? "json" : ctype.startsWith("text/") ? "text" : "blob");
  try {
    return kind === "json" ? await resp.json() : kind === "text" ? await resp.text() : await resp.blob();
  } catch (err) {
    throw new ApiError(`${method} ${url}: unreadable answer (${err.message})`, { status: resp.status, path: url });
  }
}

export function uploadForm(path, formData, { onProgress, method = "POST" } = {}) {
  const url = apiUrl(path);
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open(method, url);
    const t = getToken();
    if (t) xhr.setRequestHeader("Authorization", `Bearer ${t}`);
    xhr.responseType = "text";
    if (onProgress) xhr.upload.addEventListener("progress", (ev) => onProgress(ev.loaded, ev.lengthComputable ? ev.total : 0));
    xhr.addEventListener("error", () => reject(new ApiError(`Cannot reach the server (${method} ${url}): the upload `
      + "was interrupted. Check that casog serve is running and the network is up.", { status: 0, code: "network", path: url })));
    xhr.addEventListener("abort", () => reject(new ApiError("The upload was cancelled.", { status: 0, code: "abort", path: url })));
    xhr.addEventListener("load", () => {
      let body = null;
      try { body = JSON.parse(xhr.responseText); } catch { /* not JSON */ }
      if (xhr.status >= 200 && xhr.status < 300) resolve(body);
      else reject(errorOf(body, { status: xhr.status, statusText: xhr.statusText }, method, url));
    });
    xhr.send(formData);
  });
}

// ----------------------------------------------------------------------------- token and sign-in
export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY) || localStorage.getItem(TOKEN_KEY) || null;
}

export function setToken(token, { remember = false } = {}) {
  sessionStorage.removeItem(TOKEN_KEY);
  localStorage.removeItem(TOKEN_KEY);
  if (token) (remember ? localStorage : sessionStorage).setItem(TOKEN_KEY, token);
  whoamiCache = null;
}

/** Take a sign-in link's token out of the URL (and the history entry) and keep it for this tab. */
function takeLinkToken() {
  const fragment = new URLSearchParams(location.hash.slice(1));
  const token = fragment.get("token");
  if (!token) return null;
  fragment.delete("token");
  const rest = fragment.toString();
  history.replaceState(history.state, "", location.pathname + location.search + (rest ? "#" + rest : ""));
  setToken(token.trim());
  return token.trim();
}

/** Take a person's sign-in link (#invite=…) out of the URL and the history; signin.js redeems it. */
function takeLinkInvite() {
  const fragment = new URLSearchParams(location.hash.slice(1));
  const secret = fragment.get("invite");
  if (!secret) return null;
  fragment.delete("invite");
  const rest = fragment.toString();
  history.replaceState(history.state, "", location.pathname + location.search + (rest ? "#" + rest : ""));
  return secret.trim();
}

export function signOut() {
  const token = getToken();
  setToken(null);
  // a browser session from a sign-in link ends on the server too (POST /auth/sign-out; an API token stays)
  const done = () => { location.href = "signin.html"; };
  if (!token) return done();
  api("/auth/sign-out", { method: "POST", token }).catch(() => {}).finally(done);
}

export async function signOutEverywhere() {
  await api("/auth/sign-out-everywhere", { method: "POST" });
  signOut();
}

let whoamiCache = null;

export function whoami({ force = false } = {}) {
  if (!whoamiCache || force) {
    whoamiCache = api("/auth/whoami");
    whoamiCache.catch(() => { whoamiCache = null; });
  }
  return whoamiCache;
}

function signInHref() {
  const here = location.pathname.split("/").pop() + location.search + location.hash;
  return "signin.html?next=" + encodeURIComponent(here);
}

export async function requireSignIn() {
  try {
    return await whoami();
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) {
      if (getToken()) setToken(null); // revoked or mistyped: ask again
      location.replace(signInHref());
      return new Promise(() => {}); // the page is leaving
    }
    showError(err);
    throw err;
  }
}

export function hasScope(who, scope) {
  return !!who && (who.scopes.includes(scope) || who.scopes.includes("admin"));
}

// ----------------------------------------------------------------------------- nav and banners
export function renderNav(active) {
  const user = el("span", { class: "nav-user", id: "nav-user" });
  const nav = el("nav", { class: "nav", "aria-label": "casog pages" },
    el("a", { class: "brand", href: "episodes.html" }, "casog"),
    el("ul", {}, PAGES.map((p) => el("li", {},
      el("a", { href: p.href, "aria-current": p.key === active ? "page" : null }, p.label)))),
    user);
  const slot = document.getElementById("nav");
  const header = el("header", { class: "topbar" }, nav);
  if (slot) clear(slot, header); else document.body.prepend(header);
  if (!document.querySelector(".skip-link")) {
    document.body.prepend(el("a", { class: "skip-link", href: "#main" }, "Skip to content"));
  }
  const signInLink = () => el("a", { href: signInHref(), "aria-current": active === "signin" ? "page" : null },
    "Sign in");
  whoami().then((who) => {
    if (getToken()) {
      clear(user, el("span", { class: "who", title: "scopes: " + who.scopes.join(", ") }, who.name),
        el("button", { type: "button", class: "link", on: { click: signOut } }, "Sign out"));
    } else if (who.auth_required) {
      clear(user, signInLink());
    } else {
      clear(user, el("span", { class: "who muted", title: "authentication is off" }, "no sign-in needed"));
    }
  }).catch(() => clear(user, signInLink()));
  return header;
}

function bannerHost() {
  let host = document.getElementById("banners");
  if (!host) {
    host = el("div", { id: "banners", class: "banners" });
    const main = document.querySelector("main") || document.body;
    main.prepend(host);
  }
  return host;
}

export function showError(err, { retry } = {}) {
  const msg = typeof err === "string" ? err : (err && err.message) || String(err);
  if (err && !(typeof err === "string")) console.error(err);
  const host = bannerHost();
  let banner = document.getElementById("error-banner");
  if (!banner) {
    banner = el("div", { id: "error-banner", class: "banner banner-error", role: "alert" });
    host.prepend(banner);
  }
  const parts = [el("strong", {}, "Error: "), el("span", { class: "banner-message" }, msg)];
  const onSignIn = location.pathname.endsWith("/signin.html");
  if (err instanceof ApiError && err.status === 401 && !onSignIn) parts.push(" ", el("a", { href: signInHref() }, "Sign in"));
  if (err instanceof ApiError && err.status === 403) parts.push(el("span", { class: "muted" },
    " — your token lacks the scope for this action."));
  if (retry) parts.push(" ", el("button", { type: "button", class: "link", on: { click: () => { clearError(); retry(); } } },
    "Retry"));
  parts.push(el("button", { type: "button", class: "banner-close", "aria-label": "Dismiss the error",
    on: { click: clearError } }, "×"));
  clear(banner, ...parts);
  return banner;
}

export function clearError() {
  const b = document.getElementById("error-banner");
  if (b) b.remove();
}

export function showNotice(msg) {
  const host = bannerHost();
  let n = document.getElementById("notice-banner");
  if (!n) {
    n = el("div", { id: "notice-banner", class: "banner banner-notice", role: "status" });
    host.append(n);
  }
  n.textContent = msg;
  clearTimeout(n._timer);
  n._timer = setTimeout(() => n.remove(), 5000);
  return n;
}

// ----------------------------------------------------------------------------- DOM helpers
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k === "on") for (const [ev, fn] of Object.entries(v)) node.addEventListener(ev, fn);
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k === "style" && typeof v === "object") Object.assign(node.style, v);
    else if (k in PROPS) node[k] = v;
    else node.setAttribute(k, v === true ? "" : String(v));
  }
  append(node, children);
  return node;
}
const PROPS = { value: 1, checked: 1, disabled: 1, selected: 1, hidden: 1, htmlFor: 1, tabIndex: 1 };

function append(node, children) {
  for (const c of children) {
    if (c === null || c === undefined || c === false) continue;
    if (Array.isArray(c)) append(node, c);
    else node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
}

export function clear(node, ...children) {
  node.replaceChildren();
  append(node, children);
  return node;
}

export async function blobUrl(path, previous) {
  const blob = await api(path, { as: "blob" });
  if (previous && previous.startsWith("blob:")) URL.revokeObjectURL(previous);
  return URL.createObjectURL(blob);
}

export async function download(path, filename, query) {
  const blob = await api(path, { as: "blob", query });
  const a = el("a", { href: URL.createObjectURL(blob), download: filename });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10_000);
}

export function param(name) {
  return new URLSearchParams(location.search).get(name);
}

export function setParams(values) {
  const qs = new URLSearchParams();
  for (const [k, v] of Object.entries(values)) if (v !== null && v !== undefined && v !== "") qs.set(k, v);
  const s = qs.toString();
  history.replaceState(null, "", location.pathname + (s ? "?" + s : ""));
}

export function pageReady() {
  document.documentElement.dataset.ready = "true";
}

/** Enter in a <select> or on a checkbox/radio submits the form too (text fields do so natively). */
export function enterSubmits(form) {
  form.addEventListener("keydown", (ev) => {
    const t = ev.target;
    if (ev.key !== "Enter" || ev.isComposing) return;
    if (t.tagName === "SELECT" || (t.tagName === "INPUT" && (t.type === "checkbox" || t.type === "radio"))) {
      ev.preventDefault();
      form.requestSubmit();
    }
  });
  return form;
}

export function formValues(form) {
  const out = {};
  for (const [k, v] of new FormData(form).entries()) {
    const s = typeof v === "string" ? v.trim() : v;
    if (s !== "") out[k] = s;
  }
  return out;
}

// ----------------------------------------------------------------------------- formatting
const DASH = "—";
const finite = (x) => typeof x === "number" && Number.isFinite(x);

export const fmtNum = (x, digits = 1) => (finite(x) ? x.toFixed(digits) : DASH);
export const fmtInt = (x) => (finite(x) ? Math.round(x).toLocaleString("en-US") : DASH);
export const fmtPct = (x, digits = 0) => (finite(x) ? `${(100 * x).toFixed(digits)} %` : DASH);
export const fmtMeanStd = (m, s, digits = 1) =>
  (finite(m) ? (finite(s) ? `${m.toFixed(digits)} ± ${s.toFixed(digits)}` : m.toFixed(digits)) : DASH);

export function fmtDate(iso) {
  if (!iso) return DASH;
  return String(iso).slice(0, 10);
}

export function fmtDateTime(iso) {
  if (!iso) return DASH;
  const d = new Date(/[zZ+]|[-+]\d\d:\d\d$/.test(iso) ? iso : iso + "Z"); // the API's times are UTC
  if (Number.isNaN(d.getTime())) return String(iso);
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}`;
}

export function fmtHours(h) {
  if (!finite(h)) return DASH;
  if (h < 1 / 60) return `${Math.round(h * 3600)} s`;
  if (h < 1) return `${(h * 60).toFixed(1)} min`;
  return `${h.toFixed(2)} h`;
}

export function fmtAgo(iso) {
  if (!iso) return DASH;
  const d = new Date(/[zZ+]|[-+]\d\d:\d\d$/.test(iso) ? iso : iso + "Z");
  const s = Math.round((Date.now() - d.getTime()) / 1000);
  if (!Number.isFinite(s)) return String(iso);
  if (s < 60) return `${Math.max(s, 0)} s ago`;
  if (s < 3600) return `${Math.round(s / 60)} min ago`;
  return fmtDateTime(iso);
}

// Last, so that everything it uses is defined: a page's own module runs after this one.
export const linkToken = takeLinkToken();
export const linkInvite = takeLinkInvite();
