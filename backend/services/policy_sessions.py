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

import cv2
import numpy as np
from sqlalchemy import bindparam, insert, select, update
from sqlalchemy.orm import Session

from backend import models
from backend.errors import Conflict, InvalidInput, NotFound, TooLarge
from backend.policy import Loaded, check_answer
from backend.schemas import OperatorCreate, PackedObservation, PolicySessionCreate, SessionCreate
from backend.services import phantoms as phantoms_service
from backend.services import uploads
from casog.data.episode import Episode
from casog.sim.actions import ACTION_NAMES, START_ACTION
from casog.sim.phantom import Phantom
from casog.sim.physics import Events, SimParams, reward, tip_distance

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


class StepCache:
    """This process's (t, o_{t-1}, a_{t-1}) of the sessions it answered last: a bounded LRU map that saves
    a step the SELECT of its previous step. Only a hint: an entry is used when the session row read at the
    start of the request still says ``n_steps == t`` (steps are only added, one claim per t), so another
    process (or request) that answered a step in between makes it a miss and the step is read from the
    database as without a cache."""

    def __init__(self, size: int = 256):
        self.size = size
        self._entries: OrderedDict[str, tuple[int, np.ndarray, int]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, session_id: str, t: int) -> tuple[np.ndarray, int] | None:
        with self._lock:
            hit = self._entries.get(session_id)
            if hit is None or hit[0] != t:
                return None
            self._entries.move_to_end(session_id)
            return hit[1], hit[2]

    def put(self, session_id: str, t: int, prev_obs: np.ndarray, prev_action: int) -> None:
        """Record that o_{t-1}, a_{t-1} were committed as step t-1 (an older entry never replaces a newer)."""
        with self._lock:
            cur = self._entries.get(session_id)
            if cur is not None and cur[0] > t:
                return
            self._entries[session_id] = (t, prev_obs, prev_action)
            self._entries.move_to_end(session_id)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)

    def drop(self, session_id: str) -> None:
        with self._lock:
            self._entries.pop(session_id, None)

    def __len__(self) -> int:
        return len(self._entries)


# Core statements of a step, built once (the ORM's unit of work and statement building cost more than
# the SQL itself at 2 Hz per robot).
_SESSIONS = models.PolicySession.__table__
_STEPS = models.PolicyStep.__table__
_READ_SESSION = select(_SESSIONS.c.n_steps, _SESSIONS.c.status).where(_SESSIONS.c.id == bindparam("sid"))
_READ_STEP = select(_STEPS.c.action, _STEPS.c.height, _STEPS.c.width, _STEPS.c.vessel_packed,
                    _STEPS.c.wire_packed).where(_STEPS.c.session_id == bindparam("sid"), _STEPS.c.t == bindparam("t"))
_CLAIM = (update(_SESSIONS).where(_SESSIONS.c.id == bindparam("sid"), _SESSIONS.c.n_steps == bindparam("t"))
          .values(n_steps=bindparam("next_t")))
_RECORD = insert(_STEPS)


def _previous(db: Session, session_id: str, t: int) -> tuple[np.ndarray, int] | None:
    row = db.connection().execute(_READ_STEP, {"sid": session_id, "t": t - 1}).first()
    if row is None:
        return None
    action, h, w, vessel, wire = row
    return np.stack([_unpacked(vessel, h, w), _unpacked(wire, h, w)]).astype(np.uint8), action


