"""Peak RSS of the server process for each hostile input of issue 10 (point 3): prints figures, asserts nothing.

    .venv/bin/python bench/bombs.py [--root PATH] [--cases zip,tib,png,body]

Each case runs against a fresh service (uvicorn on a free port, SQLite, default limits, the tests'
fake policy deployed), started from ``--root`` (default: this checkout; pass a ``git worktree`` of an
older commit to measure before/after). After start-up one ordinary request of the same kind warms the
process (imports, caches); then the bomb is sent once and the server's peak RSS (``VmHWM`` in
``/proc/PID/status``) is read. Printed: the answer's status, the peak RSS after the warm-up (idle) and
after the bomb, and the growth.

- ``zip``: a ~3 MiB ``.npz`` whose ``actions`` member unpacks to 3 GiB (zeros, deflated);
- ``tib``: an ``.npz`` whose ``rewards`` member declares 8 TiB over 3 bytes;
- ``png``: a 16000x16000 black PNG (~0.7 MiB) posted to ``/act``;
- ``body``: a 200 MiB ``/act`` body (Content-Length given), streamed by the client;
- issue 31's corpus (``tests/backend/hostile.py``, ``--cases hostile`` for all of it): ``session-zip-bomb``
  (8 x 60 MiB ``.npz`` members of zeros in a ~0.5 MB zip, ``POST /sessions``), the malformed ``/sessions``
  archives, and the ``POST /imports`` cases built from the service's own LeRobot and Minari export of a
  small dataset: ``parquet-bomb``, ``many-episodes``, ``png-bomb``, ``hdf5-bomb``, the malformed zips and
  the float/string actions. Their warm-up is that export imported back (409: already stored).

The bombs of issue 10 are built once into ``--cache`` (default ``runs/bombs`` under the project): the 3 GiB
member takes a while to deflate. Issue 31's are built per case from that server's export.
"""

from __future__ import annotations

import argparse
import io
import json
import struct
import sys
import tempfile
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._service import (  # noqa: E402
    FAKE_POLICY_LOADER,
    ROOT,
    register_fake_model,
    running_process,
    service_env,
)

GIB = 1 << 30


def npy_header(shape: tuple[int, ...], dtype: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                                               "fortran_order": False, "shape": shape})
    return buf.getvalue()


def episode_arrays() -> dict[str, np.ndarray]:
    from casog.data.episode import Episode

    t = 3
    ep = Episode(wire=np.zeros((t + 1, 140, 140), bool), actions=np.zeros(t, np.int64),
                 rewards=np.zeros(t, np.float32), tip=np.full((t + 1, 2), 70, np.float32),
                 torque=np.zeros(t + 1, np.float32), on_path=np.ones(t + 1, bool), terminated=True,
                 truncated=False, meta={"operator_id": "bomber", "phantom_id": "default", "outcome": "success"})
    return ep.to_arrays()


def npz_bomb(member: str, header: bytes, payload: int) -> bytes:
    from tests.backend.fakes import npz_with_member

    return npz_with_member(episode_arrays(), member, header, payload, chunk_bytes=16 << 20)


