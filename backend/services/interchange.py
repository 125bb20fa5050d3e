"""Datasets that leave the platform in other people's formats, and sessions that come in from them.

Export: a dataset's folder (``datasets.export_folder``, the one ``casog train --data`` reads) is written
in the chosen format by the library (:func:`casog.data.interchange.export_dataset`: LeRobotDataset v3 or
Minari) and zipped, with ``annotations.json`` beside it: each episode's flags, notes and span
annotations, which none of the three formats has a field for. Import: a zip of a LeRobot or Minari
dataset folder is unpacked member by member with every size bounded (``archives.unpack``), read by the
library with the upload limits (the episode count first, every declared size from metadata before
anything is decoded, strict dtypes), and stored as one demonstration session through the upload path.
Both write their temporary files under ``<data>/tmp`` (swept at start), never the system's.

A training job's TensorBoard event files leave as a zip too (:func:`tensorboard_archive`).

The formats need the optional packages of the ``interchange`` extra; without them both directions
answer 501 and say what to install. See docs/interchange.md (the mapping) and docs/api.md.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import BinaryIO

import numpy as np
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobJournal, BlobStore
from backend.errors import Conflict, InvalidInput, NotFound, NotInstalled, TooLarge
from backend.schemas.phantoms import MAX_PHANTOM_NODES
from backend.schemas.sessions import SessionCreate
from backend.services import archives, uploads
from backend.services import datasets as datasets_service
from backend.services import phantoms as phantoms_service
from backend.services.people import Who
from backend.storage import Storage

EXPORT_FORMATS = ("npz", "lerobot", "minari")
IMPORT_FORMATS = ("lerobot", "minari")
ANNOTATIONS_FILE = "annotations.json"
INSTALL_HINT = "pip install -c constraints.txt -e '.[server]' (the platform's install has it)"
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
    """Write the dataset in ``fmt`` as a zip under ``work`` (a folder the caller removes, made by
    :func:`backend.services.archives.new_workdir` under the data folder); returns it."""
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


def _refusal(e: Exception, tmp: Path, root: Path, fmt: str) -> InvalidInput | TooLarge:
    """The library's refusal as the client's 4xx: the member named as in the archive, no server path."""
    from casog.data.interchange import DatasetTooLarge, InterchangeError

    prefix = root.relative_to(tmp).as_posix()
    if isinstance(e, InterchangeError):
        member = e.member if prefix == "." or e.member == "mapping" else f"{prefix}/{e.member}"
        cls = TooLarge if isinstance(e, DatasetTooLarge) else InvalidInput
        return cls(f"{member}: {_scrubbed(e.problem, tmp)}", file=member, field=e.field or "archive")
    return InvalidInput(f"not a readable {fmt} dataset ({type(e).__name__}: {_scrubbed(str(e), tmp)})"[:500],
                        field="archive")


def _scrubbed(message: str, tmp: Path) -> str:
    """``message`` without the server's temporary folder (a file is named relative to the archive)."""
    for path in (str(tmp.resolve()), str(tmp)):
        message = message.replace(path + "/", "").replace(path, "<archive>")
    return message


MAX_MAPPING_BYTES = 64 * 1024


def parse_mapping(text: str | bytes | None):
    """The ``mapping`` field (JSON, at most :data:`MAX_MAPPING_BYTES`) as the library's ``Mapping``, or
    ``None``; a malformed one is a 422 naming the mapping key."""
    if text is None or text == "":
        return None
    data = text.encode() if isinstance(text, str) else text
    if len(data) > MAX_MAPPING_BYTES:
        raise TooLarge(f"the mapping is {len(data)} bytes, more than {MAX_MAPPING_BYTES}", field="mapping")
    from casog.data.interchange.outside import MappingError, load_mapping

    try:
        return load_mapping(data)
    except MappingError as e:
        raise InvalidInput(f"mapping: {e.problem}", field=e.field) from None


def _registered(db: Session, blobs: BlobStore):
    """The library's phantom lookup for a mapping's ``phantom.id``: the phantoms registered here."""
    def lookup(pid: str):
        return phantoms_service.load(db, blobs, pid) if db.get(models.Phantom, pid) is not None else None
    return lookup


