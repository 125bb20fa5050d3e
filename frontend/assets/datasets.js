// datasets.html: compose a dataset from an episode filter (with the number of matching episodes shown
// before creating it), list datasets with their frozen state, export (npz, LeRobot, Minari), delete the ones
// not frozen; import a LeRobot or Minari dataset (zipped, with an optional mapping file) as a session.
import {
  api, clear, clearError, download, el, fmtDateTime, formValues, renderNav, requireSignIn, showError, showNotice,
  enterSubmits, uploadForm,
  pageReady,
} from "./common.js";

renderNav("datasets");
await requireSignIn();

const form = document.getElementById("compose");
enterSubmits(form);
const FILTER_KEYS = ["operator", "outcome", "phantom", "session_id", "robot", "date_from", "date_to", "flag", "kind",
  "unflagged"];
const count = document.getElementById("match-count");

function filterOf() {
  const v = formValues(form);
  const f = {};
  for (const k of FILTER_KEYS) if (v[k] !== undefined) f[k] = v[k];
  return f;
}

/** The filter as the API's EpisodeFilter body: kind "all" is null, unflagged a boolean. */
function filterBody(f) {
  const body = { ...f };
  if (body.kind === "all") body.kind = null;
  if (body.unflagged) body.unflagged = true;
  if (body.session_id) body.session_id = Number(body.session_id);
  return body;
}

let countSeq = 0;
async function updateCount() {
  const seq = ++countSeq;
  count.textContent = "counting…";
  try {
    const page = await api("/episodes", { query: { ...filterOf(), limit: 1 } });
    if (seq !== countSeq) return;
    count.dataset.count = String(page.total);
    count.textContent = `${page.total} episode${page.total === 1 ? "" : "s"} match this filter`;
  } catch (err) {
    if (seq !== countSeq) return;
    count.textContent = "";
    showError(err);
  }
}

let timer = null;
form.querySelector("#filter-fields").addEventListener("input", () => { clearTimeout(timer); timer = setTimeout(updateCount, 250); });
form.querySelector("#filter-fields").addEventListener("change", () => { clearTimeout(timer); updateCount(); });

/** Sorted ids as runs ("1–42, 50, 53–60"): a dataset of explicit episodes lists thousands of them. */
function idRuns(ids) {
  const sorted = [...ids].sort((a, b) => a - b);
  const runs = [];
  for (const id of sorted) {
    const last = runs[runs.length - 1];
    if (last && id === last[1] + 1) last[1] = id;
    else runs.push([id, id]);
  }
  return runs.map(([a, b]) => (a === b ? `${a}` : `${a}–${b}`));
}

const MAX_RUNS_SHOWN = 4;

/** The cell that says which episodes a dataset holds: its filter, or its explicit episode ids as runs
 * (the first few, all of them in the title). The filter column is one of eight: it must wrap, never
 * widen the table past its panel. */
function describe(filter) {
  const ids = filter?.episode_ids;
  if (Array.isArray(ids)) { // a dataset of explicit episodes (POST /datasets with episode_ids)
    const runs = idRuns(ids);
    const shown = runs.length > MAX_RUNS_SHOWN ? [...runs.slice(0, MAX_RUNS_SHOWN), "…"] : runs;
    return el("td", { class: "small filter", title: `episodes ${runs.join(", ")}` },
      `${ids.length} episode${ids.length === 1 ? "" : "s"} by id: `,
      shown.flatMap((r, i) => [i ? ", " : "", el("span", { class: "nowrap" }, r)]));
  }
  const parts = Object.entries(filter || {}).filter(([, v]) => v !== null && v !== undefined && v !== "")
    .map(([k, v]) => `${k}=${v}`);
  return el("td", { class: "small filter" }, parts.length ? parts.join(", ") : "all episodes");
}

// Export formats (GET /datasets/{id}/export.zip?format=…): our .npz folder, LeRobotDataset v3, Minari.
const EXPORT_FORMATS = [["npz", ".npz folder"], ["lerobot", "LeRobot v3"], ["minari", "Minari"]];

async function exportZip(ds, btn, format) {
  btn.disabled = true;
  try {
    await download(`/datasets/${ds.id}/export.zip`, `${ds.name}${format === "npz" ? "" : "-" + format}.zip`, { format });
  } catch (err) {
    showError(err);
  } finally {
    btn.disabled = false;
  }
}

async function remove(ds) {
  if (!confirm(`Delete dataset “${ds.name}” (${ds.n_episodes} episodes)? The episodes stay.`)) return;
  clearError();
  try {
    await api(`/datasets/${ds.id}`, { method: "DELETE" });
    showNotice(`Dataset “${ds.name}” deleted.`);
    await loadList();
  } catch (err) {
    showError(err);
  }
}

async function freeze(ds) {
  if (!confirm(`Freeze dataset “${ds.name}”? Its ${ds.n_episodes} episodes are then fixed and it can no longer be deleted.`)) return;
  clearError();
  try {
    await api(`/datasets/${ds.id}/freeze`, { method: "POST" });
    showNotice(`Dataset “${ds.name}” frozen.`);
    await loadList();
  } catch (err) {
    showError(err);
  }
}

