"""Uploading sessions: happy path, idempotent re-upload, each malformed input refused leaving nothing."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from sqlalchemy import func, select

from backend import models
from backend.runtime import Runtime
from backend.services import uploads
from tests.backend.fakes import make_episode, npz_bytes

META = {"operator": {"anon_id": "volunteer-1", "display_name": "V1"}, "phantom_id": "default",
        "date": "2024-03-01", "robot": "bench", "device": "wire"}


def post(client, files: list[tuple[str, bytes]], meta: dict | None = None, archive: bool = False):
    if archive:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for name, data in files:
                zf.writestr(name, data)
        parts = [("archive", ("session.zip", buf.getvalue(), "application/zip"))]
    else:
        parts = [("files", (name, data, "application/octet-stream")) for name, data in files]
    return client.post("/api/v1/sessions", data={"metadata": json.dumps(META if meta is None else meta)}, files=parts)


def counts(rt: Runtime) -> dict:
    with rt.sessions() as db:
        out = {m.__tablename__: db.scalar(select(func.count()).select_from(m))
               for m in (models.DemoSession, models.Episode, models.Step, models.Operator)}
    out["blobs"] = len(list(rt.blobs.keys()))
    return out


def two_episodes() -> list[tuple[str, bytes]]:
    return [("ep0.npz", npz_bytes(make_episode([0, 0, 5, 1, 0], seed=1))),
            ("ep1.npz", npz_bytes(make_episode([0, 2, 0], outcome="torque", seed=2)))]


def test_upload_then_idempotent_reupload(client, runtime: Runtime) -> None:
    before = counts(runtime)
    r = post(client, two_episodes())
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["created"] and len(body["episode_ids"]) == 2 and body["operator"]["anon_id"] == "volunteer-1"
    after = counts(runtime)
    assert after["episodes"] == 2 and after["steps"] == 6 + 4 and after["blobs"] == before["blobs"] + 2

    ep = client.get(f"/api/v1/episodes/{body['episode_ids'][0]}").json()
    assert ep["length"] == 5 and ep["backward_steps"] == 1 and ep["low_speed_rotations"] == 1
    assert ep["steps"][2]["action_name"] == "backward" and ep["steps"][5]["action"] is None
    assert ep["episode_reward"] == pytest.approx(5.0) and ep["outcome"] == "success"

    again = post(client, two_episodes())
    assert again.status_code == 200 and again.json()["episode_ids"] == body["episode_ids"]
    assert not again.json()["created"] and counts(runtime) == after

    same_as_archive = post(client, two_episodes(), archive=True)
    assert same_as_archive.status_code == 200 and same_as_archive.json()["id"] == body["id"]

    raw = client.get(f"/api/v1/episodes/{body['episode_ids'][1]}/arrays.npz").content
    assert raw == two_episodes()[1][1]  # stored exactly as uploaded
    png = client.get(f"/api/v1/episodes/{body['episode_ids'][1]}/frames/0.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_metadata_defaults_from_episodes(client) -> None:
    r = post(client, two_episodes(), meta={})
    assert r.status_code == 201, r.text
    assert r.json()["operator"]["anon_id"] == "volunteer-1" and r.json()["phantom_id"] == "default"


def _bad_cases() -> dict[str, tuple[list[tuple[str, bytes]], dict, int, str, str]]:
    good = npz_bytes(make_episode([0, 1, 2], seed=3))
    ep = make_episode([0, 1, 2], seed=4)
    return {
        "not an npz": ([("ep0.npz", good), ("bad.npz", b"this is not a zip")], META, 422, "bad.npz", "<file>"),
        "wrong dtype": ([("ep0.npz", good), ("bad.npz", npz_bytes(ep, rewards=np.zeros(3, dtype=np.int32)))],
                        META, 422, "bad.npz", "rewards"),
        "wrong shape": ([("ep0.npz", good), ("bad.npz", npz_bytes(ep, tip=np.zeros((2, 2), np.float32)))],
                        META, 422, "bad.npz", "tip"),
        "missing field": ([("ep0.npz", good), ("bad.npz", npz_bytes(ep, torque=None))], META, 422, "bad.npz",
                          "torque"),
        "action out of range": ([("ep0.npz", good), ("bad.npz", npz_bytes(ep, actions=np.array([0, 12, 1],
                                                                                            np.int8)))],
                                META, 422, "bad.npz", "actions"),
        "wrong phantom": ([("ep0.npz", good), ("bad.npz", npz_bytes(make_episode([0], phantom="other", seed=5)))],
                          META, 422, "bad.npz", "meta.phantom_id"),
        "unknown phantom": ([("ep0.npz", npz_bytes(make_episode([0], phantom="nope", seed=6)))], {}, 422,
                            "ep0.npz", "phantom_id"),
        "wrong image size": ([("ep0.npz", good), ("bad.npz", npz_bytes(make_episode([0], shape=(64, 64), seed=7)))],
                             META, 422, "bad.npz", "image_shape"),
        "other operator": ([("ep0.npz", good), ("bad.npz", npz_bytes(make_episode([0], operator="x", seed=8)))],
                           META, 422, "bad.npz", "meta.operator_id"),
        "oversize file": ([("ep0.npz", good), ("big.npz", good + b"\0" * 1_100_000)], META, 413, "big.npz", None),
    }


@pytest.mark.parametrize("case", list(_bad_cases()))
def test_malformed_upload_leaves_nothing(client, runtime: Runtime, case: str) -> None:
    files, meta, status, file, field = _bad_cases()[case]
    before = counts(runtime)
    r = post(client, files, meta)
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["file"] == file and err.get("field") == field, err
    assert counts(runtime) == before


def test_oversize_body_refused_with_413(client, runtime: Runtime) -> None:
    before = counts(runtime)
    r = post(client, [(f"ep{i}.npz", np.random.default_rng(i).bytes(900_000)) for i in range(5)])
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"
    assert counts(runtime) == before


def test_bad_metadata(client) -> None:
    r = post(client, two_episodes(), meta={"date": "not a date"})
    assert r.status_code == 422 and r.json()["error"]["field"].startswith("metadata.date")


def test_failure_during_store_leaves_nothing(client, runtime: Runtime, monkeypatch) -> None:
    """The database work fails after the first episode's blob and rows were written: all rolled back."""
    before = counts(runtime)
    calls = []
    real = uploads._insert_steps

    def fail_on_second(db, episode_id, ep):
        calls.append(episode_id)
        if len(calls) == 2:
            raise RuntimeError("disk on fire")
        real(db, episode_id, ep)

    monkeypatch.setattr(uploads, "_insert_steps", fail_on_second)
    with pytest.raises(RuntimeError):
        post(client, two_episodes())
    assert len(calls) == 2 and counts(runtime) == before


