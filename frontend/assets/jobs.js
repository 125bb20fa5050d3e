// jobs.html: start a training job (its algorithm and preset choices from GET /algorithms), follow the list
// (status, stage, progress), a live chart of the losses and TD error from the selected job's metrics history,
// cancel, download its TensorBoard event files. Polls every 1.5 s while a job is live.
import {
  api, clear, clearError, download, el, fmtAgo, fmtDateTime, fmtInt, param, renderNav, requireSignIn, setParams, showError,
  showNotice,
  enterSubmits,
  pageReady,
} from "./common.js";
import { lineChart, PALETTE } from "./chart.js";

renderNav("jobs");
await requireSignIn();

const POLL_MS = 1500, PAGE = 20;
const LIVE = new Set(["queued", "running"]);
const form = document.getElementById("start");
enterSubmits(form);
const state = { selected: Number(param("job")) || null, offset: 0, datasets: new Map(), timer: null };
const charts = {
  loss: lineChart(document.getElementById("loss-chart"), { height: 190, xLabel: "step", series: [], emptyText: "no losses yet" }),
  td: lineChart(document.getElementById("td-chart"), { height: 170, xLabel: "step", series: [], emptyText: "no TD error yet" }),
};

// ----------------------------------------------------------------------------- metrics → series
/** Training lines carry the losses, eval lines the TD errors; every numeric key but the step is a series. */
function seriesOf(metrics, kind, only) {
  const keys = new Map();
  for (const line of metrics) {
    if ((line.kind ?? "train") !== kind) continue;
    for (const [k, v] of Object.entries(line)) {
      if (k === "step" || typeof v !== "number" || (only && !only.includes(k))) continue;
      if (!keys.has(k)) keys.set(k, []);
      keys.get(k).push([line.step, v]);
    }
  }
  return [...keys].map(([name, points]) => ({ name, points }));
}

const DEFAULT_LOSSES = ["critic", "actor", "imitation", "bellman", "valid_nll"];
const NOT_LOSSES = new Set(["phase", "td_abs"]);
const shown = new Map(); // series name -> visible (the user's choice survives the polls)

function renderCharts(job) {
  const train = seriesOf(job.metrics, "train").filter((s) => !NOT_LOSSES.has(s.name));
  const defaults = train.some((s) => DEFAULT_LOSSES.includes(s.name));
  for (const s of train) if (!shown.has(s.name)) shown.set(s.name, !defaults || DEFAULT_LOSSES.includes(s.name));
  const box = document.getElementById("loss-series");
  const names = train.map((s) => s.name).join(",");
  if (box.dataset.names !== names) { // rebuild the picker only when the set of series changes
    box.dataset.names = names;
    clear(box, train.map((s) => el("label", { class: "check small" },
      el("input", { type: "checkbox", checked: shown.get(s.name), dataset: { series: s.name },
        on: { change: (ev) => { shown.set(s.name, ev.target.checked); renderCharts(state.job); } } }), s.name)));
  }
  charts.loss.update({ series: train.map((s, i) => ({ ...s, color: PALETTE[i % PALETTE.length] })).filter((s) => shown.get(s.name)) });
  const td = [...seriesOf(job.metrics, "eval", ["td_train", "td_valid"]),
    ...seriesOf(job.metrics, "train", ["td_abs"]).map((s) => ({ ...s, name: "td_abs (batch)", width: 1 }))];
  charts.td.update({ series: td });
}

// ----------------------------------------------------------------------------- list and detail
function statusPill(job) {
  const text = job.status === "running" && job.stage ? `running · ${job.stage}` : job.status;
  return el("span", { class: `pill ${job.status}`, dataset: { status: job.status } }, text);
}

function progressCell(job) {
  const pct = Math.round((job.progress || 0) * 100);
  return el("td", { class: "progress-cell" },
    el("progress", { max: 100, value: pct, "aria-label": `job ${job.id} progress` }),
    el("div", { class: "small muted" }, `${pct} % · step ${fmtInt(job.current_step)}${job.total_steps ? " / " + fmtInt(job.total_steps) : ""}`));
}

async function cancel(job) {
  clearError();
  try {
    await api(`/jobs/${job.id}/cancel`, { method: "POST" });
    showNotice(`Cancel requested for job ${job.id}.`);
    await refresh();
  } catch (err) {
    showError(err);
  }
}

function select(id) {
  state.selected = id;
  setParams({ job: id });
  refresh();
}

