/**
 * signin.js — the sign-in page: paste a token, or open the link `casog serve` prints
 * (signin.html#token=casog_…), which signs in and goes on to the page at once, or a person's sign-in link
 * (signin.html#invite=casog_…, from the People page or `casog token create`), which is redeemed once for a
 * browser session of that person (POST /auth/redeem) and goes on too. The token travels in the
 * URL's fragment, which the browser never sends: it stays out of access logs and Referer headers, and
 * common.js takes it out of the address bar and the history before anything else runs.
 */
import {
  api, clear, clearError, el, getToken, linkInvite, linkToken, pageReady, param, renderNav, setToken, showError, signOut,
  signOutEverywhere, whoami,
} from "./common.js";

renderNav("signin");
const form = document.getElementById("signin-form");
const input = document.getElementById("token");
const next = param("next");
// only pages of this site: never an absolute URL from the query string
const target = next && /^[\w.-]+\.html([?#].*)?$/.test(next) ? next : "episodes.html";
document.getElementById("continue").href = target;

function show(who, fresh) {
  const result = document.getElementById("result");
  document.getElementById("who-name").textContent = who.role ? `${who.name} (${who.role})` : who.name;
  clear(document.getElementById("who-scopes"), who.scopes.map((s) => el("span", { class: "pill info" }, s)), " ");
  document.getElementById("who-auth").textContent = who.auth_required ? "tokens required" : "authentication is off (development)";
  result.querySelector("h2").textContent = fresh ? "Signed in" : "Already signed in";
  result.classList.remove("hidden");
  document.getElementById("signout").classList.toggle("hidden", !getToken());
  document.getElementById("signout-everywhere").classList.toggle("hidden", !getToken() || who.person_id == null);
  if (fresh) document.getElementById("continue").focus();
}

form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const token = input.value.trim();
  input.removeAttribute("aria-invalid");
  if (!token) {
    input.setAttribute("aria-invalid", "true");
    showError("Enter an API token.");
    input.focus();
    return;
  }
  const button = document.getElementById("signin-submit");
  button.disabled = true;
  try {
    const who = await api("/auth/whoami", { token });
    setToken(token, { remember: document.getElementById("remember").checked });
    input.value = "";
    renderNav("signin");
    show(who, true);
  } catch (err) {
    input.setAttribute("aria-invalid", "true");
    document.getElementById("result").classList.add("hidden");
    showError(err);
    input.focus();
    input.select();
  } finally {
    button.disabled = false;
  }
});
document.getElementById("signout").addEventListener("click", signOut);
document.getElementById("signout-everywhere").addEventListener("click", async () => {
  if (!confirm("Sign out everywhere: end your sign-in in every browser, and revoke your unused links and tokens?")) return;
  try { await signOutEverywhere(); } catch (err) { showError(err); }
});

if (linkInvite) {
  // a person's sign-in link: traded once for a session of this tab
  api("/auth/redeem", { method: "POST", json: { link: linkInvite }, token: null }).then((out) => {
    setToken(out.token);
    location.replace(target);
  }).catch((err) => {
    setToken(null);
    renderNav("signin");
    showError(err);
    input.focus();
    pageReady();
  });
} else if (linkToken) {
  // the sign-in link: one click from the terminal to the pages
  whoami({ force: true }).then(() => location.replace(target)).catch((err) => {
    setToken(null);
    renderNav("signin");
    showError(err instanceof Error && err.status === 401
      ? "The sign-in link's token is unknown or revoked: restart casog serve for a new link, or paste a token."
      : err);
    input.focus();
    pageReady();
  });
} else if (getToken()) {
  whoami().then((who) => show(who, false)).catch(() => setToken(null));
} else {
  whoami().then((who) => { if (!who.auth_required) show(who, false); }).catch(() => {});
  input.focus();
}
pageReady();
