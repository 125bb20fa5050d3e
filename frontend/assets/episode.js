// episode.html?id=N: frame scrubber, per-step charts (action, reward, torque, TD error), flags and notes,
// spans (drag across a chart to select steps, label them; shaded on the charts), the link into the
// replay viewer, and model vs human: a chosen model's greedy action and π at each step beside the recorded
// action, its agreement, the steps where they differ marked on the charts (stored by the worker with the
// TD errors); for an autonomous delivery, what the endpoint served and its safety events.
import {
  api, blobUrl, clear, clearError, el, fmtDate, fmtInt, fmtNum, param, renderNav, requireSignIn, setParams,
  showError, showNotice, fmtPct,
  pageReady,
} from "./common.js";
import { lineChart, PALETTE } from "./chart.js";

renderNav("episodes");
await requireSignIn();

const id = Number(param("id"));
const $ = (sel) => document.querySelector(sel);
const img = $("#frame"), range = $("#scrubber"), label = $("#step-label");
const frames = new Map(); // "view:t" -> object URL (frames never change)
let episode = null, t = 0, layer = "frame", maskUrl = null, charts = {}, playing = null, wanted = 0;
let selection = null; // [t_start, t_end] chosen for a new span, shaded until it is saved or cleared
let tdModelCount = 0, hintTimer = null; // models with TD errors for this episode; the TD hint's next look
let policy = null, policyByT = new Map(); // the chosen model's π and greedy actions (GET /episodes/{id}/policy)
let served, servedByT = new Map(); // an autonomous delivery's served steps (undefined: not asked yet; null: none)
const DISAGREE = "#b3261e", SAFETY = "#c2571a";

if (!Number.isInteger(id) || id < 1) {
  showError("No episode chosen: open this page as episode.html?id=N (from the episode list).");
  throw new Error("no id");
}

// ----------------------------------------------------------------------------- frames
async function frameUrl(tt, view = layer === "camera" ? "camera" : "masks") {
  const key = `${view}:${tt}`;
  if (!frames.has(key)) frames.set(key, blobUrl(`/episodes/${id}/frames/${tt}.png?view=${view}`));
  try {
    return await frames.get(key);
  } catch (err) {
    frames.delete(key);
    throw err;
  }
}

async function showFrame() {
  const tt = t;
  wanted = tt;
  try {
    if (layer === "mask") {
      if (!maskUrl) maskUrl = blobUrl(`/phantoms/${encodeURIComponent(episode.phantom_id)}/mask.png`);
      img.src = await maskUrl;
      img.alt = `vessel mask of phantom ${episode.phantom_id}`;
      img.dataset.t = "mask";
      return;
    }
    const url = await frameUrl(tt);
    if (wanted !== tt) return; // the scrubber moved on meanwhile
    img.src = url;
    img.alt = layer === "camera" ? `camera view at step ${tt} (drawn from the masks)`
      : `observation o_${tt}: vessel grey, guidewire white, tip red`;
    img.dataset.t = String(tt);
    img.dataset.view = layer === "camera" ? "camera" : "masks";
    for (const n of [tt + 1, tt + 2, tt - 1]) if (n >= 0 && n <= episode.length) frameUrl(n).catch(() => {});
  } catch (err) {
    showError(err);
  }
}

function seek(next) {
  if (!episode) return;
  t = Math.max(0, Math.min(episode.length, Math.round(next)));
  range.value = String(t);
  label.textContent = `t = ${t} of ${episode.length}`;
  label.dataset.t = String(t);
  for (const c of Object.values(charts)) c.setMarker(t);
  renderStep();
  showFrame();
}

function renderStep() {
  const s = episode.steps.find((x) => x.t === t);
  const dl = $("#step-details");
  if (!s) { clear(dl); return; }
  clear(dl,
    el("dt", {}, "action a_t"), el("dd", {}, s.action_name ? `${s.action_name} (${s.action})` : "— (last observation)"),
    el("dt", {}, "reward r_t"), el("dd", {}, fmtNum(s.reward, 2)),
    el("dt", {}, "torque"), el("dd", {}, fmtNum(s.torque, 3)),
    el("dt", {}, "tip (x, y)"), el("dd", {}, `${fmtNum(s.tip_x, 1)}, ${fmtNum(s.tip_y, 1)} px`),
    el("dt", {}, "on the path"), el("dd", {}, s.on_path ? "yes" : el("strong", {}, "no")),
    el("dt", {}, "TD error"), el("dd", {}, fmtNum(s.td_error, 3)),
    ...policyDetails(s), ...servedDetails(),
  );
  renderPiTable();
}

