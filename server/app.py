"""The FastAPI application: routers, problem+json errors, request ids, lifespan (store, workers,
reapers)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sqlite3
import time
from pathlib import Path
from typing import Literal

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from cpi_cl import __version__

from . import jobs, live, logs, ops, routes_datasets, tus
from .config import Settings
from .executor import LocalPoolExecutor
from .guard import Guard
from .metrics import Metrics
from .problems import MEDIA_TYPE, PROBLEM_SCHEMA, Problem, hide_path
from .store import Store, disk_full

log = logs.get("http")
STATIC = Path(__file__).resolve().parent / "static"


def _problem_handlers(app: FastAPI) -> None:
    def extra(request: Request) -> dict[str, str]:
        h = {"X-Request-ID": getattr(request.state, "request_id", "")}
        if request.url.path.startswith("/uploads"):
            h["Tus-Resumable"] = tus.TUS_VERSION
        return h

    @app.exception_handler(Problem)
    async def on_problem(request: Request, exc: Problem):
        return exc.response(request.url.path, extra(request))

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError):
        errors = exc.errors()
        if any(e.get("type") == "json_invalid" for e in errors):
            p = Problem(400, "malformed-json", "the request body is not valid JSON")
        else:
            where = "; ".join(f"{'.'.join(str(x) for x in e.get('loc', ()))}: {e.get('msg')}"
                              for e in errors[:10])
            p = Problem(422, "invalid-parameter", f"invalid request: {where}",
                        errors=[{"loc": [str(x) for x in e.get("loc", ())], "msg": e.get("msg"),
                                 "type": e.get("type")} for e in errors[:50]])
        return p.response(request.url.path, extra(request))

    @app.exception_handler(StarletteHTTPException)
    async def on_http(request: Request, exc: StarletteHTTPException):
        kind = {404: "not-found", 405: "method-not-allowed"}.get(exc.status_code, "http-error")
        p = Problem(exc.status_code, kind, str(exc.detail), headers=dict(exc.headers or {}))
        return p.response(request.url.path, extra(request))

    @app.exception_handler(Exception)
    async def on_error(request: Request, exc: Exception):
        log.exception("unhandled error", extra={"request_id": request.state.request_id})
        p = Problem(500, "internal-error", "internal error; see the server log for the "
                    f"request id {getattr(request.state, 'request_id', '')}")
        return p.response(request.url.path, extra(request))

    async def on_storage_error(request: Request, exc: Exception):
        """A full disk (an OSError ENOSPC/EDQUOT/EFBIG, SQLite's "database or disk is full") is
        507 Insufficient Storage, never 500; any other OSError or SQLite error is internal."""
        if not disk_full(exc):
            return await on_error(request, exc)
        log.warning("disk full", extra={"request_id": getattr(request.state, "request_id", ""),
                                        "path": request.url.path, "error": str(exc)})
        p = Problem(507, "insufficient-storage", "the server's disk is full; retry later",
                    headers={"Retry-After": "60"})
        return p.response(request.url.path, extra(request))

    app.add_exception_handler(OSError, on_storage_error)
    app.add_exception_handler(sqlite3.DatabaseError, on_storage_error)


class Service(FastAPI):
    """The FastAPI application with :class:`cpi_cl.server.guard.Guard` outermost, so that its limits
    and headers cover every answer, Starlette's own 500 included."""

    guard: Guard

    async def __call__(self, scope, receive, send) -> None:
        await self.guard(scope, receive, send)

    async def _inner(self, scope, receive, send) -> None:
        await super().__call__(scope, receive, send)


def _event_waiters(app: FastAPI) -> int:
    """Event streams waiting on a change of one of the live acquisitions now."""
    manager = getattr(app.state, "live", None)
    if manager is None:
        return 0
    return sum(acq.changes.waiting for acq in list(manager.acqs.values()))


def _sweep_trash(app: FastAPI) -> None:
    """Start-up recovery of ``data_dir/jobs``: settle the trash that job dismissals cut short
    by a crash left (:meth:`cpi_cl.server.store.Store.sweep_trash`)."""
    swept = app.state.store.sweep_trash(app.state.settings.data_dir / "jobs")
    if any(swept.values()):
        log.info("dismissed jobs' trash swept", extra=swept)


def create_app(settings: Settings) -> FastAPI:
    """The service for ``settings``; the store opens and the workers start in the lifespan."""
    settings.prepare()
    hide_path(settings.data_dir, "<data-dir>")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        logs.setup()
        await anyio.to_thread.run_sync(tus.recover, app)
        await anyio.to_thread.run_sync(_sweep_trash, app)
        await anyio.to_thread.run_sync(live.start, app)
        if settings.workers != 0:
            app.state.executor = LocalPoolExecutor(settings)
            app.state.executor.start()
        reaper = asyncio.create_task(_reap(app))
        log.info("serving", extra={"data_dir": str(settings.data_dir), "auth": not settings.no_auth,
                                   "workers": getattr(app.state.executor, "count", 0)})
        try:
            yield
        finally:
            reaper.cancel()
            await anyio.to_thread.run_sync(live.stop, app)
            if app.state.executor is not None:
                await anyio.to_thread.run_sync(app.state.executor.stop)

    app = Service(
        title="cpi-cl service",
        version=__version__,
        summary="Refocus correlation plenoptic imaging data into 3D volumes (OGC API - Processes)",
        lifespan=lifespan,
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.store = Store(settings.db_path)
    app.state.metrics = Metrics(app.state.store, waiters=lambda: _event_waiters(app))
    app.state.hashers = {}
    app.state.upload_locks = {}
    app.state.executor = None
    app.guard = live.LiveGuard(app._inner, settings, on_answer=lambda method, status:
                      app.state.metrics.requests.labels(method, str(status)).inc())
    _problem_handlers(app)

    @app.middleware("http")
    async def request_log(request: Request, call_next):
        t0 = time.perf_counter()
        response = await call_next(request)  # the guard set request.state.request_id
        app.state.metrics.requests.labels(request.method, str(response.status_code)).inc()
        quiet = request.url.path in ("/livez", "/readyz", "/metrics")
        log.log(logging.DEBUG if quiet else logging.INFO, "request", extra={
            "request_id": request.state.request_id, "method": request.method,
            "path": request.url.path, "status": response.status_code,
            "user": getattr(request.state, "user", None),
            "ms": round(1000 * (time.perf_counter() - t0), 2)})
        return response

    for r in (ops.router, tus.router, routes_datasets.router, jobs.router, live.router):
        app.include_router(r)

    @app.get("/", tags=["processes"], summary="Landing page (JSON; the web page for ?f=html "
             "or a browser's Accept)")
    def index(request: Request, f: Literal["json", "html"] | None = None):
        """The OGC landing page, JSON unless the client asks for HTML: ``?f=html``, or an
        ``Accept`` that prefers text/html to JSON (a browser's); ``?f=json`` always JSON."""
        if f == "html" or (f is None and _prefers_html(request.headers.get("accept", ""))):
            return FileResponse(STATIC / "index.html", media_type="text/html")
        return JSONResponse(jobs.landing(request))

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    _document_problems(app)
    return app


def _media_ranges(accept: str) -> list[tuple[str, float]]:
    """``(type/subtype, q)`` of an ``Accept`` header (RFC 9110 section 12.5.1); a malformed q
    counts as 0."""
    ranges = []
    for part in accept.split(","):
        kind, *params = (p.strip() for p in part.split(";"))
        q = 1.0
        for param in params:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = min(max(float(value), 0.0), 1.0)
                except ValueError:
                    q = 0.0
        if kind:
            ranges.append((kind.lower(), q))
    return ranges


def _prefers_html(accept: str) -> bool:
    """True when ``accept`` rates text/html above JSON: named explicitly, with a higher q than
    the best range that matches application/json (``*/*`` alone asks for neither)."""
    ranges = _media_ranges(accept)
    html = max((q for t, q in ranges if t == "text/html"), default=0.0)
    json_q = max((q for t, q in ranges if t in ("application/json", "application/*", "*/*")),
                 default=0.0)
    return html > 0 and html >= json_q and not any(
        t == "application/json" and q >= html for t, q in ranges)


async def _reap(app: FastAPI) -> None:
    """Requeue expired leases every second; expire stale uploads every minute."""
    store = app.state.store
    last_uploads = 0.0
    while True:
        await asyncio.sleep(1.0)
        try:
            for job_id, status in await anyio.to_thread.run_sync(store.requeue_expired_if_any):
                log.warning("lease expired", extra={"job_id": job_id, "now": status})
            if time.time() - last_uploads > 60:
                last_uploads = time.time()
                for up in await anyio.to_thread.run_sync(store.expired_uploads, time.time()):
                    tus.expire(app, up)
                    log.info("upload expired", extra={"upload": up["id"]})
        except Exception:
            log.exception("reaper failed")


def _document_problems(app: FastAPI) -> None:
    """Declare problem+json 4xx answers on every operation of the OpenAPI document."""
    original = app.openapi

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        schema = original()
        schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = PROBLEM_SCHEMA
        ref = {"content": {MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
        for path in schema.get("paths", {}).values():
            for op in path.values():
                responses = op.setdefault("responses", {})
                responses.pop("422", None)
                responses["4XX"] = {"description": "problem details (RFC 9457)", **ref}
        schema["components"]["securitySchemes"] = {"bearer": {"type": "http",
                                                              "scheme": "bearer"}}
        schema["security"] = [{"bearer": []}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
