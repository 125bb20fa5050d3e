"""Span annotations (issue 11, item 2): a reviewer labels a time range of an episode; the spans are
listed, deleted, filtered on (``?label=``) and carried wherever the episode's flags and notes are. On
SQLite and PostgreSQL."""

from __future__ import annotations

from pathlib import Path

import pytest

from backend.schemas.common import MAX_ID
from tests.backend.fakes import make_episode, npz_bytes, upload


@pytest.fixture
def seeded(client) -> list[int]:
    """Two episodes of 10 and 4 steps (actions)."""
    return upload(client, [make_episode([0] * 10, seed=1, name="long"), make_episode([0, 5, 5, 1], seed=2,
                                                                                     name="short")])["episode_ids"]


def spans_url(episode_id: int | str) -> str:
    return f"/api/v1/episodes/{episode_id}/spans"


def test_create_list_and_delete_a_span(client, seeded) -> None:
    long, short = seeded
    r = client.post(spans_url(long), json={"t_start": 3, "t_end": 7, "label": "  tip-lost ", "note": "behind the catheter"})
    assert r.status_code == 201, r.text
    span = r.json()
    assert (span["episode_id"], span["t_start"], span["t_end"], span["label"], span["note"]) == (
        long, 3, 7, "tip-lost", "behind the catheter")
    assert span["author"] == "no token (authentication off)" and span["created_at"]
    # one step and the last step with an action are spans too; no note is fine
    assert client.post(spans_url(long), json={"t_start": 9, "t_end": 9, "label": "stall"}).status_code == 201
    assert client.post(spans_url(long), json={"t_start": 0, "t_end": 2, "label": "tip-lost"}).status_code == 201

    listed = client.get(spans_url(long)).json()
    assert [(s["t_start"], s["t_end"], s["label"]) for s in listed] == [(0, 2, "tip-lost"), (3, 7, "tip-lost"),
                                                                       (9, 9, "stall")]
    assert client.get(spans_url(short)).json() == []
    detail = client.get(f"/api/v1/episodes/{long}").json()  # carried where the flags and notes are
    assert [s["id"] for s in detail["spans"]] == [s["id"] for s in listed]
    item = next(e for e in client.get("/api/v1/episodes").json()["items"] if e["id"] == long)
    assert item["spans"] == listed

    r = client.delete(f"{spans_url(long)}/{span['id']}")
    assert r.status_code == 204
    assert [s["t_start"] for s in client.get(spans_url(long)).json()] == [0, 9]
    assert client.delete(f"{spans_url(long)}/{span['id']}").status_code == 404  # gone
    stall = listed[2]["id"]
    r = client.delete(f"{spans_url(short)}/{stall}")  # a span of another episode
    assert r.status_code == 404 and r.json()["error"]["field"] == "span_id"
    assert len(client.get(spans_url(long)).json()) == 2


def test_the_episode_list_filters_by_label(client, seeded) -> None:
    long, short = seeded
    client.post(spans_url(long), json={"t_start": 1, "t_end": 2, "label": "tip-lost"})
    client.post(spans_url(short), json={"t_start": 0, "t_end": 3, "label": "wire-slipped"})
    client.post(spans_url(short), json={"t_start": 1, "t_end": 1, "label": "tip-lost"})

    def ids(**params) -> list[int]:
        r = client.get("/api/v1/episodes", params=params)
        assert r.status_code == 200, r.text
        return [e["id"] for e in r.json()["items"]]

    assert ids(label="tip-lost") == [long, short]
    assert ids(label="wire-slipped") == [short]
    assert ids(label="nothing-like-it") == []
    assert ids(label="tip-lost", min_length=5) == [long]
    # a dataset built from the filter takes the same episodes
    r = client.post("/api/v1/datasets", json={"name": "slipped", "filter": {"label": "wire-slipped"}})
    assert r.status_code == 201 and r.json()["episode_ids"] == [short]


