"""Hostile input (issue 10, points 3, 4 and 8): every size bounded before it is allocated, every
delivery storable.

The bombs are checked by construction, not by timing: the server refuses them from their headers, and
the memory it allocated meanwhile (``tracemalloc`` for Python and numpy buffers; the peak RSS of a
child process for OpenCV's) stays far below what the bomb would unpack to.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import struct
import subprocess
import sys
import textwrap
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import update

from backend import models
from backend.runtime import Runtime
from backend.services import uploads
from casog.bridge import ABORTED, Reading, run_delivery
from tests.backend import fakes
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode
from tests.backend.test_policy import add_model, masks, packed
from tests.backend.test_uploads import META, counts, post

ROOT = Path(__file__).resolve().parents[2]
MAX_FRAME_BYTES = 100_000
MAX_FRAME_PIXELS = 1_000_000


@pytest.fixture
def settings(db_url: str, tmp_path: Path):  # the conftest's, with small frame limits
    return make_settings(db_url, tmp_path, max_frame_bytes=MAX_FRAME_BYTES, max_frame_pixels=MAX_FRAME_PIXELS)


# ----------------------------------------------------------------------------------------- npz bombs


def npy_header(shape: tuple[int, ...], dtype: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                                               "fortran_order": False, "shape": shape})
    return buf.getvalue()


def npz_with_member(name: str, header: bytes, payload_bytes: int, seed: int = 0) -> bytes:
    """A valid episode's ``.npz`` whose member ``name`` is replaced by ``header`` + ``payload_bytes`` zeros,
    written in 1 MiB pieces (this test never holds the unpacked member either)."""
    return fakes.npz_with_member(make_episode([0, 1, 2], seed=seed).to_arrays(), name, header, payload_bytes)


def traced_peak(fn):
    """(fn's result, the peak of memory traced while it ran, in bytes): Python objects and numpy arrays."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        out = fn()
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_zip_bomb_member_is_refused_before_it_is_unpacked(client, runtime: Runtime) -> None:
    """64 MB of ``actions`` in a ~65 KB file (a 1 MB episode limit): 413 naming file and member, and the
    server never held the 64 MB (before the fix ``np.load`` unpacked it, then the length check refused it)."""
    unpacked = 64_000_000
    bomb = npz_with_member("actions", npy_header((unpacked,), "i1"), unpacked)
    assert len(bomb) < 200_000
    before = counts(runtime)
    r, peak = traced_peak(lambda: post(client, [("bomb.npz", bomb)]))
    assert r.status_code == 413, r.text
    err = r.json()["error"]
    assert (err["file"], err["field"]) == ("bomb.npz", "actions") and "'actions.npy'" in err["message"]
    assert peak < unpacked / 8, f"{peak} bytes traced: the member was unpacked"
    assert counts(runtime) == before


def test_member_declaring_8_tib_is_a_clear_413(client) -> None:
    """A header declaring 8 TiB over 3 bytes of data: before the fix ``np.load`` tried to allocate it (500)."""
    bomb = npz_with_member("rewards", npy_header((2**41,), "<f4"), 3)
    r, peak = traced_peak(lambda: post(client, [("huge.npz", bomb)]))
    assert r.status_code == 413, r.text
    err = r.json()["error"]
    assert (err["file"], err["field"]) == ("huge.npz", "rewards")
    assert str(2**43) in err["message"] and "(2199023255552,)" in err["message"]
    assert peak < 20_000_000


def test_header_that_disagrees_with_the_data_is_422() -> None:
    lying = npz_with_member("torque", npy_header((4,), "<f4"), 4 * 4 + 400)
    with pytest.raises(uploads.InvalidInput) as e:
        uploads.parse_episode(uploads.UploadedFile("lie.npz", lying), 1_000_000)
    assert e.value.field == "torque" and "declares shape (4,)" in e.value.message and "holds 416" in e.value.message


def test_object_member_is_refused_without_numpys_pickle_wording() -> None:
    objects = npz_with_member("meta", npy_header((1,), "O"), 8)
    with pytest.raises(uploads.InvalidInput) as e:
        uploads.parse_episode(uploads.UploadedFile("obj.npz", objects), 1_000_000)
    assert e.value.field == "meta" and "Python objects" in e.value.message and "pickle" not in e.value.message


@pytest.mark.parametrize("data", [b"hello!!\n", b""], ids=["8-byte text", "empty"])
def test_text_upload_gets_a_plain_message(client, data: bytes) -> None:
    r = post(client, [("notes.npz", data)])
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert (err["file"], err["field"]) == ("notes.npz", "<file>")
    assert "pickle" not in err["message"]
    assert ("not an .npz archive" in err["message"] and "b'hello!!\\n'" in err["message"]) if data else \
        err["message"] == "the file is empty"


def test_a_real_episode_still_loads_after_the_header_checks() -> None:
    data = io.BytesIO()
    np.savez_compressed(data, **make_episode([0, 5, 1], seed=9).to_arrays())
    ep = uploads.parse_episode(uploads.UploadedFile("ok.npz", data.getvalue()), 1_000_000)
    assert ep.length == 3 and ep.wire.shape == (4, 140, 140) and ep.wire.dtype == bool


def test_memory_error_is_a_503_not_a_500(client, monkeypatch) -> None:
    def out_of_memory(*_a, **_k):
        raise MemoryError

    monkeypatch.setattr(uploads, "ingest_session", out_of_memory)
    data = io.BytesIO()
    np.savez_compressed(data, **make_episode([0, 1], seed=10).to_arrays())
    r = post(client, [("ep.npz", data.getvalue())])
    assert r.status_code == 503 and r.json()["error"]["code"] == "out_of_memory"


# ---------------------------------------------------------------------------------------- /act bombs


def png_of_zeros(width: int, height: int) -> bytes:
    """A valid RGB PNG of ``width`` x ``height`` black pixels, compressed row by row (never held whole)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(9)
    row = bytes(1 + 3 * width)  # filter byte 0 + the row's pixels
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def test_png_bomb_is_refused_from_its_header_in_a_child_that_stays_small(tmp_path: Path) -> None:
    """A 4000x4000 PNG (48 MB of pixels in ~50 KB) against a 1 MP limit: refused with 413, and the child
    process that decoded it grew by less than a tenth of the pixels (OpenCV's buffers are not Python's:
    its peak RSS is what shows them). The same frame under a limit that admits it is decoded, so the
    measurement does see a decode."""
    body = png_of_zeros(4000, 4000)
    assert len(body) < 100_000
    (tmp_path / "bomb.png").write_bytes(body)
    code = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(ROOT)!r})
        import cv2, numpy as np
        from backend.services import frames
        from backend.errors import ServiceError

        def kib(key):
            for line in open("/proc/self/status"):
                if line.startswith(key + ":"):
                    return int(line.split()[1])

        body = open({str(tmp_path / 'bomb.png')!r}, 'rb').read()
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # the peak RSS (VmHWM) starts again from the current RSS
        rss0 = kib("VmRSS")
        try:
            frames.decode_frame(body, 0.1, (140, 140), int(sys.argv[1]))
            out = {{"status": 200}}
        except ServiceError as e:
            out = {{"status": e.status, "message": e.message}}
        out["grew_kib"] = kib("VmHWM") - rss0
        print(json.dumps(out))
    """)

    def child(limit: int) -> dict:
        done = subprocess.run([sys.executable, "-c", code, str(limit)], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout.strip().splitlines()[-1])

    refused = child(MAX_FRAME_PIXELS)
    assert refused["status"] == 413 and "4000x4000" in refused["message"] and "16000000 pixels" in refused["message"]
    assert refused["grew_kib"] < 4_800, refused
    decoded = child(20_000_000)
    assert decoded["status"] == 200 and decoded["grew_kib"] > 40_000, decoded


