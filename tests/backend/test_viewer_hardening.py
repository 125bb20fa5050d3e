"""Hardening II (issue 31), the viewer and the smaller points:

- what a user named reaches viser's markdown only as literal text (``data.plain``), checked by a CommonMark
  parser and, end to end, in Chromium: no element of a hostile dataset name appears, no script of it runs;
- the proxied viewer's page gets a Content-Security-Policy whose ``script-src`` names viser's own bundle
  (by hash) and nothing else, ``connect-src 'self'``; everything else under ``/viewer/`` runs no script;
- the viewer's own port refuses a straight request — ``Host: evil.example``, no proof, a replayed or stale
  proof — with neither the page (200) nor the websocket (101), against a real running viewer;
- the viewer child stops with ``casog serve`` on SIGTERM, SIGINT and even SIGKILL, and a child that
  ignores SIGTERM is killed all the same;
- authentication off is refused with ``CASOG_ALLOWED_HOSTS='*'`` or a non-loopback viewer host;
- a robot token reads, drives and closes only its own policy sessions (another's: the unknown id's 404);
- a full disk is a 507 with a clear message, and nothing is stored;
- ``GET /algorithms`` is a constant: built without importing torch, once, answered on the event loop.
"""

from __future__ import annotations

import base64
import errno
import hashlib
import html
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import numpy as np
import pytest

from backend.runtime import Runtime
from backend.viewer import csp, data, identity
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, upload
from tests.backend.test_cli import alive, env_for, free_port

HOSTILE_NAMES = [
    '<iframe srcdoc="<script>parent.__pwned=1;parent.sessionStorage.getItem(\'casog.token\')</script>">',
    "<img src=x onerror=\"window.__pwned=2\">",
    "![x](../../../etc/passwd) [click](javascript:window.__pwned=3) <script>window.__pwned=4</script>",
    "**bold** `code` | a | b |\n# heading\n\n    indented {window.__pwned} &lt;b&gt; \\<i>",
]


# ---- the text that reaches viser ---------------------------------------------------------------------------


def escaped(text: str) -> str:
    """``text`` as a CommonMark renderer writes literal text (markdown-it: & < > and ")."""
    return html.escape(text, quote=False).replace('"', "&quot;")


def render_commonmark(md: str) -> str:
    """Markdown → HTML as a CommonMark parser with raw HTML on renders it (viser's react-markdown with
    rehype-raw-like handling, GFM tables on)."""
    from markdown_it import MarkdownIt

    return MarkdownIt("commonmark", {"html": True}).enable("table").render(md)


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_plain_text_renders_as_exactly_itself(name: str) -> None:
    from viser._gui_handles import _parse_markdown

    text = data.plain(name, limit=10_000)
    flat = " ".join(name.split())  # line breaks are spaces; nothing else changes
    assert render_commonmark(text) == f"<p>{escaped(flat)}</p>\n"
    assert "<" not in text.replace("\\<", "")  # every < escaped
    assert _parse_markdown(text, None) == text  # viser's server reads no file for ![..](..)


def test_plain_text_is_bounded_and_one_line() -> None:
    assert data.plain("a" * 500, limit=20) == "a" * 19 + "…"
    assert data.plain("a\u2028b\u200bc\x00d\r\ne") == "a b c d e"


def test_the_note_of_a_dataset_with_a_hostile_name_is_escaped(client, runtime: Runtime) -> None:
    """The viewer's note names the dataset of the job that will give the episode TD errors: a train-scope
    user chooses that name."""
    [episode_id] = upload(client, [make_episode([0, 5, 1], seed=4, name="hostile")])["episode_ids"]
    name = HOSTILE_NAMES[0] + HOSTILE_NAMES[1]
    ds = client.post("/api/v1/datasets", json={"name": name, "episode_ids": [episode_id]})
    assert ds.status_code == 201, ds.text
    job = client.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": ds.json()["id"], "preset": "smoke"})
    assert job.status_code == 202, job.text
    with runtime.sessions() as db:
        note = data.no_td_errors_note(db, episode_id)
    rendered = render_commonmark(note)
    assert "<iframe" not in rendered and "<img" not in rendered and "<script" not in rendered, rendered
    assert escaped(name) in rendered  # shown, as text
    assert rendered.startswith("<p><strong>No TD errors yet</strong>")  # the note's own markup stays


# ---- the page's policy ----------------------------------------------------------------------------------


