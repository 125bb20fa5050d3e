/**
 * teleop.js — browser teleoperation of the simulator (teleop.html).
 *
 * The page keeps the delivery as (phantom_id, seed, actions); every request sends all of it and the
 * server replays the simulator deterministically (POST /teleop/step), so any API process can answer.
 * The page never maps controls to actions itself: it sends what the operator did (held keys, or the
 * gamepad's sticks and R2) and the server maps it with the one function over the library's action
 * table (backend/services/teleop.py). The action buttons send an action index directly.
 *
 * Demonstrate here (demonstrate.html): teleop.html?phantom=…&seed=…&start_episode=E&start_t=T starts the
 * delivery at step T of stored episode E instead of the seed's start — every request carries
 * start {episode_id, t} and the server replays E's first T actions from its seed first; the saved
 * demonstration holds the operator's actions from there and keeps where it started.
 *
 * Targets: the Target list holds the phantom's own target and the vessel ends two or more bifurcations in
 * (GET /phantoms/{id}/targets); every request carries the chosen one as target [x, y] (null: the phantom's
 * own, or a start's episode's), teleop.html?target=x,y picks one, and the camera view rings it.
 */
import {
  api, clear, clearError, el, fmtNum, getToken, hasScope, param, renderNav, requireSignIn, setParams, showError,
  showNotice,
} from "./common.js";

const $ = (id) => document.getElementById(id);

let controls = null; // GET /teleop/controls: control period, deadzone, action table, keys
let who = null; // whoami
const delivery = { phantomId: null, seed: null, actions: [], devices: [], undos: 0, state: null, savedFor: null,
  start: null, target: null };
const phantomSizes = new Map(); // phantom id -> {width, height}
let chosenStart = null; // {episode_id, t} from the address (Demonstrate here) until "Use the usual start"
let started = false;
let chain = Promise.resolve(); // requests run one at a time, in the order the operator acted
let inFlight = 0;
let armedRestart = false; // Start with unsaved actions asks for a second click
const held = new Set(); // keys held now (KeyboardEvent.key, lower-cased)

// ----------------------------------------------------------------------------- requests
function enqueue(fn) {
  inFlight += 1;
  document.body.dataset.pending = String(inFlight); // for tests and styles: requests not yet answered
  const run = chain.then(fn).catch((err) => showError(err)).finally(() => {
    inFlight -= 1;
    document.body.dataset.pending = String(inFlight);
  });
  chain = run;
  return run;
}

/** Replay the delivery plus `extra` ({action} or {input}); `device` is recorded for an added action. */
function sendStep(extra, device) {
  return enqueue(async () => {
    if (!started) return;
    const before = delivery.actions.length;
    const state = await api("/teleop/step", {
      method: "POST",
      json: { phantom_id: delivery.phantomId, seed: delivery.seed, actions: delivery.actions, start: delivery.start,
        target: delivery.target, ...extra },
    });
    if (state.actions.length === before + 1) delivery.devices.push(device);
    delivery.actions = state.actions;
    delivery.state = state;
    if (state.appended !== null) setActiveDevice(device);
    render(state);
    remember();
  });
}

// An accidental reload must not lose a delivery: it lives in this tab's sessionStorage too.
const STORE_KEY = "casog.teleop.delivery";

function remember() {
  const { phantomId, seed, actions, devices, undos, savedFor, start, target } = delivery;
  sessionStorage.setItem(STORE_KEY, JSON.stringify({ phantomId, seed, actions, devices, undos, savedFor, start, target }));
}

function recalled() {
  try {
    const d = JSON.parse(sessionStorage.getItem(STORE_KEY) || "null");
    if (!(d && typeof d.phantomId === "string" && Number.isInteger(d.seed) && Array.isArray(d.actions))) return null;
    return { ...d, start: validStart(d.start), target: validTarget(d.target) };
  } catch {
    return null;
  }
}

