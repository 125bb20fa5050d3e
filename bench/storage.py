"""The storage interface, local disk against an object store (moto's S3 server on 127.0.0.1): prints
figures, asserts nothing.

    .venv/bin/python bench/storage.py [--repeat 3] [--deliveries 6]

1. put / get throughput of ``backend.storage`` on the local disk and through obstore to moto, and boto3
   (the other usual client) to the same server, for objects of a mask's, an episode's and a checkpoint's
   size;
2. ingest: the synthetic dataset (7 volunteers x ``--deliveries``) stored through the service layer
   (``uploads.ingest_episodes``: blobs + journal + rows, SQLite) into each storage;
3. job start: the dataset written out to a worker's scratch folder (``datasets.export_folder``, what a
   worker does before it starts the trainer).

moto is a Python server (werkzeug) on this machine: its figures bound what a client can show here, not
what MinIO or S3 would give; the comparison between clients on the same server is the fair part.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SIZES = [("64 KiB (a mask, a small episode)", 64 * 1024, 100), ("1 MiB (an episode)", 1024 * 1024, 30),
         ("16 MiB (a checkpoint)", 16 * 1024 * 1024, 4)]


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def moto_server():
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    os.environ.update(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_REGION="us-east-1",
                      AWS_ALLOW_HTTP="true", AWS_ENDPOINT_URL=endpoint)
    return server, endpoint


def throughput(stores: dict, boto, bucket: str, repeat: int) -> None:
    print(f"{'object size':36} {'client':22} {'put MB/s':>9} {'get MB/s':>9} {'put ms/object':>14}")
    for label, size, n in SIZES:
        data = os.urandom(size)
        for name, store in stores.items():
            keys = [f"bench/{size}/{i}" for i in range(n)]
            put = best(lambda: [store.put(k, data) for k in keys], repeat)  # noqa: B023
            get = best(lambda: [store.get(k) for k in keys], repeat)  # noqa: B023
            print(f"{label:36} {name:22} {n * size / put / 1e6:9.1f} {n * size / get / 1e6:9.1f} "
                  f"{1000 * put / n:14.2f}")
        keys = [f"boto/{size}/{i}" for i in range(n)]
        put = best(lambda: [boto.put_object(Bucket=bucket, Key=k, Body=data) for k in keys], repeat)  # noqa: B023
        get = best(lambda: [boto.get_object(Bucket=bucket, Key=k)["Body"].read() for k in keys], repeat)  # noqa: B023
        print(f"{label:36} {'boto3 -> moto':22} {n * size / put / 1e6:9.1f} {n * size / get / 1e6:9.1f} "
              f"{1000 * put / n:14.2f}")


def service_figures(urls: dict[str, str], tmp: Path, deliveries: int, repeat: int) -> None:
    from backend.db import session_scope
    from backend.runtime import Runtime
    from backend.schemas.datasets import DatasetCreate
    from backend.schemas.sessions import SessionCreate
    from backend.services import datasets, phantoms, uploads
    from backend.settings import Settings
    from casog.demos.generate import volunteer_episodes
    from casog.sim.phantom import Phantom

    episodes = volunteer_episodes(seed=0, phantom=Phantom.default(), deliveries=deliveries)
    groups: dict[str, list] = {}
    for ep in episodes:
        groups.setdefault(str(ep.meta["operator_id"]), []).append(ep)
    n_steps = sum(ep.length + 1 for ep in episodes)
    print(f"\ndataset: {len(episodes)} episodes, {n_steps} steps; SQLite database, each storage")
    print(f"{'storage':22} {'ingest s':>9} {'episodes/s':>11} {'job start s':>12} {'(dataset to scratch)':>21}")
    for name, url in urls.items():
        ingest, start = [], []
        for i in range(repeat):
            data = tmp / f"{name.split()[0]}-{i}"
            storage_url = url if url.startswith("s3://") else (data / "store").resolve().as_uri()
            if url.startswith("s3://"):
                storage_url = f"{url}/run-{i}"
            s = Settings(data_dir=data, database_url=f"sqlite:///{data / 'casog.db'}", storage_url=storage_url,
                         _env_file=None)
            from backend import migrate

            rt = Runtime(s)
            try:
                migrate.upgrade(rt.engine)
                with session_scope(rt.sessions) as db:
                    phantoms.register(db, rt.blobs, Phantom.default())
                limits = uploads.Limits(s.max_episode_bytes, s.max_files_per_upload, s.max_upload_bytes)
                t0 = time.perf_counter()
                for operator, eps in sorted(groups.items()):
                    with rt.sessions() as db:
                        uploads.ingest_episodes(db, rt.blobs, rt.journal, SessionCreate(notes="bench"), eps,
                                                [f"{operator}-{j}.npz" for j in range(len(eps))], limits)
                ingest.append(time.perf_counter() - t0)
                with rt.sessions() as db:
                    ds = datasets.create(db, DatasetCreate(name="bench"))
                    t0 = time.perf_counter()
                    folder = datasets.export_folder(db, rt.blobs, ds.id, data / "scratch" / "job-1" / "data")
                    start.append(time.perf_counter() - t0)
                    assert len(list(folder.glob("*.npz"))) == len(episodes)
            finally:
                rt.close()
        print(f"{name:22} {min(ingest):9.2f} {len(episodes) / min(ingest):11.0f} {min(start):12.2f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=3, help="runs of each figure; the best is reported")
    p.add_argument("--deliveries", type=int, default=6, help="deliveries per synthetic volunteer (7 of them)")
    a = p.parse_args()

    import boto3

    from backend.storage import open_storage

    server, endpoint = moto_server()
    try:
        boto = boto3.client("s3", endpoint_url=endpoint)
        boto.create_bucket(Bucket="bench")
        with tempfile.TemporaryDirectory(prefix="casog-bench-storage-") as tmp:
            tmp = Path(tmp)
            stores = {"local disk": open_storage((tmp / "local").as_uri()),
                      "obstore -> moto": open_storage("s3://bench/storage")}
            throughput(stores, boto, "bench", a.repeat)
            service_figures({"local disk": "file", "obstore -> moto": "s3://bench/service"}, tmp,
                            a.deliveries, a.repeat)
    finally:
        server.stop()


if __name__ == "__main__":
    main()
