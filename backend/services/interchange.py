"""Datasets that leave the platform in other people's formats, and sessions that come in from them.

Export: a dataset's folder (``datasets.export_folder``, the one ``casog train --data`` reads) is written
in the chosen format by the library (:func:`casog.data.interchange.export_dataset`: LeRobotDataset v3 or
Minari) and zipped, with ``annotations.json`` beside it: each episode's flags, notes and span
annotations, which none of the three formats has a field for. Import: a zip of a LeRobot or Minari
dataset folder is unpacked with every size bounded, read by the library (which checks every episode
as the episode loader does), and stored as one demonstration session through the upload path.

A training job's TensorBoard event files leave as a zip too (:func:`tensorboard_archive`).

The formats need the optional packages of the ``interchange`` extra; without them both directions
answer 501 and say what to install. See docs/interchange.md (the mapping) and docs/api.md.
"""

from __future__ import annotations

import io
import json
import shutil
import tempfile
import zipfile
from pathlib import Path, PurePosixPath

import numpy as np
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobStore
from backend.errors import Conflict, InvalidInput, NotFound, NotInstalled, TooLarge
from backend.schemas.sessions import SessionCreate
from backend.services import datasets as datasets_service
from backend.services import phantoms as phantoms_service
from backend.services import uploads

EXPORT_FORMATS = ("npz", "lerobot", "minari")
IMPORT_FORMATS = ("lerobot", "minari")
ANNOTATIONS_FILE = "annotations.json"
INSTALL_HINT = "pip install -c constraints.txt -e '.[interchange]'"
MAX_ARCHIVE_MEMBERS = 10_000


def _library(fmt: str):
    """The library's interchange module, or 501 when the format's packages are not installed here."""
    try:
        if fmt == "lerobot":
            import pyarrow  # noqa: F401
        elif fmt == "minari":
            import h5py  # noqa: F401
            import minari  # noqa: F401
    except ImportError as e:
        raise NotInstalled(f"the {fmt} format needs the 'interchange' extra on the server ({e.name} is "
                           f"missing): {INSTALL_HINT}", field="format") from None
    from casog.data import interchange

    return interchange


def annotations(db: Session, dataset_id: int) -> dict[str, dict]:
    """Per exported episode file: its flags, notes and spans (what the episode files do not carry)."""
    out = {}
    for ep in datasets_service.members(db, dataset_id):
        out[datasets_service.file_name(ep)] = {
            "episode_id": ep.id, "name": ep.name, "flags": sorted(f.flag for f in ep.flags), "notes": ep.notes,
            "spans": [{"t_start": s.t_start, "t_end": s.t_end, "label": s.label, "note": s.note,
                       "author": s.author, "created_at": s.created_at.isoformat()}
                      for s in sorted(ep.spans, key=lambda s: (s.t_start, s.id))]}
    return out


def _zip_folder(root: Path, target: Path, extra: dict[str, bytes]) -> None:
    with zipfile.ZipFile(target, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(root).as_posix())
        for name, data in extra.items():
            zf.writestr(name, data)


def export_archive(db: Session, blobs: BlobStore, dataset_id: int, fmt: str, work: Path) -> Path:
    """Write the dataset in ``fmt`` as a zip under ``work`` (a folder the caller removes); returns it."""
    if fmt not in EXPORT_FORMATS:
        raise InvalidInput(f"format must be one of {', '.join(EXPORT_FORMATS)}", field="format")
    datasets_service.get(db, dataset_id)
    library = None if fmt == "npz" else _library(fmt)
    folder = datasets_service.export_folder(db, blobs, dataset_id, work / "npz")
    if library is not None:
        written = library.export_dataset(folder, work / fmt, fmt)
        root = work / fmt if fmt == "minari" else written  # minari: <root>/<dataset id>/data/… kept whole
    else:
        root = folder
    target = work / "export.zip"
    notes = json.dumps(annotations(db, dataset_id), indent=1, sort_keys=True).encode()
    _zip_folder(root, target, {ANNOTATIONS_FILE: notes})
    return target


