"""``GET /episodes/{id}/td-models``: the models whose per-step TD errors the review page can show."""

from __future__ import annotations

from backend import models
from backend.runtime import Runtime
from tests.backend.fakes import make_episode, upload


def _model(db, name: str, version: int) -> models.Model:
    m = models.Model(name=name, version=version, algorithm=name, checkpoint_blob="0" * 64, config_blob="0" * 64,
                     config={}, metrics={})
    db.add(m)
    db.flush()
    return m


def test_td_models_lists_models_with_td_errors_of_that_episode(client, runtime: Runtime) -> None:
    first, second = upload(client, [make_episode([0, 0, 5], seed=1, name="e1"),
                                    make_episode([0, 1, 0, 0], seed=2, name="e2")])["episode_ids"]
    with runtime.sessions() as db:
        a, b, _unused = _model(db, "casog", 1), _model(db, "bc", 1), _model(db, "cql", 1)
        db.add_all([models.TDError(model_id=a.id, episode_id=first, t=t, td_error=0.1 * t) for t in range(3)])
        db.add(models.TDError(model_id=b.id, episode_id=first, t=0, td_error=0.5))
        db.add(models.TDError(model_id=b.id, episode_id=second, t=1, td_error=0.5))
        db.commit()
        a_id, b_id = a.id, b.id

    r = client.get(f"/api/v1/episodes/{first}/td-models")
    assert r.status_code == 200, r.text
    assert [(m["id"], m["name"], m["version"], m["n_steps"]) for m in r.json()] == [(a_id, "casog", 1, 3),
                                                                                     (b_id, "bc", 1, 1)]
    assert [m["id"] for m in client.get(f"/api/v1/episodes/{second}/td-models").json()] == [b_id]

    missing = client.get("/api/v1/episodes/999999/td-models")
    assert missing.status_code == 404 and "999999" in missing.json()["error"]["message"]
