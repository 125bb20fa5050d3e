"""The model registry: versions, checkpoints (safetensors + JSON config in the blob store), evaluations,
per-step TD errors, deployments."""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

from sqlalchemy import delete, func, insert, select
from sqlalchemy.orm import Session, selectinload

from backend import models
from backend.blobs import BlobStore, blob_batch
from backend.errors import InvalidInput, NotFound

CHECKPOINT = "model.safetensors"
CONFIG = "config.json"


def register(db: Session, blobs: BlobStore, journal_dir: Path, run_dir: Path, *, name: str, algorithm: str,
             job_id: int | None, dataset_id: int | None, metrics: dict,
             training_hours: float | None) -> models.Model:
    """Store ``run_dir/model.safetensors`` and ``config.json`` as the next version of ``name``."""
    ckpt, cfg = run_dir / CHECKPOINT, run_dir / CONFIG
    for p in (ckpt, cfg):
        if not p.is_file():
            raise InvalidInput(f"the trainer wrote no {p.name} in {run_dir}", field=p.name)
    config_bytes = cfg.read_bytes()
    try:
        config = json.loads(config_bytes)
    except json.JSONDecodeError as e:
        raise InvalidInput(f"{cfg} is not JSON ({e})", field=CONFIG) from None
    with blob_batch(blobs, journal_dir, models.committed_reference_check(db.get_bind())) as batch:
        version = (db.scalar(select(func.max(models.Model.version)).where(models.Model.name == name)) or 0) + 1
        row = models.Model(name=name, version=version, algorithm=algorithm, job_id=job_id,
                           dataset_id=dataset_id, checkpoint_blob=batch.put(ckpt.read_bytes()),
                           config_blob=batch.put(config_bytes), config=config if isinstance(config, dict)
                           else {"config": config}, metrics=metrics, training_hours=training_hours)
        db.add(row)
        db.commit()
    return row


def get(db: Session, model_id: int) -> models.Model:
    row = db.get(models.Model, model_id, options=[selectinload(models.Model.evaluations)])
    if row is None:
        raise NotFound(f"model {model_id} not found", field="model_id")
    return row


def list_all(db: Session) -> list[models.Model]:
    return list(db.scalars(select(models.Model).options(selectinload(models.Model.evaluations))
                           .order_by(models.Model.id)))


def label(row: models.Model) -> str:
    return f"{row.name}:v{row.version}"


def materialise(blobs: BlobStore, row: models.Model, root: Path) -> Path:
    """The model folder (``model.safetensors`` + ``config.json``) a policy loads from, written once."""
    folder = root / f"{row.id}-{row.checkpoint_blob[:12]}"
    if (folder / CHECKPOINT).is_file() and (folder / CONFIG).is_file():
        return folder
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=".tmp-"))
    (tmp / CHECKPOINT).write_bytes(blobs.get(row.checkpoint_blob))
    (tmp / CONFIG).write_bytes(blobs.get(row.config_blob))
    try:
        os.replace(tmp, folder)
    except OSError:  # another process materialised it first
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
    return folder


def add_evaluation(db: Session, model_id: int, result: dict) -> models.Evaluation:
    """Store one results-table row (``casog eval`` JSON: success_rate, backward_steps_mean/std, ...)."""
    def num(key: str) -> float | None:
        v = result.get(key)
        return None if v is None else float(v)

    row = models.Evaluation(
        model_id=model_id, n_episodes=int(result.get("n_episodes", 0)), seeds=list(result.get("seeds", [])),
        success_rate=float(result["success_rate"]), backward_steps_mean=num("backward_steps_mean"),
        backward_steps_std=num("backward_steps_std"), episode_reward_mean=float(result["episode_reward_mean"]),
        episode_reward_std=float(result.get("episode_reward_std", 0.0)), training_hours=num("training_hours"),
        details={k: v for k, v in result.items() if isinstance(v, (int, float, str, list, dict, bool))})
    db.add(row)
    db.commit()
    return row


_EPISODE_FILE = re.compile(r"^(\d{6})-")


def store_td_errors(db: Session, model_id: int, per_file: dict[str, list[float]]) -> int:
    """TD errors keyed by exported file name (``<episode id:06d>-<name>.npz``); returns rows stored.

    An episode's earlier TD errors of the same model are replaced (a task that ran twice stores once)."""
    rows = []
    for fname, values in per_file.items():
        m = _EPISODE_FILE.match(Path(fname).name)
        if not m:
            continue
        episode_id = int(m.group(1))
        db.execute(delete(models.TDError).where(models.TDError.model_id == model_id,
                                                models.TDError.episode_id == episode_id))
        rows.extend({"model_id": model_id, "episode_id": episode_id, "t": t, "td_error": float(v)}
                    for t, v in enumerate(values))
    if rows:
        db.execute(insert(models.TDError), rows)
    db.commit()
    return len(rows)


def current_deployment(db: Session) -> models.Deployment | None:
    return db.scalar(select(models.Deployment).order_by(models.Deployment.id.desc()).limit(1))


def record_deployment(db: Session, model_id: int) -> models.Deployment:
    row = models.Deployment(model_id=model_id)
    db.add(row)
    db.commit()
    db.refresh(row)
    return row
