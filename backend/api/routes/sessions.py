"""Uploading and reading demonstration sessions."""

from __future__ import annotations

import json
from typing import BinaryIO

from fastapi import APIRouter, Request, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.formparsers import MultiPartException

from backend import models
from backend.api.deps import READ, UPLOAD, LimitsDep, RuntimeDep, SessionDep, TokenDep
from backend.api.params import IdPath, Limit, Offset
from backend.errors import InvalidInput, TooLarge, responses
from backend.schemas.common import ErrorBody
from backend.schemas.sessions import SessionCreate, SessionPublic
from backend.services import archives, interchange, people, uploads

router = APIRouter(prefix="/sessions", tags=["sessions"])
imports_router = APIRouter(prefix="/imports", tags=["sessions"])
"""``POST /imports``: a session from another format (not under ``/sessions/``, where ``{session_id}`` is)."""

UPLOAD_BODY = {
    "requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["metadata"],
        "properties": {
            "metadata": {"type": "string", "description": "SessionCreate as JSON",
                         "example": json.dumps(SessionCreate.model_config["json_schema_extra"]["examples"][0])},
            "files": {"type": "array", "items": {"type": "string", "format": "binary"},
                      "description": "the session's episode .npz files (library format)"},
            "archive": {"type": "string", "format": "binary",
                        "description": "alternatively one .zip holding the .npz files"},
        }}}}}}


def _public(s: models.DemoSession, created: bool) -> SessionPublic:
    return SessionPublic(id=s.id, kind=s.kind, content_hash=s.content_hash, operator=s.operator,
                         phantom_id=s.phantom_id, date=s.date, robot=s.robot, device=s.device, notes=s.notes,
                         episode_ids=[e.id for e in s.episodes], created=created, uploaded_by=s.uploaded_by)


def _metadata(raw: object, required: bool) -> SessionCreate:
    if raw is None and not required:
        return SessionCreate()
    if not isinstance(raw, str):
        raise InvalidInput("the form needs a 'metadata' field with the session's JSON" if required else
                           "'metadata' must be a text field", field="metadata")
    try:
        return SessionCreate.model_validate_json(raw) if raw or required else SessionCreate()
    except ValidationError as e:
        first = e.errors()[0]
        raise InvalidInput(f"metadata: {first['msg']}",
                           field="metadata." + ".".join(str(p) for p in first["loc"])) from None


async def _form(request: Request, max_files: int) -> FormData:
    """The multipart form; its file parts stay in their spooled files (nothing read into memory here)."""
    try:
        return await request.form(max_files=max_files, max_fields=10)
    except MultiPartException as e:
        raise InvalidInput(f"unreadable multipart body: {e}", field="body") from None


def _file_parts(form: FormData, limits: uploads.Limits) -> list[tuple[str, str, BinaryIO]]:
    """(key, name, spooled file) of each ``files`` and ``archive`` part, sizes bounded from the form."""
    parts = []
    for key in ("files", "archive"):
        for item in form.getlist(key):
            if not isinstance(item, UploadFile):
                raise InvalidInput(f"'{key}' must be a file part", field=key)
            if item.size is not None and item.size > limits.max_total_bytes:
                raise TooLarge(f"{item.size} bytes, more than {limits.max_total_bytes}", file=item.filename)
            parts.append((key, item.filename or f"{key}{len(parts)}", item.file))
    return parts


@router.post("", dependencies=[UPLOAD], response_model=SessionPublic, status_code=201, openapi_extra=UPLOAD_BODY,
             responses={200: {"model": SessionPublic, "description": "already stored (same content)"},
                        409: {"model": ErrorBody}, 413: {"model": ErrorBody}, 422: {"model": ErrorBody}})
