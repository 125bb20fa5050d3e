"""Deliveries driven by the policy endpoint, from open to close: a session row, each control step
answered through this process's :class:`~backend.services.step_recorder.StepRecorder` (o_{t-1}, a_{t-1}
kept server-side, every step recorded), and a closed delivery assembled into an episode (kind
``autonomous``) and handed to :func:`backend.services.uploads.ingest_episodes`, to be reviewed like a
demonstration. What a bridge sends is checked and decoded in :mod:`backend.services.frames`."""

from __future__ import annotations

import logging
import math
import uuid

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobJournal, BlobStore
from backend.errors import Conflict, InvalidInput, NotFound, TooLarge
from backend.policy import Loaded
from backend.schemas.operators import OperatorCreate
from backend.schemas.policy import PolicySessionCreate
from backend.schemas.sessions import SessionCreate
from backend.services import phantoms as phantoms_service
from backend.services import registry, tokens, uploads
from backend.services.frames import MAX_TORQUE, Observation, unpack_mask
from backend.services.step_recorder import StepRecorder
from casog.data.episode import Episode
from casog.sim.phantom import Phantom, PhantomError
from casog.sim.physics import track_rewards

log = logging.getLogger("casog.policy")


ANYONE = object()
"""``caller`` of the functions below that checks nothing (the service's own calls)."""


def may_use(caller: models.ApiToken | None, owner: int | None) -> bool:
    """Whether ``caller`` may read, act on or close a session opened by token ``owner``: the token that
    opened it, or an admin token. Without a token (authentication off: ``require_token`` refuses that
    otherwise) anyone may, as everything else is open then."""
    if caller is None:
        return True
    return tokens.allows(caller, tokens.ADMIN) or (owner is not None and owner == caller.id)


def open_session(db: Session, body: PolicySessionCreate, caller: models.ApiToken | None = None,
                 blobs: BlobStore | None = None, deployment_id: int | None = None) -> models.PolicySession:
    """Open a delivery, owned by ``caller`` (the token that opened it), to ``body.target`` (snapped to its
    phantom's nearest centreline node; ``blobs`` holds the phantom's mask) or the phantom's own target.

    ``deployment_id``: the deployment being served. A delivery on a phantom it is not for (the phantoms its
    gate judged, ``registry.deployed_for``) is refused (409): the model was never shown to deliver there."""
    target = None
    if body.phantom_id is not None:
        ph = db.get(models.Phantom, body.phantom_id)
        if ph is None:
            raise InvalidInput(f"phantom {body.phantom_id!r} is not registered", field="phantom_id")
        dep = None if deployment_id is None else db.get(models.Deployment, deployment_id)
        if dep is not None and body.phantom_id not in (where := registry.deployed_for(dep)):
            raise Conflict(f"the deployed model (deployment {dep.id}) is for the phantoms {where}, not for "
                           f"{body.phantom_id!r}: its gate never judged it there. Deploy it for that phantom "
                           "(POST /deployments with phantoms), after an evaluation there", field="phantom_id")
        target = (ph.target_x, ph.target_y)
        if body.target is not None:
            phantom = phantoms_service.load(db, blobs, body.phantom_id)
            try:
                target = phantom.with_target(body.target).target
            except PhantomError as e:
                raise InvalidInput(f"phantom {body.phantom_id!r} cannot take the target {list(body.target)}: {e}",
                                   field="target") from None
    elif body.target is not None:
        raise InvalidInput("a target is a point on a phantom: give its phantom_id too", field="target")
    row = models.PolicySession(id=str(uuid.uuid4()), phantom_id=body.phantom_id, robot=body.robot,
                               notes=body.notes, status="open", n_steps=0,
                               token_id=None if caller is None else caller.id,
                               target_x=None if target is None else float(target[0]),
                               target_y=None if target is None else float(target[1]))
    db.add(row)
    db.commit()
    return row