async function loadList() {
  const list = await api("/datasets");
  const body = document.querySelector("#datasets tbody");
  clear(body, list.length ? list.slice().reverse().map((ds) => {
    const exportFmt = el("select", { "aria-label": `Export format of dataset ${ds.name}` },
      EXPORT_FORMATS.map(([v, label]) => el("option", { value: v }, label)));
    const exportBtn = el("button", { type: "button", "aria-label": `Export dataset ${ds.name} as a zip` }, "Export");
    exportBtn.addEventListener("click", () => exportZip(ds, exportBtn, exportFmt.value));
    return el("tr", { dataset: { datasetId: ds.id, name: ds.name } },
      el("td", {}, ds.id),
      el("td", {}, el("strong", {}, ds.name)),
      el("td", { class: "muted" }, ds.description || ""),
      el("td", { class: "num" }, ds.n_episodes),
      describe(ds.filter),
      el("td", { class: "nowrap" }, fmtDateTime(ds.created_at)),
      el("td", {}, ds.frozen_at
        ? el("span", { class: "pill info", title: `frozen since ${fmtDateTime(ds.frozen_at)}` }, "frozen")
        : el("span", { class: "pill" }, "editable")),
      el("td", {}, el("div", { class: "row" },
        el("a", { class: "button", href: `jobs.html?dataset_id=${ds.id}` }, "Train…"),
        el("span", { class: "row nowrap" }, exportFmt, exportBtn),
        ds.frozen_at ? null : el("button", { type: "button", "aria-label": `Freeze dataset ${ds.name}`,
          on: { click: () => freeze(ds) } }, "Freeze"),
        ds.frozen_at ? null : el("button", { type: "button", class: "danger", "aria-label": `Delete dataset ${ds.name}`,
          on: { click: () => remove(ds) } }, "Delete"))),
    );
  }) : el("tr", {}, el("td", { colspan: 8, class: "empty-state" }, "No datasets yet: compose one above.")));
}

form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const v = formValues(form);
  const btn = document.getElementById("create");
  btn.disabled = true;
  try {
    // An empty name goes to the server too: its answer is the message the user sees.
    const ds = await api("/datasets", { method: "POST", json: {
      name: v.name ?? "", description: v.description ?? null, filter: filterBody(filterOf()) } });
    showNotice(`Dataset “${ds.name}” created with ${ds.n_episodes} episodes.`);
    form.elements.name.value = "";
    form.elements.description.value = "";
    await loadList();
  } catch (err) {
    showError(err);
    if (err.field && /name/.test(err.field)) form.elements.name.focus();
  } finally {
    btn.disabled = false;
  }
});

try {
  const [ops, phantoms, sessions] = await Promise.all([api("/operators"), api("/phantoms"),
    api("/sessions", { query: { limit: 1000 } })]);
  for (const o of ops) form.elements.operator.append(el("option", { value: o.anon_id }, o.anon_id));
  for (const p of phantoms) form.elements.phantom.append(el("option", { value: p.id }, p.id));
  // newest first: "just my upload" is usually the last one
  for (const s of [...sessions].reverse()) {
    const by = s.uploaded_by ? `, by ${s.uploaded_by}` : "";
    form.elements.session_id.append(el("option", { value: s.id },
      `#${s.id} ${s.operator.anon_id} @ ${s.phantom_id}, ${s.date}${by} (${s.episode_ids.length})`));
  }
  const robots = [...new Set(sessions.map((s) => s.robot).filter(Boolean))].sort();
  for (const r of robots) form.elements.robot.append(el("option", { value: r }, r));
  await Promise.all([loadList(), updateCount()]);
} catch (err) {
  showError(err, { retry: () => location.reload() });
}
// ----------------------------------------------------------------------------- import
const MAX_MAPPING_BYTES = 64 * 1024; // the server's bound (backend/services/interchange.py)
const importForm = document.getElementById("import");
const importBar = document.getElementById("import-progress");
const importStatus = document.getElementById("import-status");
const importButton = document.getElementById("import-submit");

function importFailed(message) {
  importStatus.className = "small import-failed";
  importStatus.dataset.state = "error";
  importStatus.textContent = message;
}

importForm.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const archive = importForm.elements.archive.files[0];
  const mappingFile = importForm.elements.mapping.files[0];
  if (!archive) { importFailed("Choose the dataset's .zip file first."); return; }
  const body = new FormData();
  body.append("format", importForm.elements.format.value);
  const notes = importForm.elements.notes.value.trim();
  if (notes) body.append("metadata", JSON.stringify({ notes }));
  if (mappingFile) {
    if (mappingFile.size > MAX_MAPPING_BYTES) {
      importFailed(`The mapping file is ${mappingFile.size} bytes; at most ${MAX_MAPPING_BYTES}.`);
      return;
    }
    body.append("mapping", await mappingFile.text());
  }
  body.append("archive", archive, archive.name);
  importButton.disabled = true;
  importBar.classList.remove("hidden");
  importBar.max = archive.size || 1;
  importBar.value = 0;
  importStatus.className = "small";
  importStatus.dataset.state = "sending";
  importStatus.textContent = `Sending ${archive.name}…`;
  try {
    const session = await uploadForm("/imports", body, { onProgress: (done, total) => {
      importBar.max = total || archive.size || 1;
      importBar.value = done;
      if (total && done >= total) importStatus.textContent = "Sent; the server is reading the dataset and storing its episodes…";
    } });
    const n = session.episode_ids.length;
    importStatus.dataset.state = "done";
    importStatus.dataset.session = String(session.id);
    clear(importStatus, `${session.created ? "Imported" : "Already stored:"} session ${session.id}, ${n} episode`
      + `${n === 1 ? "" : "s"} (operator ${session.operator.anon_id}, phantom ${session.phantom_id}). `,
    el("a", { href: `episode.html?id=${session.episode_ids[0]}` }, "Review its first episode"));
    importForm.reset();
    updateCount();
  } catch (err) {
    importFailed(`Not imported: ${err.message}`);
  } finally {
    importButton.disabled = false;
    importBar.classList.add("hidden");
  }
});

pageReady();
