"""Reviewing: filters and paging, the operator statistics against a hand-computed case, flags and notes,
datasets built from a filter and exported as a folder the library loads."""

from __future__ import annotations

import io
import zipfile

import pytest

from casog.data.dataset import load_dataset
from tests.backend.fakes import make_episode, upload


@pytest.fixture
def seeded(client):
    a = upload(client, [make_episode([0, 5, 5, 1, 3], operator="A", seed=1, name="a1"),
                        make_episode([0, 2, 4, 0], operator="A", seed=2, name="a2"),
                        make_episode([5, 5, 5], operator="A", outcome="torque", seed=3, name="a3")],
               operator={"anon_id": "A"}, date="2024-01-10")
    b = upload(client, [make_episode([6, 0], operator="B", seed=4, name="b1")], date="2024-02-20")
    return a["episode_ids"], b["episode_ids"]


def test_operator_stats_match_hand_computed(client, seeded) -> None:
    table = client.get("/api/v1/operators/stats").json()
    by = {r["operator"]: r for r in table["operators"]}
    a, b, all_ = by["A"], by["B"], table["overall"]
    assert (a["episodes"], a["successes"]) == (3, 2) and a["success_rate"] == pytest.approx(2 / 3)
    assert a["mean_backward_steps"] == pytest.approx(1.0)  # (2 + 0) / 2: successes only, as in the paper
    assert a["mean_episode_reward"] == pytest.approx(4.0)
    assert a["mean_high_speed_rotations"] == pytest.approx(2 / 3)
    assert a["mean_low_speed_rotations"] == pytest.approx(2 / 3)
    assert (b["successes"], b["mean_backward_steps"], b["mean_low_speed_rotations"]) == (1, 1.0, 1.0)
    assert (all_["episodes"], all_["successes"]) == (4, 3)
    assert all_["mean_backward_steps"] == pytest.approx(1.0)
    assert all_["mean_episode_reward"] == pytest.approx(3.5)
    assert all_["mean_high_speed_rotations"] == pytest.approx(0.5)
    assert all_["mean_low_speed_rotations"] == pytest.approx(0.75)
    only_b = client.get("/api/v1/operators/stats", params={"operator": "B"}).json()
    assert [r["operator"] for r in only_b["operators"]] == ["B"]


def test_operator_stats_per_operator_and_phantom(client, seeded) -> None:
    """``by_phantom``: each operator's episodes, success and mean steps on each phantom, from SQL."""
    from casog.sim.phantom import Phantom

    assert client.post("/api/v1/phantoms", json={"definition": Phantom.generate(3).to_json()}).status_code == 201
    upload(client, [make_episode([0] * 6, operator="A", phantom="generated-3", outcome="truncated", seed=5,
                                 name="a4")], operator={"anon_id": "A"}, date="2024-01-11")
    table = client.get("/api/v1/operators/stats").json()
    got = [(r["operator"], r["phantom"], r["episodes"], r["successes"], r["mean_steps"]) for r in table["by_phantom"]]
    assert got == [("A", "default", 3, 2, pytest.approx(4.0)),  # (5 + 4 + 3) / 3 steps
                   ("A", "generated-3", 1, 0, pytest.approx(6.0)), ("B", "default", 1, 1, pytest.approx(2.0))]
    assert table["overall"]["mean_steps"] == pytest.approx((5 + 4 + 3 + 6 + 2) / 5)
    only = client.get("/api/v1/operators/stats", params={"phantom": "generated-3"}).json()["by_phantom"]
    assert [(r["operator"], r["phantom"]) for r in only] == [("A", "generated-3")]


def test_filters_and_paging(client, seeded) -> None:
    a_ids, b_ids = seeded

    def ids(**params) -> list[int]:
        r = client.get("/api/v1/episodes", params=params)
        assert r.status_code == 200, r.text
        return [e["id"] for e in r.json()["items"]]

    assert ids() == a_ids + b_ids
    assert ids(operator="A") == a_ids
    assert ids(outcome="torque") == [a_ids[2]]
    assert ids(success=False) == [a_ids[2]]
    assert ids(min_length=4) == a_ids[:2] and ids(max_length=3) == [a_ids[2], b_ids[0]]
    assert ids(date_from="2024-02-01") == b_ids and ids(date_to="2024-01-31") == a_ids
    assert ids(phantom="default", operator="B") == b_ids
    page = client.get("/api/v1/episodes", params={"limit": 2, "offset": 2}).json()
    assert page["total"] == 4 and [e["id"] for e in page["items"]] == [a_ids[2], b_ids[0]]
    assert client.get("/api/v1/episodes", params={"limit": 0}).status_code == 422

    r = client.patch(f"/api/v1/episodes/{a_ids[1]}", json={"flags": ["tracking-lost", "odd"], "notes": "wobbly"})
    assert r.status_code == 200 and r.json()["flags"] == ["odd", "tracking-lost"] and r.json()["notes"] == "wobbly"
    assert ids(flag="odd") == [a_ids[1]]
    assert ids(unflagged=True) == [a_ids[0], a_ids[2], b_ids[0]]
    client.patch(f"/api/v1/episodes/{a_ids[1]}", json={"flags": []})
    assert ids(flag="odd") == []
    assert client.get("/api/v1/episodes/999999").status_code == 404


def test_dataset_from_filter_and_export(client, seeded) -> None:
    a_ids, _ = seeded
    r = client.post("/api/v1/datasets", json={"name": "a-successes", "filter": {"operator": "A", "success": True}})
    assert r.status_code == 201, r.text
    ds = r.json()
    assert ds["episode_ids"] == a_ids[:2] and ds["frozen_at"] is None
    assert client.post("/api/v1/datasets", json={"name": "a-successes"}).status_code == 409
    assert client.post("/api/v1/datasets", json={"name": "none", "filter": {"operator": "Z"}}).status_code == 422

    z = client.get(f"/api/v1/datasets/{ds['id']}/export.zip")
    assert z.status_code == 200
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        zipfile.ZipFile(io.BytesIO(z.content)).extractall(tmp)
        loaded = load_dataset(tmp)  # the library's own loader accepts the export
    assert len(loaded) == 2 and set(loaded.phantoms) == {"default"}
    assert sorted(e.length for e in loaded.episodes) == [4, 5]


def test_freeze_a_dataset_by_hand(client, seeded) -> None:
    a_ids, _ = seeded
    ds = client.post("/api/v1/datasets", json={"name": "to-freeze", "filter": {"operator": "A"}}).json()
    r = client.post(f"/api/v1/datasets/{ds['id']}/freeze")
    assert r.status_code == 200 and r.json()["frozen_at"] is not None, r.text
    first = r.json()["frozen_at"]
    assert client.post(f"/api/v1/datasets/{ds['id']}/freeze").json()["frozen_at"] == first  # idempotent
    r = client.delete(f"/api/v1/datasets/{ds['id']}")
    assert r.status_code == 409 and "frozen" in r.json()["error"]["message"]
    assert client.get(f"/api/v1/datasets/{ds['id']}").json()["episode_ids"] == a_ids
    assert client.post("/api/v1/datasets/999999/freeze").status_code == 404
