"""One store for every door (issue 12, item 4): episodes built in this process (teleoperation, a served
delivery, the demo seed) go to ``uploads.ingest_episodes`` as objects — checked with the rules a file
passes, stored exactly as an upload of their files would be — and nothing is parsed back from bytes."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from backend import models
from backend.runtime import Runtime
from backend.schemas.sessions import SessionCreate
from backend.services import uploads
from casog.data.episode import Episode, episode_bytes, episode_from_npz
from tests.backend.fakes import make_episode
from tests.backend.test_policy import add_model, masks, packed
from tests.backend.test_uploads import META, counts, post

LIMITS = uploads.Limits(1_000_000, 10, 4_000_000)


def loose_episode(seed: int) -> Episode:
    """An episode as a producer may build it: int32 actions, float64 arrays, a tuple in its meta."""
    ep = make_episode([0, 0, 5, 1, 0], seed=seed, shape=(140, 140), extra=("a", 1))
    ep.actions = ep.actions.astype(np.int32)
    ep.rewards, ep.tip, ep.torque = (a.astype(np.float64) for a in (ep.rewards, ep.tip, ep.torque))
    return ep


def assert_same_checked(a: uploads.CheckedEpisode, b: uploads.CheckedEpisode) -> None:
    """Same blob, same name, same episode to build rows from (dtypes included)."""
    assert (a.name, a.sha, a.data) == (b.name, b.sha, b.data)
    for field in ("wire", "actions", "rewards", "tip", "torque", "on_path"):
        x, y = getattr(a.episode, field), getattr(b.episode, field)
        assert x.dtype == y.dtype and x.shape == y.shape and (x == y).all(), field
    assert (a.episode.terminated, a.episode.truncated, a.episode.meta) == \
           (b.episode.terminated, b.episode.truncated, b.episode.meta)


def test_objects_are_checked_into_what_an_upload_of_their_files_parses_to() -> None:
    eps = [loose_episode(1), loose_episode(2)]
    names = ["ep0.npz", "ep1.npz"]
    direct = uploads.check_episodes(eps, names, LIMITS)
    files = [uploads.UploadedFile(n, episode_bytes(e)) for n, e in zip(names, eps, strict=True)]
    parsed = uploads.parse_upload(files, LIMITS)
    for a, b in zip(direct, parsed, strict=True):
        assert_same_checked(a, b)
    assert direct[0].episode.actions.dtype == np.int64 and direct[0].episode.meta["extra"] == ["a", 1]


@pytest.mark.parametrize(("change", "field", "problem"), [
    (lambda e: setattr(e, "actions", np.array([0, 1, 2, 3, 11])), "actions", "values must lie"),
    (lambda e: e.rewards.__setitem__(2, np.nan), "rewards", "NaN"),
    (lambda e: setattr(e, "torque", np.full(6, 1e39)), "torque", "NaN or infinity"),  # inf as float32
    (lambda e: setattr(e, "wire", e.wire[:-1]), "wire", "6 masks for 5 actions"),
    (lambda e: e.meta.pop("outcome"), "meta.outcome", "missing"),
    (lambda e: e.meta.__setitem__("seed", np.int64(3)), "meta", "not JSON"),
])
def test_objects_are_refused_naming_the_file_and_field(change, field: str, problem: str) -> None:
    ep = loose_episode(3)
    change(ep)
    with pytest.raises(uploads.InvalidInput) as e:
        uploads.check_episodes([ep], ["bad.npz"], LIMITS)
    assert (e.value.file, e.value.field) == ("bad.npz", field) and problem in e.value.message


def test_the_same_limits_as_an_upload() -> None:
    with pytest.raises(uploads.InvalidInput, match="no episode files"):
        uploads.check_episodes([], [], LIMITS)
    with pytest.raises(uploads.TooLarge, match="more than the limit of 10"):
        uploads.check_episodes([loose_episode(i) for i in range(11)], [f"e{i}.npz" for i in range(11)], LIMITS)
    with pytest.raises(uploads.TooLarge, match="more than the limit of 1000") as e:
        uploads.check_episodes([loose_episode(4)], ["big.npz"], uploads.Limits(1000, 10, 4_000_000))
    assert e.value.file == "big.npz"
    with pytest.raises(uploads.InvalidInput, match="same content as 'a.npz'"):
        uploads.check_episodes([loose_episode(5), loose_episode(5)], ["a.npz", "b.npz"], LIMITS)


def test_ingested_objects_are_the_session_an_upload_of_their_files_finds(client, runtime: Runtime) -> None:
    """Stored as objects, then uploaded as files: the upload is the same content (same metadata, same
    blobs), answered with the stored ids and storing nothing more."""
    eps = [loose_episode(1), make_episode([0, 2, 0], outcome="torque", seed=2)]
    names = ["ep0.npz", "ep1.npz"]
    with runtime.sessions() as db:
        sess, created = uploads.ingest_episodes(db, runtime.blobs, runtime.journal, SessionCreate(**META),
                                                eps, names, LIMITS)
        ids = [e.id for e in sess.episodes]
        rows = [(e.name, e.blob_key, e.length, e.episode_reward, e.outcome, e.meta) for e in sess.episodes]
    assert created and len(ids) == 2
    before = counts(runtime)
    r = post(client, [(n, episode_bytes(e)) for n, e in zip(names, eps, strict=True)])
    assert r.status_code == 200 and not r.json()["created"] and r.json()["episode_ids"] == ids, r.text
    assert counts(runtime) == before
    assert rows[0][:2] == ("ep0", uploads.sha256_hex(episode_bytes(eps[0]))) and rows[0][5]["extra"] == ["a", 1]
    assert [s["action"] for s in client.get(f"/api/v1/episodes/{ids[0]}").json()["steps"]] == [0, 0, 5, 1, 0, None]


@pytest.fixture
def parsed(monkeypatch) -> list[str]:
    """The names of the files the upload parser reads (it still reads an upload's)."""
    calls: list[str] = []
    real = uploads.parse_episode

    def spy(f: uploads.UploadedFile, max_unpacked: int) -> Episode:
        calls.append(f.name)
        return real(f, max_unpacked)

    monkeypatch.setattr(uploads, "parse_episode", spy)
    return calls


def stored_episode(client, episode_id: int) -> Episode:
    npz = client.get(f"/api/v1/episodes/{episode_id}/arrays.npz").content
    with np.load(io.BytesIO(npz), allow_pickle=False) as z:
        return episode_from_npz(z)


def test_teleop_save_hands_its_episode_in_without_bytes(client, parsed: list[str]) -> None:
    r = client.post("/api/v1/teleop/save", json={"phantom_id": "default", "seed": 7, "actions": [0, 0, 1, 0],
                                                 "operator_id": "vol-anna"})
    assert r.status_code == 201, r.text
    assert stored_episode(client, r.json()["episode_id"]).actions.tolist() == [0, 0, 1, 0]
    assert parsed == []
    assert post(client, [("up.npz", episode_bytes(make_episode([0, 1], seed=8)))]).status_code == 201
    assert parsed == ["up.npz"]  # the spy is on the upload's path


def test_policy_close_hands_its_episode_in_without_bytes(client, runtime: Runtime, tmp_path: Path,
                                                         parsed: list[str]) -> None:
    mid = add_model(runtime, tmp_path, action=3)
    assert client.post("/api/v1/deployments", json={"model_id": mid}).status_code == 201
    sid = client.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()["id"]
    sent = [masks(k) for k in range(3)]
    for v, w in sent:
        assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.1)).status_code == 200
    closed = client.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "stopped"}).json()
    assert closed["episode_id"] is not None, closed
    ep = stored_episode(client, closed["episode_id"])
    assert ep.actions.tolist() == [3, 3] and (ep.wire == np.stack([w for _, w in sent])).all()
    assert ep.meta["policy_session"] == sid and parsed == []


def test_demo_seed_hands_its_episodes_in_without_bytes(client, runtime: Runtime, monkeypatch,
                                                       parsed: list[str]) -> None:
    """(``client``: the app has started up, so the default phantom is registered.)"""
    import casog.demos.generate as generate
    from backend.bootstrap import DEMO_DATASET, seed_demo

    real = generate.volunteer_episodes
    made: list[Episode] = []

    def one_each(**kw) -> list[Episode]:  # one delivery per volunteer: the path, not the dataset's size
        made[:] = real(**kw, deliveries=1)
        return made

    monkeypatch.setattr(generate, "volunteer_episodes", one_each)
    seed_demo(runtime)
    assert parsed == [] and len(made) == 7
    with runtime.sessions() as db:
        by_name = {r.name: runtime.blobs.get(r.blob_key) for r in db.query(models.Episode)}
        assert db.query(models.Dataset).filter_by(name=DEMO_DATASET).count() == 1
    assert by_name == {ep.meta["name"]: episode_bytes(ep) for ep in made}
    seed_demo(runtime)  # again: the same content, nothing new
    with runtime.sessions() as db:
        assert db.query(models.Episode).count() == 7
