"""Training jobs through the queue with the fake trainer: run → model registered (+ evaluation, TD
errors), failure, cancel (queued and running), stale heartbeat → re-queued and resumed, Redis dispatch."""

from __future__ import annotations

import datetime as dt
import json
import os
import uuid
from pathlib import Path

import pytest
from sqlalchemy import func, select, update

from backend import models
from backend.runtime import Runtime
from backend.services import jobs
from casog.sim.phantom_sets import HELD_OUT_PHANTOM_SEEDS
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, spec_steps, upload
from tests.waiting import wait_until


@pytest.fixture
def dataset_id(client) -> int:
    upload(client, [make_episode([0, 0, 5], seed=1, name="e1"), make_episode([0, 1, 0, 0], seed=2, name="e2")])
    r = client.post("/api/v1/datasets", json={"name": f"ds-{uuid.uuid4().hex[:6]}"})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def queue_job(client, dataset_id: int, **overrides) -> dict:
    r = client.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": dataset_id, "preset": "smoke",
                                          "overrides": overrides, "seed": 1})
    assert r.status_code == 202, r.text
    assert r.json()["status"] == "queued"
    return r.json()


def wait(client, job_id: int, until) -> dict:
    """The job once ``until(job)`` holds (polled; bounded only against a hang: tests/waiting.py)."""
    last: list[dict] = []

    def check() -> dict | None:
        last[:] = [client.get(f"/api/v1/jobs/{job_id}").json()]
        return last[0] if until(last[0]) else None

    try:
        return wait_until(f"job {job_id}", check, every=0.1)
    except AssertionError as e:
        raise AssertionError(f"{e}; job is {last[0]}") from None


def invocations(rt: Runtime, job_id: int) -> list[dict]:
    path = rt.settings.resolved_work_dir / f"job-{job_id}" / "run" / "invocations.jsonl"
    return [json.loads(ln) for ln in path.read_text().splitlines()] if path.exists() else []


def done(job: dict) -> bool:
    return job["status"] not in ("queued", "running")


def test_eval_selections_read_from_the_environment(monkeypatch, tmp_path: Path) -> None:
    """``CASOG_EVAL_SELECTIONS``: comma-separated (or JSON); a name outside ``SELECTIONS`` and an empty
    list are refused when the settings load, not when a job finishes."""
    from pydantic import ValidationError

    monkeypatch.setenv("CASOG_EVAL_SELECTIONS", "greedy, controls")
    assert make_settings("sqlite://", tmp_path).eval_selections == ["greedy", "controls"]
    monkeypatch.setenv("CASOG_EVAL_SELECTIONS", '["sampled"]')
    assert make_settings("sqlite://", tmp_path).eval_selections == ["sampled"]
    for bad in ("greedy,argmax", ""):
        monkeypatch.setenv("CASOG_EVAL_SELECTIONS", bad)
        with pytest.raises(ValidationError, match="eval_selections"):
            make_settings("sqlite://", tmp_path)
    # the settings, the API's schema and the library name the same selections
    from typing import get_args

    from backend.schemas.models import Selection
    from backend.settings import Settings
    from casog.evaluate import SELECTIONS

    [item] = get_args(Settings.model_fields["eval_selections"].annotation)  # list[Literal[...]]
    assert get_args(item) == get_args(Selection) == SELECTIONS


