"""Phantoms: the library's :class:`casog.sim.phantom.Phantom` stored as JSON plus a packed mask blob."""

from __future__ import annotations

import base64
import binascii
import struct
from typing import NamedTuple

import cv2
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobStore
from backend.errors import InvalidInput, NotFound
from casog.sim.phantom import Phantom, PhantomError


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
    if len(data) < 24 or not data.startswith(PNG_SIGNATURE) or data[12:16] != b"IHDR":
        raise InvalidInput("not a PNG image", field=field)
    width, height = struct.unpack(">II", data[16:24])
    if (height, width) != tuple(shape):
        raise InvalidInput(f"the mask is {height}x{width} pixels, the definition's shape {shape[0]}x{shape[1]}",
                           field=field)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != tuple(shape):
        raise InvalidInput("not a readable PNG image", field=field)
    return img > 127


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


def list_all(db: Session) -> list[models.Phantom]:
    return list(db.scalars(select(models.Phantom).order_by(models.Phantom.id)))