async def upload_session(request: Request, response: Response, rt: RuntimeDep, limits: LimitsDep,
                         token: TokenDep) -> SessionPublic:
    """Upload a session: metadata plus its episode files; all of it is stored, or nothing (who uploads is
    recorded: the person, else the token's name)."""
    by = people.who(token)
    form = await _form(request, limits.max_files + 1)
    try:
        meta = _metadata(form.get("metadata"), required=True)
        parts = _file_parts(form, limits)

        def ingest() -> SessionPublic:
            # one at a time (robot control first); unpacking, parsing and the database work all run here,
            # in a worker thread, the episode files spooled to <data>/tmp one by one
            with rt.ingest_slots, archives.workdir(rt.settings.data_dir, "upload") as tmp, rt.sessions() as db:
                files = uploads.spool(parts, tmp, limits)
                session, created = uploads.ingest_session(db, rt.blobs, rt.journal, meta, files, limits, by=by)
                return _public(session, created)

        out = await run_in_threadpool(ingest)
    finally:
        await form.close()
    if not out.created:
        response.status_code = 200
    return out


IMPORT_BODY = {
    "requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["format", "archive"],
        "properties": {
            "metadata": {"type": "string", "description": "SessionCreate as JSON (optional: operator and "
                                                          "phantom default to the episodes')"},
            "format": {"type": "string", "enum": list(interchange.IMPORT_FORMATS)},
            "mapping": {"type": "string", "description": "optional JSON: what is what in a dataset casog did not "
                                                         "write (docs/interchange.md), at most 64 KiB"},
            "archive": {"type": "string", "format": "binary",
                        "description": "one .zip of the LeRobotDataset v3 or Minari dataset folder"},
        }}}}}}


@imports_router.post("", dependencies=[UPLOAD], response_model=SessionPublic, status_code=201,
             openapi_extra=IMPORT_BODY,
             responses={200: {"model": SessionPublic, "description": "already stored (same content)"},
                        **responses(409, 413, 501)})
async def import_session(request: Request, response: Response, rt: RuntimeDep, limits: LimitsDep,
                         token: TokenDep) -> SessionPublic:
    """Import a LeRobot or Minari dataset (zipped) as one session; all of it is stored, or nothing (who
    imports is recorded as the session's uploader)."""
    by = people.who(token)
    form = await _form(request, 1)
    try:
        meta = _metadata(form.get("metadata"), required=False)
        fmt, item = form.get("format"), form.get("archive")
        if fmt not in interchange.IMPORT_FORMATS:
            raise InvalidInput(f"'format' must be one of {', '.join(interchange.IMPORT_FORMATS)}", field="format")
        if not isinstance(item, UploadFile):
            raise InvalidInput("the form needs an 'archive' file part (a .zip of the dataset folder)",
                               field="archive")
        if item.size is not None and item.size > limits.max_total_bytes:
            raise TooLarge(f"{item.size} bytes, more than {limits.max_total_bytes}", field="archive")
        mapping = form.get("mapping")
        if mapping is not None and not isinstance(mapping, str):
            raise InvalidInput("'mapping' must be a text field (the mapping's JSON)", field="mapping")
        if mapping is not None and len(mapping) > interchange.MAX_MAPPING_BYTES:
            raise TooLarge(f"the mapping is more than {interchange.MAX_MAPPING_BYTES} bytes", field="mapping")

        def ingest() -> SessionPublic:
            # unpacked to <data>/tmp, read and stored in a worker thread, one import or upload at a time
            with rt.ingest_slots, rt.sessions() as db:
                session, created = interchange.import_session(db, rt.blobs, rt.journal, meta, fmt, item.file,
                                                              limits, rt.settings.data_dir, mapping, by=by)
                return _public(session, created)

        out = await run_in_threadpool(ingest)
    finally:
        await form.close()
    if not out.created:
        response.status_code = 200
    return out


@router.get("", dependencies=[READ], response_model=list[SessionPublic])
def list_sessions(db: SessionDep, limit: Limit = 100, offset: Offset = 0) -> list[SessionPublic]:
    """Sessions, newest last."""
    return [_public(s, False) for s in uploads.list_sessions(db, limit, offset)]


@router.get("/{session_id}", dependencies=[READ], response_model=SessionPublic, responses=responses(404))
def get_session(db: SessionDep, session_id: IdPath) -> SessionPublic:
    """One session with its episode ids."""
    return _public(uploads.get_session(db, session_id), False)