// ----------------------------------------------------------------------------- model vs human
const modelName = (m) => `${m.name}:v${m.version}`;

/** A probability as a bar and its value (one cell of the π table). */
function probCell(p, strong) {
  return el("td", { class: "num nowrap", dataset: { p: p.toFixed(3) } },
    el("i", { "aria-hidden": "true", style: { display: "inline-block", height: "0.6rem", width: `${Math.max(p, 0) * 8}rem`,
      minWidth: "1px", marginRight: "0.35rem", verticalAlign: "middle", background: strong ? DISAGREE : "#7a8b94" } }),
    strong ? el("strong", {}, p.toFixed(3)) : p.toFixed(3));
}

/** π(·|o_t) of the chosen model and the served probabilities at step t, one row per action, the recorded
 *  action marked and each distribution's argmax in bold. */
function renderPiTable() {
  const box = $("#pi-at-t");
  const s = episode.steps.find((x) => x.t === t);
  const p = policyByT.get(t), sv = servedByT.get(t);
  if (!s || (!p && !sv)) { box.classList.add("hidden"); clear(box); return; }
  const names = policy?.action_names ?? served?.action_names ?? [];
  const argmax = (probs) => probs.indexOf(Math.max(...probs));
  const svMax = sv ? argmax(sv.probs) : null;
  clear(box, el("table", { class: "compact pi-table", "aria-label": `action probabilities at step ${t}` },
    el("caption", { class: "small", style: { textAlign: "left", captionSide: "top" } }, `At t = ${t}: `,
      p ? [`${modelName(policy.model)} would take `, el("strong", {}, p.greedy_name), p.agrees ? " (as recorded)" : el("strong", { style: { color: DISAGREE } }, " (not the recorded action)")] : "",
      sv?.safety ? el("strong", { style: { color: SAFETY } }, " · safety event: retract sent") : ""),
    el("thead", {}, el("tr", {}, el("th", {}, "action"), p ? el("th", { class: "num" }, `π of ${modelName(policy.model)}`) : null,
      sv ? el("th", { class: "num" }, "served") : null)),
    el("tbody", {}, names.map((name, a) => el("tr", { class: "pi-row", dataset: { a: String(a) },
      style: a === s.action ? { background: "var(--warn-soft, #fff6e0)" } : {} },
      el("td", { class: "nowrap" }, `${a} ${name}`, a === s.action ? el("span", { class: "small" }, " ◀ recorded") : ""),
      p ? probCell(p.probs[a], a === p.greedy) : null,
      sv ? probCell(sv.probs[a], a === svMax) : null)))));
  box.classList.remove("hidden");
}

function policyDetails(s) {
  if (!policy) return [];
  const p = policyByT.get(s.t);
  const who = modelName(policy.model);
  if (!p) return [el("dt", {}, `${who} greedy`), el("dd", {}, "— (last observation)")];
  return [
    el("dt", {}, `${who} greedy`), el("dd", { id: "greedy-at-t", dataset: { agrees: String(p.agrees) } },
      `${p.greedy_name} (${p.greedy}) `, p.agrees ? el("span", { class: "muted" }, "= recorded")
        : el("strong", { style: { color: DISAGREE } }, "≠ recorded")),
  ];
}

function servedDetails() {
  if (!served) return [];
  const sv = servedByT.get(t);
  if (!sv) return [el("dt", {}, "served"), el("dd", {}, "—")];
  return [
    el("dt", {}, "served"), el("dd", { id: "served-at-t", dataset: { safety: String(sv.safety) } },
      `${sv.action_name} (${sv.action})`,
      sv.safety ? [" ", el("strong", { style: { color: SAFETY } }, "safety event")] : null),
  ];
}

function chartMarks() {
  const out = [];
  for (const p of policy?.steps ?? []) {
    if (!p.agrees) out.push({ x: p.t, kind: "disagree", color: DISAGREE,
      label: `${modelName(policy.model)}: ${p.greedy_name}, recorded ${episode.steps.find((x) => x.t === p.t)?.action_name ?? "?"}` });
  }
  for (const x of served?.safety_steps ?? []) {
    out.push({ x, kind: "safety", color: SAFETY, at: "bottom", label: "safety event: retract sent" });
  }
  return out;
}

