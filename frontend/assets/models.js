// models.html: model versions with their evaluations in the paper's results-table layout, the deployed one
// marked, and a Deploy button (POST /deployments).
import {
  api, clear, clearError, el, fmtDateTime, fmtHours, fmtNum, fmtPct, hasScope, renderNav, requireSignIn, showError,
  showNotice,
  pageReady,
} from "./common.js";

renderNav("models");
const who = await requireSignIn();
const canDeploy = hasScope(who, "deploy");

const mean = (xs) => xs.reduce((a, b) => a + b, 0) / xs.length;
const std = (xs) => { const m = mean(xs); return Math.sqrt(mean(xs.map((x) => (x - m) ** 2))); };

/** One cell over a model's evaluations: the value itself for one, mean ± std for several (as the paper does over seeds). */
function over(evals, key, fmt) {
  const xs = evals.map((e) => e[key]).filter((x) => typeof x === "number" && Number.isFinite(x));
  if (!xs.length) return "—";
  return xs.length === 1 ? fmt(xs[0]) : `${fmt(mean(xs))} ± ${fmt(std(xs))}`;
}

async function deploy(model, btn) {
  clearError();
  btn.disabled = true;
  btn.textContent = "Deploying…";
  try {
    const dep = await api("/deployments", { method: "POST", json: { model_id: model.id } });
    showNotice(`Now serving ${dep.model_name}:v${dep.model_version}.`);
    await load();
  } catch (err) {
    showError(err);
    btn.disabled = false;
    btn.textContent = "Deploy";
  }
}

function modelRow(m, datasets) {
  const ev = m.evaluations;
  const hours = m.training_hours ?? (ev.find((e) => e.training_hours != null)?.training_hours ?? null);
  const deployBtn = el("button", { type: "button", class: "primary", disabled: !canDeploy,
    title: canDeploy ? "Serve this model on the policy endpoint" : "your token lacks the deploy scope",
    "aria-label": `Deploy ${m.name}:v${m.version}` }, "Deploy");
  deployBtn.addEventListener("click", () => deploy(m, deployBtn));
  return el("tr", { id: `model-${m.id}`, class: m.deployed ? "selected" : null, dataset: { modelId: m.id, deployed: String(m.deployed) } },
    el("th", { scope: "row" }, `${m.name}:v${m.version}`,
      el("div", { class: "small muted" }, `${m.algorithm} · ${m.job_id ? "job " + m.job_id : "no job"} · ${fmtDateTime(m.created_at)}`)),
    el("td", {}, m.dataset_id ? (datasets.get(m.dataset_id)?.name ?? `#${m.dataset_id}`) : "—"),
    el("td", { class: "num" }, over(ev, "success_rate", (x) => fmtPct(x, 2))),
    el("td", { class: "num" }, over(ev, "backward_steps_mean", (x) => fmtNum(x, 2))),
    el("td", { class: "num" }, over(ev, "backward_steps_std", (x) => fmtNum(x, 2))),
    el("td", { class: "num" }, over(ev, "episode_reward_mean", (x) => fmtNum(x, 2))),
    el("td", { class: "num" }, over(ev, "episode_reward_std", (x) => fmtNum(x, 2))),
    el("td", { class: "num", title: hours != null ? fmtHours(hours) : null }, hours != null ? fmtNum(hours, 3) : "—"),
    el("td", { class: "num" }, ev.length ? `${ev.reduce((a, e) => a + e.n_episodes, 0)}${ev.length > 1 ? ` (${ev.length}×)` : ""}` : "not evaluated"),
    el("td", { class: "deploy-cell" }, m.deployed ? el("span", { class: "pill deployed" }, "deployed") : deployBtn),
  );
}

function humanRow(stats) {
  const o = stats.overall;
  if (!o) return null;
  return el("tr", { class: "muted", dataset: { row: "human" } },
    el("th", { scope: "row" }, "Human", el("div", { class: "small muted" }, `${o.episodes} demonstrations`)),
    el("td", {}, "—"),
    el("td", { class: "num" }, fmtPct(o.success_rate, 2)),
    el("td", { class: "num" }, fmtNum(o.mean_backward_steps, 2)), el("td", { class: "num" }, "—"),
    el("td", { class: "num" }, fmtNum(o.mean_episode_reward, 2)), el("td", { class: "num" }, "—"),
    el("td", { class: "num" }, "—"), el("td", { class: "num" }, o.episodes), el("td", {}, ""));
}

async function load() {
  const [list, current, datasets, stats] = await Promise.all([
    api("/models"), api("/deployments/current"), api("/datasets"),
    api("/operators/stats").catch(() => ({ overall: null })),
  ]);
  const byId = new Map(datasets.map((d) => [d.id, d]));
  const body = document.querySelector("#models tbody");
  clear(body, list.length ? list.map((m) => modelRow(m, byId))
    : el("tr", {}, el("td", { colspan: 10, class: "empty-state" }, "No models yet: a finished job registers one (Jobs page).")),
  humanRow(stats));
  clear(document.getElementById("current"), current
    ? [el("span", { class: "muted" }, "Serving "), el("strong", { id: "serving" }, `${current.model_name}:v${current.model_version}`),
      el("span", { class: "muted" }, ` since ${fmtDateTime(current.created_at)}`)]
    : el("span", { class: "muted", id: "serving" }, "No model deployed: the policy endpoint answers 503."));
  if (location.hash) document.querySelector(location.hash)?.scrollIntoView({ block: "center" });
}

try {
  await load();
} catch (err) {
  showError(err, { retry: load });
}
pageReady();