def _unpack(data: bytes, dest: Path, limits: uploads.Limits) -> None:
    """Unpack a zip into ``dest`` with the upload limits: member count and every declared size checked
    before a byte is read, names that would leave ``dest`` refused, and the reading itself bounded (a
    member whose data runs past its declared size is cut off and refused)."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as e:
        raise InvalidInput(f"not a zip archive ({e})", field="archive") from None
    with zf:
        infos = [i for i in zf.infolist() if not i.is_dir()]
        if len(infos) > MAX_ARCHIVE_MEMBERS:
            raise TooLarge(f"{len(infos)} files in the archive, more than {MAX_ARCHIVE_MEMBERS}", field="archive")
        total = sum(i.file_size for i in infos)
        if total > limits.max_total_bytes:
            raise TooLarge(f"the archive unpacks to {total} bytes, more than {limits.max_total_bytes}",
                           field="archive")
        for info in infos:
            name = PurePosixPath(info.filename)
            if name.is_absolute() or ".." in name.parts or "\\" in info.filename:
                raise InvalidInput(f"archive member {info.filename!r} would leave the dataset folder",
                                   field="archive")
            target = dest.joinpath(*name.parts)
            target.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src, open(target, "wb") as out:
                copied = 0
                while chunk := src.read(1 << 20):
                    copied += len(chunk)
                    if copied > info.file_size:
                        raise TooLarge(f"{info.filename}: more data than the archive declares", field="archive")
                    out.write(chunk)


def _dataset_root(tmp: Path, fmt: str) -> Path:
    """The folder in the unpacked archive that holds the dataset: the archive's root, or its one top
    folder (a zipped folder); for Minari, the library finds ``data/main_data.hdf5`` itself."""
    entries = [p for p in tmp.iterdir() if p.name != ANNOTATIONS_FILE]
    if fmt == "lerobot" and not (tmp / "meta").is_dir() and len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return tmp


def _check_phantom(db: Session, blobs: BlobStore, pid: str, ph) -> None:
    """The imported dataset's phantom must be the one registered here under its id (the episodes' tip
    positions and rewards mean nothing on another vessel)."""
    if db.get(models.Phantom, pid) is None:
        raise InvalidInput(f"phantom {pid!r} of the dataset is not registered on this server: register it first "
                           "(POST /phantoms)", field="phantom_id")
    ours = phantoms_service.load(db, blobs, pid)
    if ours.vessel_mask.shape != ph.vessel_mask.shape or not np.array_equal(ours.vessel_mask, ph.vessel_mask):
        raise Conflict(f"phantom {pid!r} of the dataset differs from the one registered here under that id",
                       field="phantom_id")


def import_session(db: Session, blobs: BlobStore, journal_dir: Path, meta: SessionCreate, fmt: str,
                   archive: bytes, limits: uploads.Limits) -> uploads.Stored:
    """Store the episodes of a zipped LeRobot or Minari dataset as one session (all or nothing)."""
    if fmt not in IMPORT_FORMATS:
        raise InvalidInput(f"format must be one of {', '.join(IMPORT_FORMATS)}", field="format")
    library = _library(fmt)
    if len(archive) > limits.max_total_bytes:
        raise TooLarge(f"{len(archive)} bytes, more than {limits.max_total_bytes}", field="archive")
    tmp = Path(tempfile.mkdtemp(prefix="casog-import-"))
    try:
        _unpack(archive, tmp, limits)
        try:
            dataset = library.read_dataset(_dataset_root(tmp, fmt), fmt)
        except (ValueError, KeyError, OSError, FileNotFoundError) as e:
            raise InvalidInput(f"not a readable {fmt} dataset: {e}", field="archive") from None
        if len(dataset.episodes) > limits.max_files:
            raise TooLarge(f"{len(dataset.episodes)} episodes, more than the limit of {limits.max_files}",
                           field="archive")
        if len(dataset.phantoms) > 1:
            raise InvalidInput(f"the dataset holds episodes of {len(dataset.phantoms)} phantoms; a session is "
                               "recorded on one", field="archive")
        for pid, ph in dataset.phantoms.items():
            _check_phantom(db, blobs, pid, ph)
        return uploads.ingest_episodes(db, blobs, journal_dir, meta, dataset.episodes,
                                       [p.name for p in dataset.paths], limits)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


TENSORBOARD_DIR = "tensorboard"  # casog.train.trainer.TENSORBOARD_DIR, without importing torch here


def tensorboard_archive(work_dir: Path, job_id: int) -> bytes:
    """A job's TensorBoard event files (``<work>/job-N/run/tensorboard/``, written by the trainer when the
    ``tensorboard`` extra is installed), zipped so that ``tensorboard --logdir`` opens them unpacked."""
    root = work_dir / f"job-{job_id}" / "run" / TENSORBOARD_DIR
    files = sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else []
    if not files:
        raise NotFound(f"job {job_id} has no TensorBoard event files (not started yet, or its trainer ran "
                       "without the 'tensorboard' extra)", field="job_id")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for p in files:
            zf.write(p, (Path(f"job-{job_id}") / p.relative_to(root)).as_posix())
    return buf.getvalue()