def act_headers(client) -> list[tuple[bytes, bytes]]:
    return [(k.lower().encode(), v.encode()) for k, v in client.headers.items()
            if k.lower() in ("authorization", "user-agent")]


def test_act_body_is_read_in_bounded_chunks(client) -> None:
    """A 200 MiB streamed body (no Content-Length) is refused once it passes ``max_frame_bytes``: the app
    pulled at most one chunk beyond the limit, instead of reading it whole (before: up to the global
    upload limit)."""
    chunk, total = 64 * 1024, 200 * 1024 * 1024
    pulled = 0
    sent: list[dict] = []

    async def receive() -> dict:
        nonlocal pulled
        pulled += chunk
        return {"type": "http.request", "body": bytes(chunk), "more_body": pulled < total}

    async def send(msg: dict) -> None:
        sent.append(msg)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
             "path": "/api/v1/policy/sessions/s/act", "raw_path": b"/api/v1/policy/sessions/s/act",
             "query_string": b"torque=0.1", "root_path": "", "client": ("127.0.0.1", 5000),
             "server": ("testserver", 80),
             "headers": [(b"host", b"testserver"), (b"content-type", b"image/png"), *act_headers(client)]}
    asyncio.run(client.app(scope, receive, send))
    assert sent[0]["status"] == 413
    assert json.loads(sent[1]["body"])["error"]["field"] == "body"
    assert pulled <= MAX_FRAME_BYTES + chunk, f"{pulled} bytes read of a {MAX_FRAME_BYTES}-byte limit"


