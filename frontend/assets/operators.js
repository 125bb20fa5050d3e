// operators.html: the per-operator statistics (GET /operators/stats) laid out like the paper's Table 3:
// one column per operator plus the mean, one row per measure; below, the same episodes phantom by phantom
// (GET /operators/stats with each phantom, the other filters kept), and each operator on each phantom
// (the first response's by_phantom: episodes, success and mean steps).
import { api, clear, clearError, el, fmtNum, fmtPct, formValues, param, renderNav, requireSignIn, setParams, showError, enterSubmits, pageReady } from "./common.js";

renderNav("operators");
await requireSignIn();

const form = document.getElementById("filters");
enterSubmits(form);
const KEYS = ["phantom", "date_from", "date_to", "kind", "unflagged"];
const ROWS = [
  ["Success rate", (c) => `${c.successes}/${c.episodes}`, "success"],
  ["Mean backward steps", (c) => fmtNum(c.mean_backward_steps, 2), "backward"],
  ["Mean episode reward", (c) => fmtNum(c.mean_episode_reward, 2), "reward"],
  ["Mean high-speed rotation", (c) => fmtNum(c.mean_high_speed_rotations, 2), "high"],
  ["Mean low-speed rotation", (c) => fmtNum(c.mean_low_speed_rotations, 2), "low"],
];

async function load() {
  clearError();
  const f = formValues(form);
  setParams(f);
  let table;
  try {
    table = await api("/operators/stats", { query: f });
  } catch (err) {
    showError(err, { retry: load });
    return;
  }
  const cols = [...table.operators, ...(table.overall ? [{ ...table.overall, operator: "Mean" }] : [])];
  const t = document.getElementById("stats");
  clear(t.tHead, el("tr", {}, el("th", { scope: "col" }, "Operator performance"),
    cols.map((c, i) => el("th", { scope: "col", class: "num", dataset: { operator: i < table.operators.length ? c.operator : "all" } },
      i < table.operators.length ? el("a", { href: `episodes.html?operator=${encodeURIComponent(c.operator)}` }, c.operator) : c.operator))));
  clear(t.tBodies[0], cols.length ? ROWS.map(([name, fmt, key]) => el("tr", { dataset: { row: key } },
    el("th", { scope: "row" }, name),
    cols.map((c) => el("td", { class: "num" }, fmt(c))))) : el("tr", {}, el("td", { class: "empty-state" }, "No episodes match.")));
  document.getElementById("stats-note").textContent = table.overall
    ? `${table.overall.episodes} episodes of ${table.operators.length} operator${table.operators.length === 1 ? "" : "s"}; `
      + "“Mean” is over all of them (not the mean of the columns). A dash: no successful delivery to average."
    : "";
  byOperatorAndPhantom(table.by_phantom);
  await byPhantom(f);
}

/** One row per operator and phantom (the same response's ``by_phantom``). */
function byOperatorAndPhantom(rows) {
  clear(document.querySelector("#by-operator-phantom tbody"), rows.length ? rows.map((r) =>
    el("tr", { dataset: { operator: r.operator, phantom: r.phantom } },
      el("th", { scope: "row" }, el("a", { href: `episodes.html?operator=${encodeURIComponent(r.operator)}&phantom=${encodeURIComponent(r.phantom)}` }, r.operator)),
      el("td", {}, r.phantom),
      el("td", { class: "num" }, String(r.episodes)),
      el("td", { class: "num", title: `${r.successes} of ${r.episodes}` }, `${r.successes}/${r.episodes} (${fmtPct(r.success_rate, 0)})`),
      el("td", { class: "num" }, fmtNum(r.mean_steps, 1)),
      el("td", { class: "num" }, fmtNum(r.mean_backward_steps, 2))))
    : el("tr", {}, el("td", { colspan: 6, class: "empty-state" }, "No episodes match.")));
}

async function byPhantom(f) {
  const ids = f.phantom ? [f.phantom] : [...form.elements.phantom.options].map((o) => o.value).filter(Boolean);
  let rows;
  try {
    rows = await Promise.all(ids.map(async (id) => [id, await api("/operators/stats", { query: { ...f, phantom: id } })]));
  } catch (err) {
    showError(err, { retry: load });
    return;
  }
  const shown = rows.filter(([, t]) => t.overall);
  clear(document.querySelector("#by-phantom tbody"), shown.length ? shown.map(([id, t]) => el("tr", { dataset: { phantom: id } },
    el("th", { scope: "row" }, el("a", { href: `episodes.html?phantom=${encodeURIComponent(id)}` }, id)),
    el("td", { class: "num" }, String(t.operators.length)),
    el("td", { class: "num" }, `${t.overall.successes}/${t.overall.episodes}`),
    el("td", { class: "num" }, fmtNum(t.overall.mean_backward_steps, 2)),
    el("td", { class: "num" }, fmtNum(t.overall.mean_episode_reward, 2))))
    : el("tr", {}, el("td", { colspan: 5, class: "empty-state" }, "No episodes match.")));
}

try {
  const phantoms = await api("/phantoms");
  for (const p of phantoms) form.elements.phantom.append(el("option", { value: p.id }, p.id));
} catch (err) { showError(err); }
for (const k of KEYS) {
  const v = param(k), input = form.elements[k];
  if (v === null || !input) continue;
  if (input.type === "checkbox") input.checked = v === "true"; else input.value = v;
}
form.addEventListener("submit", (ev) => { ev.preventDefault(); load(); });
load().finally(pageReady);
