// phantoms.html: the registered phantoms with a preview of each mask (GET /phantoms/{id}/mask.png), and
// registering one from a vessel-mask image: the server skeletonizes the upload and draws its centreline
// (POST /phantoms/from-mask/preview), the user clicks the outset and the target on it, and
// POST /phantoms/from-mask stores it (each point snaps to its nearest centreline node).
import {
  api, blobUrl, clear, clearError, el, fmtNum, formValues, renderNav, requireSignIn, showError, showNotice, pageReady,
} from "./common.js";

renderNav("phantoms");
await requireSignIn();

const $ = (id) => document.getElementById(id);
const form = $("register");
const canvas = $("pick-canvas");
const ctx = canvas.getContext("2d");
const COLOURS = { outset: "#2e9be0", target: "#f0a30a" };
const MAX_CANVAS_PX = 400;
const pick = { image: null, width: 0, height: 0, scale: 1, outset: null, target: null, file: null };

function draw() {
  ctx.imageSmoothingEnabled = false;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (pick.image) ctx.drawImage(pick.image, 0, 0, canvas.width, canvas.height);
  for (const which of ["outset", "target"]) {
    const p = pick[which];
    if (!p) continue;
    ctx.beginPath();
    ctx.arc((p.x + 0.5) * pick.scale, (p.y + 0.5) * pick.scale, Math.max(4, pick.scale * 2), 0, 2 * Math.PI);
    ctx.lineWidth = 2;
    ctx.strokeStyle = COLOURS[which];
    ctx.stroke();
    $(`${which}-xy`).textContent = `(${p.x}, ${p.y})`;
  }
  $("register-btn").disabled = !(pick.file && pick.outset && pick.target);
}

async function preview(file) {
  clearError();
  Object.assign(pick, { image: null, outset: null, target: null, file: null });
  $("outset-xy").textContent = $("target-xy").textContent = "—";
  $("pick").classList.add("hidden");
  draw();
  if (!file) return;
  const body = new FormData();
  body.append("image", file);
  let out;
  try {
    out = await api("/phantoms/from-mask/preview", { method: "POST", body });
  } catch (err) {
    showError(err);
    return;
  }
  const img = new Image();
  img.src = out.image;
  await img.decode();
  const scale = Math.max(1, Math.floor(MAX_CANVAS_PX / Math.max(out.width, out.height))) || 1;
  const fit = Math.min(scale, MAX_CANVAS_PX / Math.max(out.width, out.height));
  Object.assign(pick, { image: img, width: out.width, height: out.height, scale: fit, file });
  canvas.width = Math.round(out.width * fit);
  canvas.height = Math.round(out.height * fit);
  $("pick-info").textContent = `${out.width}×${out.height} px, ${out.vessel_px} vessel pixels, centreline (red) `
    + `${out.centerline_px} px. Click the outset (where the wire enters), then the target.`;
  $("pick").classList.remove("hidden");
  if (!form.elements.id.value) form.elements.id.value = file.name.replace(/\.[^.]*$/, "").replace(/[^A-Za-z0-9._-]+/g, "-").replace(/^[^A-Za-z0-9]+/, "");
  draw();
}

canvas.addEventListener("click", (ev) => {
  if (!pick.image) return;
  const r = canvas.getBoundingClientRect();
  const x = Math.min(pick.width - 1, Math.max(0, Math.floor((ev.clientX - r.left) * (canvas.width / r.width) / pick.scale)));
  const y = Math.min(pick.height - 1, Math.max(0, Math.floor((ev.clientY - r.top) * (canvas.height / r.height) / pick.scale)));
  const which = form.elements.placing.value;
  pick[which] = { x, y };
  if (which === "outset") form.elements.placing.value = "target";
  draw();
});

form.elements.image.addEventListener("change", () => preview(form.elements.image.files[0]));

form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const v = formValues(form);
  const body = new FormData();
  body.append("image", pick.file);
  body.append("id", v.id || "");
  if (v.name) body.append("name", v.name);
  for (const which of ["outset", "target"]) {
    body.append(`${which}_x`, String(pick[which].x));
    body.append(`${which}_y`, String(pick[which].y));
  }
  $("register-btn").disabled = true;
  try {
    const row = await api("/phantoms/from-mask", { method: "POST", body });
    showNotice(`Registered phantom ${row.id}.`);
    form.reset();
    await preview(null);
    await list(row.id);
  } catch (err) {
    showError(err);
    draw();
  }
});

const previews = new Map(); // phantom id -> object URL of its mask

async function list(highlight) {
  let rows;
  try {
    rows = await api("/phantoms");
  } catch (err) {
    showError(err, { retry: list });
    return;
  }
  const box = $("phantoms");
  clear(box, rows.length ? rows.map((p) => {
    const img = el("img", { alt: `vessel mask of ${p.id}`, width: 180, height: 180 });
    const card = el("article", { class: "phantom-card", dataset: { phantom: p.id }, "aria-current": p.id === highlight ? "true" : null },
      img,
      el("h3", {}, p.id),
      el("p", { class: "small muted" }, `${p.width}×${p.height} px · outset (${fmtNum(p.outset_x, 0)}, ${fmtNum(p.outset_y, 0)})`
        + ` · target (${fmtNum(p.target_x, 0)}, ${fmtNum(p.target_y, 0)})`),
      el("p", { class: "small" }, el("a", { href: `teleop.html?phantom=${encodeURIComponent(p.id)}` }, "Teleoperate"), " · ",
        el("a", { href: `episodes.html?phantom=${encodeURIComponent(p.id)}` }, "Episodes")));
    const known = previews.get(p.id);
    if (known) img.src = known;
    else blobUrl(`/phantoms/${encodeURIComponent(p.id)}/mask.png`).then((u) => { previews.set(p.id, u); img.src = u; })
      .catch((err) => showError(err));
    return card;
  }) : el("p", { class: "empty-state" }, "No phantom is registered yet."));
}

list().finally(pageReady);