function undo() {
  if (!started || !delivery.actions.length) return;
  enqueue(async () => {
    const actions = delivery.actions.slice(0, -1);
    const state = await api("/teleop/step", {
      method: "POST", json: { phantom_id: delivery.phantomId, seed: delivery.seed, actions, start: delivery.start,
        target: delivery.target },
    });
    delivery.actions = state.actions;
    delivery.devices = delivery.devices.slice(0, actions.length);
    delivery.undos += 1;
    delivery.state = state;
    render(state);
    remember();
  });
}

async function start() {
  clearError();
  const phantomId = $("phantom").value;
  const seed = Number($("seed").value);
  if (!phantomId) { showError("Choose a phantom."); return; }
  if (!Number.isInteger(seed) || seed < 0 || seed > 2147483647) {
    $("seed").setAttribute("aria-invalid", "true");
    showError("The seed must be a whole number from 0 to 2147483647.");
    return;
  }
  $("seed").removeAttribute("aria-invalid");
  const unsaved = started && delivery.actions.length > 0 && delivery.savedFor !== key();
  if (unsaved && !armedRestart) {
    armedRestart = true;
    $("start").textContent = "Discard and restart";
    showNotice("This delivery is not saved: click “Discard and restart” to start anew, or Save it first.");
    return;
  }
  armedRestart = false;
  $("start").textContent = "Start";
  Object.assign(delivery, { phantomId, seed, actions: [], devices: [], undos: 0, state: null, savedFor: null,
    start: chosenStart, target: chosenStart ? null : selectedTarget() });
  started = true;
  $("saved").classList.add("hidden");
  setActiveDevice(null);
  if (typing(document.activeElement)) document.activeElement.blur(); // the keys drive, not edit the seed
  await sendStep({}, null);
}

async function save(ev) {
  ev.preventDefault();
  clearError();
  if (!started || !delivery.actions.length) return;
  const body = {
    phantom_id: delivery.phantomId, seed: delivery.seed, actions: delivery.actions, devices: delivery.devices,
    undos: delivery.undos, notes: $("notes").value.trim() || null, start: delivery.start, target: delivery.target,
  };
  if (!getToken()) {
    const op = $("operator-id").value.trim();
    if (!op) {
      $("operator-id").setAttribute("aria-invalid", "true");
      showError("Authentication is off: enter an operator id (who operated) before saving.");
      $("operator-id").focus();
      return;
    }
    $("operator-id").removeAttribute("aria-invalid");
    body.operator_id = op;
  }
  const button = $("save");
  button.disabled = true;
  const savingKey = key();
  await enqueue(async () => {
    const out = await api("/teleop/save", { method: "POST", json: body });
    delivery.savedFor = savingKey;
    remember();
    const link = el("a", { href: `episode.html?id=${out.episode_id}`, id: "saved-link" }, `episode ${out.episode_id}`);
    const from = body.start ? ` from step ${body.start.t} of episode ${body.start.episode_id}` : "";
    clear($("saved"), "Saved ", out.created ? "" : "(it was already stored) ",
      `as session ${out.session_id}, `, link,
      ` — ${out.length} steps${from}, outcome ${out.outcome}, operator ${out.operator}.`);
    $("saved").dataset.episodeId = String(out.episode_id);
    $("saved").dataset.sessionId = String(out.session_id);
    $("saved").classList.remove("hidden");
    showNotice(`Saved: episode ${out.episode_id}.`);
  });
  updateButtons();
}

// ----------------------------------------------------------------------------- rendering
const key = () => `${delivery.phantomId}|${delivery.seed}|${startKey(delivery.start)}|${delivery.target || ""}|${delivery.actions.join(",")}`;

/** [x, y] when both are finite numbers, else null (the phantom's own target). */
function validTarget(t) {
  return Array.isArray(t) && t.length === 2 && t.every((v) => typeof v === "number" && Number.isFinite(v)) ? [t[0], t[1]] : null;
}

/** The Target list's choice: null for the phantom's own, else [x, y]. */
function selectedTarget() {
  const v = $("target").value;
  return v ? validTarget(v.split(",").map(Number)) : null;
}

