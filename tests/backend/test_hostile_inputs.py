"""Hostile uploads and imports (issue 31, points 3, 4 and two of 5), built from the platform's own export
by ``tests/backend/hostile.py``: each gets its 4xx naming the member, the server's memory stays bounded,
nothing is stored, no answer shows a server path, and the work runs off the event loop with its
temporary files under ``<data>/tmp``.

Two scales. On both databases, in this process, every case at a size that limits of 32 MiB refuse
for the same reason as the issue's (the answers, the names, nothing stored). On SQLite, in a child
process with the default limits (512 MiB an upload), every case at the issue's own size, measuring the
child's peak RSS growth (``VmHWM`` after ``clear_refs``): before this change five of them grew it by
541 MiB to 4 GiB (docs/hardening.md); the bound here is 300 MiB.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from backend.runtime import Runtime
from tests.backend import hostile
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, upload
from tests.backend.test_uploads import counts

pytest.importorskip("pyarrow", reason="the interchange extra (pip install -e '.[interchange]')")
pytest.importorskip("minari", reason="the interchange extra (pip install -e '.[interchange]')")

ROOT = Path(__file__).resolve().parents[2]
SMALL_UPLOAD = 32 << 20
PEAK_BOUND_MIB = 300


@pytest.fixture
def settings(db_url: str, tmp_path: Path):
    return make_settings(db_url, tmp_path, max_upload_bytes=SMALL_UPLOAD, max_episode_bytes=8 << 20)


def exports(client) -> dict[str, bytes]:
    """A small dataset of this server, exported as LeRobot and Minari."""
    upload(client, [make_episode([0, 1, 2, 3, 4], operator="H", seed=1, name="h1"),
                    make_episode([0, 2, 4, 6], operator="H", seed=2, name="h2")])
    r = client.post("/api/v1/datasets", json={"name": "hostile", "filter": {"operator": "H"}})
    assert r.status_code == 201, r.text
    return {fmt: hostile.export(client, r.json()["id"], fmt) for fmt in ("lerobot", "minari")}


def mismatch(case: hostile.Case, status: int, body: dict, server_paths: list[str]) -> str | None:
    """Why an answer is not the one ``case`` must get (``None``: it is)."""
    err = body.get("error", {}) if isinstance(body, dict) else {}
    message = err.get("message", "")
    if status != case.status:
        return f"{case.name}: {status} {message[:200]!r}, expected {case.status}"
    if case.field is not None and err.get("field") != case.field:
        return f"{case.name}: field {err.get('field')!r}, expected {case.field!r} ({message[:200]!r})"
    if case.file is not None and case.file not in (err.get("file") or ""):
        return f"{case.name}: file {err.get('file')!r} does not name {case.file!r} ({message[:200]!r})"
    shown = json.dumps(body)
    if any(p in shown for p in server_paths):
        return f"{case.name}: the answer shows a server path: {message[:300]!r}"
    return None


def test_every_hostile_case_is_a_4xx_naming_the_member_and_stores_nothing(client, runtime: Runtime) -> None:
    built = exports(client)
    before = counts(runtime)
    server_paths = [str(runtime.settings.data_dir.resolve()), str(runtime.settings.data_dir), "/tmp/"]
    wrong = []
    for case in hostile.corpus(full=False):
        r = hostile.post(client, case, case.build(built))
        wrong.append(mismatch(case, r.status_code, r.json(), server_paths))
        assert counts(runtime) == before, f"{case.name} stored something"
    assert [w for w in wrong if w] == []
    assert list((runtime.settings.data_dir / "tmp").iterdir()) == []  # every refusal cleaned up after itself


def test_imports_and_uploads_unpack_off_the_event_loop_under_the_data_folder(client, runtime: Runtime,
                                                                             monkeypatch, tmp_path) -> None:
    """Unpacking and reading run in a worker thread (no event loop running there), in ``<data>/tmp``;
    the export writes there too; nothing is left behind, and the system temp folder is not used."""
    from backend.services import archives
    from casog.data import interchange as library

    seen: list[tuple[str, Path, bool]] = []

    def loop_running() -> bool:
        try:
            asyncio.get_running_loop()
            return True
        except RuntimeError:
            return False

    real_unpack, real_read, real_export = archives.unpack, library.read_dataset, library.export_dataset

    def unpack(f, dest, *a, **k):
        seen.append(("unpack", Path(dest), loop_running()))
        yield from real_unpack(f, dest, *a, **k)

    def read_dataset(src, *a, **k):
        seen.append(("read", Path(src), loop_running()))
        return real_read(src, *a, **k)

    def export_dataset(data, out, *a, **k):
        seen.append(("export", Path(out), loop_running()))
        return real_export(data, out, *a, **k)

    system_tmp = tmp_path / "system-tmp"
    system_tmp.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(system_tmp))
    monkeypatch.setattr(archives, "unpack", unpack)
    monkeypatch.setattr(library, "read_dataset", read_dataset)
    monkeypatch.setattr(library, "export_dataset", export_dataset)
    built = exports(client)
    sessions = hostile.Case("s", "sessions", None, 201)
    r = hostile.post(client, sessions, hostile.rezip({"x.npz": _npz()}))
    assert r.status_code == 201, r.text
    for fmt in ("lerobot", "minari"):
        r = hostile.post(client, hostile.Case("i", fmt, None, 409), built[fmt])
        assert r.status_code in (200, 409), r.text  # our own export: the same episodes
    tmp = (runtime.settings.data_dir / "tmp").resolve()
    kinds = {k for k, _, _ in seen}
    assert kinds == {"unpack", "read", "export"}, seen
    for kind, path, on_loop in seen:
        assert tmp in path.resolve().parents, f"{kind} wrote to {path}, not under {tmp}"
        assert not on_loop, f"{kind} ran on the event loop"
    assert list(tmp.iterdir()) == [] and list(system_tmp.iterdir()) == []


def _npz() -> bytes:
    from tests.backend.fakes import npz_bytes

    return npz_bytes(make_episode([0, 3, 1], operator="H", seed=7))


def test_what_a_killed_export_or_import_left_is_swept_at_start(runtime: Runtime) -> None:
    """A kill -9 during an export or an import leaves its folder in ``<data>/tmp``; the next start removes it."""
    from fastapi.testclient import TestClient

    from backend.app import create_app

    left = runtime.settings.data_dir / "tmp" / "import-killed"
    (left / "meta").mkdir(parents=True)
    (left / "meta" / "info.json").write_text("{}")
    (runtime.settings.data_dir / "tmp" / "export-killed").mkdir()
    with TestClient(create_app(runtime=runtime)) as c:
        assert c.get("/healthz").status_code == 200
    assert list((runtime.settings.data_dir / "tmp").iterdir()) == []


CHILD = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    sys.path.insert(0, sys.argv[1])
    from fastapi.testclient import TestClient
    from backend.app import create_app
    from backend.runtime import Runtime
    from backend import migrate
    from tests.backend import hostile
    from tests.backend.conftest import make_settings
    from tests.backend.test_uploads import counts

    work, cases = Path(sys.argv[2]), json.loads(sys.argv[3])

    def kib(key):
        for line in open("/proc/self/status"):
            if line.startswith(key + ":"):
                return int(line.split()[1])

    # the default limits (512 MiB an upload, 64 MiB an episode, 1000 files), as a server has them
    settings = make_settings(f"sqlite:///{work / 'casog.db'}", work, max_upload_bytes=512 << 20,
                             max_episode_bytes=64 << 20)
    rt = Runtime(settings)
    migrate.upgrade(rt.engine)
    out = []
    with TestClient(create_app(runtime=rt)) as client:
        warm = (work / "warm.zip").read_bytes()
        r = hostile.post(client, hostile.Case("warm", "lerobot", None, 201), warm)  # imports pyarrow & co
        assert r.status_code == 201, r.text
        before = counts(rt)
        for name, endpoint in cases:
            archive = (work / f"{name}.zip").read_bytes()
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # the peak RSS (VmHWM) starts again from the current RSS
            rss0 = kib("VmRSS")
            r = hostile.post(client, hostile.Case(name, endpoint, None, 0), archive)
            out.append({"name": name, "status": r.status_code, "body": r.json(), "grew_kib": kib("VmHWM") - rss0,
                        "stored": counts(rt) != before})
    rt.close()
    print(json.dumps(out))
""")