const stepButtons = (ts, max = 30) => [
  ...ts.slice(0, max).flatMap((x, i) => [i ? ", " : "", el("button", { type: "button", class: "link", title: `go to step ${x}`,
    on: { click: () => seek(x) } }, String(x))]),
  ts.length > max ? ` … (${ts.length - max} more)` : "",
];

function renderAgreement() {
  const box = $("#agreement");
  if (!policy) { box.classList.add("hidden"); delete box.dataset.agreement; return; }
  const m = policy.model;
  box.dataset.agreement = String(m.agreement);
  box.dataset.disagree = policy.disagree_steps.join(",");
  clear(box, el("strong", {}, modelName(m)), ` (${m.algorithm}) agrees with the recorded action at `,
    el("strong", { id: "agreement-pct" }, fmtPct(m.agreement, 1)), ` of the steps (${m.n_steps - m.n_disagree} of ${m.n_steps})`,
    m.n_disagree ? [el("span", {}, "; its greedy action differs at "),
      el("i", { "aria-hidden": "true", style: { color: DISAGREE, fontStyle: "normal" } }, "▼ "), "t = ", ...stepButtons(policy.disagree_steps)] : "",
    ".");
  box.classList.remove("hidden");
}

function renderServedSummary() {
  const box = $("#served-summary");
  if (!served) { box.classList.add("hidden"); return; }
  const models = [...new Set(served.steps.map((x) => x.model_id).filter((x) => x !== null))];
  clear(box, "Autonomous delivery (policy session ", el("code", {}, served.policy_session), `), served by model ${models.map((x) => `#${x}`).join(", ") || "?"}; `,
    served.safety_steps.length ? [el("i", { "aria-hidden": "true", style: { color: SAFETY, fontStyle: "normal" } }, "▲ "),
      "safety events at t = ", ...stepButtons(served.safety_steps)] : "no safety events", ".");
  box.dataset.safety = served.safety_steps.join(",");
  box.classList.remove("hidden");
}

async function loadPolicyModels() {
  const list = await api(`/episodes/${id}/policy-models`);
  const sel = $("#policy-model");
  const had = sel.value;
  clear(sel, el("option", { value: "" }, "no model"));
  for (const m of list) sel.append(el("option", { value: m.id }, `${modelName(m)} (${fmtPct(m.agreement)} agree)`));
  const want = had || param("policy_model");
  if (want && list.some((m) => String(m.id) === want)) sel.value = want;
  else if (list.length) sel.value = String(list[list.length - 1].id); // the newest model
  sel.disabled = list.length === 0;
  sel.title = list.length ? "" : "no model has π for this episode yet (the worker stores it with the TD errors)";
}

async function loadPolicy() {
  const mid = $("#policy-model").value;
  policy = mid ? await api(`/episodes/${id}/policy`, { query: { model_id: mid } }) : null;
  policyByT = new Map((policy?.steps ?? []).map((p) => [p.t, p]));
}

async function loadServed() {
  served = episode.meta?.policy_session ? await api(`/episodes/${id}/served`) : null;
  if (served && !served.steps.length) served = null;
  servedByT = new Map((served?.steps ?? []).map((x) => [x.t, x]));
}

