"""The model registry and deployments."""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy.orm import Session

from backend import models
from backend.api.deps import DEPLOY, READ, RuntimeDep, SessionDep, TokenDep
from backend.api.params import IdPath, PhantomsQuery
from backend.errors import responses
from backend.schemas.common import ErrorBody
from backend.schemas.models import (
    DeploymentCreate,
    DeploymentPublic,
    GateOverridePublic,
    GatePublic,
    ModelPublic,
    PhantomFiguresPublic,
)
from backend.services import registry
from casog.evaluate import SELECTIONS

router = APIRouter(prefix="/models", tags=["models"])
deployments_router = APIRouter(prefix="/deployments", tags=["deployments"])


def figures_public(f: registry.PhantomFigures) -> PhantomFiguresPublic:
    return PhantomFiguresPublic(phantom=f.phantom, evaluation_id=f.evaluation_id, n_episodes=f.n_episodes,
                                success_rate=f.success_rate, torque_stop_rate=f.torque_stop_rate)


def gate_public(verdict: registry.GateVerdict, override: models.Deployment | None) -> GatePublic:
    t = verdict.thresholds
    over = None if override is None else GateOverridePublic(
        deployment_id=override.id, by=override.override_by or "?", token_id=override.override_token_id,
        reason=override.override_reason or "", at=override.created_at)
    status = "overridden" if over is not None and not verdict.passed else verdict.status
    return GatePublic(status=status, reasons=verdict.reasons, evaluation_id=verdict.evaluation_id,
                      n_episodes=verdict.n_episodes, success_rate=verdict.success_rate,
                      torque_stop_rate=verdict.torque_stop_rate, min_success=t.min_success,
                      max_torque_stop_rate=t.max_torque_stop_rate, min_episodes=t.min_episodes,
                      selection=verdict.selection, phantoms=verdict.phantoms,
                      per_phantom=[figures_public(f) for f in verdict.per_phantom], override=over)


def public(row: models.Model, deployed_id: int | None, limits: registry.GateThresholds,
           overrides: dict[str, models.Deployment], phantoms: list[str]) -> ModelPublic:
    """``overrides``: the model's latest overriding deployment per selection; ``phantoms``: where a
    deployment that names none is for (``registry.deployment_phantoms``), what the gates shown judge."""
    gates = {s: gate_public(registry.judge(row, limits, s, phantoms), overrides.get(s)) for s in SELECTIONS}
    out = ModelPublic.model_validate(row, from_attributes=True)
    where = {e.id: (registry.phantom_set(e), registry.evaluated_phantoms(e),
                    [figures_public(f) for f in registry.phantom_figures(e).values()]) for e in row.evaluations}
    evaluations = [e.model_copy(update={"phantom_set": where[e.id][0], "phantoms": where[e.id][1],
                                        "per_phantom": where[e.id][2]}) for e in out.evaluations]
    return out.model_copy(
        update={"deployed": row.id == deployed_id, "gate": gates["greedy"], "gate_sampled": gates["sampled"],
                "gate_controls": gates["controls"], "evaluations": evaluations})


def _deployed_id(db: Session) -> int | None:
    dep = registry.current_deployment(db)
    return dep.model_id if dep else None


@router.get("", dependencies=[READ], response_model=list[ModelPublic], responses=responses(404))
def list_models(db: SessionDep, rt: RuntimeDep, phantoms: PhantomsQuery = None) -> list[ModelPublic]:
    """Model versions with their evaluations (rows of the paper's results table) and the gate's verdict for
    a deployment to ``phantoms`` (default: each model's dataset's)."""
    registry.require_registered(db, phantoms)
    dep, limits, over = _deployed_id(db), registry.GateThresholds.from_settings(rt.settings), registry.overrides(db)
    rows = registry.list_all(db)
    where = {m.id: list(dict.fromkeys(phantoms)) for m in rows} if phantoms else registry.deployment_phantoms_of(db, rows)
    return [public(m, dep, limits, over.get(m.id, {}), where[m.id]) for m in rows]


@router.get("/{model_id}", dependencies=[READ], response_model=ModelPublic, responses=responses(404))
def get_model(db: SessionDep, rt: RuntimeDep, model_id: IdPath, phantoms: PhantomsQuery = None) -> ModelPublic:
    """One model version, with the deployment gate's verdict (for a deployment to ``phantoms``, as above)."""
    row = registry.get(db, model_id)
    registry.require_registered(db, phantoms)
    return public(row, _deployed_id(db), registry.GateThresholds.from_settings(rt.settings),
                  registry.overrides(db, [row.id]).get(row.id, {}),
                  list(dict.fromkeys(phantoms)) if phantoms else registry.deployment_phantoms(db, row))


@router.get("/{model_id}/checkpoint.safetensors", dependencies=[READ], response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}}, **responses(404)})
def get_checkpoint(db: SessionDep, rt: RuntimeDep, model_id: IdPath) -> Response:
    """The weights (safetensors); the config is in the model's ``config``."""
    row = registry.get(db, model_id)
    return Response(rt.blobs.get(row.checkpoint_blob), media_type="application/octet-stream")


def deployment_public(dep: models.Deployment, row: models.Model) -> DeploymentPublic:
    return DeploymentPublic(id=dep.id, model_id=row.id, model_name=row.name, model_version=row.version,
                            created_at=dep.created_at, gate=dep.gate, override_by=dep.override_by,
                            override_reason=dep.override_reason, selection=dep.selection,
                            phantoms=list((dep.gate_report or {}).get("phantoms") or []),
                            deployed_by=dep.deployed_by)


@deployments_router.post("", dependencies=[DEPLOY], response_model=DeploymentPublic, status_code=201,
                         responses={404: {"model": ErrorBody}, 409: {"model": ErrorBody}, 422: {"model": ErrorBody}})
def deploy(db: SessionDep, rt: RuntimeDep, token: TokenDep, body: DeploymentCreate) -> DeploymentPublic:
    """Serve this model, taking π's argmax or drawing from π (``selection``), on the phantoms it names
    (default: its dataset's), if it passes the deployment gate on each of them with that selection (409
    with the phantom and the numbers if not), or with an ``override_reason`` (both recorded with who deploys:
    the person, else the token's name). It is loaded and test-run first; on failure the serving model stays (422)."""
    decision = registry.decide(db, body.model_id, registry.GateThresholds.from_settings(rt.settings), token,
                               body.override_reason, body.selection, body.phantoms)
    dep = rt.policy.deploy(db, body.model_id, decision)
    return deployment_public(dep, registry.get(db, dep.model_id))


@deployments_router.get("/current", dependencies=[READ], response_model=DeploymentPublic | None)
def current(db: SessionDep) -> DeploymentPublic | None:
    """The latest deployment (what the policy endpoint serves), or null."""
    dep = registry.current_deployment(db)
    return None if dep is None else deployment_public(dep, registry.get(db, dep.model_id))