def test_job_runs_and_registers_a_model(client, runtime: Runtime, dataset_id: int, monkeypatch) -> None:
    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.02")
    job = queue_job(client, dataset_id, **spec_steps(4))
    assert client.get(f"/api/v1/datasets/{dataset_id}").json()["frozen_at"] is not None
    assert client.delete(f"/api/v1/datasets/{dataset_id}").status_code == 409
    runtime.queue.start_consumer()
    job = wait(client, job["id"], done)
    assert job["status"] == "succeeded", job
    assert job["progress"] == 1.0 and job["current_step"] == job["total_steps"] == 4 and job["error"] is None
    assert [m["step"] for m in job["metrics"]] == [1, 2, 3, 4] and job["attempts"] == 1
    model = client.get(f"/api/v1/models/{job['model_id']}").json()
    assert (model["name"], model["version"], model["algorithm"], model["job_id"]) == ("casog", 1, "casog", job["id"])
    # the worker evaluates with the argmax, with draws from π and with the per-control mode, and then (greedy)
    # on the held-out phantoms no training set holds; the gate judges the default phantom's rows only
    greedy, sampled, controls, unseen = model["evaluations"]
    assert [e["selection"] for e in model["evaluations"]] == ["greedy", "sampled", "controls", "greedy"]
    assert [e["phantom_set"] for e in model["evaluations"]] == ["default", "default", "default", "held-out"]
    assert [e["success_rate"] for e in model["evaluations"]] == [0.9, 0.96, 0.93, 0.4]  # the fake trainer's figures
    assert greedy["n_episodes"] == sampled["n_episodes"] == controls["n_episodes"] == 3 and greedy["training_hours"] > 0
    assert unseen["phantoms"] == [f"generated-{s}" for s in HELD_OUT_PHANTOM_SEEDS] and greedy["phantoms"] == []
    assert unseen["n_episodes"] == len(HELD_OUT_PHANTOM_SEEDS)  # one delivery per phantom: about the default's 3
    assert model["gate"]["evaluation_id"] == greedy["id"] and model["gate_sampled"]["evaluation_id"] == sampled["id"]
    assert model["gate_controls"]["evaluation_id"] == controls["id"]
    ckpt = client.get(f"/api/v1/models/{model['id']}/checkpoint.safetensors")
    assert ckpt.status_code == 200 and len(ckpt.content) > 0
    ep_id = client.get("/api/v1/episodes").json()["items"][1]["id"]
    steps = client.get(f"/api/v1/episodes/{ep_id}", params={"td_model_id": model["id"]}).json()["steps"]
    assert [s["td_error"] for s in steps] == pytest.approx([0.1, 0.2, 0.3, 0.4, None])


def test_failing_trainer_marks_the_job_failed(client, runtime: Runtime, dataset_id: int, monkeypatch) -> None:
    monkeypatch.setenv("FAKE_TRAINER_FAIL", "1")
    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
    job = queue_job(client, dataset_id)
    runtime.queue.start_consumer()
    job = wait(client, job["id"], done)
    assert job["status"] == "failed" and "exited with code 3" in job["error"]
    assert "failing on purpose" in job["error"] and job["model_id"] is None


