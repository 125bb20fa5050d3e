// episodes.html: sessions and a filtered, sorted, paged episode list (GET /sessions, GET /episodes): the
// server filters, sorts (id, steps, reward, backward steps, flags, mean |TD error| of a model, disagreement of
// a model's greedy actions with the recorded ones) and pages.
import {
  api, clear, el, fmtDate, fmtInt, fmtNum, fmtPct, formValues, param, renderNav, requireSignIn, setParams, showError, clearError,
  enterSubmits, hasScope, showNotice, uploadForm,
  pageReady,
} from "./common.js";

renderNav("episodes");
const who = await requireSignIn();

const FILTERS = ["operator", "outcome", "phantom", "date_from", "date_to", "flag", "label", "flagged", "kind",
  "session_id", "sort", "order", "td_model_id"];
const DEFAULTS = { sort: "id", order: "asc" }; // left out of the address
const SORT_NAMES = { id: "episode #", length: "steps", episode_reward: "episode reward", backward_steps: "backward steps",
  flags: "number of flags", td_error: "mean |TD error|", disagreement: "disagreement with the model" };
const NEEDS_MODEL = { td_error: "choose the model whose TD errors to sort by",
  disagreement: "choose the model whose disagreement to sort by" };
const form = document.getElementById("filters");
enterSubmits(form);
const state = { offset: Number(param("offset")) || 0, limit: Number(param("limit")) || 20 };
let operators = new Map(); // id -> anon_id
let sessions = [];

function current() {
  const v = formValues(form);
  const f = {};
  for (const k of FILTERS) if (v[k] !== undefined && v[k] !== DEFAULTS[k]) f[k] = v[k];
  return f;
}

function fillForm() {
  for (const k of FILTERS) {
    const input = form.elements[k];
    const v = param(k);
    if (!input || v === null) continue;
    if (input.type === "checkbox") input.checked = v === "true";
    else input.value = v;
  }
  form.elements.limit.value = String(state.limit);
}

function checkSort() { // sorting by TD error or disagreement needs a model: say so before asking the server
  const why = NEEDS_MODEL[form.elements.sort.value];
  form.elements.td_model_id.setCustomValidity(why && !form.elements.td_model_id.value ? why : "");
}

function renderSortHeaders() {
  const sort = form.elements.sort.value, order = form.elements.order.value;
  document.querySelectorAll("#episodes th[data-sort]").forEach((th) => {
    const key = th.dataset.sort;
    const on = key === sort;
    if (on) th.setAttribute("aria-sort", order === "desc" ? "descending" : "ascending");
    else th.removeAttribute("aria-sort");
    if (!th.querySelector("button")) {
      const text = th.textContent;
      clear(th, el("button", { type: "button", class: "link sort", on: { click: () => sortBy(key) } }, text,
        el("span", { class: "sort-mark", "aria-hidden": "true" })));
    }
    const btn = th.querySelector("button");
    btn.title = on ? `sorted by ${SORT_NAMES[key]}, ${order === "desc" ? "descending" : "ascending"}: click to reverse`
      : `sort by ${SORT_NAMES[key]}`;
    btn.querySelector(".sort-mark").textContent = on ? (order === "desc" ? " ▼" : " ▲") : "";
  });
}

function sortBy(key) {
  const same = form.elements.sort.value === key;
  form.elements.sort.value = key;
  form.elements.order.value = same ? (form.elements.order.value === "asc" ? "desc" : "asc")
    : key === "id" ? "asc" : "desc"; // a new column starts with its largest: what triage looks at first
  if (key in NEEDS_MODEL && !form.elements.td_model_id.value && form.elements.td_model_id.options.length > 1) {
    form.elements.td_model_id.selectedIndex = form.elements.td_model_id.options.length - 1; // the newest model
  }
  checkSort();
  if (!form.reportValidity()) return;
  state.offset = 0;
  refresh();
}

