"""Deliveries driven by the policy endpoint: o_{t-1}, a_{t-1} kept server-side, every step recorded,
and a closed delivery stored as an episode (kind ``autonomous``) to be reviewed like a demonstration."""

from __future__ import annotations

import base64
import binascii
import io
import time
import uuid
from dataclasses import dataclass

import cv2
import numpy as np
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from backend import models
from backend.errors import Conflict, InvalidInput, NotFound
from backend.policy import Loaded, check_answer
from backend.schemas import OperatorCreate, PackedObservation, PolicySessionCreate, SessionCreate
from backend.services import uploads
from casog.data.episode import Episode
from casog.sim.actions import ACTION_NAMES, START_ACTION


@dataclass
class Observation:
    vessel: np.ndarray  # (H, W) bool
    wire: np.ndarray  # (H, W) bool
    torque: float
    tip: tuple[float, float] | None = None

    def stacked(self) -> np.ndarray:
        return np.stack([self.vessel, self.wire]).astype(np.uint8)  # (2, H, W), as the env's obs


def decode_frame(body: bytes, torque: float, size: tuple[int, int]) -> Observation:
    """A PNG/JPEG camera frame -> masks with the library's ``casog.sim.preprocess``."""
    from casog.sim.preprocess import preprocess

    bgr = cv2.imdecode(np.frombuffer(body, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InvalidInput("the body is not a decodable PNG or JPEG image", field="body")
    vessel, wire = preprocess(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size)
    return Observation(vessel, wire, torque)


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


def act(db: Session, loaded: Loaded, session_id: str, obs: Observation, torque_threshold: float,
        retract_action: int, started: float) -> dict:
    """One control step: the policy's action (or a retract on a torque alarm), recorded."""
    sess = get(db, session_id)
    if sess.status != "open":
        raise Conflict(f"policy session {session_id} is {sess.status}")
    if obs.vessel.shape != loaded.shape:
        raise InvalidInput(f"observation {obs.vessel.shape} does not match the model's {loaded.shape}",
                           field="observation")
    t = sess.n_steps
    prev = db.scalar(select(models.PolicyStep).where(models.PolicyStep.session_id == session_id,
                                                     models.PolicyStep.t == t - 1)) if t else None
    x = obs.stacked()
    if prev is None:
        prev_obs, prev_action = x, START_ACTION  # a first step: o_{t-1} = o_t, a_{t-1} = start
    else:
        prev_obs = np.stack([_unpacked(prev.vessel_packed, prev.height, prev.width),
                             _unpacked(prev.wire_packed, prev.height, prev.width)]).astype(np.uint8)
        prev_action = prev.action
    t_inf = time.perf_counter()
    action, probs = check_answer(*loaded.policy.act(x, prev_obs, prev_action))
    inference_ms = (time.perf_counter() - t_inf) * 1000
    safety = obs.torque >= torque_threshold
    reason = None
    if safety:
        action = retract_action
        reason = f"torque {obs.torque:.3f} >= threshold {torque_threshold:.3f}: retract"
    # Claim step t; a concurrent request for the same session loses and gets 409.
    if not db.execute(update(models.PolicySession)
                      .where(models.PolicySession.id == session_id, models.PolicySession.n_steps == t)
                      .values(n_steps=t + 1)).rowcount:
        db.rollback()
        raise Conflict("another step of this session was answered concurrently; send steps one at a time")
    server_ms = (time.perf_counter() - started) * 1000
    db.add(models.PolicyStep(session_id=session_id, t=t, model_id=loaded.model_id, action=action, probs=probs,
                             torque=obs.torque, safety=safety, height=x.shape[1], width=x.shape[2],
                             vessel_packed=_packed(obs.vessel), wire_packed=_packed(obs.wire),
                             tip_x=obs.tip[0] if obs.tip else None, tip_y=obs.tip[1] if obs.tip else None,
                             server_ms=server_ms))
    db.commit()
    return {"session_id": session_id, "t": t, "action": action, "action_name": ACTION_NAMES[action],
            "probs": probs, "model_id": loaded.model_id, "model_version": loaded.label, "safety": safety,
            "safety_reason": reason, "server_ms": server_ms, "inference_ms": inference_ms}


def steps(db: Session, session_id: str) -> list[models.PolicyStep]:
    return list(db.scalars(select(models.PolicyStep).where(models.PolicyStep.session_id == session_id)
                           .order_by(models.PolicyStep.t)))


def close(db: Session, blobs, journal_dir, session_id: str, outcome: str,  # noqa: ANN001
          limits: uploads.Limits) -> models.PolicySession:
    """Close the delivery; with a phantom and at least two steps it is stored as an autonomous episode.

    The robot never sends the observation after the last action, so the episode holds observations
    o_0..o_{T-1} and actions a_0..a_{T-2}. Rewards are unknown on a robot and stored as 0.
    """
    sess = get(db, session_id)
    if sess.status != "open":
        raise Conflict(f"policy session {session_id} is {sess.status}")
    rows = steps(db, session_id)
    episode_id = None
    if sess.phantom_id is not None and len(rows) >= 2:
        ep = _episode(rows, sess, outcome)
        buf = io.BytesIO()
        np.savez_compressed(buf, **ep.to_arrays())
        meta = SessionCreate(operator=OperatorCreate(anon_id=ep.meta["operator_id"], experience="policy"),
                             phantom_id=sess.phantom_id, date=sess.created_at.date(), robot=sess.robot,
                             notes=f"autonomous delivery, policy session {session_id}")
        demo, _ = uploads.ingest_session(db, blobs, journal_dir, meta,
                                         [uploads.UploadedFile(f"policy-{session_id}.npz", buf.getvalue())],
                                         limits, kind="autonomous")
        episode_id = demo.episodes[0].id
        sess = get(db, session_id)
    sess.status, sess.outcome, sess.closed_at, sess.episode_id = "closed", outcome, models.utcnow(), episode_id
    db.commit()
    return sess


def _episode(rows: list[models.PolicyStep], sess: models.PolicySession, outcome: str) -> Episode:
    h, w = rows[0].height, rows[0].width
    wire = np.stack([_unpacked(r.wire_packed, r.height, r.width) for r in rows])
    tip = np.array([[r.tip_x if r.tip_x is not None else -1.0, r.tip_y if r.tip_y is not None else -1.0]
                    for r in rows], dtype=np.float32)
    models_used = sorted({r.model_id for r in rows if r.model_id is not None})
    meta = {"operator_id": f"policy-model-{models_used[-1] if models_used else 'none'}",
            "phantom_id": sess.phantom_id, "outcome": outcome, "policy_session": sess.id,
            "model_ids": models_used, "safety_steps": [r.t for r in rows if r.safety], "image": [h, w]}
    return Episode(wire=wire, actions=np.array([r.action for r in rows[:-1]], dtype=np.int64),
                   rewards=np.zeros(len(rows) - 1, dtype=np.float32), tip=tip,
                   torque=np.array([r.torque for r in rows], dtype=np.float32),
                   on_path=np.zeros(len(rows), dtype=bool), terminated=outcome in ("success", "torque", "exit"),
                   truncated=outcome == "truncated", meta=meta)