def test_content_length_over_the_limit_is_refused_unread(client) -> None:
    r = client.post("/api/v1/policy/sessions/s/act", params={"torque": 0.1}, content=bytes(MAX_FRAME_BYTES + 1),
                    headers={"Content-Type": "image/png"})
    assert r.status_code == 413 and f"{MAX_FRAME_BYTES + 1} bytes" in r.json()["error"]["message"]


# ------------------------------------------------------------------------------- deliveries at the door


@pytest.fixture
def delivery(client, runtime: Runtime, tmp_path: Path) -> str:
    mid = add_model(runtime, tmp_path, action=0)
    assert client.post("/api/v1/deployments", json={"model_id": mid}).status_code == 201
    return client.post("/api/v1/policy/sessions", json={"phantom_id": "default", "robot": "sim"}).json()["id"]


def act(client, sid: str, **kw):
    return client.post(f"/api/v1/policy/sessions/{sid}/act", **kw)


@pytest.mark.parametrize("body", [b"", b"\x00" * 8, b"GIF89a....", b"BM6\x00\x00\x00"], ids=["empty", "zeros", "gif", "bmp"])
@pytest.mark.parametrize("ctype", ["image/png", "image/jpeg"])
def test_act_takes_only_png_and_jpeg_by_their_bytes(client, delivery: str, body: bytes, ctype: str) -> None:
    r = act(client, delivery, params={"torque": 0.1}, content=body, headers={"Content-Type": ctype})
    assert r.status_code == 422 and r.json()["error"]["field"] == "body", r.text


