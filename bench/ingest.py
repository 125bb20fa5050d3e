"""Upload throughput over real HTTP: prints figures, asserts nothing.

    .venv/bin/python bench/ingest.py [--seed 0] [--repeat 3]

Generates the default synthetic dataset (7 volunteers x 6 deliveries), starts a service with uvicorn on
a free port (SQLite, as ``casog serve``) and uploads it as ``casog upload`` does — one session per
operator, files read beforehand — into a fresh data folder each repeat. Prints the wall time from the
first request to the last answer (target ≤ 3 s on a 2-core CPU), and what is stored: blob bytes per
step (blob store bytes / step rows) and the database's growth.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._service import running_service, service_env  # noqa: E402


def dir_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and not p.name.startswith("."))


def sqlite_bytes(db: Path) -> int:
    """The database's size as committed (pages, WAL included)."""
    import sqlite3

    with sqlite3.connect(db) as c:
        return c.execute("PRAGMA page_count").fetchone()[0] * c.execute("PRAGMA page_size").fetchone()[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeat", type=int, default=3, help="uploads into fresh services; the best is reported")
    a = p.parse_args()

    import httpx

    from casog.data.episode import load_episode
    from casog.demos.generate import generate_dataset

    with tempfile.TemporaryDirectory(prefix="casog-bench-ingest-") as tmp:
        tmp = Path(tmp)
        paths = generate_dataset(tmp / "demos", seed=a.seed)
        groups: dict[str, list[tuple[str, bytes]]] = {}
        n_steps = 0
        for path in paths:
            ep = load_episode(path)
            n_steps += ep.length + 1
            groups.setdefault(str(ep.meta["operator_id"]), []).append((path.name, path.read_bytes()))
        file_bytes = sum(len(d) for files in groups.values() for _, d in files)
        phantom_json = json.loads(next((tmp / "demos" / "phantoms").glob("*.json")).read_text())
        print(f"dataset: {len(paths)} episodes, {n_steps} steps (observations), {file_bytes / 1e6:.2f} MB of .npz")

        times = []
        for i in range(a.repeat):
            data = tmp / f"data{i}"
            env = service_env(data)
            with running_service(env, tmp / f"server{i}.log") as url, httpx.Client(base_url=url, timeout=120) as http:
                db_before, blobs_before = sqlite_bytes(data / "casog.db"), dir_bytes(data / "blobs")
                t0 = time.perf_counter()
                r = http.post("/api/v1/phantoms", json={"definition": phantom_json})
                assert r.status_code in (200, 201), r.text
                stored = 0
                for operator, files in sorted(groups.items()):
                    r = http.post("/api/v1/sessions", data={"metadata": json.dumps({"notes": "bench"})},
                                  files=[("files", (n, d, "application/octet-stream")) for n, d in files])
                    assert r.status_code == 201, (operator, r.text)
                    stored += len(r.json()["episode_ids"])
                times.append(time.perf_counter() - t0)
                assert stored == len(paths)
                total = http.get("/api/v1/episodes", params={"limit": 1}).json()["total"]
                assert total == len(paths), total
                db_growth = sqlite_bytes(data / "casog.db") - db_before
            blob_bytes = dir_bytes(data / "blobs") - blobs_before
            print(f"  upload {i + 1}: {times[-1]:.2f} s  ({file_bytes / 1e6 / times[-1]:.1f} MB/s, "
                  f"{len(paths) / times[-1]:.0f} episodes/s)")
        print(f"\nupload and store {len(paths)} episodes over HTTP: best {min(times):.2f} s, "
              f"median {sorted(times)[len(times) // 2]:.2f} s   (target <= 3 s)")
        print(f"blob bytes per step: {blob_bytes / n_steps:.1f} B  ({blob_bytes / 1e6:.2f} MB of blobs for "
              f"{n_steps} steps; the raw masks would be {140 * 140 / 8:.0f} B/step bit-packed, "
              f"{140 * 140} B unpacked)")
        print(f"database growth per step: {db_growth / n_steps:.1f} B  (SQLite pages: {db_growth / 1e6:.2f} MB; "
              "per-step rows for the review queries)")


if __name__ == "__main__":
    main()
