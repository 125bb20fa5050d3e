/**
 * demonstrate.js — Demonstrate here (demonstrate.html, issue 11 item 4).
 *
 * For a chosen phantom and model, GET /hotspots ranks the phantom's regions (pieces of its centreline
 * branches) by the mean |TD error| the worker stored for the model, and its states (steps of stored
 * episodes) by |TD error|. The page draws the phantom with each region coloured by its mean |δ|, numbers
 * the top states on it, and lists both; "Demonstrate here" opens the teleoperation page with the
 * simulator placed at that state (teleop.html?phantom=…&seed=…&start_episode=…&start_t=…), where the
 * server replays the episode to it. Nothing is computed here but colours.
 */
import {
  api, blobUrl, clear, clearError, el, fmtInt, fmtNum, pageReady, param, renderNav, requireSignIn, setParams,
  showError,
} from "./common.js";

const $ = (id) => document.getElementById(id);
const REGIONS_SHOWN = 12; // the table lists the worst regions with steps; the map shows all of them
const STOPS = [[253, 230, 138], [245, 158, 11], [185, 28, 28]]; // pale yellow → amber → dark red (the CSS bar)
const NO_DATA = "#7d8891";

let phantoms = [];
let maskImage = null; // {phantomId, img}
let shown = null; // the last GET /hotspots answer
let selected = null; // {kind: "region"|"state", id}

/** Colour of a value in [0, 1] on the scale. */
function heat(x) {
  const t = Math.max(0, Math.min(1, x)) * (STOPS.length - 1);
  const i = Math.min(STOPS.length - 2, Math.floor(t));
  const f = t - i;
  const c = STOPS[i].map((v, k) => Math.round(v + f * (STOPS[i + 1][k] - v)));
  return `rgb(${c[0]}, ${c[1]}, ${c[2]})`;
}

function teleopHref(s) {
  const q = new URLSearchParams({ phantom: shown.phantom_id, seed: String(s.seed), start_episode: String(s.episode_id),
    start_t: String(s.t), model_id: String(shown.model_id) });
  return `teleop.html?${q}`;
}

/** "Demonstrate here" for a state: a link to the teleoperation page, or why the simulator cannot go there. */
function demonstrateCell(s) {
  if (!s) return el("td", {}, "—");
  if (!s.replayable) {
    return el("td", {},
      el("button", { type: "button", disabled: true, title: s.why_not }, "Demonstrate here"),
      el("span", { class: "why small muted" }, s.why_not));
  }
  return el("td", {}, el("a", {
    class: "button primary demonstrate", href: teleopHref(s),
    dataset: { episodeId: String(s.episode_id), t: String(s.t) },
    title: `start a teleoperated delivery at step ${s.t} of episode ${s.episode_id}`,
  }, "Demonstrate here"));
}

// ----------------------------------------------------------------------------- the map
function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error("the phantom's mask image did not load"));
    img.src = url;
  });
}

/** The vessel mask as light-grey vessels on a transparent canvas of the phantom's size. */
async function vesselLayer(phantom) {
  if (!maskImage || maskImage.phantomId !== phantom.id) {
    const url = await blobUrl(`/phantoms/${encodeURIComponent(phantom.id)}/mask.png`, maskImage && maskImage.url);
    const img = await loadImage(url);
    const layer = document.createElement("canvas");
    layer.width = phantom.width;
    layer.height = phantom.height;
    const g = layer.getContext("2d");
    g.drawImage(img, 0, 0);
    const px = g.getImageData(0, 0, layer.width, layer.height);
    for (let i = 0; i < px.data.length; i += 4) {
      const vessel = px.data[i] > 127;
      px.data.set(vessel ? [222, 226, 230, 255] : [0, 0, 0, 0], i);
    }
    g.putImageData(px, 0, 0);
    maskImage = { phantomId: phantom.id, url, layer };
  }
  return maskImage.layer;
}