def test_empty_json_or_untyped_body_is_4xx(client, delivery: str) -> None:
    r = act(client, delivery, content=b"", headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["error"] == {"code": "invalid", "message": "the body is empty",
                                                         "field": "body"}
    r = act(client, delivery, content=b"")
    assert r.status_code == 422 and r.json()["error"]["field"] == "content-type"


def test_png_over_the_pixel_limit_is_413_and_a_small_one_is_answered(client, delivery: str) -> None:
    big = act(client, delivery, params={"torque": 0.1}, content=png_of_zeros(2000, 1000),
              headers={"Content-Type": "image/jpeg"})  # the bytes decide, not the label
    assert big.status_code == 413 and "2000x1000 PNG" in big.json()["error"]["message"]
    ok = act(client, delivery, params={"torque": 0.1}, content=png_of_zeros(280, 280),
             headers={"Content-Type": "image/png"})
    assert ok.status_code == 200 and ok.json()["t"] == 0


def jpeg(width: int, height: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.zeros((height, width, 3), np.uint8))
    assert ok
    return buf.tobytes()


def test_jpeg_size_is_read_from_its_frame_header(client, delivery: str) -> None:
    from backend.services.frames import image_size

    assert image_size(jpeg(1200, 900)) == ("jpeg", 1200, 900)
    r = act(client, delivery, params={"torque": 0.1}, content=jpeg(1200, 900), headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 413 and "1200x900 JPEG" in r.json()["error"]["message"]
    assert act(client, delivery, params={"torque": 0.1}, content=jpeg(300, 300),
               headers={"Content-Type": "image/jpeg"}).status_code == 200


@pytest.mark.parametrize(("params", "field"), [
    ({"torque": "inf"}, "torque"), ({"torque": "nan"}, "torque"), ({"torque": "-0.5"}, "torque"),
    ({"torque": "1e9"}, "torque"),
    ({"torque": "0.1", "tip_x": "1e9", "tip_y": "3"}, "tip_x"),
    ({"torque": "0.1", "tip_x": "3", "tip_y": "nan"}, "tip_y"),
    ({"torque": "0.1", "tip_x": "-2", "tip_y": "3"}, "tip_x"),
])
def test_image_reading_out_of_range_is_422_naming_it(client, delivery: str, params: dict, field: str) -> None:
    r = act(client, delivery, params=params, content=png_of_zeros(140, 140), headers={"Content-Type": "image/png"})
    assert r.status_code == 422 and r.json()["error"]["field"] == field, r.text


@pytest.mark.parametrize(("extra", "field"), [
    ('"torque": 1e400', "torque"), ('"torque": 1e9', "torque"), ('"torque": NaN', "torque"),
    ('"torque": 0.1, "tip_x": 5.0, "tip_y": 1e9', "tip_y"), ('"torque": 0.1, "tip_x": Infinity, "tip_y": 2', "tip_x"),
])
def test_json_reading_out_of_range_is_422_naming_it(client, delivery: str, extra: str, field: str) -> None:
    body = packed(*masks(), 0.1)
    raw = json.dumps({k: v for k, v in body.items() if k != "torque"})[:-1] + ", " + extra + "}"
    r = act(client, delivery, content=raw.encode(), headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["error"]["field"] == field, r.text
    assert client.get(f"/api/v1/policy/sessions/{delivery}").json()["n_steps"] == 0  # nothing recorded


def test_a_delivery_with_a_safety_event_closes_and_is_stored(client, runtime: Runtime, delivery: str) -> None:
    """Torque over the threshold (a retract) on the last steps, and a row recorded before the door's
    check with an infinite torque and a tip far outside: the delivery still closes, stored as it is."""
    v, w = masks()
    assert act(client, delivery, json=packed(v, w, 0.1)).json()["safety"] is False
    assert act(client, delivery, json=packed(v, w, 0.95)).json()["safety"] is True
    assert act(client, delivery, json=packed(v, w, 0.97)).json()["safety"] is True
    runtime.recorder.flush(raise_errors=True)  # the served steps are in the database (StepRecorder batches them)
    with runtime.sessions() as db:  # what /act accepted before it checked its readings
        db.execute(update(models.PolicyStep).where(models.PolicyStep.session_id == delivery, models.PolicyStep.t == 2)
                   .values(torque=math.inf, tip_x=1e9, tip_y=float("nan")))
        db.commit()
    closed = client.post(f"/api/v1/policy/sessions/{delivery}/close", json={"outcome": "torque"})
    assert closed.status_code == 200, closed.text
    assert closed.json()["status"] == "closed" and closed.json()["episode_id"] is not None
    ep = client.get(f"/api/v1/episodes/{closed.json()['episode_id']}").json()
    assert ep["outcome"] == "torque" and ep["length"] == 2 and ep["meta"]["safety_steps"] == [1, 2]
    assert [s["torque"] for s in ep["steps"]] == pytest.approx([0.1, 0.95, 1e6])
    assert [s["tip_x"] for s in ep["steps"]] == [-1.0, -1.0, -1.0]


def test_an_episode_that_cannot_be_stored_still_closes(client, runtime: Runtime, tmp_path: Path) -> None:
    """64x64 observations on the 140x140 default phantom: no episode, but the session is closed."""
    mid = add_model(runtime, tmp_path, action=0)
    assert client.post("/api/v1/deployments", json={"model_id": mid}).status_code == 201
    sid = client.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()["id"]
    with runtime.sessions() as db:
        db.add_all([models.PolicyStep(session_id=sid, t=t, model_id=mid, action=0, probs=[0.1] * 10, torque=0.1,
                                      safety=False, height=64, width=64, vessel_packed=bytes(512),
                                      wire_packed=bytes(512), server_ms=1.0) for t in range(3)])
        db.execute(update(models.PolicySession).where(models.PolicySession.id == sid).values(n_steps=3))
        db.commit()
    closed = client.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "success"})
    assert closed.status_code == 200, closed.text
    assert (closed.json()["status"], closed.json()["episode_id"]) == ("closed", None)


def test_aborted_is_an_outcome_of_its_own(client, delivery: str) -> None:
    v, w = masks()
    for torque in (0.1, 0.2):
        assert act(client, delivery, json=packed(v, w, torque)).status_code == 200
    closed = client.post(f"/api/v1/policy/sessions/{delivery}/close", json={"outcome": "aborted"}).json()
    ep = client.get(f"/api/v1/episodes/{closed['episode_id']}").json()
    assert ABORTED == "aborted" and ep["outcome"] == "aborted" and not ep["terminated"] and not ep["truncated"]
    assert client.get("/api/v1/episodes", params={"kind": "autonomous", "outcome": "aborted"}).json()["total"] == 1


class _Script:
    """A driver whose readings are given: torque rises, and the robot's own interlock ends the delivery
    on the same reading the server answers with its safety flag."""

    def __init__(self, torques: list[float], ended_at_last: str):
        self.torques, self.ended, self.i = torques, ended_at_last, 0

    def _reading(self) -> Reading:
        last = self.i == len(self.torques) - 1
        return Reading(frame=np.zeros((140, 140, 3), np.uint8), torque=self.torques[self.i],
                       ended=self.ended if last else None)

    def reset(self) -> Reading:
        self.i = 0
        return self._reading()

    def apply(self, action: int) -> Reading:
        self.i += 1
        return self._reading()

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


def test_bridge_counts_a_safety_flag_on_the_last_answer(client, delivery: str) -> None:
    """Before: the flag on the answer to o_T was never counted, so the summary said 0 safety stops."""
    d = run_delivery(client, _Script([0.1, 0.3, 0.95], ended_at_last="torque"), "default")
    assert (d.outcome, d.steps, d.safety_stops) == ("torque", 2, 1)
    ep = client.get(f"/api/v1/episodes/{d.episode_id}").json()
    assert ep["meta"]["safety_steps"] == [2]
    # a retract executed and then flagged again on o_T is still one stop for the delivery
    d2 = run_delivery(client, _Script([0.1, 0.9, 0.85], ended_at_last=None), "default", max_steps=5)
    assert (d2.outcome, d2.steps, d2.safety_stops) == ("torque", 2, 1)


def test_npy_version_2_headers_are_accepted(client) -> None:
    """The header check accepts what np.savez writes, version 2.0 headers included."""
    arrays = make_episode([0, 1], seed=11).to_arrays()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for k, a in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, a, version=(2, 0))
            zf.writestr(f"{k}.npy", member.getvalue())
    r = post(client, [("v2.npz", buf.getvalue())], META)
    assert r.status_code == 201, r.text
