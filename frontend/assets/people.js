// people.html: invite a person (POST /people) and show their sign-in link once; per person, a new link,
// an API token (robots, scripts), expire or revoke each link/session/token, sign them out everywhere
// (POST /people/{id}/sign-out). Tokens of no person (GET /tokens) below. Needs the admin scope.
import { api, clear, clearError, el, fmtDateTime, hasScope, pageReady, renderNav, requireSignIn, showError, showNotice } from "./common.js";

renderNav("people");
const who = await requireSignIn();
const form = document.getElementById("invite");
const showAll = document.getElementById("show-all");

function showSecret(what, value) {
  document.getElementById("secret-h").textContent = value.includes("#invite=") ? "Sign-in link" : "API token";
  document.getElementById("secret-what").textContent = what;
  const input = document.getElementById("secret-value");
  input.value = value;
  document.getElementById("new-secret").classList.remove("hidden");
  input.focus();
  input.select();
}

document.getElementById("secret-copy").addEventListener("click", async () => {
  const input = document.getElementById("secret-value");
  input.select();
  try { await navigator.clipboard.writeText(input.value); showNotice("Copied."); } catch { document.execCommand?.("copy"); }
});

const linkUrl = (inv) => new URL(inv.url, location.origin).href; // the service's own address

async function act(fn, done) {
  clearError();
  try {
    const out = await fn();
    if (done) done(out);
    await load();
  } catch (err) {
    showError(err);
  }
}

function tokenLine(t, person) {
  const state = el("span", { class: `pill ${t.state === "live" ? "ok" : "muted"}` }, t.state);
  const when = t.expires_at ? ` until ${fmtDateTime(t.expires_at)}` : "";
  const live = t.state === "live";
  return el("li", { dataset: { token: t.id, kind: t.kind } },
    el("span", {}, `${t.kind} #${t.id} ${t.kind === "token" ? `“${t.name}” ` : ""}`), state,
    el("span", { class: "muted small" }, ` ${t.prefix}…${live ? when : ""}`), " ",
    live ? el("button", { type: "button", class: "link", on: { click: () => act(
      () => api(`/tokens/${t.id}/expire`, { method: "POST" }), () => showNotice(`Expired ${t.kind} #${t.id} of ${person}.`)) } }, "Expire") : null, " ",
    live ? el("button", { type: "button", class: "link", on: { click: () => act(
      () => api(`/tokens/${t.id}`, { method: "DELETE" }), () => showNotice(`Revoked ${t.kind} #${t.id} of ${person}.`)) } }, "Revoke") : null);
}

function personRow(p) {
  const shown = p.tokens.filter((t) => showAll.checked || t.state === "live");
  const robot = p.role === "robot";
  return el("tr", { dataset: { person: p.name } },
    el("td", {}, p.name),
    el("td", {}, el("span", { class: "pill info", title: p.scopes.join(", ") }, p.role)),
    el("td", { class: "small" }, shown.length ? el("ul", { class: "plain" }, shown.map((t) => tokenLine(t, p.name)))
      : el("span", { class: "muted" }, "none live")),
    el("td", {},
      robot ? null : el("button", { type: "button", on: { click: () => act(
        () => api(`/people/${p.id}/links`, { method: "POST" }),
        (inv) => showSecret(`A new sign-in link for ${p.name} (${p.role}). It signs in once, until ${fmtDateTime(inv.link.expires_at)}.`, linkUrl(inv))) } },
        "New sign-in link"), " ",
      el("button", { type: "button", on: { click: () => {
        const name = prompt(`A name for ${p.name}'s new API token (e.g. bridge-lab-2):`);
        if (!name) return;
        act(() => api(`/people/${p.id}/tokens`, { method: "POST", json: { name } }),
          (t) => showSecret(`API token “${t.name}” of ${p.name} (${p.role}): send it as Authorization: Bearer …`, t.token));
      } } }, "New API token"), " ",
      el("button", { type: "button", on: { click: () => {
        if (!confirm(`Sign ${p.name} out everywhere (every sign-in, link and token)?`)) return;
        act(() => api(`/people/${p.id}/sign-out`, { method: "POST" }), (out) => showNotice(`${p.name}: ${out.revoked} revoked.`));
      } } }, "Sign out everywhere")));
}

async function load() {
  if (!hasScope(who, "admin")) {
    showError("The People page needs an admin sign-in (the admin scope).");
    return;
  }
  const [people, tokens] = await Promise.all([api("/people"), api("/tokens", { query: { all: showAll.checked } })]);
  clear(document.querySelector("#people tbody"), people.length ? people.map(personRow)
    : el("tr", {}, el("td", { colspan: 4, class: "empty-state" }, "Nobody invited yet.")));
  const other = tokens.filter((t) => t.person_id == null);
  clear(document.querySelector("#other-tokens tbody"), other.length ? other.map((t) => el("tr", { dataset: { token: t.id } },
    el("td", {}, String(t.id)), el("td", {}, t.name), el("td", { class: "small" }, t.scopes.join(", ")),
    el("td", {}, t.state),
    el("td", {}, t.state === "live" ? el("button", { type: "button", class: "link", on: { click: () => {
      if (!confirm(`Revoke token #${t.id} (${t.name})?`)) return;
      act(() => api(`/tokens/${t.id}`, { method: "DELETE" }));
    } } }, "Revoke") : null)))
    : el("tr", {}, el("td", { colspan: 5, class: "empty-state" }, "None.")));
}

form.addEventListener("submit", (ev) => {
  ev.preventDefault();
  const name = form.elements.name.value.trim();
  const role = form.elements.role.value;
  if (!name) {
    form.elements.name.setAttribute("aria-invalid", "true");
    showError("Give the person's name.");
    form.elements.name.focus();
    return;
  }
  form.elements.name.removeAttribute("aria-invalid");
  act(() => api("/people", { method: "POST", json: { name, role } }), (inv) => {
    form.reset();
    if (!inv.url) {
      showNotice(`${inv.person.name} (robot) is added: make its API token with “New API token”.`);
      return;
    }
    showSecret(`${inv.person.name} (${inv.person.role}) is invited. Send them this link; it signs in once, until `
      + `${fmtDateTime(inv.link.expires_at)}.`, linkUrl(inv));
  });
});
showAll.addEventListener("change", () => act(async () => {}));

try { await load(); } catch (err) { showError(err, { retry: load }); }
pageReady();