/** Fill the Target list with the phantom's targets, choosing `wanted` ("x,y") when it names one of them. */
async function loadTargets(phantomId, wanted) {
  const box = $("target");
  clear(box);
  if (!phantomId) return;
  const ts = await api(`/phantoms/${encodeURIComponent(phantomId)}/targets`);
  const value = (t) => (t.own ? "" : `${t.x},${t.y}`);
  const near = wanted ? validTarget(wanted.split(",").map(Number)) : null;
  let chosen = "";
  if (near) {
    const best = ts.reduce((b, t) => (Math.hypot(t.x - near[0], t.y - near[1]) < Math.hypot(b.x - near[0], b.y - near[1]) ? t : b));
    chosen = value(best);
  }
  clear(box, ts.map((t) => el("option", { value: value(t), selected: value(t) === chosen },
    `${t.own ? "the phantom's own" : "vessel end"} (${fmtNum(t.x, 0)}, ${fmtNum(t.y, 0)}) · ${t.bifurcations} bifurcations`)));
}

/** Ring the delivery's target on the camera view. */
function markTarget(state) {
  const size = phantomSizes.get(delivery.phantomId);
  const mark = $("target-mark");
  mark.classList.toggle("hidden", !size);
  if (!size) return;
  const side = Math.max(size.width, size.height); // the frame is drawn contained in a square box
  mark.style.left = `${((state.target[0] + 0.5 + (side - size.width) / 2) / side) * 100}%`;
  mark.style.top = `${((state.target[1] + 0.5 + (side - size.height) / 2) / side) * 100}%`;
  mark.dataset.x = String(state.target[0]);
  mark.dataset.y = String(state.target[1]);
  mark.dataset.own = String(state.own_target);
  mark.title = state.own_target ? "the phantom's own target" : `target (${fmtNum(state.target[0], 0)}, ${fmtNum(state.target[1], 0)})`;
}
const startKey = (s) => (s ? `${s.episode_id}@${s.t}` : "");

/** {episode_id, t} when both are whole numbers in range (an id ≥ 1, a step ≥ 0), else null. */
function validStart(s) {
  const ok = s && Number.isInteger(s.episode_id) && s.episode_id >= 1 && s.episode_id <= 2147483647
    && Number.isInteger(s.t) && s.t >= 0 && s.t <= 2147483647;
  return ok ? { episode_id: s.episode_id, t: s.t } : null;
}

function startFromAddress() {
  const e = param("start_episode");
  const t = param("start_t");
  if (e === null && t === null) return null;
  const s = validStart({ episode_id: /^\d+$/.test(e || "") ? Number(e) : NaN, t: /^\d+$/.test(t || "") ? Number(t) : NaN });
  if (!s) showError("The address names no valid start state (start_episode and start_t must be whole numbers).");
  return s;
}

/** The Delivery panel while a start state is chosen: where, and the seed and phantom fixed to its episode's. */
function showStart() {
  const s = chosenStart;
  $("start-box").classList.toggle("hidden", !s);
  for (const id of ["seed", "new-seed", "phantom", "target"]) $(id).disabled = !!s;
  if (!s) return;
  clear($("start-text"), "Starts at step ", el("strong", {}, String(s.t)), " of ",
    el("a", { href: `episode.html?id=${s.episode_id}&t=${s.t}`, id: "start-episode-link" }, `episode ${s.episode_id}`),
    " — a state where a model's TD error is large (Demonstrate here). The simulator replays that episode to it; ",
    "the seed, the phantom and the target are the episode's, and the saved demonstration keeps where it started.");
}
const actionName = (i) => (controls ? controls.actions[i].name.replaceAll("_", " ") : String(i));

function render(state) {
  const img = $("frame");
  img.src = state.frame;
  img.alt = `camera view at step ${state.step}`;
  img.classList.remove("hidden");
  $("frame-placeholder").classList.add("hidden");
  markTarget(state);
  $("step").textContent = String(state.step);
  $("max-steps").textContent = String(state.max_steps);
  $("reward").textContent = state.reward === null ? "—" : fmtNum(state.reward, 2);
  $("total-reward").textContent = fmtNum(state.total_reward, 2);
  $("torque").textContent = fmtNum(state.torque, 3);
  const outcome = $("outcome");
  outcome.className = "pill " + (state.done ? state.outcome : "info");
  outcome.textContent = state.done ? state.outcome : state.on_path ? "in progress · on path" : "in progress · off path";
  $("note").textContent = state.done
    ? `The delivery ended (${state.outcome}): save it, or undo the last step.`
    : state.note || "";
  $("n-actions").textContent = String(state.actions.length);
  clear($("history"), state.actions.map((a, t) => el("li", {
    class: "pill", dataset: { action: String(a), device: delivery.devices[t] || "" },
    title: `step ${t + 1}: ${actionName(a)} (${delivery.devices[t] || "?"})`,
  }, `${t + 1}. ${actionName(a)}`)));
  $("history").lastElementChild?.scrollIntoView({ block: "nearest" });
  updateButtons();
}