def viser_page() -> str:
    import viser

    return (Path(viser.__file__).parent / "client" / "build" / "index.html").read_text()


def directives(policy: str) -> dict[str, list[str]]:
    return {d.split()[0]: d.split()[1:] for d in (p.strip() for p in policy.split(";")) if d}


def test_the_pages_policy_names_exactly_vizers_scripts() -> None:
    page = viser_page()
    policy = directives(csp.page_policy(page))
    scripts = policy["script-src"]
    hashes = [s for s in scripts if s.startswith("'sha256-")]
    assert len(hashes) == 2 and set(scripts) == {*hashes, "'wasm-unsafe-eval'"}, scripts  # loader + bundle
    for loose in ("'self'", "'unsafe-inline'", "'unsafe-eval'", "'strict-dynamic'", "*", "data:", "blob:"):
        assert loose not in scripts
    # the loader as written, and the bundle as the loader will insert it
    m = csp._SCRIPT.search(page)
    assert f"'sha256-{base64.b64encode(hashlib.sha256(m.group(2).encode()).digest()).decode()}'" in hashes
    bundle = csp._bundle_script(dict(csp._ATTR.findall(m.group(1))))
    assert len(bundle) > 1_000_000 and "viser" in bundle  # the decompressed client
    assert policy["connect-src"][0] == "'self'" and "*" not in policy["connect-src"]
    assert policy["default-src"] == ["'none'"] and policy["frame-ancestors"] == ["'none'"]
    assert policy["object-src"] == ["'none'"] and policy["base-uri"] == ["'none'"]
    # a page this module cannot take apart allows less, never more
    broken = page.replace('data-cs="', 'data-cs="9', 1)  # a bundle past the bound: not decoded
    assert directives(csp.page_policy(broken))["script-src"] == [hashes[0], "'wasm-unsafe-eval'"]
    assert directives(csp.page_policy("<p>no script</p>"))["script-src"] == ["'none'", "'wasm-unsafe-eval'"]


# ---- a real viewer behind a real service --------------------------------------------------------------------


