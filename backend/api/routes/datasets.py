"""Datasets: build from a filter, inspect, export (the library's folder, LeRobot or Minari; zipped)."""

from __future__ import annotations

import shutil
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response
from fastapi.responses import FileResponse
from sqlalchemy.orm import Session
from starlette.background import BackgroundTask

from backend import models
from backend.api.deps import READ, TRAIN, RuntimeDep, SessionDep
from backend.api.params import IdPath, content_disposition
from backend.errors import responses
from backend.schemas.datasets import DatasetCreate, DatasetPublic
from backend.services import archives, datasets, interchange
from backend.services.interchange import EXPORT_FORMATS

router = APIRouter(prefix="/datasets", tags=["datasets"])


def public(db: Session, ds: models.Dataset) -> DatasetPublic:
    ids = datasets.episode_ids(db, ds.id)
    return DatasetPublic(id=ds.id, name=ds.name, description=ds.description, filter=ds.filter,
                         frozen_at=ds.frozen_at, created_at=ds.created_at, n_episodes=len(ids), episode_ids=ids)


@router.post("", dependencies=[TRAIN], response_model=DatasetPublic, status_code=201,
             responses=responses(409, descriptions={409: "a dataset of this name exists"}))
def create_dataset(db: SessionDep, body: DatasetCreate) -> DatasetPublic:
    """A named dataset of the episodes matching the filter (or the listed ids)."""
    return public(db, datasets.create(db, body))


@router.get("", dependencies=[READ], response_model=list[DatasetPublic])
def list_datasets(db: SessionDep) -> list[DatasetPublic]:
    """All datasets."""
    return [public(db, d) for d in datasets.list_all(db)]


@router.get("/{dataset_id}", dependencies=[READ], response_model=DatasetPublic, responses=responses(404))
def get_dataset(db: SessionDep, dataset_id: IdPath) -> DatasetPublic:
    """One dataset."""
    return public(db, datasets.get(db, dataset_id))


@router.post("/{dataset_id}/freeze", dependencies=[TRAIN], response_model=DatasetPublic, responses=responses(404))
def freeze_dataset(db: SessionDep, dataset_id: IdPath) -> DatasetPublic:
    """Freeze the dataset now (a job queued on it freezes it too): it can no longer be deleted."""
    return public(db, datasets.freeze_now(db, dataset_id))


@router.delete("/{dataset_id}", dependencies=[TRAIN], status_code=204,
               responses=responses(404, 409, descriptions={409: "the dataset is frozen"}))
def delete_dataset(db: SessionDep, dataset_id: IdPath) -> Response:
    """Delete a dataset that no job has used."""
    datasets.delete(db, dataset_id)
    return Response(status_code=204)


@router.get("/{dataset_id}/export.zip", dependencies=[READ], response_class=FileResponse,
            responses={200: {"content": {"application/zip": {}}}, **responses(404, 501)})
def export_dataset(db: SessionDep, rt: RuntimeDep, dataset_id: IdPath,
                   format: Annotated[Literal[EXPORT_FORMATS], Query(
                       description="npz: the folder `casog train --data` reads; lerobot: LeRobotDataset v3; "
                                   "minari: a Minari dataset (both need the server's `interchange` extra)")] = "npz",
                   ) -> FileResponse:
    """The dataset zipped in a format, with ``annotations.json`` (flags, notes, spans per episode file)."""
    ds = datasets.get(db, dataset_id)
    work = archives.new_workdir(rt.settings.data_dir, "export")  # under the data folder: a kill leaves it to the sweep
    try:
        archive = interchange.export_archive(db, rt.blobs, dataset_id, format, work)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    suffix = "" if format == "npz" else f"-{format}"
    return FileResponse(archive, media_type="application/zip",
                        headers={"Content-Disposition": content_disposition(f"{ds.name}{suffix}.zip")},
                        background=BackgroundTask(shutil.rmtree, work, ignore_errors=True))