function updateButtons() {
  const done = !!(delivery.state && delivery.state.done);
  for (const b of document.querySelectorAll("#action-grid button")) b.disabled = !started || done;
  $("undo").disabled = !started || !delivery.actions.length;
  const canUpload = hasScope(who, "upload");
  const saved = delivery.savedFor !== null && delivery.savedFor === key();
  $("save").disabled = !canUpload || !started || !delivery.actions.length || saved;
  $("save-hint").textContent = !canUpload ? "Your token lacks the upload scope: ask for one to save."
    : saved ? "This delivery is saved." : !delivery.actions.length ? "Start a delivery and take at least one step."
      : "";
}

function setActiveDevice(device) {
  const d = $("active-device");
  d.textContent = device || "none yet";
  d.classList.toggle("active", !!device);
  d.dataset.device = device || "";
}

function buildActionGrid() {
  // columns left to right as the right stick: clockwise (left) … counterclockwise (right)
  const order = [2, 1, 0, -1, -2];
  const head = { 2: "fast CW", 1: "slow CW", 0: "no rotation", "-1": "slow CCW", "-2": "fast CCW" };
  const grid = $("action-grid");
  const cells = [el("span", {}), order.map((r) => el("span", { class: "head" }, head[r]))];
  for (const [translation, label] of [[1, "forward"], [-1, "backward"]]) {
    cells.push(el("span", { class: "head" }, label));
    for (const r of order) {
      const a = controls.actions.find((x) => x.translation === translation && x.rotation === r);
      cells.push(el("button", {
        type: "button", disabled: true, dataset: { action: String(a.index) }, title: actionName(a.index),
        "aria-label": actionName(a.index),
        on: { click: () => sendStep({ action: a.index }, "buttons") },
      }, `${translation > 0 ? "↑" : "↓"}${r > 0 ? " ⟳" : r < 0 ? " ⟲" : ""}${Math.abs(r) === 2 ? "⟫" : ""}`));
    }
  }
  clear(grid, cells);
}

// ----------------------------------------------------------------------------- keyboard
function typing(target) {
  return target instanceof HTMLElement && (target.isContentEditable || ["INPUT", "TEXTAREA", "SELECT"].includes(target.tagName));
}