def raw_request(port: int, lines: list[str]) -> tuple[int, dict[str, str]]:
    """Send a request as written (the Host header exactly as given); (status, headers) of the answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    head = buf.split(b"\r\n\r\n", 1)[0].decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in head[1:] if ":" in ln)}
    return int(head[0].split()[1]), headers


def upgrade(host: str, extra: dict[str, str] | None = None) -> list[str]:
    import viser

    return ["GET / HTTP/1.1", f"Host: {host}", "Upgrade: websocket", "Connection: Upgrade",
            f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}", "Sec-WebSocket-Version: 13",
            f"Sec-WebSocket-Protocol: viser-v{viser.__version__}",
            *(f"{k}: {v}" for k, v in (extra or {}).items())]


def page_request(host: str, extra: dict[str, str] | None = None) -> list[str]:
    return ["GET / HTTP/1.1", f"Host: {host}", "Connection: close", *(f"{k}: {v}" for k, v in (extra or {}).items())]


@pytest.mark.parametrize("engine_kind", ["sqlite"])
def test_the_viewers_port_refuses_every_request_not_from_the_proxy(runtime: Runtime, proxied_viewer) -> None:
    api, viewer = proxied_viewer
    port, key = viewer.port, identity.instance_key(runtime.settings)
    local = f"127.0.0.1:{port}"

    # DNS rebinding: a page on evil.example re-pointed at 127.0.0.1, no proof — neither page nor websocket
    for lines in (page_request(f"evil.example:{port}"), upgrade(f"evil.example:{port}"),
                  page_request(local), upgrade(local)):  # ... nor from this machine without the proof
        status, headers = raw_request(port, lines)
        assert status == 403, (lines[1], status)
        assert identity.PROOF_HEADER.lower() not in headers
    # the proxy's proof, but for another Host: still refused
    _, proof = identity.upstream_headers(key)
    assert raw_request(port, upgrade(f"evil.example:{port}", proof))[0] == 403
    # another deployment's key, a stale proof, a proof used before
    assert raw_request(port, page_request(local, identity.upstream_headers(b"x" * 32)[1]))[0] == 403
    challenge = identity.new_challenge()
    stale = {identity.CHALLENGE_HEADER: challenge,
             identity.REQUEST_HEADER: identity.sign_request(key, challenge, now=time.time() - 3600)}
    assert raw_request(port, page_request(local, stale))[0] == 403
    _, proof = identity.upstream_headers(key)
    status, headers = raw_request(port, upgrade(local, proof))
    assert status == 101 and identity.proof_ok(key, proof[identity.CHALLENGE_HEADER],
                                               headers.get(identity.PROOF_HEADER.lower()))
    assert raw_request(port, upgrade(local, proof))[0] == 403  # replayed
    # the proxy itself gets through, as ever
    assert identity.probe(f"http://{local}", key) == "ours"
    r = httpx.get(f"http://{api}/viewer/", timeout=60)
    assert r.status_code == 200 and "<title>Viser</title>" in r.text


@pytest.mark.parametrize("engine_kind", ["sqlite"])
def test_the_proxied_page_carries_the_policy(runtime: Runtime, proxied_viewer) -> None:
    api, _ = proxied_viewer
    for encoding in ("identity", "gzip"):
        r = httpx.get(f"http://{api}/viewer/", headers={"Accept-Encoding": encoding}, timeout=60)
        assert r.status_code == 200
        assert r.headers["content-security-policy"] == csp.page_policy(r.text)
        assert r.headers["x-frame-options"] == "DENY"
    elsewhere = httpx.get(f"http://{api}/viewer/casog-no-such-file.js", timeout=60)  # viser's 404, relayed
    assert elsewhere.headers["content-security-policy"] == csp.OTHER
    assert "script-src" not in elsewhere.headers["content-security-policy"]  # default-src 'none' covers it
    with httpx.Client(base_url=f"http://{api}", cookies={"casog_viewer": "forged"}) as http:
        refused = http.get("/viewer/")
        assert refused.status_code == 401 and refused.headers["content-security-policy"] == csp.OTHER


@pytest.mark.parametrize("engine_kind", ["sqlite"])
def test_a_hostile_dataset_name_shows_as_text_in_the_real_viewer(client, runtime: Runtime, proxied_viewer) -> None:
    """End to end in Chromium: the note names the hostile dataset; no element of it appears, nothing of
    it runs, the page's own scripts run under the policy."""
    from playwright.sync_api import sync_playwright

    from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS

    api, _ = proxied_viewer
    [episode_id] = upload(client, [make_episode([0, 5, 1, 0], seed=5, name="xss")])["episode_ids"]
    name = HOSTILE_NAMES[0] + " " + HOSTILE_NAMES[1]
    ds = client.post("/api/v1/datasets", json={"name": name, "episode_ids": [episode_id]}).json()["id"]
    assert client.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": ds,
                                             "preset": "smoke"}).status_code == 202
    if not Path(CHROMIUM).exists():
        pytest.fail(f"no chromium at {CHROMIUM} (apt install chromium)", pytrace=False)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            dialogs: list[str] = []
            page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
            page.add_init_script("window.__refused = []; document.addEventListener('securitypolicyviolation', "
                                 "e => window.__refused.push(e.effectiveDirective + ' ' + e.blockedURI));")
            page.goto(f"http://{api}/viewer/episode/{episode_id}/")
            page.get_by_text("No TD errors yet").wait_for(timeout=60_000)
            note = page.get_by_text("No TD errors yet").locator("xpath=ancestor-or-self::p[1]")
            assert "<iframe srcdoc=" in note.inner_text() and "onerror=" in note.inner_text()
            page.wait_for_timeout(1000)  # an injected element's script would have run by now
            assert page.evaluate("window.__pwned") is None and not dialogs
            assert page.locator("iframe").count() == 0
            assert page.locator("img[onerror], [srcdoc]").count() == 0
            assert page.evaluate("sessionStorage.length") == 0  # (the admin's token would sit there)
            # the policy refused nothing the viewer needs: the one refusal is the eval of viser's splat
            # sorter, built at load and never used here (tests/browser/test_viewer_page.py)
            assert set(page.evaluate("window.__refused")) <= {"script-src eval"}, page.evaluate("window.__refused")
            assert page.locator("canvas").count() >= 1
        finally:
            browser.close()


# ---- the viewer child stops with casog serve ---------------------------------------------------------------


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def wait_gone(pid: int, limit_s: float) -> bool:
    end = time.monotonic() + limit_s
    while alive(pid) and time.monotonic() < end:
        time.sleep(0.1)
    return not alive(pid)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL], ids=["TERM", "INT", "KILL"])
