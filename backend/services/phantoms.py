"""Phantoms: the library's :class:`casog.sim.phantom.Phantom` stored as JSON plus a packed mask blob."""

from __future__ import annotations

import base64
import binascii
import math
import struct
from pathlib import Path
from typing import BinaryIO, NamedTuple

import cv2
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobStore
from backend.errors import Conflict, InvalidInput, NotFound, TooLarge
from backend.schemas.phantoms import MAX_PHANTOM_NODES, MAX_PHANTOM_SIDE
from casog.sim.centerline import prune_spurs
from casog.sim.observation import TARGET_RADIUS_PX
from casog.sim.phantom import Phantom, PhantomError
from casog.sim.phantom_io import read_mask


class Registered(NamedTuple):
    row: models.Phantom
    created: bool  # False: one with this id was stored before (returned unchanged)


def checked(phantom: Phantom, field: str = "definition") -> Phantom:
    """``phantom`` if a delivery can run on it (:meth:`Phantom.check`), else :class:`InvalidInput` (422)
    saying why: a registry must never hold geometry the simulator cannot start a delivery on."""
    try:
        return phantom.check()
    except PhantomError as e:
        raise InvalidInput(f"degenerate phantom geometry: {e}", field=field) from None


def register(db: Session, blobs: BlobStore, phantom: Phantom) -> Registered:
    """Store ``phantom`` unless one with its id exists (then the stored one is returned, unchanged).
    Degenerate geometry is refused (:func:`checked`), whether or not the id is known."""
    checked(phantom)
    row = db.get(models.Phantom, phantom.id)
    if row is not None:
        return Registered(row, False)
    key, _ = blobs.put(np.packbits(phantom.vessel_mask.reshape(-1).astype(bool)).tobytes())
    (ox, oy), (tx, ty) = phantom.outset, phantom.target
    row = models.Phantom(id=phantom.id, height=phantom.shape[0], width=phantom.shape[1],
                         definition=phantom.to_json(), mask_blob=key,
                         outset_x=ox, outset_y=oy, target_x=tx, target_y=ty)
    db.add(row)
    db.flush()
    return Registered(row, True)


def from_definition(definition: dict, mask: np.ndarray | None = None) -> Phantom:
    try:
        return Phantom.from_json(definition, mask)
    except (PhantomError, KeyError, TypeError, ValueError) as e:
        raise InvalidInput(f"not a valid phantom definition: {e}", field="definition") from None


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def mask_from_png_base64(text: str, shape: tuple[int, int], field: str = "vessel_mask_png_base64") -> np.ndarray:
    """The vessel mask (pixels over 127) of a base64 grayscale PNG that must be ``shape`` (H, W); the size
    is read from the PNG header and checked before anything is decoded, so no PNG can unpack to more
    than the definition's (bounded) shape."""
    try:
        data = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise InvalidInput("not base64 (RFC 4648, standard alphabet)", field=field) from None
    height, width = png_size(data, field)
    if (height, width) != tuple(shape):
        raise InvalidInput(f"the mask is {height}x{width} pixels, the definition's shape {shape[0]}x{shape[1]}",
                           field=field)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != tuple(shape):
        raise InvalidInput("not a readable PNG image", field=field)
    return img > 127


def png_size(head: bytes, field: str) -> tuple[int, int]:
    """(height, width) from a PNG's header (its first 24 bytes), before anything is decoded."""
    if len(head) < 24 or not head.startswith(PNG_SIGNATURE) or head[12:16] != b"IHDR":
        raise InvalidInput("not a PNG image", field=field)
    width, height = struct.unpack(">II", head[16:24])
    return height, width


# ----------------------------------------------------------------------------- from a mask image
MAX_MASK_PNG_BYTES = 8 * 1024 * 1024
"""The largest vessel-mask PNG accepted (a 1024 x 1024 grey PNG is at most about 1 MiB)."""
SPUR_PX = 4
"""Skeleton end branches shorter than this are noise: what :meth:`Phantom.from_mask` prunes too."""


def save_mask_png(file: BinaryIO, dest: Path, field: str = "image") -> tuple[int, int]:
    """Copy an uploaded vessel-mask PNG to ``dest`` (a file under ``<data>/tmp``), bounded: at most
    :data:`MAX_MASK_PNG_BYTES`, and a side of at most :data:`MAX_PHANTOM_SIDE` px read from the PNG header
    before anything is decoded. Returns (height, width)."""
    data = file.read(MAX_MASK_PNG_BYTES + 1)
    if len(data) > MAX_MASK_PNG_BYTES:
        raise TooLarge(f"the mask image is more than {MAX_MASK_PNG_BYTES} bytes", field=field)
    height, width = png_size(data[:24], field)
    if not (1 <= height <= MAX_PHANTOM_SIDE and 1 <= width <= MAX_PHANTOM_SIDE):
        raise InvalidInput(f"the mask is {height}x{width} pixels; a phantom is at most {MAX_PHANTOM_SIDE} "
                           "pixels a side", field=field)
    dest.write_bytes(data)
    return height, width


