"""An autonomous delivery's TD errors are computed by a queue task after its policy session closed: until
they are stored the episode says they are being computed (``td_computing``), and when the task fails,
that it failed and why (``td_failed``) — never "train a model" while they are on their way."""

from __future__ import annotations

import sys
import threading

from sqlalchemy import select

from backend import models
from backend.services import episodes, registry
from backend.viewer import data as viewer_data
from backend.worker import run_episode_td
from tests.backend.fakes import make_episode, upload


def served_episode(client, rt, tag: str) -> tuple[int, list[int]]:
    """An episode whose metadata names two serving models (as policy_sessions.close writes it)."""
    model_ids = []
    with rt.sessions() as db:
        for name in (f"a-{tag}", f"b-{tag}"):
            row = models.Model(name=name, version=1, algorithm="casog", checkpoint_blob=rt.blobs.put(b"weights")[0],
                               config_blob=rt.blobs.put(b"{}")[0], config={}, metrics={})
            db.add(row)
            db.commit()
            model_ids.append(row.id)
    ep = make_episode([0, 0, 5, 1], operator=f"policy-model-{model_ids[-1]}", model_ids=model_ids)
    [episode_id] = upload(client, [ep])["episode_ids"]
    return episode_id, model_ids


def progress(client, episode_id: int) -> tuple[list[int], dict[str, str]]:
    r = client.get(f"/api/v1/episodes/{episode_id}")
    assert r.status_code == 200, r.text
    return r.json()["td_computing"], r.json()["td_failed"]


def test_computing_then_stored_or_failed(client, runtime) -> None:
    episode_id, (a, b) = served_episode(client, runtime, "states")
    assert progress(client, episode_id) == ([a, b], {})
    with runtime.sessions() as db:
        note = viewer_data.no_td_errors_note(db, episode_id)
    assert note.startswith(f"**TD errors being computed** for episode {episode_id}"), note
    assert "No TD errors yet" not in note

    with runtime.sessions() as db:  # a's task failed, b's TD errors are stored
        episodes.record_td_outcome(db, episode_id, a, "the trainer's td command exited with status 3")
        db.commit()
        ep = db.get(models.Episode, episode_id)
        registry.store_td_errors(db, b, {f"{episode_id:06d}-{ep.name}.npz": [0.1, 0.2, 0.3, 0.4]})
        db.commit()
    assert progress(client, episode_id) == ([], {str(a): "the trainer's td command exited with status 3"})

    with runtime.sessions() as db:  # a retry that stored a's clears its failure
        episodes.record_td_outcome(db, episode_id, a, None)
        db.commit()
        assert "td_failed" not in db.get(models.Episode, episode_id).meta
    assert progress(client, episode_id) == ([a], {})


def test_a_demonstration_has_nothing_being_computed(client) -> None:
    [episode_id] = upload(client, [make_episode([0, 1, 0])])["episode_ids"]
    assert progress(client, episode_id) == ([], {})


def test_the_worker_records_a_failed_task(client, runtime, settings, monkeypatch) -> None:
    episode_id, (a, b) = served_episode(client, runtime, "worker")
    monkeypatch.setattr(settings, "trainer_command", [sys.executable, "-c", "raise SystemExit(3)"])
    run_episode_td(runtime, episode_id, threading.Event())
    computing, failed = progress(client, episode_id)
    assert computing == []
    assert set(failed) == {str(a), str(b)}
    assert failed[str(a)] == "the trainer's td command exited with status 3 (the worker's log has its output)"
    assert str(settings.data_dir) not in failed[str(a)]  # no server path in what the page shows
    with runtime.sessions() as db:
        note = viewer_data.no_td_errors_note(db, episode_id)
        assert note.startswith(f"**TD errors failed** for episode {episode_id}: model {a}: "), note
        assert db.scalar(select(models.TDError).where(models.TDError.episode_id == episode_id)) is None
