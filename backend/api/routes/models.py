"""The model registry and deployments."""

from __future__ import annotations

from fastapi import APIRouter, Response

from backend import models
from backend.api.deps import DEPLOY, READ, RuntimeDep, SessionDep
from backend.schemas import DeploymentCreate, DeploymentPublic, ErrorBody, ModelPublic
from backend.services import registry

router = APIRouter(prefix="/models", tags=["models"])
deployments_router = APIRouter(prefix="/deployments", tags=["deployments"])


def public(row: models.Model, deployed_id: int | None) -> ModelPublic:
    return ModelPublic.model_validate(row, from_attributes=True).model_copy(update={"deployed": row.id == deployed_id})


def _deployed_id(db) -> int | None:  # noqa: ANN001
    dep = registry.current_deployment(db)
    return dep.model_id if dep else None


@router.get("", dependencies=[READ], response_model=list[ModelPublic])
def list_models(db: SessionDep) -> list[ModelPublic]:
    """Model versions with their evaluations (rows of the paper's results table)."""
    dep = _deployed_id(db)
    return [public(m, dep) for m in registry.list_all(db)]


@router.get("/{model_id}", dependencies=[READ], response_model=ModelPublic)
def get_model(db: SessionDep, model_id: int) -> ModelPublic:
    """One model version."""
    return public(registry.get(db, model_id), _deployed_id(db))


@router.get("/{model_id}/checkpoint.safetensors", dependencies=[READ], response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}}})
def get_checkpoint(db: SessionDep, rt: RuntimeDep, model_id: int) -> Response:
    """The weights (safetensors); the config is in the model's ``config``."""
    row = registry.get(db, model_id)
    return Response(rt.blobs.get(row.checkpoint_blob), media_type="application/octet-stream")


def deployment_public(dep: models.Deployment, row: models.Model) -> DeploymentPublic:
    return DeploymentPublic(id=dep.id, model_id=row.id, model_name=row.name, model_version=row.version,
                            created_at=dep.created_at)


@deployments_router.post("", dependencies=[DEPLOY], response_model=DeploymentPublic, status_code=201,
                         responses={404: {"model": ErrorBody}, 422: {"model": ErrorBody}})
def deploy(db: SessionDep, rt: RuntimeDep, body: DeploymentCreate) -> DeploymentPublic:
    """Serve this model: it is loaded and test-run first; on failure the serving model stays (422)."""
    dep = rt.policy.deploy(db, body.model_id)
    return deployment_public(dep, registry.get(db, dep.model_id))


@deployments_router.get("/current", dependencies=[READ], response_model=DeploymentPublic | None)
def current(db: SessionDep) -> DeploymentPublic | None:
    """The latest deployment (what the policy endpoint serves), or null."""
    dep = registry.current_deployment(db)
    return None if dep is None else deployment_public(dep, registry.get(db, dep.model_id))
