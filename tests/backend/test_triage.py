"""Triage (issue 11, item 3): the episode list sorted and filtered by the database — by id, length,
episode reward, backward steps, number of flags, and mean |TD error| under a chosen model (a per-episode
summary written with the per-step TD errors, and filled by the migration from those already stored) —
ascending or descending, paged, filtered to flagged episodes and by span label. On SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from backend import migrate, models
from backend.runtime import Runtime
from backend.schemas.common import MAX_ID
from backend.services import registry
from tests.backend.fakes import add_model, make_episode, upload


@pytest.fixture
def seeded(client) -> list[int]:
    """e1..e4: (length, episode reward, backward steps) = (5, 5, 2), (4, 12, 0), (3, -6, 3), (2, 2, 1);
    flags: e2 two, e4 one."""
    ids = upload(client, [make_episode([0, 5, 5, 1, 3], reward=1.0, seed=1, name="e1"),
                          make_episode([0, 2, 4, 0], reward=3.0, seed=2, name="e2"),
                          make_episode([5, 5, 5], reward=-2.0, outcome="torque", seed=3, name="e3"),
                          make_episode([6, 0], reward=1.0, seed=4, name="e4")])["episode_ids"]
    assert client.patch(f"/api/v1/episodes/{ids[1]}", json={"flags": ["odd", "tracking-lost"]}).status_code == 200
    assert client.patch(f"/api/v1/episodes/{ids[3]}", json={"flags": ["odd"]}).status_code == 200
    return ids


def listed(client, **params) -> list[int]:
    r = client.get("/api/v1/episodes", params=params)
    assert r.status_code == 200, r.text
    return [e["id"] for e in r.json()["items"]]


def test_sort_by_each_column_both_ways(client, seeded) -> None:
    e1, e2, e3, e4 = seeded
    assert listed(client) == [e1, e2, e3, e4]  # by id unless told
    assert listed(client, sort="id", order="desc") == [e4, e3, e2, e1]
    assert listed(client, sort="length") == [e4, e3, e2, e1]
    assert listed(client, sort="length", order="desc") == [e1, e2, e3, e4]
    assert listed(client, sort="episode_reward") == [e3, e4, e1, e2]
    assert listed(client, sort="episode_reward", order="desc") == [e2, e1, e4, e3]
    assert listed(client, sort="backward_steps", order="desc") == [e3, e1, e4, e2]
    assert listed(client, sort="backward_steps") == [e2, e4, e1, e3]
    assert listed(client, sort="flags", order="desc") == [e2, e4, e1, e3]  # ties (no flags) by id
    assert listed(client, sort="flags") == [e1, e3, e4, e2]


def test_sorted_pages_and_filters(client, seeded) -> None:
    e1, e2, e3, e4 = seeded
    page = client.get("/api/v1/episodes", params={"sort": "length", "order": "desc", "limit": 2, "offset": 2}).json()
    assert page["total"] == 4 and [e["id"] for e in page["items"]] == [e3, e4]
    pages = [listed(client, sort="flags", limit=1, offset=i) for i in range(4)]  # ties never repeat or skip
    assert sum(pages, []) == [e1, e3, e4, e2]

    assert listed(client, flagged=True) == [e2, e4]
    assert listed(client, flagged=True, sort="length") == [e4, e2]
    assert listed(client, unflagged=True, sort="episode_reward", order="desc") == [e1, e3]
    client.post(f"/api/v1/episodes/{e1}/spans", json={"t_start": 0, "t_end": 1, "label": "tip-lost"})
    client.post(f"/api/v1/episodes/{e4}/spans", json={"t_start": 1, "t_end": 1, "label": "tip-lost"})
    assert listed(client, label="tip-lost", sort="length") == [e4, e1]
    assert listed(client, label="tip-lost", flagged=True) == [e4]
    r = client.post("/api/v1/datasets", json={"name": "flagged", "filter": {"flagged": True}})
    assert r.status_code == 201 and r.json()["episode_ids"] == [e2, e4]


def test_sort_by_mean_abs_td_error_of_a_model(client, runtime: Runtime, seeded) -> None:
    e1, e2, e3, e4 = seeded
    casog, other = add_model(runtime, "casog"), add_model(runtime, "bc")
    with runtime.sessions() as db:  # as the worker stores them: keyed by the exported file name
        registry.store_td_errors(db, casog, {f"{e1:06d}-e1.npz": [0.1, -0.3], f"{e2:06d}-e2.npz": [-1.0],
                                             f"{e3:06d}-e3.npz": [0.5, 0.5, -0.5]})
        registry.store_td_errors(db, other, {f"{e4:06d}-e4.npz": [9.0]})
    assert listed(client, sort="td_error", td_model_id=casog, order="desc") == [e2, e3, e1, e4]  # none: last
    assert listed(client, sort="td_error", td_model_id=casog) == [e1, e3, e2, e4]  # none: last both ways
    items = client.get("/api/v1/episodes", params={"sort": "td_error", "td_model_id": casog}).json()["items"]
    assert [e["mean_abs_td_error"] for e in items] == [pytest.approx(0.2), pytest.approx(0.5), pytest.approx(1.0),
                                                       None]
    assert listed(client, sort="td_error", td_model_id=other, order="desc") == [e4, e1, e2, e3]
    # a model's values come along with any sort; without a model there are none
    by_length = client.get("/api/v1/episodes", params={"sort": "length", "td_model_id": casog}).json()["items"]
    assert [(e["id"], e["mean_abs_td_error"]) for e in by_length][0] == (e4, None)
    assert all(e["mean_abs_td_error"] is None for e in client.get("/api/v1/episodes").json()["items"])

    with runtime.sessions() as db:  # stored again (a task that ran twice): the summary follows
        registry.store_td_errors(db, casog, {f"{e2:06d}-e2.npz": [0.0, 0.0]})
        row = db.get(models.EpisodeTDSummary, (casog, e2))
        assert (row.mean_abs_td_error, row.n_steps) == (0.0, 2)
    assert listed(client, sort="td_error", td_model_id=casog) == [e2, e1, e3, e4]


@pytest.mark.parametrize(("params", "status", "field"), [
    ({"sort": "name"}, 422, "query.sort"),
    ({"sort": "length; DROP TABLE episodes"}, 422, "query.sort"),
    ({"order": "sideways"}, 422, "query.order"),
    ({"sort": "td_error"}, 422, "td_model_id"),
    ({"sort": "td_error", "td_model_id": "0"}, 422, "query.td_model_id"),
    ({"sort": "td_error", "td_model_id": str(MAX_ID + 1)}, 422, "query.td_model_id"),
    ({"sort": "td_error", "td_model_id": str(MAX_ID)}, 404, "td_model_id"),
    ({"flagged": "maybe"}, 422, "query.flagged"),
])
def test_bad_sorts_name_the_parameter(client, seeded, params: dict, status: int, field: str) -> None:
    r = client.get("/api/v1/episodes", params=params)
    assert r.status_code == status, r.text
    assert r.json()["error"]["field"] == field


def test_the_migration_fills_the_summaries_from_stored_td_errors(client, runtime: Runtime, seeded) -> None:
    e1, e2, *_ = seeded
    m = add_model(runtime)
    with runtime.sessions() as db:  # per-step rows from before the summaries existed
        db.add_all([models.TDError(model_id=m, episode_id=e1, t=t, td_error=v) for t, v in enumerate([1.0, -3.0])])
        db.add(models.TDError(model_id=m, episode_id=e2, t=0, td_error=-0.5))
        db.commit()
        steps_before = len(db.scalars(select(models.Step)).all())
    migrate.downgrade(runtime.engine, "0004")
    migrate.upgrade(runtime.engine)
    with runtime.sessions() as db:
        got = {(r.episode_id, r.mean_abs_td_error, r.n_steps) for r in db.scalars(select(models.EpisodeTDSummary))}
        assert got == {(e1, 2.0, 2), (e2, 0.5, 1)}
        assert len(db.scalars(select(models.Step)).all()) == steps_before  # episodes were not rebuilt
    assert listed(client, sort="td_error", td_model_id=m, order="desc")[:2] == [e1, e2]
    assert listed(client, flagged=True) == [e2, seeded[3]]