// ----------------------------------------------------------------------------- charts
function renderCharts() {
  const box = $("#charts");
  for (const c of Object.values(charts)) c.destroy();
  charts = {};
  clear(box);
  const rows = episode.steps;
  const pts = (key) => rows.map((s) => [s.t, s[key] ?? null]);
  const pick = (x) => seek(x);
  const xDomain = [0, Math.max(episode.length, 1)];
  const common = { height: 118, onPick: pick, onSelect: select, bands: spanBands(), xDomain, marker: t, marks: chartMarks() };
  const who = policy ? modelName(policy.model) : null;
  charts.action = lineChart(box, { ...common, title: "Action a_t (0–4 forward, 5–9 backward; rotation within)",
    series: [{ name: "recorded action", points: pts("action"), step: true },
      ...(policy ? [{ name: `${who} greedy`, points: rows.map((s) => [s.t, policyByT.get(s.t)?.greedy ?? null]), step: true,
        color: DISAGREE, dash: "4 3", width: 1.3 }] : [])], yDomain: [-0.5, 9.5] });
  if (policy || served) {
    const recordedProb = (m, s) => (s.action === null ? null : m.get(s.t)?.probs[s.action] ?? null);
    charts.pi = lineChart(box, { ...common, title: "Probability of the recorded action a_t", yDomain: [0, 1],
      series: [...(policy ? [{ name: `π of ${who}`, points: rows.map((s) => [s.t, recordedProb(policyByT, s)]), color: "#7b4fa0" }] : []),
        ...(served ? [{ name: "served π", points: rows.map((s) => [s.t, recordedProb(servedByT, s)]), color: "#3c6e9e" }] : [])] });
  }
  charts.reward = lineChart(box, { ...common, title: "Reward r_t", series: [{ name: "reward", points: pts("reward"), color: "#5b8c2a" }] });
  charts.torque = lineChart(box, { ...common, title: "Motor torque", series: [{ name: "torque", points: pts("torque"), color: "#c2571a" }] });
  const tdName = $("#td-model").selectedOptions[0]?.textContent;
  charts.td = lineChart(box, { ...common, height: 140, xLabel: "step t",
    title: $("#td-model").value ? `TD error (${tdName})` : "TD error",
    emptyText: $("#td-model").value ? "this model has no TD errors for this episode"
      : tdModelCount ? "choose a model with TD errors above" : "no TD errors yet (see above)",
    series: [{ name: "TD error", points: pts("td_error"), color: "#b3261e" }] });
  box.querySelectorAll(".chart-wrap").forEach((w, i) => { w.dataset.chart = Object.keys(charts)[i]; });
}

// ----------------------------------------------------------------------------- spans
const spanForm = $("#span-form");
const labelColor = (label) => { // the same label has the same colour on every chart and every visit
  let h = 0;
  for (const ch of label) h = (h * 31 + ch.codePointAt(0)) >>> 0;
  return PALETTE[h % PALETTE.length];
};
const lastStep = () => Math.max(episode.length - 1, 0); // spans cover steps with an action: 0..length-1

function spanBands() {
  const bands = (episode?.spans ?? []).map((sp) => ({ x0: sp.t_start, x1: sp.t_end, label: sp.label,
    color: labelColor(sp.label) }));
  if (selection) bands.push({ x0: selection[0], x1: selection[1], label: "selected", pending: true });
  return bands;
}

function renderBands() {
  for (const c of Object.values(charts)) c.setBands(spanBands());
}

function select(a, b) {
  const lo = Math.max(0, Math.min(a, b)), hi = Math.min(lastStep(), Math.max(a, b));
  selection = [lo, Math.max(lo, hi)];
  spanForm.elements.t_start.value = String(selection[0]);
  spanForm.elements.t_end.value = String(selection[1]);
  spanForm.dataset.selection = `${selection[0]}-${selection[1]}`;
  renderBands();
  spanForm.elements.label.focus();
}

function selectionFromFields() {
  const a = Number(spanForm.elements.t_start.value), b = Number(spanForm.elements.t_end.value);
  if (spanForm.elements.t_start.value === "" || spanForm.elements.t_end.value === "" ||
      !Number.isInteger(a) || !Number.isInteger(b)) { selection = null; delete spanForm.dataset.selection; }
  else { selection = [a, b]; spanForm.dataset.selection = `${a}-${b}`; }
  renderBands();
}

function clearSelection() {
  selection = null;
  spanForm.elements.t_start.value = "";
  spanForm.elements.t_end.value = "";
  delete spanForm.dataset.selection;
  renderBands();
}

function renderSpans() {
  const list = $("#span-list");
  const spans = episode.spans ?? [];
  clear(list, spans.length ? spans.map((sp) => el("li", { class: "span-item", dataset: { spanId: sp.id, label: sp.label } },
    el("i", { class: "swatch", style: { background: labelColor(sp.label) }, "aria-hidden": "true" }),
    el("button", { type: "button", class: "link", title: `go to step ${sp.t_start}`, on: { click: () => seek(sp.t_start) } },
      el("strong", {}, sp.label), ` ${sp.t_start}–${sp.t_end}`),
    sp.note ? el("span", { class: "span-note" }, ` ${sp.note}`) : null,
    el("span", { class: "muted small" }, ` · ${sp.author} · ${fmtDate(sp.created_at)}`),
    el("button", { type: "button", class: "link danger", "aria-label": `Delete span ${sp.label} ${sp.t_start}–${sp.t_end}`,
      on: { click: () => deleteSpan(sp) } }, "Delete"),
  )) : el("li", { class: "muted" }, "no spans yet"));
  const labels = new Set([...spans.map((sp) => sp.label), ...[...$("#known-labels").options].map((o) => o.value)]);
  clear($("#known-labels"), [...labels].sort().map((l) => el("option", { value: l })));
}

