// models.html: model versions with their greedy evaluations in the paper's results-table layout, the
// deployed one marked, the deployment gate's verdict (pass / fail with the numbers / overridden by whom and
// why / not evaluated), and a Deploy button (POST /deployments) — for a model the gate refuses, "Deploy
// anyway…" asks for the reason the server records with the token's name. The "Sampled from π" and
// "Per-control mode" columns do the same for a deployment that draws each action from π (selection
// "sampled") or takes each gamepad control's own mode (selection "controls"), each judged on the model's
// evaluations with that selection. Under the success rate: the model's greedy success on the phantoms of
// its dataset (seen in training, whatever they are; each phantom's own below) and on the held-out ones no
// training set holds (unseen). The gate judges the phantoms a deployment is for: by default its dataset's;
// "Deploy for" names others (ticked registered phantoms, kept in the page's ?phantoms=): the gates shown are
// then judged there (GET /models?phantoms=…) and Deploy sends them.
import {
  api, clear, clearError, el, fmtDateTime, fmtHours, fmtNum, fmtPct, hasScope, renderNav, requireSignIn, showError,
  showNotice,
  pageReady,
} from "./common.js";

renderNav("models");
const who = await requireSignIn();
const canDeploy = hasScope(who, "deploy");

/** The phantoms ticked under "Deploy for" ([]: each model's own), from the page's ?phantoms=a&phantoms=b. */
let deployFor = new URLSearchParams(location.search).getAll("phantoms");
const phantomsQuery = () => deployFor.map((p) => `phantoms=${encodeURIComponent(p)}`).join("&");

const mean = (xs) => xs.reduce((a, b) => a + b, 0) / xs.length;
const std = (xs) => { const m = mean(xs); return Math.sqrt(mean(xs.map((x) => (x - m) ** 2))); };

/** One cell over a model's evaluations: the value itself for one, mean ± std for several (as the paper does over seeds). */
function over(evals, key, fmt) {
  const xs = evals.map((e) => e[key]).filter((x) => typeof x === "number" && Number.isFinite(x));
  if (!xs.length) return "—";
  return xs.length === 1 ? fmt(xs[0]) : `${fmt(mean(xs))} ± ${fmt(std(xs))}`;
}

/** The selections beside the paper's greedy columns: how each names itself, and its gate's field. */
const OTHER = {
  sampled: { gate: "gate_sampled", verb: "Deploy sampled", what: "with sampled actions", serving: "drawing each action from π",
    title: "Serve this model on the policy endpoint, drawing each action from π" },
  controls: { gate: "gate_controls", verb: "Deploy per-control", what: "with the per-control mode",
    serving: "taking each control's own mode",
    title: "Serve this model on the policy endpoint, taking each gamepad control by its own marginal of π" },
};

async function deploy(model, selection, btn, overrideReason) {
  clearError();
  const label = btn.textContent;
  btn.disabled = true;
  btn.textContent = "Deploying…";
  try {
    const json = { model_id: model.id, selection };
    if (deployFor.length) json.phantoms = deployFor;
    if (overrideReason !== undefined) json.override_reason = overrideReason;
    const dep = await api("/deployments", { method: "POST", json });
    showNotice(`Now serving ${dep.model_name}:v${dep.model_version}${OTHER[dep.selection] ? ", " + OTHER[dep.selection].serving : ""}` +
      ` for ${dep.phantoms.join(", ")}` + (dep.gate === "overridden" ? ` (gate overridden by ${dep.override_by}).` : "."));
    await load();
  } catch (err) {
    showError(err);
    btn.disabled = false;
    btn.textContent = label;
  }
}

const GATE_LABEL = { pass: "pass", fail: "fail", not_evaluated: "not evaluated", overridden: "overridden" };
const GATE_PILL = { pass: "ok", fail: "bad", not_evaluated: "warn", overridden: "warn" };

