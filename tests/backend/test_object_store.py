"""The platform on an object store (``CASOG_STORAGE_URL=s3://…`` against moto's S3 server on 127.0.0.1):
upload → train (the fake trainer) → deploy → policy steps → TD errors of the delivery, with nothing of it
under the data folder; a job resumed from the checkpoint in the store by a worker with an empty scratch
folder."""

from __future__ import annotations

import io
import json
import shutil
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from backend.runtime import Runtime
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, spec_steps, upload
from tests.backend.test_jobs import done, queue_job, wait
from tests.backend.test_policy import masks, packed


@pytest.fixture
def s3_runtime(db_url: str, tmp_path: Path, s3_url: str) -> Iterator[Runtime]:
    # one evaluation (the store is the point here, not the evaluations: test_jobs.py): fewer processes
    rt = Runtime(make_settings(db_url, tmp_path, storage_url=s3_url, deploy_min_episodes=3,
                               store_sync_interval_s=0.0, eval_selections=["greedy"], eval_held_out=False))
    yield rt
    rt.close()


@pytest.fixture
def s3_client(s3_runtime: Runtime):
    from fastapi.testclient import TestClient

    from backend.app import create_app

    with TestClient(create_app(runtime=s3_runtime)) as c:
        yield c


# What shares an object store across machines shares PostgreSQL too (SQLite with the store: test_blob_journal.py).
@pytest.mark.parametrize("engine_kind", ["postgresql"])
def test_the_pipeline_on_an_object_store(s3_client, s3_runtime: Runtime, monkeypatch) -> None:
    c, rt = s3_client, s3_runtime
    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
    upload(c, [make_episode([0, 0, 5], seed=1, name="e1"), make_episode([0, 1, 0, 0], seed=2, name="e2")])
    ds = c.post("/api/v1/datasets", json={"name": f"ds-{uuid.uuid4().hex[:6]}"}).json()["id"]
    job = queue_job(c, ds, **spec_steps(4))
    rt.queue.start_consumer()
    job = wait(c, job["id"], done)
    assert job["status"] == "succeeded" and job["error"] is None, job
    name = f"job-{job['id']}"
    # the run, its logs and evaluation reports are in the store; the blobs too
    kept = set(rt.work.list(name + "/"))
    assert {f"{name}/run/model.safetensors", f"{name}/run/metrics.jsonl", f"{name}/run/checkpoint.json",
            f"{name}/train.log", f"{name}/eval.json", f"{name}/run.json"} <= kept, kept
    assert not any(k.startswith(f"{name}/data/") for k in kept)  # the dataset is the blobs', not copied
    assert len(list(rt.blobs.keys())) == 5  # two episodes, the default phantom's mask, the model's two files
    # deploy, serve three steps, close: the delivery is an episode whose TD errors the worker stores
    mid = job["model_id"]
    r = c.post("/api/v1/deployments", json={"model_id": mid})
    assert r.status_code == 201, r.text
    sid = c.post("/api/v1/policy/sessions", json={"phantom_id": "default", "robot": "sim"}).json()["id"]
    v, w = masks()
    for _ in range(3):
        r = c.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.1))
        assert r.status_code == 200 and r.json()["model_id"] == mid, r.text
    eid = c.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "success"}).json()["episode_id"]
    steps = wait_until_td(c, eid, mid)
    assert [s["td_error"] for s in steps] == pytest.approx([0.1, 0.2, None])
    # TensorBoard event files are read back from the store
    rt.work.put(f"{name}/run/tensorboard/events.out.tfevents.1.host", b"event bytes")
    r = c.get(f"/api/v1/jobs/{job['id']}/tensorboard.zip")
    assert r.status_code == 200
    assert zipfile.ZipFile(io.BytesIO(r.content)).namelist() == [f"{name}/events.out.tfevents.1.host"]
    # the data folder holds the databases of the embedded parts and nothing of what the store holds
    data = rt.settings.data_dir
    assert not (data / "blobs").exists() and not (data / "jobs").exists()


def wait_until_td(c, episode_id: int, model_id: int) -> list[dict]:
    from tests.waiting import wait_until

    def check():
        steps = c.get(f"/api/v1/episodes/{episode_id}", params={"td_model_id": model_id}).json()["steps"]
        return steps if steps[0]["td_error"] is not None else None

    return wait_until(f"TD errors of episode {episode_id}", check, every=0.1)