function renderList(page) {
  const body = document.querySelector("#jobs tbody");
  clear(body, page.items.length ? page.items.map((job) => el("tr", {
    class: job.id === state.selected ? "selected" : null, dataset: { jobId: job.id, status: job.status },
  },
  el("td", {}, el("button", { type: "button", class: "link", "aria-pressed": job.id === state.selected ? "true" : "false",
    "aria-label": `Show job ${job.id}`, on: { click: () => select(job.id) } }, `#${job.id}`)),
  el("td", {}, job.algorithm, el("div", { class: "small muted" }, `${job.preset} · seed ${job.seed}`)),
  el("td", { class: "wrap-anywhere" }, state.datasets.get(job.dataset_id)?.name ?? `#${job.dataset_id}`),
  el("td", {}, statusPill(job)),
  progressCell(job),
  el("td", { class: "nowrap" }, job.model_id ? el("a", { href: `models.html#model-${job.model_id}` }, `model ${job.model_id}`) : "—"),
  el("td", {}, LIVE.has(job.status) && !job.cancel_requested
    ? el("button", { type: "button", class: "danger", "aria-label": `Cancel job ${job.id}`, on: { click: () => cancel(job) } }, "Cancel")
    : job.cancel_requested && LIVE.has(job.status) ? el("span", { class: "muted small" }, "canceling…") : null),
  )) : el("tr", {}, el("td", { colspan: 7, class: "empty-state" }, "No jobs yet: start one above.")));
  const to = page.offset + page.items.length;
  document.getElementById("page-label").textContent = page.total ? `${page.offset + 1}–${to} of ${page.total}` : "";
  document.getElementById("prev").disabled = page.offset <= 0;
  document.getElementById("next").disabled = to >= page.total;
}

async function tensorboard(job, btn) {
  btn.disabled = true;
  try {
    await download(`/jobs/${job.id}/tensorboard.zip`, `job-${job.id}-tensorboard.zip`);
  } catch (err) {
    showError(err);
  } finally {
    btn.disabled = false;
  }
}

function renderDetail(job) {
  document.getElementById("detail-empty").classList.toggle("hidden", !!job);
  document.getElementById("detail-body").classList.toggle("hidden", !job);
  if (!job) return;
  document.getElementById("detail-h").textContent = `Job #${job.id}: ${job.algorithm} (${job.preset})`;
  clear(document.getElementById("detail-kv"),
    el("dt", {}, "status"), el("dd", { id: "detail-status" }, statusPill(job)),
    el("dt", {}, "stage"), el("dd", {}, job.stage ?? "—"),
    el("dt", {}, "progress"), el("dd", {}, `${Math.round(job.progress * 100)} % (step ${fmtInt(job.current_step)}${job.total_steps ? " of " + fmtInt(job.total_steps) : ""})`),
    el("dt", {}, "dataset"), el("dd", {}, state.datasets.get(job.dataset_id)?.name ?? `#${job.dataset_id}`),
    el("dt", {}, "seed · overrides"), el("dd", {}, `${job.seed} · ${Object.keys(job.overrides).length ? JSON.stringify(job.overrides) : "none"}`),
    el("dt", {}, "run spec"), el("dd", {}, job.config ? el("details", { id: "detail-spec" },
      el("summary", {}, `the resolved config (${fmtInt(job.config.pretrain_steps + job.config.rl_steps)} steps), as the trainer runs it`),
      el("pre", { class: "mono small spec" }, JSON.stringify(job.config, null, 2))) : "—"),
    el("dt", {}, "worker · attempts"), el("dd", {}, `${job.worker ?? "—"} · ${job.attempts}`),
    el("dt", {}, "heartbeat"), el("dd", {}, fmtAgo(job.heartbeat_at)),
    el("dt", {}, "created · finished"), el("dd", {}, `${fmtDateTime(job.created_at)} · ${fmtDateTime(job.finished_at)}`),
    el("dt", {}, "model"), el("dd", {}, job.model_id ? el("a", { href: `models.html#model-${job.model_id}` }, `model ${job.model_id} (deploy it on Models)`) : "—"),
    el("dt", {}, "TensorBoard"), el("dd", {}, job.status === "queued" ? "—" : el("button", {
      type: "button", "aria-label": `Download the TensorBoard event files of job ${job.id}`,
      title: "a zip: unpack it and run tensorboard --logdir .",
      on: { click: (e) => tensorboard(job, e.currentTarget) } }, "Event files (.zip)")),
  );
  clear(document.getElementById("detail-error"), job.error
    ? el("div", { class: `banner ${job.status === "failed" ? "banner-error" : "banner-notice"}`, style: { paddingRight: "0.9rem" } },
      el("strong", {}, job.status === "failed" ? "Failed: " : "Note: "), el("span", { class: "mono small", style: { whiteSpace: "pre-wrap" } }, job.error))
    : null);
  renderCharts(job);
}