@pytest.mark.parametrize("engine_kind", ["sqlite"], indirect=True)
def test_at_full_size_every_case_keeps_the_servers_memory_bounded(client, tmp_path: Path) -> None:
    """The issue's own sizes against the default limits, in a child process: each case its 4xx, the
    peak RSS growth under 300 MiB (before: +541 MiB to +3969 MiB), nothing stored."""
    built = exports(client)
    work = tmp_path / "child"
    work.mkdir()
    cases = hostile.corpus(full=True)
    for case in cases:
        (work / f"{case.name}.zip").write_bytes(case.build(built))
    # a dataset the child has not stored: its first import is a 201 that warms the import path
    from casog.data.dataset import save_phantom
    from casog.data.episode import save_episode
    from casog.data.interchange import export_dataset
    from casog.sim.phantom import Phantom

    folder = tmp_path / "theirs"
    save_phantom(Phantom.default(), folder)
    save_episode(make_episode([0, 0, 6, 0], operator="lab-B", seed=11), folder / "b0.npz")
    root = export_dataset(folder, tmp_path / "lr", "lerobot")
    (work / "warm.zip").write_bytes(hostile.rezip({p.relative_to(root).as_posix(): p.read_bytes()
                                                   for p in sorted(root.rglob("*")) if p.is_file()}))
    done = subprocess.run([sys.executable, "-c", CHILD, str(ROOT), str(work),
                           json.dumps([[c.name, c.endpoint] for c in cases])],
                          capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    results = {r["name"]: r for r in json.loads(done.stdout.strip().splitlines()[-1])}
    wrong = []
    for case in cases:
        r = results[case.name]
        wrong.append(mismatch(case, r["status"], r["body"], [str(work), "/tmp/"]))
        if r["grew_kib"] > PEAK_BOUND_MIB * 1024:
            wrong.append(f"{case.name}: the server's peak RSS grew by {r['grew_kib'] // 1024} MiB")
        if r["stored"]:
            wrong.append(f"{case.name}: stored something")
    assert [w for w in wrong if w] == [], results


def test_an_unexpected_reader_error_shows_no_server_path(client, runtime: Runtime, monkeypatch) -> None:
    """What a reader raises beyond its own refusals (h5py and pyarrow put file names in theirs) reaches
    the client without the server's temporary folder: the file is named as in the archive."""
    from casog.data import interchange as library

    def failing(src, *a, **k):
        raise OSError(f"Unable to open file (name = '{Path(src) / 'data' / 'main_data.hdf5'}', errno = 2)")

    monkeypatch.setattr(library, "read_dataset", failing)
    r = hostile.post(client, hostile.Case("x", "minari", None, 422), exports(client)["minari"])
    assert r.status_code == 422, r.text
    message = r.json()["error"]["message"]
    assert "'data/main_data.hdf5'" in message and str(runtime.settings.data_dir) not in message, message
    assert "/tmp" not in message and r.json()["error"]["field"] == "archive"


KILLED_CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    sys.path.insert(0, sys.argv[1])
    from backend import migrate
    from backend.runtime import Runtime
    from backend.schemas.sessions import SessionCreate
    from backend.services import interchange, uploads
    from casog.data import interchange as library
    from tests.backend.conftest import make_settings

    work, archive = Path(sys.argv[2]), Path(sys.argv[3])

    def stuck(src, *a, **k):  # the import is reading when the kill comes
        (work / "reading").write_text(str(src))
        time.sleep(3600)

    library.read_dataset = stuck
    rt = Runtime(make_settings(f"sqlite:///{work / 'casog.db'}", work))
    migrate.upgrade(rt.engine)
    limits = uploads.Limits(rt.settings.max_episode_bytes, rt.settings.max_files_per_upload,
                            rt.settings.max_upload_bytes)
    with rt.sessions() as db, open(archive, "rb") as f:
        interchange.import_session(db, rt.blobs, rt.journal, SessionCreate(), "lerobot", f, limits,
                                   rt.settings.data_dir)
""")


@pytest.mark.parametrize("engine_kind", ["sqlite"], indirect=True)
def test_a_kill_during_an_import_leaves_its_files_in_the_data_folder_until_the_next_start(client, tmp_path) -> None:
    """kill -9 while an import is being read: its unpacked files are under ``<data>/tmp`` (the system temp
    folder, here the child's ``TMPDIR``, gets nothing), and a start of the service on that data folder
    removes them."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from tests.waiting import wait_until

    work, system_tmp = tmp_path / "killed", tmp_path / "system-tmp"
    work.mkdir()
    system_tmp.mkdir()
    (work / "archive.zip").write_bytes(exports(client)["lerobot"])
    env = {**os.environ, "TMPDIR": str(system_tmp)}
    child = subprocess.Popen([sys.executable, "-c", KILLED_CHILD, str(ROOT), str(work), str(work / "archive.zip")],
                             cwd=ROOT, env=env, stderr=subprocess.PIPE)
    try:
        wait_until("the child to be reading its import", lambda: (work / "reading").exists() or child.poll() is not None)
        assert child.poll() is None, child.stderr.read().decode()[-3000:]
        child.kill()  # SIGKILL: no finally runs
        child.wait()
    finally:
        if child.poll() is None:
            child.kill()
    reading = Path((work / "reading").read_text())
    tmp = work / "data" / "tmp"
    assert tmp.resolve() in reading.resolve().parents and (reading / "meta" / "info.json").is_file()
    assert list(system_tmp.iterdir()) == []
    rt = Runtime(make_settings(f"sqlite:///{work / 'casog.db'}", work))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            assert c.get("/healthz").status_code == 200
    finally:
        rt.close()
    assert list(tmp.iterdir()) == []