async function deleteSpan(sp) {
  clearError();
  try {
    await api(`/episodes/${id}/spans/${sp.id}`, { method: "DELETE" });
    episode.spans = episode.spans.filter((x) => x.id !== sp.id);
    renderSpans();
    renderBands();
    showNotice(`Span ${sp.label} ${sp.t_start}–${sp.t_end} deleted.`);
  } catch (err) {
    showError(err);
  }
}

// ----------------------------------------------------------------------------- data
function renderInfo() {
  const e = episode;
  document.title = `${e.name} · casog`;
  $("#title").textContent = `Episode ${e.name} (#${e.id})`;
  clear($("#outcome"), el("span", { class: `pill ${e.outcome}` }, e.outcome));
  clear($("#info"),
    el("dt", {}, "session"), el("dd", {}, el("a", { href: `episodes.html?session_id=${e.session_id}` }, `#${e.session_id}`), ` · episode ${e.index}`),
    el("dt", {}, "operator"), el("dd", { id: "info-operator" }, e.meta?.operator_id ?? `#${e.operator_id}`),
    el("dt", {}, "phantom"), el("dd", {}, e.phantom_id),
    el("dt", {}, "date"), el("dd", {}, fmtDate(e.date)),
    el("dt", {}, "steps"), el("dd", {}, `${fmtInt(e.length)} (${e.terminated ? "terminated" : e.truncated ? "truncated" : "open"})`),
    el("dt", {}, "episode reward"), el("dd", {}, fmtNum(e.episode_reward, 2)),
    el("dt", {}, "backward steps"), el("dd", {}, fmtInt(e.backward_steps)),
    el("dt", {}, "rotations high / low"), el("dd", {}, `${e.high_speed_rotations} / ${e.low_speed_rotations}`),
    ...(e.start_episode_id == null ? [] : [  // a demonstration begun with "Demonstrate here"
      el("dt", {}, "started at"), el("dd", { id: "info-start" }, `step ${e.start_t} of `,
        el("a", { href: `episode.html?id=${e.start_episode_id}` }, `episode #${e.start_episode_id}`))]),
  );
  range.max = String(e.length);
}

function renderAnnotations() {
  $("#flags").value = episode.flags.join(", ");
  $("#notes").value = episode.notes ?? "";
  clear($("#flag-chips"), episode.flags.length ? episode.flags.map((f) => el("span", { class: "flag" }, f))
    : el("span", { class: "muted" }, "no flags"));
}

async function loadEpisode() {
  const td = $("#td-model").value;
  episode = await api(`/episodes/${id}`, { query: { td_model_id: td || null } });
  if (served === undefined) await loadServed().catch((err) => { served = null; showError(err); });
  renderInfo();
  renderAgreement();
  renderServedSummary();
  renderCharts();
  renderSpans();
}

async function loadTdModels() {
  const list = await api(`/episodes/${id}/td-models`);
  const sel = $("#td-model");
  clear(sel, el("option", { value: "" }, "no model"));
  for (const m of list) sel.append(el("option", { value: m.id }, `${m.name}:v${m.version}`));
  const want = param("td_model");
  if (want && list.some((m) => String(m.id) === want)) sel.value = want;
  else if (list.length) sel.value = String(list[list.length - 1].id); // the newest model
  sel.disabled = list.length === 0;
  sel.title = list.length ? "" : "no model has TD errors for this episode yet (train a job on a dataset holding it)";
  tdModelCount = list.length;
}

// ----------------------------------------------------------------------------- TD errors absent: say why
// Without TD errors the TD chart would stay empty: say so above it, with what to do, and follow the jobs
// whose dataset holds this episode (casog serve --seed-demo queues one) until one of them has stored them.
const HINT_POLL_MS = 3000;
const datasetNames = new Map();

function jobState(j) {
  if (j.status === "queued") return "queued";
  const stage = { training: `training, ${fmtPct(j.progress)}`, evaluating: "evaluating in the simulator",
    td: "computing the TD errors" }[j.stage] ?? fmtPct(j.progress);
  return `running (${stage})`;
}