def png_of_zeros(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(9)
    row = bytes(1 + 3 * width)
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def cached(cache: Path, name: str, build: Callable[[], bytes]) -> bytes:
    path = cache / name
    if not path.exists():
        t0 = time.perf_counter()
        cache.mkdir(parents=True, exist_ok=True)
        path.write_bytes(build())
        print(f"  built {name}: {path.stat().st_size / 2**20:.2f} MiB in {time.perf_counter() - t0:.0f} s", flush=True)
    return path.read_bytes()


def vm(pid: int, key: str) -> int:
    """``VmHWM`` (peak RSS) or ``VmRSS`` of a process, bytes."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(key)


def upload(http: httpx.Client, name: str, data: bytes) -> httpx.Response:
    return http.post("/api/v1/sessions", data={"metadata": json.dumps({"notes": "bomb"})},
                     files=[("files", (name, data, "application/octet-stream"))])


def hostile_dataset(http: httpx.Client) -> dict[str, bytes]:
    """A small dataset on the server, exported as LeRobot and Minari (what issue 31's cases are built from)."""
    from tests.backend import hostile
    from tests.backend.fakes import make_episode, upload

    upload(http, [make_episode([0, 1, 2, 3, 4], operator="bomber", seed=1, name="h1"),
                  make_episode([0, 2, 4, 6], operator="bomber", seed=2, name="h2")])
    r = http.post("/api/v1/datasets", json={"name": "hostile", "filter": {"operator": "bomber"}})
    assert r.status_code == 201, r.text
    return {fmt: hostile.export(http, r.json()["id"], fmt) for fmt in ("lerobot", "minari")}


def run_hostile(case, root: Path, tmp: Path, timeout: float) -> dict:
    """One case of issue 31's corpus against a fresh server: warm-up (the export imported back), then the case."""
    import httpx

    from tests.backend import hostile

    data = tmp / f"data-{case.name}"
    env = service_env(data, require_auth="false")
    out: dict = {"case": case.name}
    with running_process(env, tmp / f"server-{case.name}.log", root) as (url, proc), \
            httpx.Client(base_url=url, timeout=timeout) as http:
        exports = hostile_dataset(http)
        warm = hostile.Case("warm", "lerobot" if case.endpoint == "sessions" else case.endpoint, None, 409)
        r = hostile.post(http, warm, exports[warm.endpoint])
        assert r.status_code in (200, 409), r.text
        t0 = time.perf_counter()
        bomb = case.build(exports)
        out["build_s"] = time.perf_counter() - t0
        out["size"] = len(bomb)
        idle = vm(proc.pid, "VmHWM")
        t0 = time.perf_counter()
        try:
            r = hostile.post(http, case, bomb)
            try:
                said = r.json().get("error", {}).get("message", "")
            except ValueError:
                said = r.text
            status = f"{r.status_code} {said[:70]}"
        except httpx.HTTPError as e:
            status = f"no answer in {timeout:.0f} s ({type(e).__name__})"
        out["seconds"] = time.perf_counter() - t0
        time.sleep(0.5)
        out.update(status=status, idle=idle, peak=vm(proc.pid, "VmHWM"), alive=proc.poll() is None)
        stored = [len(http.get("/api/v1/sessions", timeout=600).json())] if proc.poll() is None else ["?"]
        out["sessions"] = stored[0]
    return out


def run_case(case: str, bomb: bytes, root: Path, tmp: Path) -> dict:
    import httpx

    data = tmp / f"data-{case}"
    env = service_env(data, policy_loader=FAKE_POLICY_LOADER, require_auth="false")
    mid = register_fake_model(env, tmp / f"run-{case}", root, action=0)
    out: dict = {"case": case}
    with running_process(env, tmp / f"server-{case}.log", root) as (url, proc), \
            httpx.Client(base_url=url, timeout=300) as http:
        r = http.post("/api/v1/deployments", json={"model_id": mid, "override_reason": "bench/bombs.py"})
        assert r.status_code == 201, r.text
        sid = http.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()["id"]
        act = f"/api/v1/policy/sessions/{sid}/act"
        # warm-up: the same kind of request, harmless
        if case in ("zip", "tib"):
            buf = io.BytesIO()
            np.savez_compressed(buf, **episode_arrays())
            r = upload(http, "warm.npz", buf.getvalue())
        else:
            r = http.post(act, params={"torque": 0.1}, content=png_of_zeros(640, 480),
                          headers={"Content-Type": "image/png"})
        assert r.status_code in (200, 201), r.text
        idle = vm(proc.pid, "VmHWM")
        t0 = time.perf_counter()
        try:
            if case in ("zip", "tib"):
                r = upload(http, f"{case}.npz", bomb)
            elif case == "png":
                r = http.post(act, params={"torque": 0.1}, content=bomb, headers={"Content-Type": "image/png"})
            else:
                size = 200 << 20
                piece = bytes(1 << 20)
                r = http.post(act, params={"torque": 0.1}, content=(piece for _ in range(size >> 20)),
                              headers={"Content-Type": "image/png", "Content-Length": str(size)})
            try:
                said = r.json().get("error", {}).get("message", "")
            except ValueError:
                said = r.text
            status = f"{r.status_code} {said[:70]}"
        except httpx.HTTPError as e:
            status = f"connection: {type(e).__name__}"
        out["seconds"] = time.perf_counter() - t0
        time.sleep(0.5)
        out.update(status=status, idle=idle, peak=vm(proc.pid, "VmHWM"), alive=proc.poll() is None)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=ROOT, help="checkout whose server code runs")
    p.add_argument("--cases", default="zip,tib,png,body,hostile",
                   help="issue 10's zip,tib,png,body and issue 31's corpus by name, or 'hostile' for all of it")
    p.add_argument("--cache", type=Path, default=Path(__file__).resolve().parent.parent / "runs" / "bombs")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds an answer to one of issue 31's cases may take")
    a = p.parse_args()

    from tests.backend import hostile

    corpus = {c.name: c for c in hostile.corpus(full=True)}
    wanted = [n for c in a.cases.split(",") for n in (corpus if c == "hostile" else [c])]
    old = [c for c in wanted if c not in corpus]

    builders = {
        "zip": ("zip-3gib.npz", lambda: npz_bomb("actions", npy_header((3 * GIB,), "i1"), 3 * GIB)),
        "tib": ("tib-8.npz", lambda: npz_bomb("rewards", npy_header((2 * 2**40,), "<f4"), 3)),
        "png": ("png-16000.png", lambda: png_of_zeros(16000, 16000)),
        "body": ("body", lambda: b""),
    }
    bombs = {c: cached(a.cache, builders[c][0], builders[c][1]) for c in old}
    print(f"server code: {a.root.resolve()}")
    print(f"{'case':22} {'bomb':>9} {'idle peak':>10} {'bomb peak':>10} {'growth':>9} {'time':>6}  answer")
    with tempfile.TemporaryDirectory(prefix="casog-bench-bombs-") as tmp:
        for name in wanted:
            if name not in corpus:
                continue
            r = run_hostile(corpus[name], a.root.resolve(), Path(tmp), a.timeout)
            print(f"{name:22} {r['size'] / 2**20:>5.2f} MiB {r['idle'] / 2**20:>7.0f} MiB {r['peak'] / 2**20:>7.0f} MiB "
                  f"{(r['peak'] - r['idle']) / 2**20:>+6.0f} MiB {r['seconds']:>5.1f}s  {r['status']}"
                  f"  (sessions stored after: {r['sessions']})" + ("" if r["alive"] else "  (server died)"), flush=True)
        for c in old:
            r = run_case(c, bombs[c], a.root.resolve(), Path(tmp))
            size = "200 MiB" if c == "body" else f"{len(bombs[c]) / 2**20:.2f} MiB"
            print(f"{c:22} {size:>9} {r['idle'] / 2**20:>7.0f} MiB {r['peak'] / 2**20:>7.0f} MiB "
                  f"{(r['peak'] - r['idle']) / 2**20:>+6.0f} MiB {r['seconds']:>5.1f}s  {r['status']}"
                  + ("" if r["alive"] else "  (server died)"), flush=True)


if __name__ == "__main__":
    main()