async function loadChoices() {
  const [ops, phantoms, models] = await Promise.all([api("/operators"), api("/phantoms"),
    api("/models").catch(() => [])]); // the list works without models
  const mSel = form.elements.td_model_id;
  for (const m of models) mSel.append(el("option", { value: m.id }, `${m.name}:v${m.version}`));
  operators = new Map(ops.map((o) => [o.id, o.anon_id]));
  const opSel = form.elements.operator;
  for (const o of ops) opSel.append(el("option", { value: o.anon_id }, o.display_name ? `${o.anon_id} (${o.display_name})` : o.anon_id));
  const phSel = form.elements.phantom;
  for (const p of phantoms) phSel.append(el("option", { value: p.id }, p.id));
}

function sessionMatches(s, f) {
  if (f.operator && s.operator.anon_id !== f.operator) return false;
  if (f.phantom && s.phantom_id !== f.phantom) return false;
  if (f.kind && f.kind !== "all" && s.kind !== f.kind) return false;
  if (f.date_from && s.date < f.date_from) return false;
  if (f.date_to && s.date > f.date_to) return false;
  return true;
}

// Filters on what an episode is, not on its session: a session is listed when one of its episodes matches
// them, which only the server knows (it applies them to the episode list).
const EPISODE_FILTERS = ["outcome", "flag", "label", "flagged"];
const PAGE_MAX = 1000; // the API's largest page

/** session id -> how many of its episodes match the episode filters of `f`; null when none is set. */
async function matchingPerSession(f) {
  if (!EPISODE_FILTERS.some((k) => f[k] !== undefined)) return null;
  const query = Object.fromEntries(Object.entries(f).filter(([k]) => !["session_id", "sort", "order", "td_model_id"].includes(k)));
  const counts = new Map();
  for (let offset = 0; ; offset += PAGE_MAX) {
    const page = await api("/episodes", { query: { ...query, limit: PAGE_MAX, offset } });
    for (const e of page.items) counts.set(e.session_id, (counts.get(e.session_id) ?? 0) + 1);
    if (!page.items.length || offset + page.items.length >= page.total) return counts;
  }
}

let sessionsSeq = 0;
async function renderSessions() {
  const f = current();
  const seq = ++sessionsSeq;
  const matching = await matchingPerSession(f);
  if (seq !== sessionsSeq) return; // a newer filter is being shown
  const body = document.querySelector("#sessions tbody");
  const shown = sessions.filter((s) => sessionMatches(s, f) && (!matching || matching.has(s.id)));
  clear(body, shown.length ? shown.map((s) => {
    const on = String(s.id) === f.session_id;
    const n = s.episode_ids.length;
    return el("tr", { class: on ? "selected" : null, dataset: { sessionId: s.id },
      title: s.uploaded_by ? `uploaded by ${s.uploaded_by}` : null },
      el("td", {}, el("button", { type: "button", class: "link", "aria-pressed": on ? "true" : "false",
        title: on ? "Show all sessions again" : `Show only the episodes of session ${s.id}`,
        on: { click: () => pickSession(on ? "" : String(s.id)) } }, `#${s.id}`)),
      el("td", {}, s.operator.anon_id),
      el("td", {}, s.phantom_id),
      el("td", { class: "nowrap" }, fmtDate(s.date)),
      matching ? el("td", { class: "num nowrap", title: `${matching.get(s.id)} of the session's ${n} episodes match the filters` },
        `${matching.get(s.id)} / ${n}`) : el("td", { class: "num" }, n));
  }) : el("tr", {}, el("td", { colspan: 5, class: "empty-state" }, "No sessions match.")));
  const label = document.getElementById("session-filter");
  clear(label, f.session_id ? ["Only session ", f.session_id, " — ",
    el("button", { type: "button", class: "link", on: { click: () => pickSession("") } }, "show all sessions")] : []);
}

function pickSession(id) {
  form.elements.session_id.value = id;
  state.offset = 0;
  refresh();
}