def _read_upload(path: Path, field: str) -> np.ndarray:
    mask = read_mask(path)
    if mask is None:
        raise InvalidInput("not a readable PNG image", field=field)
    if not mask.any():
        raise InvalidInput("the mask has no vessel pixels (pixels over 127 are vessel)", field=field)
    return mask


def centerline_preview(path: Path, field: str = "image") -> dict:
    """What the page shows before the outset and target are picked: the mask (grey) with its centreline
    (the skeleton, spurs pruned as :meth:`Phantom.from_mask` does; red) as a PNG data URL, pixel for pixel."""
    from skimage.morphology import skeletonize

    mask = _read_upload(path, field)
    skel = prune_spurs(skeletonize(mask), SPUR_PX)
    rgb = np.zeros((*mask.shape, 3), np.uint8)  # OpenCV's BGR
    rgb[mask] = (110, 110, 110)
    rgb[skel] = (40, 40, 230)
    ok, png = cv2.imencode(".png", rgb)
    assert ok
    return {"height": int(mask.shape[0]), "width": int(mask.shape[1]), "vessel_px": int(mask.sum()),
            "centerline_px": int(skel.sum()), "image": "data:image/png;base64," + base64.b64encode(png).decode()}


def from_mask(db: Session, blobs: BlobStore, path: Path, phantom_id: str, outset: tuple[float, float],
              target: tuple[float, float], name: str = "", field: str = "image") -> models.Phantom:
    """Skeletonize the mask image at ``path`` into a phantom (:meth:`Phantom.from_mask`) going from
    ``outset`` to ``target`` (x, y px; each snaps to its nearest centreline node), check it and store it.
    An id that is registered already is a :class:`Conflict`: a mask upload never returns another phantom."""
    if db.get(models.Phantom, phantom_id) is not None:
        raise Conflict(f"a phantom {phantom_id!r} is registered already: choose another id", field="id")
    _read_upload(path, field)
    try:
        ph = Phantom.from_mask(path, outset, target, pid=phantom_id)
    except PhantomError as e:
        message = str(e).replace(str(path), "the mask")
        raise InvalidInput(message, field="target" if message.startswith("target") else "outset") from None
    if len(ph.nodes) > MAX_PHANTOM_NODES:
        raise InvalidInput(f"the centreline has {len(ph.nodes)} nodes, more than {MAX_PHANTOM_NODES}", field=field)
    ph.name = name or phantom_id
    return register(db, blobs, checked(ph, field="target")).row


def get_row(db: Session, phantom_id: str) -> models.Phantom:
    row = db.get(models.Phantom, phantom_id)
    if row is None:
        raise NotFound(f"phantom {phantom_id!r} is not registered", field="phantom_id")
    return row


def vessel_mask(blobs: BlobStore, row: models.Phantom) -> np.ndarray:
    packed = np.frombuffer(blobs.get(row.mask_blob), dtype=np.uint8)
    return np.unpackbits(packed, count=row.height * row.width).reshape(row.height, row.width).astype(bool)


def load(db: Session, blobs: BlobStore, phantom_id: str) -> Phantom:
    """The library phantom, rebuilt from the stored JSON and mask."""
    row = get_row(db, phantom_id)
    return Phantom.from_json(row.definition, vessel_mask(blobs, row))


DISTINCT_TARGET_PX = 2 * TARGET_RADIUS_PX
"""Targets closer than this are one place on the roadmap (their discs overlap): listed once."""


def targets(phantom: Phantom) -> list[dict]:
    """Where deliveries on ``phantom`` may go: its own target first, then every vessel end at least
    ``MIN_TARGET_BIFURCATIONS`` bifurcations from the inlet (:meth:`Phantom.target_candidates`)."""
    out: list[dict] = []
    for node in [phantom.target_node, *phantom.target_candidates()]:
        ph = phantom.with_target(node)
        x, y = ph.target
        if any(math.dist((x, y), (t["x"], t["y"])) < DISTINCT_TARGET_PX for t in out):
            continue  # the same vessel end as one listed (a candidate beside the phantom's own target)
        out.append({"x": x, "y": y, "node": node, "own": node == phantom.target_node,
                    "bifurcations": phantom.bifurcations_to(node), "path_px": round(ph.correct_path_length, 1)})
    return out


def list_all(db: Session) -> list[models.Phantom]:
    return list(db.scalars(select(models.Phantom).order_by(models.Phantom.id)))