async function drawMap(h) {
  const phantom = phantoms.find((p) => p.id === h.phantom_id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  const k = canvas.width / Math.max(phantom.width, phantom.height);
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.fillStyle = "#f4f6f7";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(await vesselLayer(phantom), 0, 0, phantom.width * k, phantom.height * k);
  const top = Math.max(...h.regions.map((g) => g.mean_abs_td_error ?? 0), 0);
  const xy = ([x, y]) => [x * k, y * k];
  ctx.lineCap = "round";
  ctx.lineJoin = "round";
  const order = [...h.regions].sort((a, b) => (a.mean_abs_td_error ?? -1) - (b.mean_abs_td_error ?? -1));
  for (const g of order) { // the worst drawn last, on top
    ctx.beginPath();
    g.points.forEach((p, i) => (i ? ctx.lineTo(...xy(p)) : ctx.moveTo(...xy(p))));
    const none = g.mean_abs_td_error === null;
    ctx.setLineDash(none ? [2, 3] : []);
    ctx.lineWidth = none ? 1.5 : 2.4 * k;
    ctx.strokeStyle = none ? NO_DATA : heat(top > 0 ? g.mean_abs_td_error / top : 0);
    ctx.stroke();
  }
  ctx.setLineDash([]);
  const pick = selected && selected.kind === "region" ? h.regions.find((g) => g.id === selected.id) : null;
  if (pick) {
    ctx.beginPath();
    pick.points.forEach((p, i) => (i ? ctx.lineTo(...xy(p)) : ctx.moveTo(...xy(p))));
    ctx.lineWidth = 3.6 * k;
    ctx.strokeStyle = "rgba(11, 110, 138, 0.55)";
    ctx.stroke();
  }
  const dot = (x, y, r, fill, text) => {
    ctx.beginPath();
    ctx.arc(x * k, y * k, r, 0, 2 * Math.PI);
    ctx.fillStyle = fill;
    ctx.fill();
    if (text) {
      ctx.fillStyle = "#fff";
      ctx.font = "bold 11px system-ui, sans-serif";
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText(text, x * k, y * k + 0.5);
    }
  };
  dot(phantom.outset_x, phantom.outset_y, 5, "#0b6e8a");
  dot(phantom.target_x, phantom.target_y, 6, "#1d7a46");
  h.states.slice(0, 20).forEach((s, i) => {
    const on = selected && selected.kind === "state" && selected.id === `${s.episode_id}:${s.t}`;
    dot(s.tip_x, s.tip_y, on ? 10 : 8, on ? "#0b6e8a" : "rgba(31, 41, 51, 0.85)", String(i + 1));
  });
  $("scale-max").textContent = top > 0 ? fmtNum(top, 3) : "—";
  canvas.dataset.regions = String(h.regions.length);
  canvas.dataset.drawn = `${h.model_id}:${h.phantom_id}:${h.region_px}`;
}

// ----------------------------------------------------------------------------- the tables
function select(kind, id) {
  selected = selected && selected.kind === kind && selected.id === id ? null : { kind, id };
  for (const tr of document.querySelectorAll("#states tbody tr, #regions tbody tr")) {
    tr.classList.toggle("selected", !!selected && tr.dataset.kind === selected.kind && tr.dataset.key === String(selected.id));
  }
  drawMap(shown).catch((err) => showError(err));
}

function render(h) {
  shown = h;
  selected = null;
  const byId = new Map(h.regions.map((g) => [g.id, g]));
  const top = Math.max(...h.regions.map((g) => g.mean_abs_td_error ?? 0), 0);
  const regionName = (id) => {
    const g = byId.get(id);
    return g ? `branch ${g.branch}, ${fmtInt(g.depth_start)}–${fmtInt(g.depth_end)} px` : String(id);
  };
  clear($("states").tBodies[0], h.states.length ? h.states.map((s, i) => el("tr", {
    dataset: { kind: "state", key: `${s.episode_id}:${s.t}`, episodeId: String(s.episode_id), t: String(s.t) },
  },
  el("td", {}, el("span", { class: "marker-no" }, String(i + 1))),
  el("td", {}, el("a", { href: `episode.html?id=${s.episode_id}&t=${s.t}&td_model=${h.model_id}` }, s.episode_name)),
  el("td", { class: "num" }, String(s.t)),
  el("td", { class: "num" }, fmtNum(Math.abs(s.td_error), 3)),
  el("td", { class: "nowrap" }, `${fmtNum(s.tip_x, 1)}, ${fmtNum(s.tip_y, 1)}`),
  el("td", {}, el("button", { type: "button", class: "link", on: { click: () => select("state", `${s.episode_id}:${s.t}`) },
    title: "show it on the map" }, regionName(s.region_id))),
  el("td", { class: "num" }, String(s.n_demonstrations)),
  demonstrateCell(s),
  )) : el("tr", {}, el("td", { colspan: 8, class: "empty-state" }, "No stored TD errors of this model on this phantom.")));

  const visited = h.regions.filter((g) => g.n_steps > 0);
  clear($("regions").tBodies[0], visited.length ? visited.slice(0, REGIONS_SHOWN).map((g) => el("tr", {
    dataset: { kind: "region", key: String(g.id), regionId: String(g.id) },
  },
  el("td", {}, el("span", { class: "heat-swatch", style: { background: heat(top > 0 ? g.mean_abs_td_error / top : 0) } }),
    el("button", { type: "button", class: "link", on: { click: () => select("region", g.id) }, title: "show it on the map" },
      g.label)),
  el("td", { class: "num" }, fmtInt(g.n_steps)),
  el("td", { class: "num" }, fmtNum(g.mean_abs_td_error, 3)),
  el("td", { class: "num" }, fmtNum(g.max_abs_td_error, 3)),
  el("td", { class: "num" }, String(g.n_demonstrations)),
  demonstrateCell(g.worst),
  )) : el("tr", {}, el("td", { colspan: 6, class: "empty-state" }, "No region has steps with TD errors.")));
  $("regions-more").textContent = visited.length > REGIONS_SHOWN
    ? `${visited.length - REGIONS_SHOWN} more regions with steps are coloured on the map; ${h.regions.length - visited.length} have none.`
    : `${h.regions.length - visited.length} of ${h.regions.length} regions have no steps with TD errors (dashed on the map).`;
  $("summary").textContent = `${fmtInt(h.n_steps)} stored TD errors of model ${h.model_id} on phantom ${h.phantom_id}; `
    + `${visited.length} of ${h.regions.length} regions visited. Numbers mark the top states.`;
  return drawMap(h);
}

// ----------------------------------------------------------------------------- choices and loading
async function loadModels(phantomId, wanted) {
  const models = await api("/hotspots/models", { query: { phantom_id: phantomId } });
  clear($("model"), models.map((m) => el("option", { value: String(m.id), selected: String(m.id) === wanted },
    `${m.name} v${m.version} (${m.algorithm}, ${fmtInt(m.n_steps)} steps)`)));
  const hint = $("empty");
  hint.classList.toggle("hidden", models.length > 0);
  hint.textContent = models.length ? "" : `No model has TD errors on phantom ${phantomId} yet: train one (Jobs page) — `
    + "the worker stores a model's TD errors on its dataset after training.";
  $("show").disabled = !models.length;
  return models;
}

async function show() {
  clearError();
  const modelId = $("model").value;
  const phantomId = $("phantom").value;
  if (!modelId) { // no model with TD errors on this phantom: nothing to rank
    shown = null;
    for (const t of ["states", "regions"]) clear($(t).tBodies[0]);
    $("summary").textContent = "";
    $("regions-more").textContent = "";
    return;
  }
  const query = { model_id: modelId, phantom_id: phantomId, region_px: $("region-px").value,
    per_episode: $("per-episode").value, limit: 20 };
  setParams({ phantom: phantomId, model_id: modelId, region_px: query.region_px, per_episode: query.per_episode });
  const h = await api("/hotspots", { query });
  await render(h);
}

async function init() {
  renderNav("demonstrate");
  await requireSignIn();
  try {
    phantoms = await api("/phantoms");
    const wanted = param("phantom") || "default";
    clear($("phantom"), phantoms.map((p) => el("option", { value: p.id, selected: p.id === wanted },
      `${p.id} (${p.width}×${p.height})`)));
    for (const [id, name] of [["region-px", "region_px"], ["per-episode", "per_episode"]]) {
      const v = param(name);
      if (v && [...$(id).options].some((o) => o.value === v)) $(id).value = v;
    }
    if (!phantoms.length) {
      showError("No phantom is registered on this server.");
    } else {
      await loadModels($("phantom").value, param("model_id"));
      await show();
    }
  } catch (err) {
    showError(err, { retry: init });
  }
  $("choose").addEventListener("submit", (ev) => { ev.preventDefault(); show().catch((err) => showError(err)); });
  $("phantom").addEventListener("change", () => loadModels($("phantom").value, null).then(show)
    .catch((err) => showError(err)));
  for (const id of ["model", "region-px", "per-episode"]) {
    $(id).addEventListener("change", () => show().catch((err) => showError(err)));
  }
  pageReady();
}

init();
