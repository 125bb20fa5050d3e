"""The policy endpoint the robot bridge calls every control step (see ``docs/bridge-contract.md``)."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from backend import models
from backend.api.deps import ROBOT, LimitsDep, RuntimeDep, SessionDep, TokenDep
from backend.api.params import KeyPath
from backend.errors import InvalidInput, TooLarge, responses
from backend.schemas.common import ErrorBody
from backend.schemas.policy import (
    ActPublic,
    PackedObservation,
    PolicySessionClose,
    PolicySessionCreate,
    PolicySessionPublic,
)
from backend.services import frames, policy_sessions

router = APIRouter(prefix="/policy", tags=["policy"])

ACT_BODY = {"requestBody": {"required": True, "content": {
    "image/png": {"schema": {"type": "string", "format": "binary"}},
    "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
    "application/json": {"schema": PackedObservation.model_json_schema()},
}}, "parameters": [
    {"name": "torque", "in": "query", "required": False, "schema": {"type": "number", "minimum": 0},
     "description": "measured motor torque; required with an image body (JSON bodies carry it inside)"},
    *({"name": n, "in": "query", "required": False, "schema": {"type": "number"},
       "description": "optional tip position (pixels) with an image body; recorded, and with it the closed "
                      "delivery's rewards are recomputed (docs/bridge-contract.md)"} for n in ("tip_x", "tip_y")),
]}


def _query_tip(request: Request) -> tuple[float, float] | None:
    q = request.query_params
    if "tip_x" not in q and "tip_y" not in q:
        return None
    try:
        return float(q["tip_x"]), float(q["tip_y"])  # finite and in the frame: frames.check_reading
    except (KeyError, ValueError):
        raise InvalidInput("tip_x and tip_y go together, as numbers (pixels)", field="tip_x") from None


async def read_body(request: Request, limit: int) -> bytes:
    """The request body, read in chunks and refused (413) as soon as it passes ``limit`` bytes."""
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:
        raise TooLarge(f"{int(length)} bytes, more than the limit of {limit}", field="body")
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
        if len(buf) > limit:
            raise TooLarge(f"more than the limit of {limit} bytes", field="body")
    return bytes(buf)


def _public(s: models.PolicySession, model_id: int | None, n_steps: int | None = None) -> PolicySessionPublic:
    """``n_steps``: this process's count, pending steps included, when it serves the delivery."""
    return PolicySessionPublic(id=s.id, status=s.status, n_steps=max(s.n_steps, n_steps or 0), model_id=model_id,
                               created_at=s.created_at, episode_id=s.episode_id, outcome=s.outcome,
                               phantom_id=s.phantom_id, target=policy_sessions.target_of(s))


@router.post("/sessions", dependencies=[ROBOT], response_model=PolicySessionPublic, status_code=201,
             responses={503: {"model": ErrorBody, "description": "no model deployed"},
                        409: {"model": ErrorBody, "description": "the deployment is not for this phantom"}})
def open_session(db: SessionDep, rt: RuntimeDep, token: TokenDep, body: PolicySessionCreate) -> PolicySessionPublic:
    """Open a delivery; the server keeps o_{t-1} and a_{t-1} for it. It is the calling token's: only that
    token (or an admin token) may read, drive and close it — to any other its id is unknown (404)."""
    loaded = rt.policy.require(db)
    return _public(policy_sessions.open_session(db, body, token, rt.blobs, loaded.deployment_id), loaded.model_id)


@router.get("/sessions/{session_id}", dependencies=[ROBOT], response_model=PolicySessionPublic,
            responses=responses(404, descriptions={404: "no such session, or another token's"}))
def get_session(db: SessionDep, rt: RuntimeDep, token: TokenDep, session_id: KeyPath) -> PolicySessionPublic:
    """A delivery's state."""
    cur = rt.policy.current
    return _public(policy_sessions.get(db, session_id, token), cur.model_id if cur else None,
                   rt.recorder.n_steps(session_id))


@router.post("/sessions/{session_id}/act", dependencies=[ROBOT], response_model=ActPublic, openapi_extra=ACT_BODY,
             responses=responses(404, 409, 503, descriptions={409: "the session is closed, or a step of it is "
                                                             "being answered", 503: "no model deployed",
                                                             404: "no such session, or another token's"}))
async def act(request: Request, rt: RuntimeDep, token: TokenDep, session_id: KeyPath) -> Response:
    """The action for the current observation (camera frame or packed masks) and measured torque."""
    started = time.perf_counter()
    s = rt.settings
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    body = await read_body(request, s.max_frame_bytes)

    def answer() -> Response:
        with rt.sessions() as db:
            loaded = rt.policy.require(db)  # the reference this request keeps, whatever swaps meanwhile
            if ctype in ("image/png", "image/jpeg"):
                try:
                    torque = float(request.query_params["torque"])
                except (KeyError, ValueError):
                    raise InvalidInput("an image body needs ?torque=<measured torque>", field="torque") from None
                tip = _query_tip(request)
                frames.check_reading(torque, tip, loaded.shape)  # before the frame is decoded
                obs = frames.decode_frame(body, torque, loaded.shape, s.max_frame_pixels)
                obs.tip = tip
            elif ctype == "application/json":
                try:
                    packed = PackedObservation.model_validate_json(body)
                except ValidationError as e:
                    first = e.errors()[0]
                    raise InvalidInput(first["msg"] if body else "the body is empty",
                                       field=".".join(str(p) for p in first["loc"]) or "body") from None
                tip = (packed.tip_x, packed.tip_y) if packed.tip_x is not None and packed.tip_y is not None else None
                frames.check_reading(packed.torque, tip, (packed.height, packed.width))
                obs = frames.decode_packed(packed)
            else:
                raise InvalidInput(f"unsupported content type {ctype!r}: send image/png, image/jpeg or "
                                   "application/json (packed masks)", field="content-type")
            out = ActPublic(**policy_sessions.act(db, loaded, session_id, obs, s.torque_threshold,
                                                  s.retract_action, started, rt.recorder, token))
            # serialised here, in the same trip to the threadpool, instead of validated again on the loop
            return Response(out.model_dump_json(), media_type="application/json")

    return await run_in_threadpool(answer)


@router.post("/sessions/{session_id}/close", dependencies=[ROBOT], response_model=PolicySessionPublic,
             responses=responses(404, 409, descriptions={409: "the session is closed",
                                                         404: "no such session, or another token's"}))
def close_session(db: SessionDep, rt: RuntimeDep, limits: LimitsDep, token: TokenDep, session_id: KeyPath,
                  body: PolicySessionClose) -> PolicySessionPublic:
    """End the delivery; it is stored as an autonomous episode when its phantom is known."""
    sess = policy_sessions.close(db, rt.blobs, rt.journal, session_id, body.outcome, limits,
                                 rt.recorder, token)
    if sess.episode_id is not None:
        rt.queue.enqueue_episode_td(sess.episode_id)  # the serving models' TD errors, for review
    cur = rt.policy.current
    return _public(sess, cur.model_id if cur else None)
