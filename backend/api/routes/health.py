"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from backend.api.deps import RuntimeDep
from backend.errors import EVERY_ROUTE, responses
from backend.schemas.health import Health

router = APIRouter(tags=["health"], responses=responses(*EVERY_ROUTE))


@router.get("/healthz", response_model=Health)
def healthz() -> Health:
    """The process is alive."""
    return Health(status="ok")


@router.get("/readyz", response_model=Health, responses={503: {"model": Health, "description": "a check failed"}})
def readyz(rt: RuntimeDep):
    """Database reachable, queue reachable, and the deployed policy loaded when one is deployed."""
    checks: dict[str, str] = {}
    try:
        with rt.sessions() as db:
            db.execute(text("SELECT 1"))
            loaded = rt.policy.sync(db, force=True)
            from backend.services import registry

            dep = registry.current_deployment(db)
        checks["database"] = "ok"
        if dep is None:
            checks["policy"] = "none deployed"
        elif loaded is not None and loaded.deployment_id == dep.id:
            checks["policy"] = f"serving {loaded.label}"
        elif loaded is not None:
            checks["policy"] = f"serving {loaded.label}; deployment {dep.id} failed to load"
        else:
            checks["policy"] = f"error: deployment {dep.id} (model {dep.model_id}) not loaded"
    except Exception as e:
        checks.setdefault("database", f"error: {type(e).__name__}: {e}")
    try:
        rt.queue.ping()
        checks["queue"] = f"ok ({rt.queue.kind})"
    except Exception as e:
        checks["queue"] = f"error: {type(e).__name__}: {e}"
    ok = all(not v.startswith("error") for v in checks.values())
    return JSONResponse(Health(status="ok" if ok else "unavailable", checks=checks).model_dump(),
                        status_code=200 if ok else 503)