def test_killed_upload_is_cleaned_on_recovery(client, runtime: Runtime) -> None:
    """A process killed between writing blobs and committing leaves a journal; recovery removes its blobs."""
    import subprocess
    import sys
    import textwrap

    before = counts(runtime)
    script = textwrap.dedent(f"""
        import os
        from backend.runtime import Runtime
        from backend.settings import Settings
        from backend.services import uploads
        rt = Runtime(Settings.model_validate_json({runtime.settings.model_dump_json()!r}))
        real = uploads._insert_steps
        def die(db, episode_id, ep):
            real(db, episode_id, ep)
            os._exit(9)  # killed mid-upload: blob written and rows flushed, nothing committed
        uploads._insert_steps = die
        from tests.backend.test_uploads import two_episodes
        from backend.schemas.sessions import SessionCreate
        from tests.backend.test_uploads import META
        files = [uploads.UploadedFile(n, d) for n, d in two_episodes()]
        limits = uploads.Limits(10**7, 100, 10**8)
        with rt.sessions() as db:
            uploads.ingest_session(db, rt.blobs, rt.journal, SessionCreate(**META), files, limits)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 9, proc.stderr
    left = counts(runtime)
    # the orphans: both episodes' blobs (every blob is put before the first row), journalled
    assert left["episodes"] == before["episodes"] and left["blobs"] == before["blobs"] + 2
    assert journalled(runtime) == 2
    removed = runtime.recover()
    assert len(removed) == 2 and counts(runtime) == before and journalled(runtime) == 0


def test_duplicate_file_within_an_upload_is_refused(client, runtime: Runtime) -> None:
    before = counts(runtime)
    files = two_episodes()
    r = post(client, [*files, ("copy.npz", files[0][1])])
    assert r.status_code == 422 and r.json()["error"]["file"] == "copy.npz", r.text
    assert "same content" in r.json()["error"]["message"] and counts(runtime) == before


def test_episode_stored_in_another_session_is_a_conflict(client, runtime: Runtime) -> None:
    """Other metadata (another session) with an episode that is already stored: 409, nothing added."""
    first = post(client, two_episodes())
    assert first.status_code == 201
    before = counts(runtime)
    new = ("ep2.npz", npz_bytes(make_episode([0, 0, 0], seed=9)))
    r = post(client, [new, two_episodes()[1]], meta={**META, "notes": "another sitting"})
    assert r.status_code == 409 and r.json()["error"]["file"] == "ep1.npz", r.text
    assert counts(runtime) == before


# Blobs are shared by content: a rolled-back upload must never delete a blob that another upload's
# committed rows reference, or that another upload in flight is about to reference.

def _batch(rt: Runtime):
    from backend.blobs import blob_batch

    return blob_batch(rt.blobs, rt.journal, rt.sessions())


def journalled(rt: Runtime) -> int:
    with rt.sessions() as db:
        return db.scalar(select(func.count()).select_from(models.BlobJournalEntry))


class _Abort(Exception):
    pass


def test_rollback_keeps_a_shared_blob_that_a_committed_upload_references(client, runtime: Runtime) -> None:
    name, data = two_episodes()[0]
    key = uploads.sha256_hex(data)
    with pytest.raises(_Abort):
        with _batch(runtime) as a:  # upload A writes the blob first ...
            assert a.put(data) == key
            r = post(client, [(name, data)])  # ... B stores a session with the same episode and commits ...
            assert r.status_code == 201, r.text
            raise _Abort  # ... then A fails
    assert runtime.blobs.exists(key)
    ep_id = r.json()["episode_ids"][0]
    assert client.get(f"/api/v1/episodes/{ep_id}/arrays.npz").content == data
    assert client.get(f"/api/v1/episodes/{ep_id}/frames/0.png").status_code == 200


def test_rollback_keeps_a_blob_another_upload_is_storing(runtime: Runtime) -> None:
    data = two_episodes()[0][1]
    key = uploads.sha256_hex(data)
    a, b = _batch(runtime).__enter__(), _batch(runtime).__enter__()
    a.put(data)  # A writes the blob
    b.put(data)  # B, in flight, will reference it
    a.rollback()  # A fails while B still needs the blob
    assert runtime.blobs.exists(key)
    b.rollback()  # then B fails too: now nobody needs it
    assert not runtime.blobs.exists(key) and journalled(runtime) == 0


def test_concurrent_uploads_sharing_blobs_lose_nothing(client, runtime: Runtime, monkeypatch) -> None:
    """Six sessions with the same episode files at once, half of them failing mid-store: the stored
    session keeps its blobs and no blob is left that no row references."""
    import threading

    real = uploads._insert_steps

    def flaky(db, episode_id, ep):
        real(db, episode_id, ep)
        if db.get(models.Episode, episode_id).session.notes == "fail":
            raise RuntimeError("store failed")

    monkeypatch.setattr(uploads, "_insert_steps", flaky)
    statuses: dict[int, int] = {}
    start = threading.Barrier(6)

    def one(i: int) -> None:
        start.wait()
        try:
            statuses[i] = post(client, two_episodes(), meta={**META, "notes": "fail" if i % 2 else f"ok {i}"}
                               ).status_code
        except RuntimeError:
            statuses[i] = 500

    threads = [threading.Thread(target=one, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ok = [statuses[i] for i in range(0, 6, 2)]
    assert sorted(ok) == [201, 409, 409], statuses  # one of the good sessions stores, the others clash
    assert all(statuses[i] in (409, 500) for i in range(1, 6, 2)), statuses
    with runtime.sessions() as db:
        keys = set(db.scalars(select(models.Episode.blob_key))) | set(db.scalars(select(models.Phantom.mask_blob)))
        stored = list(db.scalars(select(models.Episode.id).order_by(models.Episode.id)))
    assert set(runtime.blobs.keys()) == keys  # nothing lost, nothing left over
    assert journalled(runtime) == 0
    for ep_id, (_, data) in zip(stored, two_episodes(), strict=True):
        assert client.get(f"/api/v1/episodes/{ep_id}/arrays.npz").content == data


def test_frames_as_masks_or_as_the_camera_view_drawn_from_them(client) -> None:
    """The camera view is the library's camera model over the stored masks: the library's preprocessing
    takes it back to those masks."""
    import cv2

    from casog.demos.generate import record_episode
    from casog.sim.env import GuidewireDeliveryEnv
    from casog.sim.phantom import Phantom
    from casog.sim.preprocess import preprocess

    steps = iter([0] * 8)  # a simulated delivery: the wire is a real wire in the vessel
    ep = record_episode(GuidewireDeliveryEnv(), lambda _obs: next(steps, None), seed=1,
                        meta={"operator_id": "volunteer-1", "name": "sim"})
    ep_id = post(client, [("sim.npz", npz_bytes(ep))]).json()["episode_ids"][0]
    vessel = Phantom.default().vessel_mask
    for t in (0, 3):
        masks = cv2.imdecode(np.frombuffer(client.get(f"/api/v1/episodes/{ep_id}/frames/{t}.png").content,
                                           np.uint8), cv2.IMREAD_COLOR)
        assert masks.shape == (140, 140, 3)
        assert ((masks == (255, 255, 255)).all(-1) == ep.wire[t]).mean() > 0.999  # wire white (tip red)
        r = client.get(f"/api/v1/episodes/{ep_id}/frames/{t}.png", params={"view": "camera"})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        bgr = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert bgr.shape == (420, 420, 3)  # drawn at 3x
        v, w = preprocess(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (140, 140))
        iou = lambda a, b: (a & b).sum() / max((a | b).sum(), 1)  # noqa: E731
        assert iou(v, vessel) > 0.95 and iou(w, ep.wire[t]) > 0.8, (iou(v, vessel), iou(w, ep.wire[t]))
    r = client.get(f"/api/v1/episodes/{ep_id}/frames/0.png", params={"view": "xray"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "query.view"