/** A gate reason whose setting's name (CASOG_DEPLOY_MIN_SUCCESS) may break at its underscores only,
 * never inside one of its words: the reason's own words wrap at spaces. */
function reasonText(r) {
  return r.split(/(CASOG_[A-Z0-9_]+)/).map((part, i) => (i % 2
    ? el("span", { class: "setting" }, part.split("_").flatMap((w, j, all) => (j < all.length - 1 ? [w + "_", el("wbr")] : [w])))
    : part));
}

/** The gate's verdict: a pill, the numbers it judged against the thresholds, why it fails, who overrode it and why. */
function gateVerdict(g, cls) {
  if (!g) return el(cls === "gate" ? "td" : "div", {}, "—");
  const where = g.phantoms && !(g.phantoms.length === 1 && g.phantoms[0] === "default")
    ? ` on ${g.phantoms.length > 3 ? `${g.phantoms.length} phantoms` : g.phantoms.join(", ")}` : "";
  const numbers = g.evaluation_id == null || cls !== "gate" ? null  // the other columns show their success above
    : `${fmtPct(g.success_rate, 1)} success${where} (≥ ${fmtPct(g.min_success, 1)}), ` +
      `${g.torque_stop_rate == null ? "torque stops not recorded" : fmtPct(g.torque_stop_rate, 1) + " torque stops"} ` +
      `(≤ ${fmtPct(g.max_torque_stop_rate, 1)}), ${g.n_episodes} deliveries (≥ ${g.min_episodes})`;
  return el(cls === "gate" ? "td" : "div", { class: cls, dataset: { gate: g.status } },
    el("span", { class: `pill ${GATE_PILL[g.status] || ""}` }, GATE_LABEL[g.status] || g.status),
    numbers && el("div", { class: "small muted gate-numbers" }, numbers),
    g.status !== "pass" && g.reasons.length
      ? el("ul", { class: "small gate-reasons" }, g.reasons.map((r) => el("li", {}, reasonText(r)))) : null,
    g.override && el("div", { class: "small gate-override" }, "Overridden by ", el("strong", {}, g.override.by),
      ` (${fmtDateTime(g.override.at)}): `, el("q", {}, g.override.reason)));
}

/** Deploy for a model that passes; for one that does not, "Deploy anyway…" opens a reason field first.
 * ``selection``: "greedy" (π's argmax), "sampled" (a draw from π) or "controls" (the per-control mode), each
 * judged by its own gate. */
function deployControls(m, selection) {
  const other = OTHER[selection];
  const name = `${m.name}:v${m.version}`;
  const what = other ? `${name} ${other.what}` : name;
  const verb = other ? other.verb : "Deploy";
  const title = !canDeploy ? "your token lacks the deploy scope" : other ? other.title : "Serve this model on the policy endpoint";
  if (m[other ? other.gate : "gate"]?.status === "pass") {
    const btn = el("button", { type: "button", class: "primary", disabled: !canDeploy, title,
      "aria-label": `Deploy ${what}` }, "Deploy");  // the column says which selection
    btn.addEventListener("click", () => deploy(m, selection, btn));
    return btn;
  }
  const open = el("button", { type: "button", disabled: !canDeploy, title: canDeploy
    ? "It does not pass the deployment gate: deploy it only with a reason (recorded with your token's name)" : title,
  "aria-label": `Deploy ${what} anyway` }, "Deploy anyway…");
  const id = `override-${other ? selection + "-" : ""}${m.id}`;
  const reason = el("textarea", { id, rows: 2, maxlength: 1000,
    placeholder: "why this model may steer the robot anyway" });
  const submit = el("button", { type: "submit", class: "primary" }, `${verb} with override`);
  const form = el("form", { class: "override-form", hidden: true },
    el("label", { htmlFor: id }, `Reason for overriding the gate (${what})`), reason,
    el("div", { class: "small muted" }, "Recorded with your token's name and shown here."),
    submit, " ", el("button", { type: "button", class: "link", on: { click: () => { form.hidden = true; open.hidden = false; } } },
      "Cancel"));
  form.addEventListener("submit", (e) => { e.preventDefault(); deploy(m, selection, submit, reason.value); });
  open.addEventListener("click", () => { open.hidden = true; form.hidden = false; reason.focus(); });
  return el("div", {}, open, form);
}

