"""Issue 31's probe of the viewer and the smaller points, against a checkout: prints figures, asserts nothing.

    .venv/bin/python bench/viewer_probe.py [--root PATH] [--before PATH]

Each checkout (``--root``, default this one; ``--before``: e.g. ``git worktree add ../before <commit>``)
is probed in a fresh Python process that imports the service from it: SQLite in a temporary folder,
authentication on with an admin token (two robot tokens made with it), a fake model deployed, the replay
viewer (viser) on a free port behind the service's ``/viewer/`` proxy (``TestClient``). Printed per case:

- ``viewer page (Host: evil.example)`` / ``viewer websocket (Host: evil.example)``: the status of a request
  straight to the viser port, no proof (DNS rebinding against 127.0.0.1);
- ``proxied page script-src``: what the Content-Security-Policy of ``/viewer/`` lets run;
- ``hostile dataset name in the note``: whether the viewer's note, rendered as CommonMark with raw HTML
  (as viser renders it), holds an ``<iframe>`` element;
- ``auth off + ALLOWED_HOSTS=*`` / ``auth off + VIEWER_HOST=0.0.0.0``: whether the settings load;
- ``robot B on robot A's session``: the statuses of GET, /act and /close;
- ``upload on a full disk``: the status of ``POST /sessions`` while the blob write raises ENOSPC;
- ``first GET /algorithms``: the first answer's time in a fresh process (after start-up and one other
  request), and whether answering it imported torch.

The viewer child's shutdown with ``casog serve`` is pinned by tests/backend/test_viewer_hardening.py.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

CHILD = r'''
import base64, errno, json, os, socket, sys, tempfile, time
from pathlib import Path
root = sys.argv[1]
sys.path.insert(0, root)
out = {}
tmp = Path(tempfile.mkdtemp())
from backend.settings import Settings
from pydantic import ValidationError
for case, kw in (("auth off + ALLOWED_HOSTS=*", {"allowed_hosts": ["*"]}),
                 ("auth off + VIEWER_HOST=0.0.0.0", {"viewer_host": "0.0.0.0"})):
    try:
        Settings(require_auth=False, environment="development", _env_file=None, **kw)
        out[case] = "accepted"
    except ValidationError:
        out[case] = "refused at load"

ADMIN = "probe-admin-token-" + "x" * 30
settings = Settings(database_url=f"sqlite:///{tmp / 'c.db'}", data_dir=tmp / "data", environment="test",
                    require_auth=True, admin_token=ADMIN, embedded_worker=False, allowed_hosts=["testserver"],
                    policy_loader="tests.backend.fakes:load_policy", _env_file=None)
from fastapi.testclient import TestClient
from backend.app import create_app
from backend.runtime import Runtime
rt = Runtime(settings)
admin = {"Authorization": f"Bearer {ADMIN}"}
with TestClient(create_app(runtime=rt)) as c:
    c.get("/api/v1/episodes", headers=admin)  # the first request of any kind pays for the stack's own warm-up
    t = time.perf_counter()
    torch_before = "torch" in sys.modules
    r = c.get("/api/v1/algorithms", headers=admin)
    out["first GET /algorithms"] = (f"{(time.perf_counter() - t) * 1000:.0f} ms, status {r.status_code}"
                                    + (", imported torch" if not torch_before and "torch" in sys.modules else ""))

    # the viewer, behind the proxy
    def free():
        s = socket.socket(); s.bind(("127.0.0.1", 0)); p = s.getsockname()[1]; s.close(); return p
    from backend.viewer.app import ReplayViewer
    viewer = ReplayViewer(rt, "127.0.0.1", 0)
    rt.settings.viewer_upstream = f"http://127.0.0.1:{viewer.port}"
    def raw(lines):
        with socket.create_connection(("127.0.0.1", viewer.port), timeout=30) as s:
            s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
            buf = b""
            while b"\r\n" not in buf:
                chunk = s.recv(4096)
                if not chunk: break
                buf += chunk
        return int(buf.split(b" ")[1])
    host = f"Host: evil.example:{viewer.port}"
    out["viewer page (Host: evil.example)"] = raw(["GET / HTTP/1.1", host, "Connection: close"])
    key = base64.b64encode(os.urandom(16)).decode()
    import viser
    out["viewer websocket (Host: evil.example)"] = raw(["GET / HTTP/1.1", host, "Upgrade: websocket",
        "Connection: Upgrade", f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13",
        f"Sec-WebSocket-Protocol: viser-v{viser.__version__}"])

    from tests.backend.fakes import make_episode, npz_bytes
    files = [("files", ("e.npz", npz_bytes(make_episode([0, 5, 1], seed=3)), "application/octet-stream"))]
    up = c.post("/api/v1/sessions", data={"metadata": json.dumps({"phantom_id": "default"})}, files=files,
                headers=admin).json()
    ep = up["episode_ids"][0]
    link = c.get("/api/v1/viewer/link", params={"episode_id": ep}, headers=admin).json()["url"]
    page = c.get(link)
    policy = page.headers.get("content-security-policy", "")
    script = next((d.strip() for d in policy.split(";") if d.strip().startswith("script-src")), None)
    if script is None:
        out["proxied page script-src"] = f"none set (status {page.status_code}; CSP {policy!r}): anything runs"
    else:
        words = script.split()[1:]
        hashes = sum(w.startswith("'sha256-") for w in words)
        rest = [w for w in words if not w.startswith("'sha256-")]
        out["proxied page script-src"] = f"{hashes} hashes" + (" + " + " ".join(rest) if rest else "")
    viewer.stop()

    # the note of a hostile dataset name
    name = '<iframe srcdoc="<script>parent.x=1</script>">'
    ds = c.post("/api/v1/datasets", json={"name": name, "episode_ids": [ep]}, headers=admin).json()["id"]
    c.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": ds, "preset": "smoke"}, headers=admin)
    from backend.viewer import data
    from markdown_it import MarkdownIt
    with rt.sessions() as db:
        note = data.no_td_errors_note(db, ep)
    rendered = MarkdownIt("commonmark", {"html": True}).render(note)
    out["hostile dataset name in the note"] = "an <iframe> element" if "<iframe" in rendered else "text, escaped"

    # robot B on robot A's session
    sys.path.insert(0, root)
    from tests.backend.test_policy import add_model, masks, packed
    mid = add_model(rt, tmp, action=2)
    c.post("/api/v1/deployments", json={"model_id": mid}, headers=admin)
    tok = {}
    for who in "ab":
        r = c.post("/api/v1/tokens", json={"name": f"robot-{who}", "scopes": ["robot"]}, headers=admin)
        tok[who] = {"Authorization": f"Bearer {r.json()['token']}"}
    sid = c.post("/api/v1/policy/sessions", json={}, headers=tok["a"]).json()["id"]
    v, w = masks()
    got = [c.get(f"/api/v1/policy/sessions/{sid}", headers=tok["b"]).status_code,
           c.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.1), headers=tok["b"]).status_code,
           c.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "aborted"}, headers=tok["b"]).status_code]
    out["robot B on robot A's session (GET, act, close)"] = " / ".join(map(str, got))

    # a full disk
    from backend.blobs import BlobStore
    def full(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")
    BlobStore.put = full
    files = [("files", ("f.npz", npz_bytes(make_episode([0, 1, 1], seed=4)), "application/octet-stream"))]
    c2 = TestClient(c.app, raise_server_exceptions=False)
    r = c2.post("/api/v1/sessions", data={"metadata": json.dumps({"phantom_id": "default"})}, files=files,
                headers=admin)
    try:
        code = r.json()["error"]["code"]
    except Exception:  # a bare 500
        code = ""
    out["upload on a full disk"] = f"{r.status_code} {code}".strip()
rt.close()
print("PROBE " + json.dumps(out))
'''


def probe(root: Path) -> dict:
    with tempfile.TemporaryDirectory() as cwd:
        env = {**os.environ, "PYTHONPATH": str(root)}
        env = {k: v for k, v in env.items() if not k.startswith("CASOG_")}
        r = subprocess.run([sys.executable, "-c", CHILD, str(root)], cwd=cwd, env=env, capture_output=True, text=True,
                           timeout=900)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("PROBE ")), None)
    if line is None:
        raise SystemExit(f"the probe of {root} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return json.loads(line.removeprefix("PROBE "))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=HERE, help="the checkout to probe (default: this one)")
    ap.add_argument("--before", type=Path, default=None, help="another checkout, probed first")
    args = ap.parse_args()
    runs = ([("before", args.before.resolve())] if args.before else []) + [("after", args.root.resolve())]
    results = {name: probe(root) for name, root in runs}
    cases = list(results["after"])
    print("| case | " + " | ".join(name for name, _ in runs) + " |")
    print("|---|" + "---|" * len(runs))
    for case in cases:
        print(f"| {case} | " + " | ".join(str(results[name].get(case, "—")) for name, _ in runs) + " |")


if __name__ == "__main__":
    main()