def test_cancel_queued_job(client, runtime: Runtime, dataset_id: int) -> None:
    job = queue_job(client, dataset_id)
    r = client.post(f"/api/v1/jobs/{job['id']}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    assert runtime.queue.run_once()  # the dispatched task finds the job canceled and does nothing
    assert invocations(runtime, job["id"]) == []
    assert client.post(f"/api/v1/jobs/{job['id']}/cancel").status_code == 409


def test_cancel_running_job_kills_the_trainer(client, runtime: Runtime, dataset_id: int) -> None:
    job = queue_job(client, dataset_id, **spec_steps(1000))  # 0.05 s a step
    runtime.queue.start_consumer()
    wait(client, job["id"], lambda j: j["status"] == "running" and j["current_step"] >= 2)
    assert client.post(f"/api/v1/jobs/{job['id']}/cancel").status_code == 200
    job = wait(client, job["id"], done)  # canceled, or (a failure) succeeded after its 1000 steps
    assert job["status"] == "canceled" and job["current_step"] < 1000
    pid = invocations(runtime, job["id"])[0]["pid"]
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_stale_heartbeat_requeues_and_resumes(client, runtime: Runtime, dataset_id: int, monkeypatch) -> None:
    """A worker died mid-run (its heartbeat stopped); maintenance re-queues, the next run resumes."""
    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
    job = queue_job(client, dataset_id, **spec_steps(6))
    job_id = job["id"]
    runtime.queue.huey.flush()  # the dispatch died with the worker
    with runtime.sessions() as db:
        assert jobs.claim(db, job_id, "dead-host:1:1")
        db.execute(update(models.TrainingJob).where(models.TrainingJob.id == job_id)
                   .values(heartbeat_at=models.utcnow() - dt.timedelta(seconds=120), current_step=3))
        db.commit()
    run = runtime.settings.resolved_work_dir / f"job-{job_id}" / "run"
    run.mkdir(parents=True)
    (run / "checkpoint.json").write_text(json.dumps({"step": 3}))  # what the dead run left
    runtime.queue.maintenance()
    job = client.get(f"/api/v1/jobs/{job_id}").json()
    assert job["status"] == "queued" and "stopped sending heartbeats" in job["error"]
    runtime.queue.start_consumer()
    job = wait(client, job_id, done)
    assert job["status"] == "succeeded" and job["attempts"] == 2, job
    [inv] = invocations(runtime, job_id)
    assert inv["resume"] and "--resume" in inv["argv"]
    assert [m["step"] for m in job["metrics"]] == [4, 5, 6]


def test_stale_job_gives_up_after_max_attempts(client, runtime: Runtime, dataset_id: int) -> None:
    job_id = queue_job(client, dataset_id)["id"]
    with runtime.sessions() as db:
        db.execute(update(models.TrainingJob).where(models.TrainingJob.id == job_id)
                   .values(status="running", worker="w", attempts=runtime.settings.max_attempts,
                           heartbeat_at=models.utcnow() - dt.timedelta(hours=1)))
        db.commit()
        assert jobs.reap_stale(db, 30, runtime.settings.max_attempts) == []
    job = client.get(f"/api/v1/jobs/{job_id}").json()
    assert job["status"] == "failed" and "gave up" in job["error"]


def test_redis_queue_dispatches_to_a_consumer(db_url: str, tmp_path: Path, redis_url: str, monkeypatch) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app

    settings = make_settings(db_url, tmp_path, queue_url=redis_url, queue_name=f"casog-test-{uuid.uuid4().hex}")
    api_rt, worker_rt = Runtime(settings), Runtime(settings)  # two processes' worth: API and worker
    try:
        assert api_rt.queue.kind == "redis"
        with TestClient(create_app(runtime=api_rt)) as client:
            assert client.get("/readyz").json()["checks"]["queue"] == "ok (redis)"
            upload(client, [make_episode([0, 5, 0], seed=3)])
            ds = client.post("/api/v1/datasets", json={"name": "r"}).json()["id"]
            monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
            job = queue_job(client, ds, **spec_steps(3))
            assert api_rt.queue.pending() == 1
            worker_rt.queue.start_consumer()
            job = wait(client, job["id"], done)
            assert job["status"] == "succeeded" and job["model_id"] is not None
            assert job["worker"].split(":")[1] == str(os.getpid())
    finally:
        api_rt.queue.huey.flush()
        worker_rt.close()
        api_rt.close()


def test_job_rows_count(runtime: Runtime) -> None:
    with runtime.sessions() as db:
        assert db.scalar(select(func.count()).select_from(models.TrainingJob)) == 0  # each test owns its data


def test_the_run_spec_is_resolved_once_and_is_what_the_trainer_runs(client, runtime: Runtime, dataset_id: int,
                                                                    monkeypatch) -> None:
    """The job row keeps the resolved TrainConfig; the worker hands it whole to ``train --spec``, and the
    model's config.json is that config (the fake trainer writes what it read, as the real one does)."""
    from casog.train import TrainConfig, make_config

    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
    overrides = {**spec_steps(3), "gamma": 0.95, "net.downsample": 2}
    job = queue_job(client, dataset_id, **overrides)
    expected = make_config("casog", "smoke", overrides, seed=1)
    assert TrainConfig.from_dict(job["config"]) == expected and job["total_steps"] is None
    with runtime.sessions() as db:
        assert jobs.run_spec(jobs.get(db, job["id"])) == expected
    runtime.queue.start_consumer()
    job = wait(client, job["id"], done)
    assert job["status"] == "succeeded" and job["total_steps"] == 3, job
    work = runtime.settings.resolved_work_dir / f"job-{job['id']}"
    [inv] = invocations(runtime, job["id"])
    assert inv["argv"][:3] == ["train", "--spec", str(work / "run.json")]
    assert TrainConfig.load(work / "run.json") == expected
    model = client.get(f"/api/v1/models/{job['model_id']}").json()
    assert TrainConfig.from_dict({k: v for k, v in model["config"].items() if k != "fake"}) == expected


def test_a_job_queued_before_the_spec_was_stored_is_resolved_from_preset_and_overrides(
        client, runtime: Runtime, dataset_id: int) -> None:
    from casog.train import make_config

    job_id = queue_job(client, dataset_id, **spec_steps(2))["id"]
    with runtime.sessions() as db:  # a row from before migration 0008
        db.execute(update(models.TrainingJob).where(models.TrainingJob.id == job_id).values(config=None))
        db.commit()
        assert jobs.run_spec(jobs.get(db, job_id)) == make_config("casog", "smoke", spec_steps(2), seed=1)
    runtime.queue.start_consumer()
    assert wait(client, job_id, done)["status"] == "succeeded"


def test_overrides_the_trainer_refuses_are_refused_before_queueing(client, dataset_id: int) -> None:
    for overrides in ({"steps": 4}, {"net.depth": 2}, {"rl_steps": "many"}, {"checkpoint_every": 3}):
        r = client.post("/api/v1/jobs", json={"dataset_id": dataset_id, "preset": "smoke", "overrides": overrides})
        assert r.status_code == 422 and r.json()["error"]["field"] == "overrides", (overrides, r.text)
    assert client.get("/api/v1/jobs").json()["total"] == 0