def test_the_viewer_child_stops_with_casog_serve(tmp_path: Path, sig: int) -> None:
    port, viewer_port = free_port(), free_port()
    env = env_for(data_dir=tmp_path / "data", database_url=f"sqlite:///{tmp_path / 'c.db'}", require_auth="false",
                  viewer_port=viewer_port, embedded_worker="false")
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        serve = subprocess.Popen([sys.executable, "-m", "casog.cli", "serve", "--port", str(port),
                                  "--log-level", "warning"], cwd=tmp_path, env=env, stdout=out,
                                 stderr=subprocess.STDOUT)
    viewer_pid = None
    try:
        deadline = time.monotonic() + 180  # imports, migration, the viewer's start, on a busy 2-core machine
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert serve.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.3)
        [viewer_pid] = [c for c in children(serve.pid) if " viewer " in cmdline(c)]
        assert f"--parent-pid {serve.pid}" in cmdline(viewer_pid)
        assert identity.probe(f"http://127.0.0.1:{viewer_port}", identity.instance_key(
            make_settings(f"sqlite:///{tmp_path / 'c.db'}", tmp_path))) == "ours"
        serve.send_signal(sig)
        serve.wait(60)
        assert wait_gone(viewer_pid, 30), f"the viewer (pid {viewer_pid}) outlived casog serve: {log.read_text()}"
        with pytest.raises(OSError):  # and its port is free again
            socket.create_connection(("127.0.0.1", viewer_port), timeout=2).close()
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()
        if viewer_pid is not None and alive(viewer_pid):
            os.kill(viewer_pid, signal.SIGKILL)


STUBBORN_PARENT = """
import signal, subprocess, sys, time
from backend.viewer import process
# the dispositions of a `casog serve` started from a terminal (a test runner's worker may ignore SIGINT or,
# under nohup, SIGHUP, and ignored signals are inherited)
signal.signal(signal.SIGINT, signal.default_int_handler)
signal.signal(signal.SIGHUP, signal.SIG_DFL)
child = subprocess.Popen([sys.executable, "-c",
    "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); time.sleep(600)"],
    stdout=subprocess.PIPE)
child.stdout.readline()
process.stop_with_this_process(child, grace_s=1.0)
print(child.pid, flush=True)
time.sleep(600)
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=["TERM", "INT", "HUP"])
def test_a_child_that_ignores_sigterm_is_killed_with_its_parent(sig: int) -> None:
    """What the probe saw once: a viewer that ignored SIGTERM outlived `casog serve`. The parent's
    handler stops the child first — SIGTERM, then SIGKILL after the grace — and then dies of the signal."""
    parent = subprocess.Popen([sys.executable, "-c", STUBBORN_PARENT], stdout=subprocess.PIPE,
                              env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    child = int(parent.stdout.readline())
    try:
        parent.send_signal(sig)
        rc = parent.wait(30)
        assert rc != 0
        assert wait_gone(child, 10)
    finally:
        for pid in (parent.pid, child):
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


IGNORING_PARENT = """
import signal, subprocess, sys
from backend.viewer import process
signal.signal(signal.SIGHUP, signal.SIG_IGN)
signal.signal(signal.SIGINT, signal.default_int_handler)
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
process.stop_with_this_process(child, grace_s=1.0)
print(signal.getsignal(signal.SIGHUP) == signal.SIG_IGN, signal.getsignal(signal.SIGINT) == signal.default_int_handler)
child.kill()
child.wait()
"""


def test_a_signal_the_service_ignores_stays_ignored() -> None:
    """Under ``nohup`` SIGHUP is ignored: `casog serve` goes on after it, so its viewer must not be stopped
    by it either (no handler goes in); a signal with its default action gets the stopping handler."""
    out = subprocess.run([sys.executable, "-c", IGNORING_PARENT], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "False"]


# ---- settings refused at load -----------------------------------------------------------------------------


@pytest.mark.parametrize(("overrides", "words"), [
    ({"allowed_hosts": ["*"]}, "CASOG_ALLOWED_HOSTS='*'"),
    ({"allowed_hosts": ["lab.example", "*"]}, "CASOG_ALLOWED_HOSTS='*'"),
    ({"viewer_host": "0.0.0.0"}, "CASOG_VIEWER_HOST='0.0.0.0'"),
    ({"viewer_host": "::"}, "CASOG_VIEWER_HOST='::'"),
    ({"viewer_host": "192.168.1.20"}, "CASOG_VIEWER_HOST='192.168.1.20'"),
])
def test_auth_off_with_an_open_host_is_refused_at_load(overrides: dict, words: str) -> None:
    from pydantic import ValidationError

    from backend.settings import Settings

    with pytest.raises(ValidationError) as refused:
        Settings(require_auth=False, environment="development", _env_file=None, **overrides)
    assert words in str(refused.value) and "CASOG_REQUIRE_AUTH=false" in str(refused.value)
    Settings(require_auth=True, admin_token="a" * 40, environment="development", _env_file=None, **overrides)


def test_auth_off_on_loopback_names_is_still_allowed() -> None:
    from backend.settings import Settings

    for ok in ({}, {"allowed_hosts": ["testserver"]}, {"viewer_host": "localhost"}, {"viewer_host": "127.0.0.2"}):
        Settings(require_auth=False, environment="development", _env_file=None, **ok)


def test_casog_serve_says_why_it_refuses(tmp_path: Path) -> None:
    for env in ({"CASOG_ALLOWED_HOSTS": "*"}, {"CASOG_VIEWER_HOST": "0.0.0.0"}):
        r = subprocess.run([sys.executable, "-m", "casog.cli", "serve", "--no-viewer"], cwd=tmp_path,
                           env={**env_for(data_dir=tmp_path / "d", require_auth="false"), **env},
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and "refuses to start" in r.stderr and "CASOG_REQUIRE_AUTH=false" in r.stderr, r.stderr


# ---- a robot's policy sessions are its own -----------------------------------------------------------------

ADMIN = "hardening-admin-token-" + "x" * 24


@pytest.fixture
def robots(db_url: str, tmp_path: Path):
    """(client, {"a": headers, "b": headers, "admin": headers}): auth on, a fake model deployed."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from tests.backend.test_policy import add_model

    rt = Runtime(make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=ADMIN))
    admin = {"Authorization": f"Bearer {ADMIN}"}
    try:
        with TestClient(create_app(runtime=rt)) as c:
            mid = add_model(rt, tmp_path, action=2)
            assert c.post("/api/v1/deployments", json={"model_id": mid}, headers=admin).status_code == 201
            heads = {"admin": admin}
            for who in ("a", "b"):
                r = c.post("/api/v1/tokens", json={"name": f"robot-{who}", "scopes": ["robot"]}, headers=admin)
                heads[who] = {"Authorization": f"Bearer {r.json()['token']}"}
            yield c, heads
    finally:
        rt.close()