/** A column of another selection: success over its evaluations, their gate, and its deploy controls. */
function selectionCell(m, selection, deployedHow) {
  const ev = m.evaluations.filter((e) => e.selection === selection && e.phantom_set === "default");
  return el("td", { class: `selection-cell ${selection}-cell` },
    el("div", { class: "num" }, ev.length ? over(ev, "success_rate", (x) => fmtPct(x, 2)) : "not evaluated"),
    gateVerdict(m[OTHER[selection].gate], `gate-${selection}`),
    deployedHow === selection ? el("span", { class: "pill deployed" }, `deployed, ${selection}`) : deployControls(m, selection));
}

/** Greedy success on the seen and the unseen (held-out) phantoms, each set's latest evaluation; null when
 * the model has neither. */
function phantomSets(m) {
  const latest = (set) => m.evaluations.filter((e) => e.phantom_set === set && e.selection === "greedy")
    .reduce((a, e) => (!a || e.id > a.id ? e : a), null);
  const parts = [["seen", "seen"], ["held-out", "unseen"]].map(([set, label]) => {
    const e = latest(set);
    return e && el("span", { class: "phantom-set", dataset: { phantomSet: set },
      title: `${e.n_episodes} greedy deliveries on ${e.phantoms.length} ${label} phantoms: ${e.phantoms.join(", ")}` },
    `${label} ${fmtPct(e.success_rate, 0)}`);
  }).filter(Boolean);
  if (!parts.length) return null;
  const seen = latest("seen");
  return el("div", { class: "small muted" },
    el("div", { class: "nowrap" }, parts.flatMap((p, i) => (i ? [" · ", p] : [p]))),
    seen?.per_phantom?.length ? perPhantom(seen) : null);
}

const PER_PHANTOM_SHOWN = 4;

/** The seen evaluation phantom by phantom (each trained-on phantom's own greedy success); the first few
 * shown, all of them in the title. */
function perPhantom(e) {
  const figs = e.per_phantom;
  const item = (f) => el("span", { class: "phantom-figure nowrap", dataset: { phantom: f.phantom },
    title: `${f.n_episodes} greedy deliveries on ${f.phantom}` }, `${f.phantom} ${fmtPct(f.success_rate, 0)}`);
  const shown = figs.slice(0, PER_PHANTOM_SHOWN).map(item);
  const rest = figs.length - shown.length;
  return el("div", { class: "per-phantom", title: figs.map((f) => `${f.phantom}: ${fmtPct(f.success_rate, 0)}`).join("\n") },
    shown.flatMap((p, i) => (i ? [", ", p] : [p])), rest > 0 ? ` and ${rest} more` : null);
}

