"""Deliveries driven by the policy endpoint: o_{t-1}, a_{t-1} kept server-side, every step recorded,
and a closed delivery stored as an episode (kind ``autonomous``) to be reviewed like a demonstration."""

from __future__ import annotations

import base64
import binascii
import io
import logging
import math
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from sqlalchemy import bindparam, insert, select, update
from sqlalchemy.orm import Session, sessionmaker

from backend import models
from backend.blobs import BlobStore
from backend.errors import Conflict, InvalidInput, NotFound, TooLarge
from backend.policy import Loaded, check_answer
from backend.schemas import OperatorCreate, PackedObservation, PolicySessionCreate, SessionCreate
from backend.services import phantoms as phantoms_service
from backend.services import uploads
from casog.data.episode import Episode
from casog.sim.actions import ACTION_NAMES, START_ACTION
from casog.sim.phantom import Phantom
from casog.sim.physics import track_rewards

log = logging.getLogger("casog.policy")


@dataclass
class Observation:
    vessel: np.ndarray  # (H, W) bool
    wire: np.ndarray  # (H, W) bool
    torque: float
    tip: tuple[float, float] | None = None

    def stacked(self) -> np.ndarray:
        return np.stack([self.vessel, self.wire]).astype(np.uint8)  # (2, H, W), as the env's obs


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...): every 0xC0-0xCF but
# DHT (C4), JPG (C8) and DAC (CC), which are tables, not frame headers.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def image_size(body: bytes) -> tuple[str, int, int]:
    """(format, width, height) of a PNG or JPEG from its header, without decoding it.

    The format is taken from the first bytes, not from the content type: ``cv2.imdecode`` decodes
    whatever it recognises (BMP, TIFF, HDR...), so only these two are let through to it."""
    if body.startswith(PNG_SIGNATURE):
        if len(body) < 24 or body[12:16] != b"IHDR":
            raise InvalidInput("a PNG without its IHDR header", field="body")
        return "png", int.from_bytes(body[16:20], "big"), int.from_bytes(body[20:24], "big")
    if body.startswith(b"\xff\xd8"):
        i = 2
        while i + 4 <= len(body):
            if body[i] != 0xFF:
                break
            marker = body[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
                i += 2
                continue
            if marker == 0xDA:  # start of scan before any frame header
                break
            if marker in _JPEG_SOF:
                if i + 9 > len(body):
                    break
                return "jpeg", int.from_bytes(body[i + 7:i + 9], "big"), int.from_bytes(body[i + 5:i + 7], "big")
            i += 2 + int.from_bytes(body[i + 2:i + 4], "big")
        raise InvalidInput("a JPEG without a readable frame header", field="body")
    what = f"starts with {body[:8]!r}" if body else "is empty"
    raise InvalidInput(f"the body is not a PNG or JPEG image (it {what})", field="body")


def decode_frame(body: bytes, torque: float, size: tuple[int, int], max_pixels: int) -> Observation:
    """A PNG/JPEG camera frame -> masks with the library's ``casog.sim.preprocess``.

    The frame's pixels are bounded from its header before ``cv2.imdecode`` allocates them."""
    from casog.sim.preprocess import preprocess

    kind, w, h = image_size(body)
    if w < 1 or h < 1:
        raise InvalidInput(f"a {w}x{h} {kind.upper()} has no pixels", field="body")
    if w * h > max_pixels:
        raise TooLarge(f"a {w}x{h} {kind.upper()} frame: {w * h} pixels, more than the limit of {max_pixels}",
                       field="body")
    try:
        bgr = cv2.imdecode(np.frombuffer(body, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        bgr = None
    if bgr is None:
        raise InvalidInput(f"the body is not a decodable {kind.upper()} image", field="body")
    vessel, wire = preprocess(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size)
    return Observation(vessel, wire, torque)


MAX_TORQUE = 1e6
"""A torque reading above this is no measurement (thresholds are ~1); it also keeps the stored float32 finite."""


def check_reading(torque: float, tip: tuple[float, float] | None, shape: tuple[int, int]) -> None:
    """Refuse, before anything is decoded, what a delivery could not store: a torque not finite or not in
    [0, MAX_TORQUE], a tip not finite or outside the (H, W) frame (−1 is the format's "unknown").

    An infinite torque would still be answered with a retract, but the episode format refuses it, and
    the delivery — the one most worth reviewing — could then never be stored. 422 names the field."""
    if not (math.isfinite(torque) and 0 <= torque <= MAX_TORQUE):
        raise InvalidInput(f"torque must be a finite number in [0, {MAX_TORQUE:g}], got {torque!r}",
                           field="torque")
    if tip is not None:
        h, w = shape
        for name, v, side in (("tip_x", tip[0], w), ("tip_y", tip[1], h)):
            if not (math.isfinite(v) and -1 <= v <= side):
                raise InvalidInput(f"{name} must be a finite pixel position in [-1, {side}], got {v!r}", field=name)


def decode_packed(obs: PackedObservation) -> Observation:
    n = obs.height * obs.width
    masks = []
    for name in ("vessel_packed", "wire_packed"):
        try:
            raw = base64.b64decode(getattr(obs, name), validate=True)
        except (binascii.Error, ValueError):
            raise InvalidInput("not valid base64", field=name) from None
        if len(raw) != (n + 7) // 8:
            raise InvalidInput(f"expected {(n + 7) // 8} bytes for a {obs.height}x{obs.width} mask, got {len(raw)}",
                               field=name)
        masks.append(np.unpackbits(np.frombuffer(raw, np.uint8), count=n).reshape(obs.height, obs.width).astype(bool))
    tip = (obs.tip_x, obs.tip_y) if obs.tip_x is not None and obs.tip_y is not None else None
    return Observation(masks[0], masks[1], obs.torque, tip)


def open_session(db: Session, body: PolicySessionCreate) -> models.PolicySession:
    if body.phantom_id is not None and db.get(models.Phantom, body.phantom_id) is None:
        raise InvalidInput(f"phantom {body.phantom_id!r} is not registered", field="phantom_id")
    row = models.PolicySession(id=str(uuid.uuid4()), phantom_id=body.phantom_id, robot=body.robot,
                               notes=body.notes, status="open", n_steps=0)
    db.add(row)
    db.commit()
    return row


def get(db: Session, session_id: str) -> models.PolicySession:
    row = db.get(models.PolicySession, session_id)
    if row is None:
        raise NotFound(f"policy session {session_id} not found")
    return row


def _packed(mask: np.ndarray) -> bytes:
    return np.packbits(mask.reshape(-1)).tobytes()


def _unpacked(raw: bytes, h: int, w: int) -> np.ndarray:
    return np.unpackbits(np.frombuffer(raw, np.uint8), count=h * w).reshape(h, w).astype(bool)


# Core statements of a step, built once (the ORM's unit of work and statement building cost more than
# the SQL itself at 2 Hz per robot).
_SESSIONS = models.PolicySession.__table__
_STEPS = models.PolicyStep.__table__
_READ_SESSION = select(_SESSIONS.c.n_steps, _SESSIONS.c.status).where(_SESSIONS.c.id == bindparam("sid"))
_READ_STEP = select(_STEPS.c.action, _STEPS.c.height, _STEPS.c.width, _STEPS.c.vessel_packed,
                    _STEPS.c.wire_packed).where(_STEPS.c.session_id == bindparam("sid"), _STEPS.c.t == bindparam("t"))
_CLAIM = (update(_SESSIONS).where(_SESSIONS.c.id == bindparam("sid"), _SESSIONS.c.n_steps == bindparam("t"),
                                  _SESSIONS.c.status == "open")
          .values(n_steps=bindparam("next_t")))
_RECORD = insert(_STEPS)


def _previous(db: Session, session_id: str, t: int) -> tuple[np.ndarray, int] | None:
    row = db.connection().execute(_READ_STEP, {"sid": session_id, "t": t - 1}).first()
    if row is None:
        return None
    action, h, w, vessel, wire = row
    return np.stack([_unpacked(vessel, h, w), _unpacked(wire, h, w)]).astype(np.uint8), action


@dataclass
class _Delivery:
    """What this process knows of one open delivery."""

    t: int
    """The next step's index: steps 0..t-1 are answered (recorded, or pending in this process)."""
    stored: int
    """``n_steps`` as the database has it after this process's last flush of the delivery."""
    prev: tuple[np.ndarray, int] | None
    """o_{t-1}, a_{t-1}."""
    flushing: int = 0
    """Steps of this delivery in a flush under way (the database may hold ``stored`` or ``stored + flushing``)."""
    busy: bool = False
    """A request of this delivery is being answered (a second one at once is 409)."""
    sealed: bool = False
    """Being closed: no further step."""


class StepRecorder:
    """Served steps kept in memory and written by a background thread in batches, so that ``/act`` never
    waits on the database's write lock (on SQLite an upload holds it for a whole session's rows).

    The answer to step t is returned once the step is in memory; the writer commits every pending step
    within ``interval_s`` (each batch one transaction). The compare-and-set on ``n_steps`` is kept, in
    two places: a request claims step t of a delivery in memory (a concurrent request of the same
    delivery gets 409), and each flush claims its steps in the database (``n_steps`` from what this
    process last stored to that plus the batch, only while the session is open), so two processes never
    both store a step t. Each request still reads the session row (a read: it never waits on a writer,
    WAL on SQLite): a delivery that another process answered or closed meanwhile is reloaded from the
    database or refused, as before. API processes can take turns on a delivery at the control period
    (0.5 s), far above the flush interval; a step answered by two processes within one interval is stored
    once, and the other process's copy is counted in :attr:`lost` and logged.

    :meth:`flush` is what ``close`` calls first: nothing served is missing from the stored episode. A
    flush that fails (database down, lock timeout) puts its steps back and is retried; only the end of
    the process loses what was pending (at most ``interval_s`` of steps, or the time the database was
    unreachable).
    """

    def __init__(self, sessions: sessionmaker, interval_s: float = 0.05, size: int = 4096):
        self.sessions = sessions
        self.interval_s = interval_s
        self.size = size
        self.lost = 0
        self._deliveries: OrderedDict[str, _Delivery] = OrderedDict()
        self._pending: list[dict] = []
        self._lock = threading.Lock()
        self._flush_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------------------ the request path

    def act(self, db: Session, loaded: Loaded, session_id: str, obs: Observation, torque_threshold: float,
            retract_action: int, started: float) -> dict:
        """One control step: the policy's action (or a retract on a torque alarm), recorded (pending)."""
        row = db.connection().execute(_READ_SESSION, {"sid": session_id}).first()
        if row is None:
            raise NotFound(f"policy session {session_id} not found")
        n_steps, status = row
        if status != "open":
            self.forget(session_id)
            raise Conflict(f"policy session {session_id} is {status}")
        if obs.vessel.shape != loaded.shape:
            raise InvalidInput(f"observation {obs.vessel.shape} does not match the model's {loaded.shape}",
                               field="observation")
        d = self._claim(db, session_id, n_steps)
        try:
            t = d.t
            x = obs.stacked()
            prev_obs, prev_action = d.prev if d.prev is not None else (x, START_ACTION)  # o_{-1} = o_0
            t_inf = time.perf_counter()
            action, probs = check_answer(*loaded.policy.act(x, prev_obs, prev_action))
            inference_ms = (time.perf_counter() - t_inf) * 1000
        except BaseException:
            with self._lock:
                d.busy = False
            raise
        safety = obs.torque >= torque_threshold
        reason = None
        if safety:
            action = retract_action
            reason = f"torque {obs.torque:.3f} >= threshold {torque_threshold:.3f}: retract"
        server_ms = (time.perf_counter() - started) * 1000
        step = {"session_id": session_id, "t": t, "model_id": loaded.model_id, "action": action, "probs": probs,
                "torque": obs.torque, "safety": safety, "height": x.shape[1], "width": x.shape[2],
                "vessel_packed": _packed(obs.vessel), "wire_packed": _packed(obs.wire),
                "tip_x": obs.tip[0] if obs.tip else None, "tip_y": obs.tip[1] if obs.tip else None,
                "server_ms": server_ms, "created_at": models.utcnow()}
        binary = obs.vessel.dtype == bool and obs.wire.dtype == bool  # as a read of the step gives it: 0/1
        with self._lock:
            self._pending.append(step)
            d.t, d.prev, d.busy = t + 1, (x if binary else (x != 0).astype(np.uint8), action), False
        self._start()
        self._wake.set()
        return {"session_id": session_id, "t": t, "action": action, "action_name": ACTION_NAMES[action],
                "probs": probs, "model_id": loaded.model_id, "model_version": loaded.label, "safety": safety,
                "safety_reason": reason, "server_ms": server_ms, "inference_ms": inference_ms}

    def _claim(self, db: Session, session_id: str, n_steps: int) -> _Delivery:
        """This process's delivery, checked against the session row just read; marked busy."""
        with self._lock:
            d = self._deliveries.get(session_id)
            # A count below what this process stored is a read taken before its own flush committed;
            # only a count beyond it says that another process answered steps meanwhile.
            if d is not None and n_steps > d.stored + d.flushing:
                if d.t > d.stored + d.flushing:  # our pending steps lost the race to another process
                    log.error("policy session %s: another process answered steps %d.. while this one had "
                              "steps up to %d pending; those will not be stored", session_id, n_steps, d.t - 1)
                    mine = [s for s in self._pending if s["session_id"] == session_id]
                    self._pending = [s for s in self._pending if s["session_id"] != session_id]
                    self.lost += len(mine)
                d = None  # answered elsewhere meanwhile: the database knows better
            if d is not None:
                if d.busy or d.sealed:
                    raise Conflict("another step of this session is being answered (or it is being closed); "
                                   "send steps one at a time")
                d.busy = True
                self._deliveries.move_to_end(session_id)
                return d
        prev = _previous(db, session_id, n_steps) if n_steps else None
        with self._lock:
            cur = self._deliveries.get(session_id)
            if cur is not None and (cur.busy or cur.sealed):
                raise Conflict("another step of this session was answered concurrently; send steps one at a time")
            d = _Delivery(t=n_steps, stored=n_steps, prev=prev, busy=True)
            self._deliveries[session_id] = d
            self._evict()
            return d

    def _evict(self) -> None:
        """Keep at most ``size`` deliveries, dropping the least recent with nothing pending (under the lock)."""
        if len(self._deliveries) <= self.size:
            return
        for sid in list(self._deliveries):
            d = self._deliveries[sid]
            if not d.busy and d.t == d.stored and not d.flushing:
                del self._deliveries[sid]
                if len(self._deliveries) <= self.size:
                    return

    def n_steps(self, session_id: str) -> int | None:
        """Steps answered by this process (pending included), when it holds the delivery."""
        with self._lock:
            d = self._deliveries.get(session_id)
            return d.t if d is not None else None

    def seal(self, session_id: str, sealed: bool = True) -> None:
        """No further step of this delivery (it is being closed); ``sealed=False`` undoes it."""
        with self._lock:
            d = self._deliveries.get(session_id)
            if d is not None:
                if sealed and d.busy:
                    raise Conflict("a step of this session is being answered; close it after the answer")
                d.sealed = sealed

    def forget(self, session_id: str) -> None:
        with self._lock:
            self._deliveries.pop(session_id, None)

    def __len__(self) -> int:
        return len(self._deliveries)

    # ----------------------------------------------------------------------------------- the writer

    def flush(self, raise_errors: bool = False) -> int:
        """Commit every pending step now (in one transaction); returns how many were stored."""
        with self._flush_lock:
            with self._lock:
                batch, self._pending = self._pending, []
                runs: dict[str, list[dict]] = {}
                for step in batch:
                    runs.setdefault(step["session_id"], []).append(step)
                for sid, steps in runs.items():
                    if (d := self._deliveries.get(sid)) is not None:
                        d.flushing = len(steps)
            if not batch:
                return 0
            stored, refused = [], []
            try:
                with self.sessions() as db:
                    conn = db.connection()
                    for sid, steps in runs.items():
                        first = steps[0]["t"]
                        if conn.execute(_CLAIM, {"sid": sid, "t": first, "next_t": first + len(steps)}).rowcount:
                            conn.execute(_RECORD, steps)
                            stored.append(sid)
                        else:
                            refused.append(sid)
                    db.commit()
            except BaseException:
                with self._lock:  # nothing is lost: the steps go back, first, for the next flush
                    self._pending = batch + self._pending
                    for sid in runs:
                        if (d := self._deliveries.get(sid)) is not None:
                            d.flushing = 0
                if raise_errors:
                    raise
                log.exception("storing %d policy steps failed; retrying", len(batch))
                return 0
            with self._lock:
                for sid in stored:
                    if (d := self._deliveries.get(sid)) is not None:
                        d.stored, d.flushing = runs[sid][-1]["t"] + 1, 0
                for sid in refused:  # closed or answered by another process meanwhile
                    later = [s for s in self._pending if s["session_id"] == sid]
                    self._pending = [s for s in self._pending if s["session_id"] != sid]
                    self.lost += len(runs[sid]) + len(later)
                    self._deliveries.pop(sid, None)
                    log.error("policy session %s: steps %d..%d not stored (closed, or answered by another "
                              "process meanwhile)", sid, runs[sid][0]["t"], runs[sid][-1]["t"] + len(later))
            return len(batch) - sum(len(runs[s]) for s in refused)

    def _start(self) -> None:
        if self._thread is None:
            with self._lock:
                if self._thread is None:
                    self._thread = threading.Thread(target=self._run, name="policy-step-writer", daemon=True)
                    self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(1.0)
            self._wake.clear()
            time.sleep(self.interval_s)  # gather the steps of a few robots into one transaction
            try:
                self.flush()
            except Exception:  # noqa: BLE001 - flush logs; the writer must outlive any one failure
                time.sleep(self.interval_s)

    def close(self) -> None:
        """Stop the writer after a last flush."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.flush()


def act(db: Session, loaded: Loaded, session_id: str, obs: Observation, torque_threshold: float,
        retract_action: int, started: float, recorder: StepRecorder) -> dict:
    """One control step through this process's :class:`StepRecorder` (see there for what is kept when)."""
    return recorder.act(db, loaded, session_id, obs, torque_threshold, retract_action, started)


def steps(db: Session, session_id: str) -> list[models.PolicyStep]:
    return list(db.scalars(select(models.PolicyStep).where(models.PolicyStep.session_id == session_id)
                           .order_by(models.PolicyStep.t)))


def close(db: Session, blobs: BlobStore, journal_dir: Path, session_id: str, outcome: str,
          limits: uploads.Limits, recorder: StepRecorder | None = None) -> models.PolicySession:
    """Close the delivery; with a phantom and at least two steps it is stored as an autonomous episode.

    The episode holds the observations o_0..o_{T-1} that were sent and the actions a_0..a_{T-2}: the
    answer to the last observation is not part of it (a bridge that posts the final state after its
    last executed action makes the episode complete). Rewards and ``on_path`` are recomputed with the
    simulator's reward rule when every step carried a tip position
    (:func:`casog.sim.physics.track_rewards`); otherwise they are unknown and stored as 0 / false.
    """
    if recorder is not None:  # every step served is in the database before the episode is built
        recorder.seal(session_id)
        try:
            recorder.flush(raise_errors=True)
        except BaseException:
            recorder.seal(session_id, False)
            raise
    db.expire_all()  # the flush committed in a session of its own
    sess = get(db, session_id)
    if sess.status != "open":
        raise Conflict(f"policy session {session_id} is {sess.status}")
    rows = steps(db, session_id)
    episode_id = None
    if sess.phantom_id is not None and len(rows) >= 2:
        ep = _episode(rows, sess, outcome, phantoms_service.load(db, blobs, sess.phantom_id))
        buf = io.BytesIO()
        np.savez_compressed(buf, **ep.to_arrays())
        meta = SessionCreate(operator=OperatorCreate(anon_id=ep.meta["operator_id"], experience="policy"),
                             phantom_id=sess.phantom_id, date=sess.created_at.date(), robot=sess.robot,
                             notes=f"autonomous delivery, policy session {session_id}")
        try:
            demo, _ = uploads.ingest_session(db, blobs, journal_dir, meta,
                                             [uploads.UploadedFile(f"policy-{session_id}.npz", buf.getvalue())],
                                             limits, kind="autonomous")
            episode_id = demo.episodes[0].id
        except (InvalidInput, TooLarge) as e:
            # The delivery still closes (its steps stay in policy_steps); a session that could never be
            # closed would keep the robot's delivery open for ever.
            log.error("policy session %s closed without an episode: %s (file %s, field %s)",
                      session_id, e.message, e.file, e.field)
        sess = get(db, session_id)
    sess.status, sess.outcome, sess.closed_at, sess.episode_id = "closed", outcome, models.utcnow(), episode_id
    db.commit()
    if recorder is not None:
        recorder.forget(session_id)
    return sess


def _episode(rows: list[models.PolicyStep], sess: models.PolicySession, outcome: str,
             phantom: Phantom | None) -> Episode:
    h, w = rows[0].height, rows[0].width
    wire = np.stack([_unpacked(r.wire_packed, r.height, r.width) for r in rows])

    def known(r: models.PolicyStep) -> bool:  # a tip the format can store (steps are checked at the door)
        return (r.tip_x is not None and r.tip_y is not None and math.isfinite(r.tip_x) and math.isfinite(r.tip_y)
                and -1 <= r.tip_x <= w and -1 <= r.tip_y <= h)

    tip = np.array([[r.tip_x, r.tip_y] if known(r) else [-1.0, -1.0] for r in rows], dtype=np.float32)
    # A reading no measurement gives (only rows from before the door's check) is stored as the maximum.
    torque = np.array([r.torque if math.isfinite(r.torque) and 0 <= r.torque <= MAX_TORQUE else MAX_TORQUE
                       for r in rows], dtype=np.float32)
    models_used = sorted({r.model_id for r in rows if r.model_id is not None})
    tracked = phantom is not None and (h, w) == phantom.shape and all(known(r) for r in rows)
    if tracked:
        rewards, on_path = track_rewards(phantom, tip, torque, outcome)
    else:
        rewards, on_path = np.zeros(len(rows) - 1, dtype=np.float32), np.zeros(len(rows), dtype=bool)
    meta = {"operator_id": f"policy-model-{models_used[-1] if models_used else 'none'}",
            "phantom_id": sess.phantom_id, "outcome": outcome, "policy_session": sess.id,
            "model_ids": models_used, "safety_steps": [r.t for r in rows if r.safety], "image": [h, w],
            "rewards": "tip track" if tracked else "unknown"}
    return Episode(wire=wire, actions=np.array([r.action for r in rows[:-1]], dtype=np.int64),
                   rewards=rewards, tip=tip, torque=torque, on_path=on_path,
                   terminated=outcome in ("success", "torque", "exit"), truncated=outcome == "truncated", meta=meta)