@pytest.mark.parametrize("engine_kind", ["postgresql"])  # what is stored where is the point, not the database
def test_a_job_resumes_from_the_store_on_a_machine_that_never_saw_it(s3_client, s3_runtime: Runtime,
                                                                     monkeypatch) -> None:
    """The first attempt's worker died after step 3 (its checkpoint in the store, its scratch lost): the
    next one, with an empty scratch folder, fetches the run and resumes at step 4."""
    c, rt = s3_client, s3_runtime
    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
    upload(c, [make_episode([0, 0, 5], seed=1, name="e1")])
    ds = c.post("/api/v1/datasets", json={"name": f"ds-{uuid.uuid4().hex[:6]}"}).json()["id"]
    job_id = queue_job(c, ds, **spec_steps(6))["id"]
    rt.work.put(f"job-{job_id}/run/checkpoint.json", json.dumps({"step": 3}).encode())  # the fake's checkpoint
    rt.work.put(f"job-{job_id}/run/metrics.jsonl", b"".join(json.dumps({"step": s}).encode() + b"\n"
                                                           for s in (1, 2, 3)))
    shutil.rmtree(rt.settings.resolved_scratch_dir, ignore_errors=True)
    rt.queue.start_consumer()
    job = wait(c, job_id, done)
    assert job["status"] == "succeeded", job
    inv = [json.loads(ln) for ln in rt.work.get(f"job-{job_id}/run/invocations.jsonl").decode().splitlines()]
    assert [i["resume"] for i in inv] == [True]
    assert [m["step"] for m in job["metrics"]] == [1, 2, 3, 4, 5, 6]


def test_the_checkpoint_goes_to_the_store_whole(s3_url: str, tmp_path: Path) -> None:
    """``RunSync``: a checkpoint is copied only once complete (``state.json``, written last, is its newest
    file), under its step, then the pointer; the one before is dropped; a fresh folder fetches the latest."""
    import os

    from backend.storage import open_storage
    from backend.worker import RunSync

    store = open_storage(s3_url).sub("jobs")
    out = tmp_path / "scratch" / "run"
    ck = out / "checkpoint"
    ck.mkdir(parents=True)

    def checkpoint(step: int, complete: bool = True) -> None:
        (ck / "state.safetensors").write_bytes(f"state {step}".encode())
        (ck / "optim.safetensors").write_bytes(f"optim {step}".encode())
        if complete:
            (ck / "state.json").write_text(json.dumps({"step": step}))
            t = (ck / "optim.safetensors").stat().st_mtime_ns + 1_000_000
            os.utime(ck / "state.json", ns=(t, t))

    sync = RunSync(store, "job-7", out, interval_s=0.0)
    (out / "metrics.jsonl").write_text('{"step": 10}\n')
    checkpoint(10)
    sync.push()
    assert json.loads(store.get("job-7/checkpoint.json")) == {"step": 10}
    assert store.get("job-7/checkpoints/10/state.safetensors") == b"state 10"
    assert store.get("job-7/run/metrics.jsonl") == b'{"step": 10}\n'
    assert not any("/run/checkpoint/" in k for k in store.list("job-7/"))
    checkpoint(20, complete=False)  # the trainer is writing the next one: the store keeps step 10
    os.utime(ck / "optim.safetensors", ns=((ck / "state.json").stat().st_mtime_ns + 10**9,) * 2)
    sync.push()
    assert json.loads(store.get("job-7/checkpoint.json")) == {"step": 10}
    checkpoint(20)
    sync.push()
    assert json.loads(store.get("job-7/checkpoint.json")) == {"step": 20}
    assert sorted(store.list("job-7/checkpoints/")) == [f"job-7/checkpoints/20/{n}" for n in
                                                        ("optim.safetensors", "state.json", "state.safetensors")]
    elsewhere = tmp_path / "other-machine" / "run"
    RunSync(store, "job-7", elsewhere, interval_s=0.0).fetch()
    assert (elsewhere / "checkpoint" / "state.safetensors").read_bytes() == b"state 20"
    assert (elsewhere / "metrics.jsonl").read_text() == '{"step": 10}\n'
    # on a local store the trainer's folder is the store's: nothing to copy
    local = open_storage((tmp_path / "data").as_uri()).sub("jobs")
    assert not RunSync(local, "job-7", local.local_path("job-7") / "run", interval_s=0.0).active
