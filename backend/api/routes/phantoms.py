"""Phantoms (vascular models)."""

from __future__ import annotations

import cv2
import numpy as np
from fastapi import APIRouter, Request, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.formparsers import MultiPartException

from backend.api.deps import READ, UPLOAD, RuntimeDep, SessionDep
from backend.api.params import KeyPath
from backend.errors import InvalidInput, responses
from backend.schemas.phantoms import (
    CenterlinePreview,
    PhantomCreate,
    PhantomFromMask,
    PhantomPublic,
    PhantomTarget,
)
from backend.services import archives, phantoms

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


def _body(fields: dict[str, str]) -> dict:
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["image", *[k for k in fields if k != "name"]],
        "properties": {"image": {"type": "string", "format": "binary",
                                 "description": "the vessel mask, a PNG (pixels over 127 are vessel)"},
                       **{k: {"type": "string", "description": d} for k, d in fields.items()}}}}}}}


FROM_MASK_FIELDS = {"id": "the new phantom's id", "name": "a name to show (optional)",
                    "outset_x": "where deliveries start, x (px)", "outset_y": "y (px)",
                    "target_x": "where they go, x (px)", "target_y": "y (px)"}


async def _mask_form(request: Request) -> tuple[FormData, UploadFile]:
    try:
        form = await request.form(max_files=1, max_fields=len(FROM_MASK_FIELDS))
    except MultiPartException as e:
        raise InvalidInput(f"unreadable multipart body: {e}", field="body") from None
    image = form.get("image")
    if not isinstance(image, UploadFile):
        await form.close()
        raise InvalidInput("the form needs an 'image' file part (a vessel-mask PNG)", field="image")
    return form, image


@router.post("/from-mask/preview", dependencies=[UPLOAD], response_model=CenterlinePreview,
             openapi_extra=_body({}), responses=responses(413))
async def preview_from_mask(request: Request, rt: RuntimeDep) -> CenterlinePreview:
    """Skeletonize a vessel-mask image and draw its centreline over it (nothing is stored)."""
    form, image = await _mask_form(request)
    try:
        def run() -> CenterlinePreview:
            with rt.ingest_slots, archives.workdir(rt.settings.data_dir, "phantom") as tmp:
                phantoms.save_mask_png(image.file, tmp / "mask.png")
                return CenterlinePreview(**phantoms.centerline_preview(tmp / "mask.png"))

        return await run_in_threadpool(run)
    finally:
        await form.close()


@router.post("/from-mask", dependencies=[UPLOAD], response_model=PhantomPublic, status_code=201,
             openapi_extra=_body(FROM_MASK_FIELDS), responses=responses(409, 413))
async def create_from_mask(request: Request, rt: RuntimeDep) -> PhantomPublic:
    """Register a phantom from a vessel-mask image, by skeletonization, with its outset and target."""
    form, image = await _mask_form(request)
    try:
        try:
            body = PhantomFromMask.model_validate({k: v for k, v in form.items() if k != "image"})
        except ValidationError as e:
            first = e.errors()[0]
            raise InvalidInput(f"{first['msg']}", field=".".join(str(p) for p in first["loc"])) from None

        def run() -> PhantomPublic:
            with rt.ingest_slots, archives.workdir(rt.settings.data_dir, "phantom") as tmp, rt.sessions() as db:
                phantoms.save_mask_png(image.file, tmp / "mask.png")
                row = phantoms.from_mask(db, rt.blobs, tmp / "mask.png", body.id, (body.outset_x, body.outset_y),
                                         (body.target_x, body.target_y), body.name)
                db.commit()
                return PhantomPublic.model_validate(row)

        return await run_in_threadpool(run)
    finally:
        await form.close()


@router.get("/{phantom_id}", dependencies=[READ], response_model=PhantomPublic, responses=responses(404))
def get_phantom(db: SessionDep, phantom_id: KeyPath):
    """One phantom."""
    return phantoms.get_row(db, phantom_id)


@router.get("/{phantom_id}/definition", dependencies=[READ], responses=responses(404))
def get_definition(db: SessionDep, phantom_id: KeyPath) -> dict:
    """The library's phantom JSON (centerline graph with radii, outset and target nodes)."""
    return phantoms.get_row(db, phantom_id).definition


@router.get("/{phantom_id}/targets", dependencies=[READ], response_model=list[PhantomTarget],
            responses=responses(404))
def get_targets(db: SessionDep, rt: RuntimeDep, phantom_id: KeyPath) -> list[dict]:
    """Where deliveries on the phantom may be sent: its own target, then each vessel end at least two
    bifurcations from the inlet (teleoperation's and a policy session's ``target``)."""
    return phantoms.targets(phantoms.load(db, rt.blobs, phantom_id))


@router.get("/{phantom_id}/mask.png", dependencies=[READ], response_class=Response,
            responses={200: {"content": {"image/png": {}}}, **responses(404)})
def get_mask(db: SessionDep, rt: RuntimeDep, phantom_id: KeyPath) -> Response:
    """The vessel mask as a PNG."""
    mask = phantoms.vessel_mask(rt.blobs, phantoms.get_row(db, phantom_id))
    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    return Response(buf.tobytes(), media_type="image/png")
