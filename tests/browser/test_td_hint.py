"""Issue 11 item 5, "TD errors on first start": an episode page without TD errors says so in words, with what
to do — train a model (Jobs page) — and, while a job whose dataset holds the episode is queued or running,
names it with its progress, follows it, and draws the TD errors once they are stored."""

from __future__ import annotations

import datetime as dt
import json
import re
import uuid
from collections.abc import Iterator

import pytest
from playwright.sync_api import Page, expect
from sqlalchemy import delete, update

from backend import models
from backend.services import datasets, registry
from tests.backend.fakes import make_episode, npz_bytes


@pytest.fixture(autouse=True)
def no_script_errors(page: Page) -> Iterator[None]:
    yield
    thrown = [e for e in page.casog_errors if e.startswith("page error")]
    assert not thrown, thrown


def test_episode_without_td_errors_says_what_to_do_and_follows_the_job(signed_in_page: Page, live_server,
                                                                       shot) -> None:
    page, rt = signed_in_page, live_server.runtime
    tag = uuid.uuid4().hex[:8]
    ep = make_episode([0, 0, 5, 0, 0, 1], operator=f"td-hint-{tag}", seed=int(tag, 16) % 2**31, name=f"hint-{tag}")
    r = live_server.api("POST", "/sessions", data={"metadata": json.dumps({})},
                        files=[("files", (f"hint-{tag}.npz", npz_bytes(ep), "application/octet-stream"))])
    assert r.status_code == 201, r.text
    [episode_id] = r.json()["episode_ids"]

    # No model has TD errors for it and no job trains on it: the page says so, and where to go.
    page.goto(f"/ui/episode.html?id={episode_id}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    hint = page.locator("#td-hint")
    expect(hint).to_be_visible()
    expect(hint).to_have_attribute("data-state", "untrained")
    expect(hint).to_have_text("No TD errors yet: train a model on a dataset holding this episode (Jobs page); its "
                              "per-step TD errors show here once the job has finished.")
    expect(hint.get_by_role("link", name="Jobs page")).to_have_attribute("href", "jobs.html")
    expect(page.locator('[data-chart="td"] .empty')).to_have_text("no TD errors yet (see above)")
    expect(page.get_by_label("TD error of")).to_be_disabled()

    # A job on a dataset holding it is running (a row of our own, not dispatched: its heartbeat lies in the
    # future, so no maintenance pass takes it for stale or orphaned): named, with its progress, followed.
    name = f"td-hint-{tag}"
    with rt.sessions() as db:
        from backend.schemas.datasets import DatasetCreate

        ds_id = datasets.create(db, DatasetCreate(name=name, episode_ids=[episode_id])).id
        job = models.TrainingJob(algorithm="casog", dataset_id=ds_id, preset="smoke", overrides={}, seed=0,
                                 status="running", stage="training", progress=0.4, current_step=4, total_steps=10,
                                 worker="elsewhere:1:test", metrics=[],
                                 heartbeat_at=models.utcnow() + dt.timedelta(hours=1))
        db.add(job)
        db.commit()
        job_id = job.id
    model_id = None
    try:
        page.reload()
        page.locator("html[data-ready=true]").wait_for(state="attached")
        expect(hint).to_have_attribute("data-state", "running")
        expect(hint).to_have_text(f"No TD errors yet: train a model on this dataset (Jobs page) — training job {job_id} "
                                  f"(casog, preset smoke, dataset “{name}”) is running (training, 40 %). Its TD errors "
                                  "show here when it finishes.")
        expect(hint.get_by_role("link", name=f"training job {job_id}")).to_have_attribute("href",
                                                                                         f"jobs.html?job={job_id}")
        shot(page, "episode-td-hint")
        with rt.sessions() as db:
            db.execute(update(models.TrainingJob).where(models.TrainingJob.id == job_id).values(progress=0.7))
            db.commit()
        expect(hint).to_contain_text("is running (training, 70 %)")  # the page follows the job

        # It finishes with the episode's TD errors stored: the hint goes, the chart draws them.
        with rt.sessions() as db:
            model = models.Model(name=f"hint-{tag}", version=1, algorithm="casog", checkpoint_blob="0" * 64,
                                 config_blob="0" * 64, config={}, metrics={}, job_id=job_id)
            db.add(model)
            db.commit()
            model_id = model.id
            row = db.get(models.Episode, episode_id)
            registry.store_td_errors(db, model_id, {datasets.file_name(row): [0.5, 1.0, 0.2, 0.1, 0.3, 0.4]})
            db.execute(update(models.TrainingJob).where(models.TrainingJob.id == job_id)
                       .values(status="succeeded", stage="done", progress=1.0, finished_at=models.utcnow()))
            db.commit()
        expect(hint).to_be_hidden()
        expect(page.get_by_label("TD error of")).to_have_value(str(model_id))
        expect(page.locator('[data-chart="td"] path[data-series="TD error"]')).to_have_attribute("d", re.compile(r"^M.*L"))
    finally:  # this test's model and job go again: other tests pick the newest model with TD errors
        with rt.sessions() as db:
            if model_id is not None:
                db.execute(delete(models.TDError).where(models.TDError.model_id == model_id))
                db.execute(delete(models.EpisodeTDSummary).where(models.EpisodeTDSummary.model_id == model_id))
                db.execute(delete(models.Model).where(models.Model.id == model_id))
            db.execute(delete(models.TrainingJob).where(models.TrainingJob.id == job_id))
            db.commit()


def test_an_autonomous_delivery_says_its_td_errors_are_being_computed_then_that_they_failed(
        signed_in_page: Page, live_server) -> None:
    """Issue 32: while the queue task after a policy session scores the delivery with the models that served
    it, the page says so (not "train a model"); when the task fails, it says that and why."""
    from backend.services import episodes

    page, rt = signed_in_page, live_server.runtime
    tag = uuid.uuid4().hex[:8]
    with rt.sessions() as db:
        model = models.Model(name=f"served-{tag}", version=1, algorithm="casog", checkpoint_blob="0" * 64,
                             config_blob="0" * 64, config={}, metrics={})
        db.add(model)
        db.commit()
        model_id = model.id
    ep = make_episode([0, 0, 5, 0], operator=f"policy-model-{model_id}", seed=int(tag, 16) % 2**31,
                      name=f"served-{tag}", model_ids=[model_id])
    r = live_server.api("POST", "/sessions", data={"metadata": json.dumps({})},
                        files=[("files", (f"served-{tag}.npz", npz_bytes(ep), "application/octet-stream"))])
    assert r.status_code == 201, r.text
    [episode_id] = r.json()["episode_ids"]
    try:
        page.goto(f"/ui/episode.html?id={episode_id}")
        page.locator("html[data-ready=true]").wait_for(state="attached")
        hint = page.locator("#td-hint")
        expect(hint).to_have_attribute("data-state", "computing")
        expect(hint).to_have_text(f"TD errors being computed: this delivery's per-step TD errors under the model that "
                                  f"served it (model {model_id}) are being computed; they show here when they are stored.")
        with rt.sessions() as db:  # the task fails: the page, following it, says so
            episodes.record_td_outcome(db, episode_id, model_id, "the trainer's td command exited with status 1")
            db.commit()
        expect(hint).to_have_attribute("data-state", "failed")
        expect(hint).to_contain_text(f"TD errors failed: computing this delivery's TD errors failed (model {model_id}: "
                                     "the trainer's td command exited with status 1)")
        expect(hint).not_to_contain_text("No TD errors yet")
    finally:
        with rt.sessions() as db:
            db.execute(delete(models.Model).where(models.Model.id == model_id))
            db.commit()
