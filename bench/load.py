"""Robot control under upload load (issue 10, point 6): prints a table, asserts nothing.

    .venv/bin/python bench/load.py [--configs 8x2,16x4] [--dbs sqlite,postgresql] [--seconds 30]
                                   [--inference-ms 5] [--root PATH]
                                   [--hostile 4 --hostile-cases session-zip-bomb,hdf5-bomb,...]

Per configuration (robots x uploaders, on SQLite or PostgreSQL) a fresh service is started with uvicorn
on a free port (one process, as ``casog serve``; the tests' fake policy deployed, answering after
``--inference-ms``), then for ``--seconds``:

- each robot runs deliveries of ``--steps`` steps through ``/act`` at the 0.5 s control period (packed
  masks, as a bridge that segments itself does), closing each delivery as ``success``;
- each uploader uploads sessions of 6 episodes x 200 steps (synthetic, distinct) one after another.

With ``--hostile N`` (issue 31), N more clients (each a process of its own, so that their encoding of
the bodies does not take the robots' clients' GIL) post hostile archives back to back for the whole run,
each going through ``--hostile-cases`` in turn, one post per ``--hostile-period`` (default the control
period, 0.5 s; an answer that takes longer is followed at once by the next post): the cases of ``tests/backend/hostile.py`` at the issue's
sizes, built before the run from this server's own LeRobot and Minari export (``session-zip-bomb`` goes
to ``POST /sessions``, the others to ``POST /imports``). The bar under 8 robots + 4 hostile uploads: p99
<= 100 ms and max <= 500 ms (one control period); every hostile answer a 4xx.

Printed per configuration: ``/act`` p50/p99/max seen by the client, its error count (any answer but
200, or no answer), and the lost steps: steps answered 200 that the delivery's stored episode lacks
(each closed delivery's episode must hold all of its observations). Then the uploads done. The target:
p99 <= 100 ms (goal 50 ms), 0 errors, 0 lost steps. The clients run in this process and share the 2
cores with the server; ``--root`` runs another checkout's server (``git worktree``) for a before/after.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import multiprocessing
import queue
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._service import (  # noqa: E402
    FAKE_POLICY_LOADER,
    ROOT,
    percentile,
    register_fake_model,
    running_process,
    service_env,
)

PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
PERIOD_S = 0.5


@dataclass
class Robot:
    latencies: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    deliveries: list[tuple[str, int, int | None]] = field(default_factory=list)
    """(session id, steps answered 200, stored episode id)"""


def packed_body(rng: np.random.Generator, torque: float) -> dict:
    enc = lambda m: base64.b64encode(np.packbits(m.reshape(-1)).tobytes()).decode()  # noqa: E731
    return {"height": 140, "width": 140, "vessel_packed": enc(rng.random((140, 140)) < 0.2),
            "wire_packed": enc(rng.random((140, 140)) < 0.02), "torque": torque}


def robot_run(url: str, k: int, steps: int, stop: threading.Event, start: threading.Barrier, out: Robot) -> None:
    import httpx

    rng = np.random.default_rng(k)
    bodies = [packed_body(rng, 0.1) for _ in range(8)]
    with httpx.Client(base_url=url, timeout=30) as http:
        start.wait()
        time.sleep(PERIOD_S * k / 16)  # robots' control clocks are not in phase
        while not stop.is_set():
            r = http.post("/api/v1/policy/sessions", json={"phantom_id": "default", "robot": f"load-{k}"})
            if r.status_code != 201:
                out.errors.append(f"open {r.status_code}")
                time.sleep(PERIOD_S)
                continue
            sid, ok = r.json()["id"], 0
            for i in range(steps):
                t0 = time.perf_counter()
                try:
                    r = http.post(f"/api/v1/policy/sessions/{sid}/act", json=bodies[i % len(bodies)])
                    code = r.status_code
                except httpx.HTTPError as e:
                    code = type(e).__name__
                out.latencies.append((time.perf_counter() - t0) * 1000)
                if code == 200:
                    ok += 1
                else:
                    out.errors.append(f"act {code}")
                if stop.is_set():
                    break
                time.sleep(max(0.0, PERIOD_S - (time.perf_counter() - t0)))
            r = http.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "success"})
            if r.status_code != 200:
                out.errors.append(f"close {r.status_code}: {r.text[:200]}")
                out.deliveries.append((sid, ok, None))
            else:
                out.deliveries.append((sid, ok, r.json()["episode_id"]))


def upload_payloads(n: int, seed: int) -> list[list[tuple[str, bytes]]]:
    """``n`` sessions of 6 distinct episodes: six base episodes, each file made distinct by its meta
    (``np.savez``, uncompressed: compressing hundreds of files would take minutes on a busy machine)."""
    from tests.backend.fakes import make_episode

    bases = []
    for e in range(6):
        rng = np.random.default_rng([seed, e])
        bases.append(make_episode(list(rng.integers(0, 10, 200)), operator="load-uploader", seed=e).to_arrays())
    out = []
    for u in range(n):
        files = []
        for e, arrays in enumerate(bases):
            meta = json.dumps({"operator_id": "load-uploader", "phantom_id": "default", "outcome": "success",
                               "upload": [seed, u, e]}).encode()
            buf = io.BytesIO()
            np.savez(buf, **{**arrays, "meta": np.frombuffer(meta, np.uint8)})
            files.append((f"u{u}-e{e}.npz", buf.getvalue()))
        out.append(files)
    return out


def uploader_run(url: str, payloads: list, stop: threading.Event, start: threading.Barrier, done: list) -> None:
    import httpx

    with httpx.Client(base_url=url, timeout=120) as http:
        start.wait()
        for files in payloads:
            if stop.is_set():
                break
            r = http.post("/api/v1/sessions", data={"metadata": json.dumps({"notes": "load"})},
                          files=[("files", (n, d, "application/octet-stream")) for n, d in files])
            done.append(r.status_code)


def hostile_run(url: str, archives: list[tuple[str, str, bytes]], stop, start, answers, period: float) -> None:
    """One hostile client, in a process of its own (its encoding of the bodies must not take the GIL
    from the robots' clients in this one): posts ``(name, endpoint, archive)`` in turn until ``stop``,
    one every ``period`` seconds (or back to back when an answer takes longer)."""
    import httpx

    from tests.backend import hostile

    cases = [(hostile.Case(name, endpoint, None, 0), archive) for name, endpoint, archive in archives]
    with httpx.Client(base_url=url, timeout=600) as http:
        start.wait()
        k = 0
        while not stop.is_set():
            case, archive = cases[k % len(cases)]
            k += 1
            t0 = time.perf_counter()
            try:
                answers.put((case.name, hostile.post(http, case, archive).status_code))
            except httpx.HTTPError as e:
                answers.put((case.name, type(e).__name__))
            stop.wait(max(0.0, period - (time.perf_counter() - t0)))


def hostile_archives(http: httpx.Client, names: list[str]) -> list[tuple[str, str, bytes]]:
    """The cases ``names`` of issue 31's corpus, built from this server's own export of a small dataset."""
    from tests.backend import hostile
    from tests.backend.fakes import make_episode, upload

    upload(http, [make_episode([0, 1, 2, 3, 4], operator="bomber", seed=1, name="h1"),
                  make_episode([0, 2, 4, 6], operator="bomber", seed=2, name="h2")])
    r = http.post("/api/v1/datasets", json={"name": "hostile", "filter": {"operator": "bomber"}})
    assert r.status_code == 201, r.text
    exports = {fmt: hostile.export(http, r.json()["id"], fmt) for fmt in ("lerobot", "minari")}
    corpus = {c.name: c for c in hostile.corpus(full=True)}
    return [(n, corpus[n].endpoint, corpus[n].build(exports)) for n in names]


def lost_steps(http: httpx.Client, robots: list[Robot]) -> tuple[int, int]:
    """(steps answered but missing from the stored episodes, deliveries checked)."""
    lost = checked = 0
    for rb in robots:
        for _sid, ok, episode_id in rb.deliveries:
            if ok < 2:
                continue  # no episode with under two steps
            checked += 1
            if episode_id is None:
                lost += ok
                continue
            ep = http.get(f"/api/v1/episodes/{episode_id}").json()
            lost += ok - (ep["length"] + 1)
    return lost, checked


def pg_database() -> tuple[str, callable]:
    import psycopg

    name = f"casog_load_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as c:
        c.execute(f'CREATE DATABASE "{name}"')

    def drop() -> None:
        with psycopg.connect(PG_ADMIN, autocommit=True) as c:
            c.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    return f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}", drop


def run_config(db: str, robots: int, uploaders: int, seconds: float, steps: int, inference_ms: float,
               payloads: list, root: Path, tmp: Path, hostile: int = 0, hostile_cases: list[str] = (),
               hostile_period: float = PERIOD_S) -> dict:
    import httpx

    data = tmp / f"data-{db}-{robots}x{uploaders}"
    drop = None
    values = {"policy_loader": FAKE_POLICY_LOADER, "require_auth": "false"}
    if db == "postgresql":
        values["database_url"], drop = pg_database()
    env = service_env(data, **values)
    try:
        mid = register_fake_model(env, tmp / f"run-{db}-{robots}x{uploaders}", root, action=0,
                                  sleep=inference_ms / 1000)
        with running_process(env, tmp / f"server-{db}-{robots}x{uploaders}.log", root) as (url, _), \
                httpx.Client(base_url=url, timeout=120) as http:
            r = http.post("/api/v1/deployments", json={"model_id": mid, "override_reason": "bench/load.py"})
            assert r.status_code == 201, r.text
            bombs = hostile_archives(http, list(hostile_cases)) if hostile else []
            stop, start = threading.Event(), threading.Barrier(robots + uploaders + 1)
            rbs = [Robot() for _ in range(robots)]
            uploads: list[int] = []
            per = len(payloads) // max(uploaders, 1)
            threads = [threading.Thread(target=robot_run, args=(url, k, steps, stop, start, rbs[k]))
                       for k in range(robots)]
            threads += [threading.Thread(target=uploader_run,
                                         args=(url, payloads[u * per:(u + 1) * per], stop, start, uploads))
                        for u in range(uploaders)]
            mp = multiprocessing.get_context("spawn")
            h_stop, h_start, h_answers = mp.Event(), mp.Event(), mp.Queue()
            procs = [mp.Process(target=hostile_run, args=(url, bombs[h:] + bombs[:h], h_stop, h_start, h_answers,
                                                           hostile_period))
                     for h in range(hostile)]
            for pr in procs:
                pr.start()
            for t in threads:
                t.start()
            start.wait()
            h_start.set()
            time.sleep(seconds)
            stop.set()
            h_stop.set()
            for t in threads:
                t.join()
            answers: list[tuple[str, object]] = []
            while any(pr.is_alive() for pr in procs) or not h_answers.empty():
                try:
                    answers.append(h_answers.get(timeout=1))
                except queue.Empty:
                    pass
            for pr in procs:
                pr.join()
            lat = [x for rb in rbs for x in rb.latencies]
            errors = [e for rb in rbs for e in rb.errors]
            lost, checked = lost_steps(http, rbs)
    finally:
        if drop is not None:
            drop()
    return {"db": db, "robots": robots, "uploaders": uploaders, "acts": len(lat),
            "p50": percentile(lat, 50), "p99": percentile(lat, 99), "max": max(lat), "errors": len(errors),
            "error_kinds": sorted(set(errors))[:3], "lost": lost, "deliveries": checked,
            "uploads": sum(c == 201 for c in uploads), "upload_failures": sum(c != 201 for c in uploads),
            "hostile": len(answers), "hostile_answers": sorted({f"{n} {c}" for n, c in answers})}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", default="8x2,16x4", help="robots x uploaders, comma-separated")
    p.add_argument("--dbs", default="sqlite,postgresql")
    p.add_argument("--seconds", type=float, default=30.0, help="load per configuration")
    p.add_argument("--steps", type=int, default=20, help="steps per delivery (then it is closed, a new one opened)")
    p.add_argument("--inference-ms", type=float, default=5.0, help="the fake policy's time per answer")
    p.add_argument("--root", type=Path, default=ROOT, help="checkout whose server code runs")
    p.add_argument("--hostile", type=int, default=0, help="clients posting issue 31's hostile archives meanwhile")
    p.add_argument("--hostile-cases", default="session-zip-bomb,parquet-bomb,hdf5-bomb,png-bomb,many-episodes",
                   help="cases of tests/backend/hostile.py those clients go through")
    p.add_argument("--hostile-period", type=float, default=PERIOD_S,
                   help="seconds between one hostile client's posts (0: back to back)")
    a = p.parse_args()

    configs = [tuple(int(x) for x in c.split("x")) for c in a.configs.split(",")]
    most = max(u for _, u in configs)
    # enough distinct sessions that no uploader runs dry (an upload of 6 x 200 steps takes ~1 s or more)
    payloads = upload_payloads(max(1, most) * int(a.seconds / 2 + 2), seed=0)
    print(f"server code: {a.root.resolve()}; {a.seconds:.0f} s per configuration, deliveries of {a.steps} "
          f"steps at {PERIOD_S} s, fake policy {a.inference_ms:g} ms; uploads of 6 episodes x 200 steps "
          f"({sum(len(d) for _, d in payloads[0]) / 1e6:.1f} MB)"
          + (f"; {a.hostile} hostile clients posting {a.hostile_cases}, one post per {a.hostile_period:g} s each"
             if a.hostile else ""))
    print(f"{'db':10} {'robots':>6} {'upl':>4} {'acts':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
          f"{'errors':>6} {'lost':>5} {'deliv':>5} {'uploads':>7}")
    with tempfile.TemporaryDirectory(prefix="casog-bench-load-") as tmp:
        for db in a.dbs.split(","):
            for robots, uploaders in configs:
                r = run_config(db, robots, uploaders, a.seconds, a.steps, a.inference_ms, payloads,
                               a.root.resolve(), Path(tmp), a.hostile, a.hostile_cases.split(","), a.hostile_period)
                print(f"{r['db']:10} {r['robots']:>6} {r['uploaders']:>4} {r['acts']:>6} {r['p50']:>7.1f} "
                      f"{r['p99']:>7.1f} {r['max']:>7.1f} {r['errors']:>6} {r['lost']:>5} {r['deliveries']:>5} "
                      f"{r['uploads']:>7}" + (f"  errors: {r['error_kinds']}" if r["errors"] else "")
                      + (f"  upload failures: {r['upload_failures']}" if r["upload_failures"] else "")
                      + (f"\n    {r['hostile']} hostile posts answered: {', '.join(r['hostile_answers'])}"
                         if a.hostile else ""), flush=True)


if __name__ == "__main__":
    main()