async function loadEpisodes() {
  const f = current();
  const page = await api("/episodes", { query: { ...f, limit: state.limit, offset: state.offset } });
  if (page.items.length === 0 && page.total > 0 && state.offset > 0) { // the filter shrank below this page
    state.offset = 0;
    return loadEpisodes();
  }
  const body = document.querySelector("#episodes tbody");
  clear(body, page.items.length ? page.items.map((e) => el("tr", { dataset: { episodeId: e.id, operator: operators.get(e.operator_id) ?? "" } },
    el("td", {}, el("a", { href: `episode.html?id=${e.id}` }, e.id)),
    el("td", {}, el("a", { href: `episode.html?id=${e.id}`, ...shortName(e.name) })),
    el("td", { class: "operator" }, operators.get(e.operator_id) ?? `#${e.operator_id}`),
    el("td", {}, e.phantom_id),
    el("td", { class: "nowrap" }, fmtDate(e.date)),
    el("td", {}, el("span", { class: `pill ${e.outcome}` }, e.outcome)),
    el("td", { class: "num" }, fmtInt(e.length)),
    el("td", { class: "num" }, fmtNum(e.episode_reward, 1)),
    el("td", { class: "num" }, fmtInt(e.backward_steps)),
    el("td", { class: "num" }, `${e.high_speed_rotations} / ${e.low_speed_rotations}`),
    el("td", { class: "num td" }, fmtNum(e.mean_abs_td_error, 3)),
    el("td", { class: "num td agree" }, fmtPct(e.agreement)),
    el("td", { class: "flags" }, e.flags.map((fl) => el("span", { class: "flag" }, fl)),
      [...new Set(e.spans.map((sp) => sp.label))].map((l) =>
        el("span", { class: "flag span-label", title: `span: ${spanTitle(e, l)}` }, l))),
  )) : el("tr", {}, el("td", { colspan: 13, class: "empty-state" }, "No episodes match these filters.")));

  const total = document.getElementById("episode-total");
  total.dataset.total = String(page.total);
  total.textContent = `— ${page.total} ${page.total === 1 ? "episode matches" : "episodes match"}`;
  const from = page.total ? page.offset + 1 : 0, to = page.offset + page.items.length;
  document.getElementById("page-label").textContent = `${from}–${to} of ${page.total}`;
  document.getElementById("prev").disabled = page.offset <= 0;
  document.getElementById("next").disabled = to >= page.total;
  document.getElementById("episode-summary").textContent = `${page.total} episode${page.total === 1 ? "" : "s"}`;
  for (const [listId, values] of [["known-flags", page.items.flatMap((e) => e.flags)],
    ["known-labels", page.items.flatMap((e) => e.spans.map((sp) => sp.label))]]) {
    const dl = document.getElementById(listId);
    const known = new Set(values);
    for (const o of dl.options) known.add(o.value);
    clear(dl, [...known].sort().map((v) => el("option", { value: v })));
  }
  renderSortHeaders();
  // the |TD| column only while a model is chosen: the table is wide enough without an empty one
  document.getElementById("episodes").classList.toggle("no-td", !form.elements.td_model_id.value);
}

// An autonomous delivery is named after its policy session ("policy-<UUID>"): 43 characters that wrap to
// five lines in a narrow column. Its first 8 hex digits tell the deliveries of a page apart.
const UUID_TAIL = /([0-9a-f]{8})-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$/i;

/** The link attributes for an episode name: a UUID tail shortened (one line), the whole name in the title. */
function shortName(name) {
  const m = UUID_TAIL.exec(name);
  if (!m) return { text: name };
  return { text: `${name.slice(0, m.index)}${m[1]}…`, title: name, class: "nowrap", "aria-label": name };
}

function spanTitle(e, label) {
  return e.spans.filter((sp) => sp.label === label).map((sp) => `${sp.t_start}–${sp.t_end}`).join(", ");
}

async function refresh() {
  clearError();
  setParams({ ...current(), limit: state.limit === 20 ? null : state.limit, offset: state.offset || null });
  try {
    await Promise.all([renderSessions(), loadEpisodes()]);
  } catch (err) {
    showError(err, { retry: refresh });
  }
}

