"""Datasets: named episode sets built from a filter, frozen once trained on, exported as the library's
dataset folder (``phantoms/<id>.json`` + ``.png``, ``*.npz``)."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import func, insert, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobStore
from backend.errors import Conflict, InvalidInput, NotFound
from backend.schemas.datasets import DatasetCreate
from backend.services import episodes as episodes_service
from backend.services import phantoms as phantoms_service
from casog.files import atomic_write_bytes

IN_CHUNK = 1000


def create(db: Session, body: DatasetCreate) -> models.Dataset:
    if body.episode_ids is not None:
        wanted = sorted(set(body.episode_ids))
        found: set[int] = set()
        for i in range(0, len(wanted), IN_CHUNK):  # SQLite allows 32766 bound values a statement
            found.update(db.scalars(select(models.Episode.id).where(models.Episode.id.in_(wanted[i:i + IN_CHUNK]))))
        missing = [i for i in wanted if i not in found]
        if missing:
            raise InvalidInput(f"episodes not found: {missing[:20]}", field="episode_ids")
        ids = wanted
        flt = {"episode_ids": ids}
    else:
        ids = episodes_service.ids(db, body.filter)
        flt = body.filter.model_dump(mode="json", exclude_none=True)
    if not ids:
        raise InvalidInput("the dataset would have no episodes", field="filter")
    ds = models.Dataset(name=body.name, description=body.description, filter=flt)
    db.add(ds)
    try:
        db.flush()
    except IntegrityError:
        db.rollback()
        raise Conflict(f"a dataset named {body.name!r} exists", field="name") from None
    db.execute(insert(models.DatasetEpisode), [{"dataset_id": ds.id, "episode_id": i} for i in ids])
    db.commit()
    return ds


def get(db: Session, dataset_id: int) -> models.Dataset:
    ds = db.get(models.Dataset, dataset_id)
    if ds is None:
        raise NotFound(f"dataset {dataset_id} not found", field="dataset_id")
    return ds


def by_name(db: Session, name: str) -> models.Dataset | None:
    return db.scalar(select(models.Dataset).where(models.Dataset.name == name))


def episode_ids(db: Session, dataset_id: int) -> list[int]:
    DE = models.DatasetEpisode
    return list(db.scalars(select(DE.episode_id).where(DE.dataset_id == dataset_id).order_by(DE.episode_id)))


def count(db: Session, dataset_id: int) -> int:
    DE = models.DatasetEpisode
    return db.scalar(select(func.count()).where(DE.dataset_id == dataset_id)) or 0


def phantom_ids(db: Session, dataset_ids: list[int]) -> dict[int, list[str]]:
    """The phantoms each dataset's episodes were recorded in (sorted ids), by dataset id; a dataset
    without episodes is absent."""
    E, DE = models.Episode, models.DatasetEpisode
    out: dict[int, list[str]] = {}
    ids = sorted(set(dataset_ids))
    for i in range(0, len(ids), IN_CHUNK):
        q = (select(DE.dataset_id, E.phantom_id).join(E, E.id == DE.episode_id)
             .where(DE.dataset_id.in_(ids[i:i + IN_CHUNK])).distinct())
        for dataset_id, phantom_id in db.execute(q):
            out.setdefault(dataset_id, []).append(phantom_id)
    return {k: sorted(v) for k, v in out.items()}


def list_all(db: Session) -> list[models.Dataset]:
    return list(db.scalars(select(models.Dataset).order_by(models.Dataset.id)))


def freeze(db: Session, ds: models.Dataset) -> None:
    """Mark as frozen (its episodes and the dataset itself can no longer change or go); done when a job is
    queued on it, or by hand (``freeze_now``) to fix a dataset before training. Idempotent."""
    if ds.frozen_at is None:
        ds.frozen_at = models.utcnow()


def freeze_now(db: Session, dataset_id: int) -> models.Dataset:
    ds = get(db, dataset_id)
    freeze(db, ds)
    db.commit()
    return ds


def delete(db: Session, dataset_id: int) -> None:
    ds = get(db, dataset_id)
    if ds.frozen_at is not None:
        raise Conflict(f"dataset {dataset_id} is frozen (since {ds.frozen_at:%Y-%m-%d %H:%M} UTC): it stays")
    db.delete(ds)
    db.commit()


def members(db: Session, dataset_id: int) -> list[models.Episode]:
    E, DE = models.Episode, models.DatasetEpisode
    return list(db.scalars(select(E).join(DE, DE.episode_id == E.id).where(DE.dataset_id == dataset_id)
                           .order_by(E.id)))


def file_name(ep: models.Episode) -> str:
    return f"{ep.id:06d}-{ep.name}.npz"


def export_folder(db: Session, blobs: BlobStore, dataset_id: int, folder: Path) -> Path:
    """Write the dataset as the folder the library trains on (``casog.data.load_dataset``)."""
    folder.mkdir(parents=True, exist_ok=True)
    eps = members(db, dataset_id)
    for pid in sorted({e.phantom_id for e in eps}):
        phantoms_service.load(db, blobs, pid).save(folder / "phantoms")
    for ep in eps:
        target = folder / file_name(ep)
        if not target.exists():
            atomic_write_bytes(target, blobs.get(ep.blob_key), mode=0o600)
    return folder
