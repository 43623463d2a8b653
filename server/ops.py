"""Operations: ``/livez``, ``/readyz``, ``/metrics``, ``/admin/workers``."""

from __future__ import annotations

import shutil
import time

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse

from . import logs
from .auth import Caller, metrics_reader, optional_admin
from .problems import Problem, redact

router = APIRouter(tags=["operations"])
log = logs.get("ops")


@router.get("/livez", summary="The process is up")
def livez() -> dict:
    return {"status": "ok"}


@router.get("/readyz", summary="Store, disk and an OpenCL worker are ready",
            responses={503: {"description": "not ready"}})
def readyz(request: Request) -> Response:
    """``{"status": "ready"}`` or 503 ``{"status": "not ready"}`` for anyone (probes); which
    check failed, the free bytes and the devices only for an admin token (and in the log)."""
    st = request.app.state
    checks: dict[str, dict] = {}
    try:
        checks["store"] = {"ok": st.store.ping()}
    except Exception as exc:  # the store file is gone or corrupt
        checks["store"] = {"ok": False, "error": redact(str(exc))}
    free = shutil.disk_usage(st.settings.data_dir).free
    checks["disk"] = {"ok": free >= st.settings.min_free_bytes, "free_bytes": free}
    if st.executor is None:
        checks["device"] = {"ok": True, "note": "no local workers (--workers 0)"}
    else:
        recent = [w for w in st.store.workers() if time.time() - w["heartbeat"] < 10]
        devices = sorted({w["device"] for w in recent if w["device"]})
        checks["device"] = {"ok": bool(devices), "devices": devices, "workers": len(recent)}
    ok = all(c["ok"] for c in checks.values())
    if not ok:
        log.info("not ready", extra={"checks": checks})
    body: dict = {"status": "ready" if ok else "not ready"}
    if optional_admin(request):
        body["checks"] = checks
    return JSONResponse(body, status_code=200 if ok else 503)


@router.get("/metrics", summary="Prometheus metrics (an admin or metrics token)",
            response_class=Response, dependencies=[Depends(metrics_reader)])
def metrics(request: Request) -> Response:
    return Response(request.app.state.metrics.render(),
                    media_type="text/plain; version=0.0.4; charset=utf-8")


@router.get("/admin/workers", summary="Worker processes (admin)")
def workers(request: Request, who: Caller) -> dict:
    if not who.admin:
        raise Problem(403, "admin-only", "this needs an admin token")
    st = request.app.state
    return {"workers": st.store.workers(),
            "processes": [] if st.executor is None else st.executor.describe()}