form.elements.sort.addEventListener("change", checkSort);
form.elements.td_model_id.addEventListener("change", checkSort);
form.addEventListener("submit", (ev) => {
  ev.preventDefault();
  checkSort();
  if (!form.reportValidity()) return;
  state.limit = Number(form.elements.limit.value) || 20;
  state.offset = 0;
  refresh();
});
form.addEventListener("reset", () => {
  setTimeout(() => { // after the browser has reset the fields
    form.elements.session_id.value = "";
    form.elements.kind.value = "demonstration";
    checkSort();
    state.offset = 0;
    state.limit = 20;
    refresh();
  });
});
document.getElementById("prev").addEventListener("click", () => { state.offset = Math.max(0, state.offset - state.limit); refresh(); });
document.getElementById("next").addEventListener("click", () => { state.offset += state.limit; refresh(); });

// ----------------------------------------------------------------------------- upload a session (POST /sessions)
const upload = document.getElementById("upload");
const MB = 1024 * 1024;
if (!hasScope(who, "upload")) upload.classList.add("hidden");

/** The form POST /sessions takes: the .npz files as `files`, or one .zip as `archive`; refused here when it
 * cannot be right (the server checks everything again: sizes, contents, one operator and phantom). */
function uploadBody() {
  const files = [...upload.elements.files.files];
  if (!files.length) throw new Error("Choose the session's .npz files, or one .zip of them.");
  const zips = files.filter((f) => /\.zip$/i.test(f.name));
  const other = files.filter((f) => !/\.(zip|npz)$/i.test(f.name));
  if (other.length) throw new Error(`${other.map((f) => f.name).join(", ")}: not an .npz episode or a .zip of them.`);
  if (zips.length && files.length > 1) throw new Error("Upload one .zip on its own, or .npz files without a .zip.");
  const meta = {};
  for (const k of ["robot", "device", "notes"]) {
    const v = upload.elements[k].value.trim();
    if (v) meta[k] = v;
  }
  const body = new FormData();
  body.append("metadata", JSON.stringify(meta));
  for (const f of files) body.append(zips.length ? "archive" : "files", f, f.name);
  return { body, files, bytes: files.reduce((n, f) => n + f.size, 0) };
}

upload.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const bar = document.getElementById("upload-progress");
  const status = document.getElementById("upload-status");
  const button = document.getElementById("upload-submit");
  let sent;
  try {
    sent = uploadBody();
  } catch (err) {
    status.textContent = "";
    showError(err);
    upload.elements.files.focus();
    return;
  }
  button.disabled = true;
  bar.classList.remove("hidden");
  bar.max = 1;
  bar.value = 0;
  status.textContent = `Uploading ${sent.files.length} file${sent.files.length === 1 ? "" : "s"} (${(sent.bytes / MB).toFixed(1)} MB)…`;
  try {
    const out = await uploadForm("/sessions", sent.body, { onProgress: (done, total) => {
      bar.max = total || sent.bytes || 1;
      bar.value = done;
      if (total && done >= total) status.textContent = "Uploaded; the server is checking and storing the episodes…";
    } });
    bar.value = bar.max;
    const what = `session ${out.id}: ${out.episode_ids.length} episode${out.episode_ids.length === 1 ? "" : "s"} `
      + `of ${out.operator.anon_id} at ${out.phantom_id}`;
    status.textContent = out.created ? `Stored ${what}.` : `Already stored: ${what} (nothing new).`;
    status.dataset.session = out.id;
    showNotice(status.textContent);
    upload.reset();
    // the new session, and its operator if it is a new one (their name in the lists and the filter)
    const [all, ops] = await Promise.all([api("/sessions", { query: { limit: 1000 } }), api("/operators")]);
    sessions = all;
    const opSel = form.elements.operator;
    for (const o of ops) {
      if (!operators.has(o.id)) opSel.append(el("option", { value: o.anon_id }, o.anon_id));
      operators.set(o.id, o.anon_id);
    }
    await refresh();
  } catch (err) {
    bar.classList.add("hidden");
    status.textContent = "Nothing was stored.";
    showError(err);
  } finally {
    button.disabled = false;
  }
});

try {
  await loadChoices();
  fillForm();
  sessions = await api("/sessions", { query: { limit: 1000 } });
} catch (err) {
  showError(err);
}
refresh().finally(pageReady);