function onKeyDown(ev) {
  const k = ev.key.toLowerCase();
  if (!controls || !(k in controls.keys) || typing(ev.target) || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  if (k !== "shift") held.add(k);
  if (k.startsWith("arrow")) ev.preventDefault(); // no scrolling while driving
  if (ev.repeat || k === "shift" || !started) return; // one action per press; Shift only modifies
  if (delivery.state && delivery.state.done) return;
  const keys = [...held, ...(ev.shiftKey ? ["Shift"] : [])];
  sendStep({ input: { device: "keyboard", keys } }, "keyboard");
}

function onKeyUp(ev) {
  held.delete(ev.key.toLowerCase());
}

// ----------------------------------------------------------------------------- gamepad
function firstPad() {
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  for (const p of pads || []) if (p && p.connected !== false) return p;
  return null;
}

/** Every control period: read the first gamepad; a step only while the left stick is past the deadzone. */
function pollGamepad() {
  const pad = firstPad();
  if (!pad) {
    $("pad-status").textContent = "none — connect one and press any of its buttons";
    $("pad-readout").textContent = "";
    return;
  }
  const leftY = Number(pad.axes[1] || 0);
  const rightX = Number(pad.axes[2] || 0);
  const r2b = pad.buttons[7];
  const r2 = !!(r2b && (r2b.pressed || r2b.value > 0.5));
  $("pad-status").textContent = `connected (${pad.id || "gamepad"})`;
  $("pad-readout").textContent = `left stick Y ${leftY.toFixed(2)} · right stick X ${rightX.toFixed(2)} · R2 ${r2 ? "held" : "up"}`;
  if (!started || Math.abs(leftY) <= controls.deadzone) return;
  if (delivery.state && delivery.state.done) return;
  if (inFlight > 0) return; // the previous step is still being answered: skip this tick, never pile up
  sendStep({ input: { device: "gamepad", left_y: leftY, right_x: rightX, r2 } }, "gamepad");
}

// ----------------------------------------------------------------------------- start-up
async function init() {
  renderNav("teleop");
  who = await requireSignIn();
  $("operator-name").textContent = getToken() ? who.name : "—";
  $("operator-field").classList.toggle("hidden", !!getToken());
  try {
    const [c, phantoms] = await Promise.all([api("/teleop/controls"), api("/phantoms")]);
    controls = c;
    const wanted = param("phantom");
    clear($("phantom"), phantoms.map((p) => el("option", { value: p.id, selected: p.id === (wanted || "default") },
      `${p.id} (${p.width}×${p.height})`)));
    for (const p of phantoms) phantomSizes.set(p.id, { width: p.width, height: p.height });
    if (!phantoms.length) showError("No phantom is registered on this server: register one on the Phantoms page first.");
    await loadTargets($("phantom").value, param("target"));
  } catch (err) {
    showError(err, { retry: init });
    return;
  }
  $("seed").value = param("seed") ?? String(Math.floor(Math.random() * 100000));
  chosenStart = startFromAddress();
  showStart();
  $("period").textContent = String(controls.control_period_s);
  $("deadzone").textContent = String(controls.deadzone);
  $("max-steps").textContent = String(controls.max_steps);
  buildActionGrid();
  updateButtons();
  $("setup").addEventListener("submit", (ev) => { ev.preventDefault(); start(); });
  $("new-seed").addEventListener("click", () => { $("seed").value = String(Math.floor(Math.random() * 100000)); });
  $("undo").addEventListener("click", undo);
  $("phantom").addEventListener("change", () => loadTargets($("phantom").value).catch((err) => showError(err)));
  $("clear-start").addEventListener("click", () => {
    chosenStart = null;
    showStart();
    setParams({ phantom: $("phantom").value });
    showNotice("The next Start begins at the seed's usual start.");
  });
  $("save-form").addEventListener("submit", save);
  document.addEventListener("keydown", onKeyDown);
  document.addEventListener("keyup", onKeyUp);
  window.addEventListener("blur", () => held.clear()); // keys released while away never send keyup
  window.addEventListener("gamepadconnected", pollGamepad);
  setInterval(pollGamepad, controls.control_period_s * 1000);
  const previous = recalled();
  const sameStart = (p) => startKey(p.start) === startKey(chosenStart) && (!chosenStart || p.seed === Number($("seed").value));
  if (chosenStart && !(previous && previous.actions.length && sameStart(previous))) {
    if (previous && previous.actions.length && previous.savedFor === null) {
      showNotice(`This tab's unsaved delivery (${previous.actions.length} steps) was set aside for the chosen start.`);
    }
    await start(); // Demonstrate here: straight to the state
  } else if (previous && previous.actions.length && [...$("phantom").options].some((o) => o.value === previous.phantomId)) {
    $("phantom").value = previous.phantomId;
    $("seed").value = String(previous.seed);
    await loadTargets(previous.phantomId, previous.target ? previous.target.join(",") : null);
    Object.assign(delivery, { devices: [], undos: 0, savedFor: null }, previous, { state: null });
    chosenStart = delivery.start; // a delivery begun at a stored state goes on from it
    showStart();
    started = true;
    await sendStep({}, null); // replays the recalled actions
    showNotice(`Resumed the delivery of this tab (${delivery.actions.length} steps).`);
  }
  document.body.dataset.ready = "true";
}

init();