def target_of(sess: models.PolicySession) -> tuple[float, float] | None:
    """The (x, y) the delivery goes to; None without a phantom."""
    return None if sess.target_x is None or sess.target_y is None else (sess.target_x, sess.target_y)


def get(db: Session, session_id: str, caller: models.ApiToken | None | object = ANYONE) -> models.PolicySession:
    """The session; another token's is not found, exactly as an unknown id (:func:`may_use`)."""
    row = db.get(models.PolicySession, session_id)
    if row is None or (caller is not ANYONE and not may_use(caller, row.token_id)):
        raise NotFound(f"policy session {session_id} not found")
    return row


def act(db: Session, loaded: Loaded, session_id: str, obs: Observation, torque_threshold: float,
        retract_action: int, started: float, recorder: StepRecorder,
        caller: models.ApiToken | None | object = ANYONE) -> dict:
    """One control step through this process's :class:`StepRecorder` (see there for what is kept when),
    for ``caller``'s own sessions only."""
    may = None if caller is ANYONE else (lambda owner: may_use(caller, owner))
    return recorder.act(db, loaded, session_id, obs, torque_threshold, retract_action, started, may)


def steps(db: Session, session_id: str) -> list[models.PolicyStep]:
    return list(db.scalars(select(models.PolicyStep).where(models.PolicyStep.session_id == session_id)
                           .order_by(models.PolicyStep.t)))


def close(db: Session, blobs: BlobStore, journal: BlobJournal, session_id: str, outcome: str,
          limits: uploads.Limits, recorder: StepRecorder | None = None,
          caller: models.ApiToken | None | object = ANYONE) -> models.PolicySession:
    """Close the delivery; with a phantom and at least two steps it is stored as an autonomous episode.

    The episode holds the observations o_0..o_{T-1} that were sent and the actions a_0..a_{T-2}: the
    answer to the last observation is not part of it (a bridge that posts the final state after its
    last executed action makes the episode complete). Rewards and ``on_path`` are recomputed with the
    simulator's reward rule when every step carried a tip position
    (:func:`casog.sim.physics.track_rewards`); otherwise they are unknown and stored as 0 / false.
    Only ``caller``'s own session (:func:`may_use`) is closed; another's is not found, before anything
    of it is touched.
    """
    get(db, session_id, caller)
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
        phantom = phantoms_service.load(db, blobs, sess.phantom_id)
        own = phantom.target_node
        if target_of(sess) is not None:
            try:  # the reward's Dijkstra map and the success test follow the session's target
                phantom = phantom.with_target(target_of(sess))
            except PhantomError as e:  # the phantom cannot take it (checked at open: not expected)
                log.error("policy session %s: target %s not usable on %s (%s); rewards towards its own",
                          session_id, target_of(sess), sess.phantom_id, e)
        ep = _episode(rows, sess, outcome, phantom, None if phantom.target_node == own else phantom.target)
        meta = SessionCreate(operator=OperatorCreate(anon_id=ep.meta["operator_id"], experience="policy"),
                             phantom_id=sess.phantom_id, date=sess.created_at.date(), robot=sess.robot,
                             notes=f"autonomous delivery, policy session {session_id}")
        try:
            demo, _ = uploads.ingest_episodes(db, blobs, journal, meta, [ep], [f"policy-{session_id}.npz"],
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
             phantom: Phantom | None, target: tuple[float, float] | None = None) -> Episode:
    """``target``: where the delivery went when not the phantom's own (the episode's ``meta.target``)."""
    h, w = rows[0].height, rows[0].width
    wire = np.stack([unpack_mask(r.wire_packed, r.height, r.width) for r in rows])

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
    if target is not None:
        meta["target"] = [float(v) for v in target]
    return Episode(wire=wire, actions=np.array([r.action for r in rows[:-1]], dtype=np.int64),
                   rewards=rewards, tip=tip, torque=torque, on_path=on_path,
                   terminated=outcome in ("success", "torque", "exit"), truncated=outcome == "truncated", meta=meta)