async function activeJobs() {
  const pages = await Promise.all(["running", "queued"].map((status) =>
    api("/jobs", { query: { episode_id: id, status, limit: 10 } })));
  return pages.flatMap((p) => p.items).sort((a, b) => a.id - b.id);
}

async function renderTdHint() {
  clearTimeout(hintTimer);
  const box = $("#td-hint");
  if (tdModelCount) { box.classList.add("hidden"); delete box.dataset.state; return; }
  // an autonomous delivery: the queue task after its policy session closed scores it with the models that
  // served it (GET /episodes/{id}: td_computing, td_failed)
  const computing = episode?.td_computing ?? [], failed = Object.entries(episode?.td_failed ?? {});
  const modelsText = (ids) => ids.map((m) => `model ${m}`).join(", ");
  const jobsPage = el("a", { href: "jobs.html" }, "Jobs page");
  if (computing.length) {
    box.dataset.state = "computing";
    clear(box, el("strong", {}, "TD errors being computed: "), `this delivery's per-step TD errors under the `
      + `model${computing.length > 1 ? "s" : ""} that served it (${modelsText(computing)}) are being computed; `
      + "they show here when they are stored.");
    hintTimer = setTimeout(followJobs, HINT_POLL_MS);
    box.classList.remove("hidden");
    return;
  }
  if (failed.length) {
    box.dataset.state = "failed";
    clear(box, el("strong", {}, "TD errors failed: "), "computing this delivery's TD errors failed ("
      + failed.map(([m, why]) => `model ${m}: ${why}`).join("; ") + "). Train a model on a dataset holding it (",
      jobsPage, ") for TD errors of another model.");
    box.classList.remove("hidden");
    return;
  }
  const jobs = await activeJobs();
  const lead = el("strong", {}, "No TD errors yet: ");
  if (!jobs.length) {
    box.dataset.state = "untrained";
    clear(box, lead, "train a model on a dataset holding this episode (", jobsPage,
      "); its per-step TD errors show here once the job has finished.");
  } else {
    const j = jobs[0];
    if (!datasetNames.has(j.dataset_id)) {
      datasetNames.set(j.dataset_id, (await api(`/datasets/${j.dataset_id}`)).name);
    }
    box.dataset.state = j.status;
    box.dataset.jobId = String(j.id);
    clear(box, lead, "train a model on this dataset (", jobsPage, ") — ",
      el("a", { href: `jobs.html?job=${j.id}` }, `training job ${j.id}`),
      ` (${j.algorithm}, preset ${j.preset}, dataset “${datasetNames.get(j.dataset_id)}”) is ${jobState(j)}`,
      jobs.length > 1 ? ` (and ${jobs.length - 1} more)` : "",
      ". Its TD errors show here when it finishes.");
    hintTimer = setTimeout(followJobs, HINT_POLL_MS);
  }
  box.classList.remove("hidden");
}

async function followJobs() {
  try {
    if (episode?.td_computing?.length) { // the delivery's own scoring: has it finished or failed?
      const now = await api(`/episodes/${id}`);
      episode.td_computing = now.td_computing;
      episode.td_failed = now.td_failed;
    }
    await loadTdModels();
    if (tdModelCount) { // a job has stored them (and π with them): draw them
      await loadPolicyModels();
      await loadPolicy();
      await loadEpisode();
      seek(t);
    }
    await renderTdHint();
  } catch {
    hintTimer = setTimeout(followJobs, 4 * HINT_POLL_MS); // the server is busy or restarting: later
  }
}

// ----------------------------------------------------------------------------- events
range.addEventListener("input", () => seek(Number(range.value)));
$("#step-prev").addEventListener("click", () => seek(t - 1));
$("#step-next").addEventListener("click", () => seek(t + 1));
document.addEventListener("keydown", (ev) => {
  const tag = ev.target.tagName;
  if (ev.target === range || tag === "TEXTAREA" || tag === "SELECT" || (tag === "INPUT" && ev.target.type !== "radio")) return;
  if (ev.altKey || ev.ctrlKey || ev.metaKey) return;
  const moves = { ArrowLeft: -1, ArrowRight: 1 };
  if (ev.key in moves) { seek(t + moves[ev.key]); ev.preventDefault(); }
  else if (ev.key === "Home") { seek(0); ev.preventDefault(); }
  else if (ev.key === "End") { seek(episode.length); ev.preventDefault(); }
});
$("#play").addEventListener("click", () => {
  const btn = $("#play");
  if (playing) {
    clearInterval(playing); playing = null;
    btn.textContent = "Play"; btn.setAttribute("aria-pressed", "false");
    return;
  }
  if (t >= episode.length) seek(0);
  btn.textContent = "Pause"; btn.setAttribute("aria-pressed", "true");
  playing = setInterval(() => {
    if (t >= episode.length) { btn.click(); return; }
    seek(t + 1);
  }, 250);
});
document.querySelectorAll('input[name="layer"]').forEach((r) => r.addEventListener("change", () => {
  layer = r.value;
  showFrame();
}));
const keepParams = () => setParams({ id, td_model: $("#td-model").value || null,
  policy_model: $("#policy-model").value || null });