def act(db: Session, loaded: Loaded, session_id: str, obs: Observation, torque_threshold: float,
        retract_action: int, started: float, cache: StepCache | None = None) -> dict:
    """One control step: the policy's action (or a retract on a torque alarm), recorded.

    The session row is read first (``n_steps`` is this step's t), the step is claimed with a
    compare-and-set on ``n_steps`` (a concurrent request for the session loses it: 409) and recorded in
    the same transaction, committed before the answer is returned. ``cache`` spares the read of o_{t-1},
    a_{t-1} when this process answered step t-1 (see :class:`StepCache`)."""
    conn = db.connection()
    row = conn.execute(_READ_SESSION, {"sid": session_id}).first()
    if row is None:
        raise NotFound(f"policy session {session_id} not found")
    t, status = row
    if status != "open":
        raise Conflict(f"policy session {session_id} is {status}")
    if obs.vessel.shape != loaded.shape:
        raise InvalidInput(f"observation {obs.vessel.shape} does not match the model's {loaded.shape}",
                           field="observation")
    x = obs.stacked()
    prev = None
    if t:
        prev = cache.get(session_id, t) if cache is not None else None
        if prev is None:
            prev = _previous(db, session_id, t)
    prev_obs, prev_action = prev if prev is not None else (x, START_ACTION)  # a first step: o_{t-1} = o_t
    t_inf = time.perf_counter()
    action, probs = check_answer(*loaded.policy.act(x, prev_obs, prev_action))
    inference_ms = (time.perf_counter() - t_inf) * 1000
    safety = obs.torque >= torque_threshold
    reason = None
    if safety:
        action = retract_action
        reason = f"torque {obs.torque:.3f} >= threshold {torque_threshold:.3f}: retract"
    # Claim step t; a concurrent request for the same session loses and gets 409.
    if not conn.execute(_CLAIM, {"sid": session_id, "t": t, "next_t": t + 1}).rowcount:
        db.rollback()
        raise Conflict("another step of this session was answered concurrently; send steps one at a time")
    server_ms = (time.perf_counter() - started) * 1000
    conn.execute(_RECORD, {
        "session_id": session_id, "t": t, "model_id": loaded.model_id, "action": action, "probs": probs,
        "torque": obs.torque, "safety": safety, "height": x.shape[1], "width": x.shape[2],
        "vessel_packed": _packed(obs.vessel), "wire_packed": _packed(obs.wire),
        "tip_x": obs.tip[0] if obs.tip else None, "tip_y": obs.tip[1] if obs.tip else None,
        "server_ms": server_ms, "created_at": models.utcnow()})
    db.commit()
    if cache is not None:  # as a read of step t gives it: 0/1 masks
        binary = obs.vessel.dtype == bool and obs.wire.dtype == bool
        cache.put(session_id, t + 1, x if binary else (x != 0).astype(np.uint8), action)
    return {"session_id": session_id, "t": t, "action": action, "action_name": ACTION_NAMES[action],
            "probs": probs, "model_id": loaded.model_id, "model_version": loaded.label, "safety": safety,
            "safety_reason": reason, "server_ms": server_ms, "inference_ms": inference_ms}


def steps(db: Session, session_id: str) -> list[models.PolicyStep]:
    return list(db.scalars(select(models.PolicyStep).where(models.PolicyStep.session_id == session_id)
                           .order_by(models.PolicyStep.t)))


def close(db: Session, blobs, journal_dir, session_id: str, outcome: str,  # noqa: ANN001
          limits: uploads.Limits, cache: StepCache | None = None) -> models.PolicySession:
    """Close the delivery; with a phantom and at least two steps it is stored as an autonomous episode.

    The episode holds the observations o_0..o_{T-1} that were sent and the actions a_0..a_{T-2}: the
    answer to the last observation is not part of it (a bridge that posts the final state after its
    last executed action makes the episode complete). Rewards and ``on_path`` are recomputed with the
    simulator's reward rule when every step carried a tip position (:func:`track_rewards`); otherwise
    they are unknown and stored as 0 / false.
    """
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
    if cache is not None:
        cache.drop(session_id)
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


def track_rewards(phantom: Phantom, tip: np.ndarray, torque: np.ndarray, outcome: str,
                  params: SimParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """r_0..r_{T-2} and on_path_0..on_path_{T-1} of a delivery from its tip track (T, 2) and torque (T,).

    The simulator's own rule (``casog.sim.physics.reward``) applied to the events the track shows: each
    tip is put on the nearest centerline node; the progress telescopes from the last on-path distance;
    −20/+20 for leaving/rejoining the correct path; −50 on the last transition of an ``exit`` delivery;
    −100 where the torque after an action is over ``params.torque_limit``. For the simulator (which
    reports its tip node's position) this gives its rewards exactly (``tests/test_bridge.py``).
    """
    params = params or SimParams()
    tree = phantom.tree
    d2 = ((tip[:, None, :].astype(np.float64) - phantom.nodes[None, :, :]) ** 2).sum(axis=2)  # (T, N)
    nodes = d2.argmin(axis=1)
    on_path = tree.on_path[nodes].astype(bool)
    first = int(nodes[0])
    while not tree.on_path[first] and tree.parent[first] >= 0:  # measured from where the tip left the path
        first = int(tree.parent[first])
    last = tip_distance(phantom, first)
    rewards = np.zeros(len(nodes) - 1, dtype=np.float32)
    for t in range(len(nodes) - 1):
        dist = tip_distance(phantom, int(nodes[t + 1]))
        progress = 0.0
        if on_path[t + 1]:
            progress, last = last - dist, dist
        ev = Events(moved=0, blocked=False, left_path=bool(on_path[t] and not on_path[t + 1]),
                    returned=bool(on_path[t + 1] and not on_path[t]),
                    exited=outcome == "exit" and t == len(nodes) - 2, torque=float(torque[t + 1]),
                    over_torque=bool(torque[t + 1] > params.torque_limit), success=False, distance=dist,
                    progress=progress)
        rewards[t] = sum(reward(params, ev).values())
    return rewards, on_path
