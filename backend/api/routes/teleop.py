"""Browser teleoperation of the simulator: replay-and-step, and save as a demonstration."""

from __future__ import annotations

from fastapi import APIRouter, Response

from backend.api.deps import READ, UPLOAD, LimitsDep, RuntimeDep, SessionDep, TokenDep
from backend.schemas.common import ErrorBody
from backend.schemas.teleop import TeleopControls, TeleopSave, TeleopSaved, TeleopState, TeleopStep
from backend.services import people, teleop

router = APIRouter(prefix="/teleop", tags=["teleop"])

ERRORS = {404: {"model": ErrorBody, "description": "unknown phantom"},
          409: {"model": ErrorBody, "description": "the delivery ended before the last action"},
          413: {"model": ErrorBody}, 422: {"model": ErrorBody}}


@router.get("/controls", dependencies=[READ], response_model=TeleopControls)
def get_controls() -> TeleopControls:
    """The control period, the gamepad deadzone, the action table and the keyboard keys."""
    return teleop.controls()


@router.post("/step", dependencies=[READ], response_model=TeleopState, responses=ERRORS)
def step(db: SessionDep, rt: RuntimeDep, body: TeleopStep) -> TeleopState:
    """Replay ``actions`` from ``seed`` (plus ``action`` or the one ``input`` maps to) and return the frame."""
    return teleop.step(db, rt.blobs, body)


@router.post("/save", dependencies=[UPLOAD], response_model=TeleopSaved, status_code=201,
             responses={200: {"model": TeleopSaved, "description": "already stored (same content)"}, **ERRORS})
def save(db: SessionDep, rt: RuntimeDep, limits: LimitsDep, token: TokenDep, body: TeleopSave,
         response: Response) -> TeleopSaved:
    """Store the delivery as a demonstration session of the signed-in operator (one episode)."""
    operator = teleop.operator_for(token, body.operator_id)
    session, created = teleop.save(db, rt.blobs, rt.journal, limits, body, operator, people.who(token))
    if not created:
        response.status_code = 200
    ep = session.episodes[0]
    return TeleopSaved(session_id=session.id, episode_id=ep.id, operator=operator, kind=session.kind,
                       created=created, outcome=ep.outcome, length=ep.length, total_reward=ep.episode_reward)