def test_a_robot_token_acts_on_and_closes_only_its_own_sessions(robots) -> None:
    from tests.backend.test_policy import masks, packed

    c, who = robots
    sid = c.post("/api/v1/policy/sessions", json={"phantom_id": "default"}, headers=who["a"]).json()["id"]
    v, w = masks()
    assert c.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.1), headers=who["a"]).status_code == 200
    unknown = str(uuid.uuid4())

    def answers(path: str, body, headers) -> tuple[int, dict]:
        r = c.post(path, json=body, headers=headers) if body is not None else c.get(path, headers=headers)
        return r.status_code, r.json()

    for suffix, body in (("", None), ("/act", packed(v, w, 0.1)), ("/close", {"outcome": "success"})):
        theirs = answers(f"/api/v1/policy/sessions/{sid}{suffix}", body, who["b"])
        none = answers(f"/api/v1/policy/sessions/{unknown}{suffix}", body, who["b"])
        assert theirs[0] == none[0] == 404, (suffix, theirs, none)
        assert theirs[1]["error"]["message"].replace(sid, "ID") == none[1]["error"]["message"].replace(unknown, "ID")
    # nothing of it changed: the owner goes on at step 1, and closes it
    a1 = c.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.2), headers=who["a"])
    assert a1.status_code == 200 and a1.json()["t"] == 1, a1.text
    assert c.get(f"/api/v1/policy/sessions/{sid}", headers=who["a"]).json()["n_steps"] == 2
    closed = c.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "success"}, headers=who["a"])
    assert closed.status_code == 200 and closed.json()["status"] == "closed"
    # an admin may close any robot's (a delivery left open)
    other = c.post("/api/v1/policy/sessions", json={}, headers=who["b"]).json()["id"]
    assert c.get(f"/api/v1/policy/sessions/{other}", headers=who["a"]).status_code == 404
    r = c.post(f"/api/v1/policy/sessions/{other}/close", json={"outcome": "aborted"}, headers=who["admin"])
    assert r.status_code == 200, r.text