function modelRow(m, datasets, current) {
  // the paper's table: greedy deliveries on the default phantom
  const ev = m.evaluations.filter((e) => !OTHER[e.selection] && e.phantom_set === "default");
  const deployedHow = m.deployed ? (current?.selection ?? "greedy") : null;
  const hours = m.training_hours ?? (ev.find((e) => e.training_hours != null)?.training_hours ?? null);
  return el("tr", { id: `model-${m.id}`, class: m.deployed ? "selected" : null, dataset: { modelId: m.id, deployed: String(m.deployed) } },
    el("th", { scope: "row" }, `${m.name}:v${m.version}`,
      el("div", { class: "small muted" }, `${m.algorithm} · ${m.job_id ? "job " + m.job_id : "no job"} · ${fmtDateTime(m.created_at)}`)),
    el("td", {}, m.dataset_id ? (datasets.get(m.dataset_id)?.name ?? `#${m.dataset_id}`) : "—"),
    el("td", { class: "num" }, over(ev, "success_rate", (x) => fmtPct(x, 2)), phantomSets(m)),
    el("td", { class: "num" }, over(ev, "backward_steps_mean", (x) => fmtNum(x, 2))),
    el("td", { class: "num" }, over(ev, "backward_steps_std", (x) => fmtNum(x, 2))),
    el("td", { class: "num" }, over(ev, "episode_reward_mean", (x) => fmtNum(x, 2))),
    el("td", { class: "num" }, over(ev, "episode_reward_std", (x) => fmtNum(x, 2))),
    el("td", { class: "num", title: hours != null ? fmtHours(hours) : null }, hours != null ? fmtNum(hours, 3) : "—"),
    el("td", { class: "num" }, ev.length ? `${ev.reduce((a, e) => a + e.n_episodes, 0)}${ev.length > 1 ? ` (${ev.length}×)` : ""}` : "not evaluated"),
    gateVerdict(m.gate, "gate"),
    ...Object.keys(OTHER).map((s) => selectionCell(m, s, deployedHow)),
    el("td", { class: "deploy-cell" }, deployedHow === "greedy" ? el("span", { class: "pill deployed" }, "deployed")
      : deployControls(m, "greedy")),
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
    el("td", { class: "num" }, "—"), el("td", { class: "num" }, o.episodes), el("td", {}, ""),
    ...Object.keys(OTHER).map(() => el("td", {}, "")), el("td", {}, ""));
}

/** "Deploy for": a checkbox per registered phantom; ticking one judges (and deploys) every model there. */
function deployForChoices(phantoms) {
  const known = new Set(phantoms.map((p) => p.id));
  deployFor = deployFor.filter((p) => known.has(p));  // a phantom removed since the link was made
  clear(document.getElementById("deploy-phantoms"), phantoms.map((p) => {
    const box = el("input", { type: "checkbox", value: p.id, checked: deployFor.includes(p.id) });
    box.addEventListener("change", async () => {
      deployFor = [...document.querySelectorAll("#deploy-phantoms input:checked")].map((b) => b.value);
      const qs = phantomsQuery();
      history.replaceState(null, "", location.pathname + (qs ? "?" + qs : "") + location.hash);
      try {
        await load();
      } catch (err) {
        showError(err, { retry: load });
      }
    });
    return el("label", { class: "nowrap" }, box, " ", p.id);
  }));
}

async function load() {
  const qs = phantomsQuery();
  const [list, current, datasets, stats] = await Promise.all([
    api(`/models${qs ? "?" + qs : ""}`), api("/deployments/current"), api("/datasets"),
    api("/operators/stats").catch(() => ({ overall: null })),
  ]);
  const byId = new Map(datasets.map((d) => [d.id, d]));
  const body = document.querySelector("#models tbody");
  clear(body, list.length ? list.map((m) => modelRow(m, byId, current))
    : el("tr", {}, el("td", { colspan: 13, class: "empty-state" }, "No models yet: a finished job registers one (Jobs page).")),
  humanRow(stats));
  clear(document.getElementById("current"), current
    ? [el("span", { class: "muted" }, "Serving "), el("strong", { id: "serving" }, `${current.model_name}:v${current.model_version}`),
      el("span", { class: "muted" }, `${OTHER[current.selection] ? `, ${OTHER[current.selection].serving},` : ""}` +
        `${current.phantoms.length ? ` for ${current.phantoms.join(", ")},` : ""} since ${fmtDateTime(current.created_at)}`)]
    : el("span", { class: "muted", id: "serving" }, "No model deployed: the policy endpoint answers 503."));
  if (location.hash) document.querySelector(location.hash)?.scrollIntoView({ block: "center" });
}

try {
  deployForChoices(await api("/phantoms"));  // once: a reload of the table keeps the focus on a ticked box
  await load();
} catch (err) {
  showError(err, { retry: load });
}
pageReady();