async function refresh() {
  clearTimeout(state.timer);
  let live = false;
  try {
    const page = await api("/jobs", { query: { limit: PAGE, offset: state.offset } });
    renderList(page);
    live = page.items.some((j) => LIVE.has(j.status));
    if (state.selected) {
      const job = await api(`/jobs/${state.selected}`);
      state.job = job;
      renderDetail(job);
      live = live || LIVE.has(job.status);
    } else {
      renderDetail(null);
    }
  } catch (err) {
    showError(err);
    live = true; // keep trying: the server may be restarting
  }
  document.getElementById("poll-state").textContent = live ? "live: updating every 1.5 s" : "";
  if (live) state.timer = setTimeout(refresh, document.hidden ? 10 * POLL_MS : POLL_MS); // slower in a background tab
}

document.addEventListener("visibilitychange", () => { if (!document.hidden && state.timer) refresh(); });

// ----------------------------------------------------------------------------- start
async function loadDatasets() {
  const list = await api("/datasets");
  state.datasets = new Map(list.map((d) => [d.id, d]));
  const sel = form.elements.dataset_id;
  clear(sel, list.length ? list.slice().reverse().map((d) => el("option", { value: d.id },
    `${d.name} (#${d.id}, ${d.n_episodes} episodes${d.frozen_at ? ", frozen" : ""})`))
    : el("option", { value: "" }, "no datasets: compose one on the Datasets page"));
  const want = param("dataset_id");
  if (want && state.datasets.has(Number(want))) sel.value = want;
}

/** The algorithm and preset choices come from the server (GET /algorithms: the library's lists), never a copy. */
async function loadAlgorithms() {
  const cat = await api("/algorithms");
  const f = form.elements;
  const describe = () => {
    const a = cat.algorithms.find((x) => x.name === f.algorithm.value);
    document.getElementById("algorithm-help").textContent = a ? `${a.name}: ${a.description}` : "";
  };
  clear(f.algorithm, cat.algorithms.map((a) => el("option", { value: a.name, title: a.description }, a.name)));
  clear(f.preset, cat.presets.map((p) => el("option", { value: p.name }, p.name)));
  f.algorithm.value = cat.default_algorithm;
  f.preset.value = cat.default_preset;
  f.algorithm.addEventListener("change", describe);
  describe();
  document.getElementById("preset-help").textContent = cat.presets.map((p) =>
    `${p.name}: ${fmtInt(p.pretrain_steps)} + ${fmtInt(p.rl_steps)} steps, batch ${p.batch_size}`).join(" · ")
    + " (pretraining + offline RL).";
}

form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const f = form.elements;
  let overrides = {};
  if (f.overrides.value.trim()) {
    try {
      overrides = JSON.parse(f.overrides.value);
    } catch (err) {
      showError(`Overrides must be a JSON object, e.g. {"batch_size": 32} (${err.message}).`);
      f.overrides.focus();
      return;
    }
  }
  const btn = document.getElementById("start-job");
  btn.disabled = true;
  try {
    const job = await api("/jobs", { method: "POST", json: {
      algorithm: f.algorithm.value, preset: f.preset.value, dataset_id: f.dataset_id.value === "" ? null : Number(f.dataset_id.value),
      seed: Number(f.seed.value || 0), overrides } });
    showNotice(`Job ${job.id} queued.`);
    state.offset = 0;
    await loadDatasets(); // its dataset is frozen now
    select(job.id);
  } catch (err) {
    showError(err);
  } finally {
    btn.disabled = false;
  }
});

document.getElementById("prev").addEventListener("click", () => { state.offset = Math.max(0, state.offset - PAGE); refresh(); });
document.getElementById("next").addEventListener("click", () => { state.offset += PAGE; refresh(); });

try {
  await Promise.all([loadAlgorithms(), loadDatasets()]);
} catch (err) {
  showError(err);
}
refresh().finally(pageReady);