$("#td-model").addEventListener("change", async () => {
  clearError();
  keepParams();
  try { await loadEpisode(); seek(t); } catch (err) { showError(err); }
});
$("#policy-model").addEventListener("change", async () => {
  clearError();
  keepParams();
  try {
    await loadPolicy();
    renderAgreement();
    renderCharts();
    seek(t);
  } catch (err) { showError(err); }
});

$("#annotate").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const flags = $("#flags").value.split(",").map((s) => s.trim()).filter(Boolean);
  const btn = $("#save");
  btn.disabled = true;
  try {
    const out = await api(`/episodes/${id}`, { method: "PATCH", json: { flags, notes: $("#notes").value } });
    episode.flags = out.flags; episode.notes = out.notes;
    renderAnnotations();
    showNotice("Flags and notes saved.");
  } catch (err) {
    showError(err);
  } finally {
    btn.disabled = false;
  }
});

spanForm.elements.t_start.addEventListener("input", selectionFromFields);
spanForm.elements.t_end.addEventListener("input", selectionFromFields);
$("#span-from-t").addEventListener("click", () => {
  const end = spanForm.elements.t_end.value === "" ? Math.min(t, lastStep()) : Number(spanForm.elements.t_end.value);
  select(Math.min(t, lastStep()), Math.max(end, Math.min(t, lastStep())));
});
$("#span-to-t").addEventListener("click", () => {
  const start = spanForm.elements.t_start.value === "" ? Math.min(t, lastStep()) : Number(spanForm.elements.t_start.value);
  select(Math.min(start, t), Math.min(t, lastStep()));
});
$("#span-clear").addEventListener("click", clearSelection);
spanForm.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const f = spanForm.elements;
  const btn = $("#span-add");
  btn.disabled = true;
  try {
    const sp = await api(`/episodes/${id}/spans`, { method: "POST", json: {
      t_start: Number(f.t_start.value), t_end: Number(f.t_end.value), label: f.label.value,
      note: f.note.value.trim() ? f.note.value : null } });
    episode.spans = [...episode.spans, sp].sort((a, b) => a.t_start - b.t_start || a.id - b.id);
    f.label.value = ""; f.note.value = "";
    clearSelection();
    renderSpans();
    showNotice(`Span ${sp.label} ${sp.t_start}–${sp.t_end} added.`);
  } catch (err) {
    showError(err);
  } finally {
    btn.disabled = false;
  }
});

$("#open-viewer").addEventListener("click", async () => {
  clearError();
  // Open the tab now, while the click still counts as a user gesture (popup blockers), and point it at
  // the viewer once the server has answered; close it again if the server refuses.
  const tab = window.open("", "_blank");
  if (tab) {
    tab.opener = null;
    tab.document.title = "Opening the replay viewer…";
    tab.document.body.textContent = "Opening the replay viewer…";
  }
  try {
    const model = $("#td-model").value;
    const link = await api("/viewer/link", { query: { episode_id: id, model_id: model || null } });
    if (!link || !link.url) throw new Error("the server gave no viewer address");
    const url = new URL(link.url, location.href).href; // the API may answer a path on this server
    if (tab) tab.location.href = url; else window.open(url, "_blank", "noopener");
  } catch (err) {
    if (tab) tab.close();
    showError(err);
  }
});

try {
  await loadTdModels().catch((err) => showError(err)); // the page works without TD errors
  await loadPolicyModels().then(loadPolicy).catch((err) => showError(err)); // ... and without π
  await loadEpisode();
  renderTdHint().catch(() => {}); // only a hint: the page works without it
  renderAnnotations();
  $("#back").href = "episodes.html";
  seek(Number(param("t")) || 0);
} catch (err) {
  showError(err, { retry: () => location.reload() });
}
pageReady();