def import_session(db: Session, blobs: BlobStore, journal: BlobJournal, meta: SessionCreate, fmt: str,
                   archive: BinaryIO | bytes, limits: uploads.Limits, data_dir: Path,
                   mapping: str | bytes | None = None, by: Who | None = None) -> uploads.Stored:
    """Store the episodes of a zipped LeRobot or Minari dataset as one session (all or nothing).

    The archive (a file, e.g. the upload's spooled part) is unpacked into ``<data>/tmp`` with every size
    bounded (:func:`backend.services.archives.unpack`), then read by the library with the upload limits
    (episode count first, then the declared sizes, all before decoding) and stored through the upload
    path. ``mapping`` (JSON, docs/interchange.md) reads a dataset that casog did not write; its phantom
    is a registered one by id, or one skeletonised from a mask image in the archive (registered here
    when its id is new). Runs in a worker thread."""
    if fmt not in IMPORT_FORMATS:
        raise InvalidInput(f"format must be one of {', '.join(IMPORT_FORMATS)}", field="format")
    library = _library(fmt)
    parsed = parse_mapping(mapping)
    f = io.BytesIO(archive) if isinstance(archive, bytes) else archive
    f.seek(0, io.SEEK_END)
    if f.tell() > limits.max_total_bytes:
        raise TooLarge(f"{f.tell()} bytes, more than {limits.max_total_bytes}", field="archive")
    f.seek(0)
    member_limits = archives.ArchiveLimits(MAX_ARCHIVE_MEMBERS, limits.max_total_bytes, limits.max_total_bytes)
    with archives.workdir(data_dir, "import") as tmp:
        for _ in archives.unpack(f, tmp, member_limits):
            pass
        root = _dataset_root(tmp, fmt)
        read_limits = library.ReadLimits(max_episodes=limits.max_files, max_bytes=limits.max_total_bytes)
        try:
            if parsed is None:
                dataset = library.read_dataset(root, fmt, limits=read_limits)
            else:
                dataset = library.read_dataset(root, fmt, mapping=parsed, phantoms=_registered(db, blobs),
                                               limits=read_limits)
        except MemoryError:
            raise
        except (ValueError, KeyError, TypeError, AttributeError, IndexError, OSError, AssertionError) as e:
            raise _refusal(e, tmp, root, fmt) from None
        if len(dataset.phantoms) > 1:
            raise InvalidInput(f"the dataset holds episodes of {len(dataset.phantoms)} phantoms; a session is "
                               "recorded on one", field="archive")
        for pid, ph in dataset.phantoms.items():
            if parsed is not None and parsed.phantom.mask and db.get(models.Phantom, pid) is None:
                if len(ph.nodes) > MAX_PHANTOM_NODES:
                    raise InvalidInput(f"the mask's centreline has {len(ph.nodes)} nodes, more than "
                                       f"{MAX_PHANTOM_NODES}", field="mapping.phantom.mask")
                phantoms_service.register(db, blobs, phantoms_service.checked(ph, field="mapping.phantom"))
            _check_phantom(db, blobs, pid, ph)
        return uploads.ingest_episodes(db, blobs, journal, meta, dataset.episodes,
                                       [p.name for p in dataset.paths], limits, by=by)


TENSORBOARD_DIR = "tensorboard"  # casog.train.trainer.TENSORBOARD_DIR, without importing torch here


def tensorboard_archive(work: Storage, job_id: int) -> bytes:
    """A job's TensorBoard event files (``job-N/run/tensorboard/`` of the job folders' storage, written by
    the trainer when the ``tensorboard`` extra is installed), zipped so that ``tensorboard --logdir`` opens
    them unpacked."""
    prefix = f"job-{job_id}/run/{TENSORBOARD_DIR}/"
    keys = list(work.list(prefix))
    if not keys:
        raise NotFound(f"job {job_id} has no TensorBoard event files (not started yet, or its trainer ran "
                       "without the 'tensorboard' extra)", field="job_id")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in keys:
            zf.writestr(f"job-{job_id}/{key[len(prefix):]}", work.get(key))
    return buf.getvalue()
