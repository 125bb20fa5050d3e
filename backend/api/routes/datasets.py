"""Datasets: build from a filter, inspect, export as the library's dataset folder (zip)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from backend import models
from backend.api.deps import READ, TRAIN, RuntimeDep, SessionDep
from backend.schemas import DatasetCreate, DatasetPublic, ErrorBody
from backend.services import datasets

router = APIRouter(prefix="/datasets", tags=["datasets"])


def public(db, ds: models.Dataset) -> DatasetPublic:  # noqa: ANN001
    ids = datasets.episode_ids(db, ds.id)
    return DatasetPublic(id=ds.id, name=ds.name, description=ds.description, filter=ds.filter,
                         frozen_at=ds.frozen_at, created_at=ds.created_at, n_episodes=len(ids), episode_ids=ids)


@router.post("", dependencies=[TRAIN], response_model=DatasetPublic, status_code=201,
             responses={409: {"model": ErrorBody}})
def create_dataset(db: SessionDep, body: DatasetCreate) -> DatasetPublic:
    """A named dataset of the episodes matching the filter (or the listed ids)."""
    return public(db, datasets.create(db, body))


@router.get("", dependencies=[READ], response_model=list[DatasetPublic])
def list_datasets(db: SessionDep) -> list[DatasetPublic]:
    """All datasets."""
    return [public(db, d) for d in datasets.list_all(db)]


@router.get("/{dataset_id}", dependencies=[READ], response_model=DatasetPublic)
def get_dataset(db: SessionDep, dataset_id: int) -> DatasetPublic:
    """One dataset."""
    return public(db, datasets.get(db, dataset_id))


@router.post("/{dataset_id}/freeze", dependencies=[TRAIN], response_model=DatasetPublic)
def freeze_dataset(db: SessionDep, dataset_id: int) -> DatasetPublic:
    """Freeze the dataset now (a job queued on it freezes it too): it can no longer be deleted."""
    return public(db, datasets.freeze_now(db, dataset_id))


@router.delete("/{dataset_id}", dependencies=[TRAIN], status_code=204, responses={409: {"model": ErrorBody}})
def delete_dataset(db: SessionDep, dataset_id: int) -> Response:
    """Delete a dataset that no job has used."""
    datasets.delete(db, dataset_id)
    return Response(status_code=204)


@router.get("/{dataset_id}/export.zip", dependencies=[READ], response_class=Response,
            responses={200: {"content": {"application/zip": {}}}})
def export_dataset(db: SessionDep, rt: RuntimeDep, dataset_id: int) -> Response:
    """The dataset as the ``.npz`` folder the library trains on (``casog train --data``), zipped."""
    ds = datasets.get(db, dataset_id)
    return Response(datasets.export_zip(db, rt.blobs, dataset_id), media_type="application/zip",
                    headers={"Content-Disposition": f'attachment; filename="{ds.name}.zip"'})
