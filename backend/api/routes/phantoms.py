"""Phantoms (vascular models)."""

from __future__ import annotations

import cv2
import numpy as np
from fastapi import APIRouter, Response

from backend.api.deps import READ, UPLOAD, RuntimeDep, SessionDep
from backend.api.params import KeyPath
from backend.errors import responses
from backend.schemas.phantoms import PhantomCreate, PhantomPublic
from backend.services import phantoms

router = APIRouter(prefix="/phantoms", tags=["phantoms"])


@router.get("", dependencies=[READ], response_model=list[PhantomPublic])
def list_phantoms(db: SessionDep) -> list:
    """All registered phantoms."""
    return phantoms.list_all(db)


@router.post("", dependencies=[UPLOAD], response_model=PhantomPublic, status_code=201,
             responses={200: {"model": PhantomPublic, "description": "registered before (same id): the stored one"}})
def create_phantom(db: SessionDep, rt: RuntimeDep, body: PhantomCreate, response: Response):
    """Register a phantom from the library's JSON (idempotent by id: an existing one is returned)."""
    definition = body.definition.model_dump()
    mask = None
    if body.vessel_mask_png_base64:
        mask = phantoms.mask_from_png_base64(body.vessel_mask_png_base64, definition["shape"])
    row, created = phantoms.register(db, rt.blobs, phantoms.from_definition(definition, mask))
    db.commit()
    if not created:
        response.status_code = 200
    return row


@router.get("/{phantom_id}", dependencies=[READ], response_model=PhantomPublic, responses=responses(404))
def get_phantom(db: SessionDep, phantom_id: KeyPath):
    """One phantom."""
    return phantoms.get_row(db, phantom_id)


@router.get("/{phantom_id}/definition", dependencies=[READ], responses=responses(404))
def get_definition(db: SessionDep, phantom_id: KeyPath) -> dict:
    """The library's phantom JSON (centerline graph with radii, outset and target nodes)."""
    return phantoms.get_row(db, phantom_id).definition


@router.get("/{phantom_id}/mask.png", dependencies=[READ], response_class=Response,
            responses={200: {"content": {"image/png": {}}}, **responses(404)})
def get_mask(db: SessionDep, rt: RuntimeDep, phantom_id: KeyPath) -> Response:
    """The vessel mask as a PNG."""
    mask = phantoms.vessel_mask(rt.blobs, phantoms.get_row(db, phantom_id))
    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    return Response(buf.tobytes(), media_type="image/png")
