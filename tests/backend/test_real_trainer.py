"""The real library trainer end to end, on SQLite and PostgreSQL: a job with the ``smoke`` preset goes
queued → running → succeeded (``casog train --spec``: the config it ran is the job's run spec), its model
is registered, evaluated in the simulator (``casog eval --json``: an ``EvalReport``), its TD errors stored
→ deployed → the policy endpoint answers with it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from backend import models
from backend.runtime import Runtime
from casog.evaluate import EvalReport
from casog.train import TrainConfig, make_config
from casog.train.policy import controls_mode
from tests.backend.conftest import make_settings
from tests.backend.fakes import upload
from tests.waiting import wait_until


def test_smoke_job_with_the_real_trainer(db_url: str, tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from casog.demos.generate import volunteer_episodes
    from casog.demos.volunteers import VOLUNTEERS

    settings = make_settings(db_url, tmp_path, trainer_command=[], policy_loader="casog.train.policy:load_policy",
                             eval_episodes=2, heartbeat_interval_s=0.5)
    rt = Runtime(settings)
    try:
        with TestClient(create_app(runtime=rt)) as client:
            eps = volunteer_episodes(seed=0, volunteers=VOLUNTEERS[:2], deliveries=1)
            for ep in eps:
                upload(client, [ep])
            ds = client.post("/api/v1/datasets", json={"name": "smoke"}).json()["id"]
            bad = client.post("/api/v1/jobs", json={"dataset_id": ds, "preset": "smoke", "overrides": {"nope": 1}})
            assert bad.status_code == 422 and bad.json()["error"]["field"] == "overrides"
            job = client.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": ds, "preset": "smoke"}).json()
            statuses = [job["status"]]
            rt.queue.start_consumer()

            def finished(job_id: int = job["id"]) -> dict | None:
                """The job once it has left queued/running; every status it was seen in, in order."""
                job = client.get(f"/api/v1/jobs/{job_id}").json()
                if job["status"] != statuses[-1]:
                    statuses.append(job["status"])
                return job if job["status"] not in ("queued", "running") else None

            # five torch processes (train, three evaluations, TD errors): seconds on an idle machine,
            # minutes on a busy one — the bound only tells a hung job from a slow one
            job = wait_until("the smoke job to finish", finished)
            assert statuses == ["queued", "running", "succeeded"] and job["error"] is None, (statuses, job)
            assert job["stage"] == "done" and job["attempts"] == 1 and job["heartbeat_at"] is not None
            assert job["total_steps"] == 12 and job["current_step"] == 12 and job["progress"] == 1.0
            model = client.get(f"/api/v1/models/{job['model_id']}").json()
            # one run spec: the config the trainer ran is the job's, but for what it resolves on the machine
            ran, spec = TrainConfig.from_dict(model["config"]), TrainConfig.from_dict(job["config"])
            assert spec == make_config("casog", "smoke", seed=0) and ran.total_steps == job["total_steps"]
            assert dataclasses.replace(ran, net=dataclasses.replace(ran.net, bf16=False, channels_last=False)) == spec
            # on the default phantom: greedy, with actions drawn from π, with the per-control mode; then greedy
            # on the held-out phantoms (one delivery each), an EvalReport too
            evs = model["evaluations"]
            assert [(e["selection"], e["phantom_set"]) for e in evs] == [
                ("greedy", "default"), ("sampled", "default"), ("controls", "default"), ("greedy", "held-out")]
            unseen = evs.pop()
            assert unseen["n_episodes"] == len(unseen["phantoms"]) == 10 and 0 <= unseen["success_rate"] <= 1
            for ev in evs:
                assert ev["n_episodes"] == 2 and 0 <= ev["success_rate"] <= 1
                with rt.sessions() as db:  # one eval schema: the row holds the EvalReport `casog eval --json` wrote
                    report = EvalReport.from_dict(db.get(models.Evaluation, ev["id"]).details)
                assert report.n_episodes == 2 and len(report.per_seed[0].deliveries) == 2
                assert report.success_rate == ev["success_rate"] and report.training_hours == ev["training_hours"]
                assert report.selection == ev["selection"]
            ep_id = client.get("/api/v1/episodes").json()["items"][0]["id"]
            steps = client.get(f"/api/v1/episodes/{ep_id}", params={"td_model_id": model["id"]}).json()["steps"]
            tds = [s["td_error"] for s in steps]
            assert tds[-1] is None and all(np.isfinite(tds[:-1])) and len(tds) == eps[0].length + 1

            # a smoke model evaluated on 2 deliveries fails the deployment gate: deployed by override
            assert client.post("/api/v1/deployments", json={"model_id": model["id"]}).status_code == 409
            r = client.post("/api/v1/deployments", json={"model_id": model["id"],
                                                          "override_reason": "pipeline smoke test"})
            assert r.status_code == 201 and r.json()["gate"] == "overridden", r.text
            sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
            import base64

            enc = lambda m: base64.b64encode(np.packbits(m.reshape(-1)).tobytes()).decode()  # noqa: E731
            body = {"vessel_packed": enc(np.ones((140, 140), bool)), "wire_packed": enc(eps[0].wire[0]),
                    "torque": 0.0}
            r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=body)
            assert r.status_code == 200, r.text
            assert 0 <= r.json()["action"] < 10 and sum(r.json()["probs"]) == pytest.approx(1, abs=1e-4)
            assert r.json()["action"] == int(np.argmax(r.json()["probs"])) and r.json()["selection"] == "greedy"

            # the library's loader serves a sampled deployment: Policy(selection="sampled") draws from π
            r = client.post("/api/v1/deployments", json={"model_id": model["id"], "selection": "sampled",
                                                          "override_reason": "pipeline smoke test, sampled"})
            assert r.status_code == 201 and r.json()["selection"] == "sampled", r.text
            r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=body)
            assert r.status_code == 200 and r.json()["selection"] == "sampled", r.text
            assert r.json()["probs"][r.json()["action"]] > 0

            # ... and one with the per-control mode: the action is controls_mode of the π it answers with
            r = client.post("/api/v1/deployments", json={"model_id": model["id"], "selection": "controls",
                                                          "override_reason": "pipeline smoke test, per-control"})
            assert r.status_code == 201 and r.json()["selection"] == "controls", r.text
            r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=body)
            assert r.status_code == 200 and r.json()["selection"] == "controls", r.text
            probs = torch.tensor([r.json()["probs"]])
            assert r.json()["action"] == int(controls_mode(probs)[0])
    finally:
        rt.close()