# ---- a full disk is a 507 ---------------------------------------------------------------------------------


def test_a_full_disk_is_507_and_stores_nothing(client, runtime: Runtime, monkeypatch: pytest.MonkeyPatch) -> None:
    from backend.blobs import BlobStore

    def full(self, data: bytes):
        raise OSError(errno.ENOSPC, "No space left on device", str(self.storage.local_path("secret/path")))

    monkeypatch.setattr(BlobStore, "put", full)
    from tests.backend.fakes import npz_bytes

    before = client.get("/api/v1/episodes").json()["total"]

    files = [("files", ("e.npz", npz_bytes(make_episode([0, 5, 1], seed=9)), "application/octet-stream"))]
    r = client.post("/api/v1/sessions", data={"metadata": json.dumps({"phantom_id": "default"})}, files=files)
    assert r.status_code == 507, r.text
    err = r.json()["error"]
    assert err["code"] == "insufficient_storage" and "disk is full" in err["message"]
    assert "secret" not in r.text and str(runtime.settings.data_dir) not in r.text  # no server path
    assert client.get("/api/v1/episodes").json()["total"] == before
    spec = client.get("/openapi.json").json()
    assert "507" in spec["paths"]["/api/v1/sessions"]["post"]["responses"]


def test_another_os_error_stays_a_500(runtime: Runtime, monkeypatch: pytest.MonkeyPatch) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.blobs import BlobStore
    from tests.backend.fakes import npz_bytes

    def broken(self, data: bytes):
        raise OSError(errno.EIO, "Input/output error")

    with TestClient(create_app(runtime=runtime), raise_server_exceptions=False) as c:
        monkeypatch.setattr(BlobStore, "put", broken)  # after the start-up's own registration
        files = [("files", ("e.npz", npz_bytes(make_episode([0, 1], seed=8)), "application/octet-stream"))]
        r = c.post("/api/v1/sessions", data={"metadata": json.dumps({"phantom_id": "default"})}, files=files)
        assert r.status_code == 500


def test_disk_full_is_recognised_through_the_layers() -> None:
    import sqlite3

    from sqlalchemy.exc import OperationalError

    from backend.errors import disk_full

    assert disk_full(OSError(errno.ENOSPC, "full"))
    assert disk_full(OSError(errno.EDQUOT, "quota"))
    assert not disk_full(OSError(errno.EACCES, "denied")) and not disk_full(FileNotFoundError("x"))
    try:
        try:
            raise OSError(errno.ENOSPC, "full")
        except OSError as e:
            raise RuntimeError("while writing") from e
    except RuntimeError as wrapped:
        assert disk_full(wrapped)
    assert disk_full(OperationalError("INSERT", {}, sqlite3.OperationalError("database or disk is full")))
    assert not disk_full(OperationalError("INSERT", {}, sqlite3.OperationalError("database is locked")))


# ---- GET /algorithms is a constant ----------------------------------------------------------------------


def test_the_catalog_needs_no_torch_and_is_built_once() -> None:
    code = ("import sys, time; t = time.perf_counter(); from backend.services import algorithms as a; "
            "body = a.catalog_json(); assert a.catalog_json() is body; "
            "print(json.dumps({'torch': 'torch' in sys.modules, 'algos': 'casog.algos' in sys.modules}))")
    r = subprocess.run([sys.executable, "-c", "import json; " + code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"torch": False, "algos": False}


def test_the_catalogs_descriptions_are_the_algorithm_modules() -> None:
    import inspect

    from backend.services import algorithms
    from casog.algos import ALGORITHMS

    for family, cls in ALGORITHMS.items():
        assert cls.__module__ == f"casog.algos.{family}"  # where family_doc reads it
        assert algorithms.family_doc(family) == inspect.getdoc(sys.modules[cls.__module__])


def test_get_algorithms_answers_on_the_event_loop(client) -> None:
    import inspect

    from backend.api.routes import algorithms as route
    from backend.services import algorithms

    assert inspect.iscoroutinefunction(route.list_algorithms)  # no trip to a threadpool a load may have filled
    first, again = client.get("/api/v1/algorithms"), client.get("/api/v1/algorithms")
    assert first.status_code == 200 and first.content == again.content == algorithms.catalog_json()
    assert first.headers["content-type"] == "application/json"
    assert np.all([a["description"] for a in first.json()["algorithms"]])