@pytest.mark.parametrize(("body", "field"), [
    ({"t_start": 5, "t_end": 4, "label": "x"}, "body.t_end"),            # ends before it starts
    ({"t_start": -1, "t_end": 4, "label": "x"}, "body.t_start"),
    ({"t_start": 0, "t_end": 10, "label": "x"}, "t_end"),                 # = length: o_T has no action
    ({"t_start": 10, "t_end": 12, "label": "x"}, "t_start"),
    ({"t_start": 0, "t_end": MAX_ID + 1, "label": "x"}, "body.t_end"),
    ({"t_start": 0, "t_end": 1, "label": "x" * 51}, "body.label"),
    ({"t_start": 0, "t_end": 1, "label": "   "}, "body.label"),
    ({"t_start": 0, "t_end": 1, "label": "a\nb"}, "body.label"),
    ({"t_start": 0, "t_end": 1}, "body.label"),
    ({"t_start": 0, "t_end": 1, "label": "x", "note": "n" * 10_001}, "body.note"),
    ({"t_start": 0, "t_end": 1, "label": "x", "note": "a\x00b"}, "body.note"),
    ({"t_start": True, "t_end": 1, "label": "x"}, "body.t_start"),
])
def test_bad_spans_are_422_naming_the_field(client, seeded, body: dict, field: str) -> None:
    r = client.post(spans_url(seeded[0]), json=body)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == field, r.json()
    assert client.get(spans_url(seeded[0])).json() == []


def test_unknown_episodes_and_ids_out_of_range(client, seeded) -> None:
    body = {"t_start": 0, "t_end": 1, "label": "x"}
    for method, url, kw in (("POST", spans_url(MAX_ID), {"json": body}), ("GET", spans_url(MAX_ID), {}),
                            ("DELETE", f"{spans_url(MAX_ID)}/1", {})):
        r = client.request(method, url, **kw)
        assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", (method, r.text)
    for bad in ("0", str(MAX_ID + 1), "x"):
        assert client.get(spans_url(bad)).status_code == 422
        assert client.delete(f"{spans_url(seeded[0])}/{bad}").status_code == 422


def test_scopes_and_the_author_is_the_tokens_name(db_url: str, tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.runtime import Runtime
    from tests.backend.conftest import make_settings

    admin = {"Authorization": "Bearer " + "t" * 40}
    rt = Runtime(make_settings(db_url, tmp_path, require_auth=True, admin_token="t" * 40))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            r = c.post("/api/v1/sessions", data={"metadata": "{}"}, headers=admin, files=[
                ("files", ("e.npz", npz_bytes(make_episode([0, 0, 1], seed=3)), "application/octet-stream"))])
            assert r.status_code == 201, r.text
            ep = r.json()["episode_ids"][0]

            def token(name: str, scopes: list[str]) -> dict:
                t = c.post("/api/v1/tokens", json={"name": name, "scopes": scopes}, headers=admin).json()["token"]
                return {"Authorization": f"Bearer {t}"}

            reader, reviewer = token("reader", ["read"]), token("reviewer-1", ["upload"])
            body = {"t_start": 0, "t_end": 2, "label": "tip-lost"}
            assert c.post(spans_url(ep), json=body).status_code == 401
            r = c.post(spans_url(ep), json=body, headers=reader)
            assert r.status_code == 403, r.text
            r = c.post(spans_url(ep), json=body, headers=reviewer)
            assert r.status_code == 201 and r.json()["author"] == "reviewer-1"
            span = r.json()["id"]
            assert c.get(spans_url(ep), headers=reviewer).status_code == 403  # listing is `read`, as GET /episodes
            assert [s["id"] for s in c.get(spans_url(ep), headers=reader).json()] == [span]
            assert c.delete(f"{spans_url(ep)}/{span}", headers=reader).status_code == 403
            assert c.delete(f"{spans_url(ep)}/{span}", headers=reviewer).status_code == 204
    finally:
        rt.close()
