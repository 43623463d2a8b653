"""OGC API - Processes: ``/processes``, execution, ``/jobs``, status, results, dismissal."""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import threading
from collections import OrderedDict
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import urlencode

import numpy as np
from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import FileResponse, JSONResponse

from cpi_cl.errors import DatasetError
from cpi_cl.files.dataset_files import header_dataset, info_setup
from cpi_cl.model.optics import plan_to_json
from cpi_cl.request.requests import PROCESS_REQUESTS, InputError
from cpi_cl.volumes.checks import StackError
from cpi_cl.volumes.formats import SERVICE_FORMATS
from cpi_cl.volumes.read import read_stack
from cpi_cl.volumes.results import FORMATS, available_formats, derive, derived_meta
from cpi_cl.volumes.sections import (
    COLORMAPS,
    FRAME_SIZE,
    MAX_FRAME,
    MAX_SIDE,
    Axis,
    StackView,
    ViewError,
    colour,
)

from . import logs
from .artifacts import digest_header
from .auth import Caller, Principal
from .problems import Problem, not_found
from .processes import (
    PROCESSES,
    ReconstructRequest,
    RefocusRequest,
    describe,
    process_available,
)
from .store import JOB_STATUSES, QuotaExceeded, new_id
from .times import rfc3339
from .urls import base_url

router = APIRouter()
log = logs.get("jobs")
Status = Literal["accepted", "running", "successful", "failed", "dismissed"]
FormatName = Literal[SERVICE_FORMATS]
REL = "http://www.opengis.net/def/rel/ogc/1.0/"


def iso(t: float | None) -> str | None:
    """``t`` as RFC 3339, or None when unknown."""
    return None if t is None else rfc3339(t)


def link(href: str, rel: str, type_: str = "application/json", **extra) -> dict:
    """An OGC link object (``href``, ``rel``, ``type``; ``title``, ``length``... as given)."""
    return {"href": href, "rel": rel, "type": type_, **extra}


def status_info(job: dict, base: str, manifest: dict | None = None) -> dict:
    """The OGC statusInfo of a job (plus ``reason`` for failures and cancellations, ``planes``
    for progress, and for a successful job's own document the ``manifest``: every format,
    extra image and the stack's metadata, which the results document does not hold).

    ``started`` and ``finished`` are left out until known: statusInfo declares them date-time
    strings, and a null is not one."""
    href = f"{base}/jobs/{job['id']}"
    links = [link(href, "self", title="status")]
    if job["status"] == "successful":
        links.append(link(f"{href}/results", REL + "results", title="results"))
    info = {
        "jobID": job["id"],
        "processID": job["process"],
        "type": "process",
        "status": job["status"],
        "message": job["message"] or job["status"],
        **{k: iso(job[k]) for k in ("created", "started", "finished", "updated")
           if job[k] is not None},
        "progress": int(job["progress"]),
        "attempt": int(job["attempt"]),
        "links": links,
    }
    if job["reason"]:
        info["reason"] = job["reason"]
    if job["planes_total"]:
        info["planes"] = {"done": int(job["planes_done"]), "total": int(job["planes_total"])}
    if manifest is not None:
        info["manifest"] = _manifest_doc(manifest, f"{href}/results")
    return info


def _file_link(manifest: dict, base: str, name: str, **extra) -> dict:
    """The link to the result file ``name``; ``length`` in bytes, ``sha256`` its digest (both
    left out for a derived file not written yet: it is written on its first download)."""
    meta = manifest["files"][name]
    known = {"length": meta["bytes"], "sha256": meta["sha256"]} if "sha256" in meta else {}
    return link(f"{base}/{name}", "enclosure", meta["type"], **known, **extra)


def _results_dir(request: Request, job_id: str) -> Path:
    return request.app.state.settings.data_dir / "jobs" / job_id / "results"


def _with_derived(request: Request, job_id: str, manifest: dict) -> dict:
    """The job's manifest with its derived files in ``files``: size and digest of those
    written (:func:`cpi_cl.volumes.results.derived_meta`), the media type alone of the others."""
    folder = _results_dir(request, job_id)
    files = dict(manifest["files"])
    for name, entry in manifest.get("derived", {}).items():
        files[name] = derived_meta(folder, name) or {"type": entry["type"]}
    return {**manifest, "files": files}


def _manifest_doc(manifest: dict, base: str) -> dict:
    """What a successful job wrote beyond its declared outputs (job document, ``manifest``)."""
    return {
        "formats": {fmt: _file_link(manifest, base, FORMATS[fmt][0])
                    for fmt in manifest["formats"]},
        "skipped_formats": manifest.get("skipped_formats", {}),
        "extras": {n: _file_link(manifest, base, n)
                   for n in ("mip.png", "contact_sheet.png", "all_in_focus.png", "depth.tif",
                             "xz.png") if n in manifest["files"]},
        "planes": manifest["planes"],
        "meta": manifest["meta"],
        **{k: manifest[k] for k in ("compute_seconds", "refocus_seconds") if k in manifest},
    }


# --- landing and conformance -------------------------------------------------------------------
#: no ``oas30``: FastAPI serves OpenAPI 3.1, for which Part 1 (1.0) has no conformance class
CONFORMANCE = [
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/ogc-process-description",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/json",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/job-list",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/dismiss",
]


def openapi_media_type(request: Request) -> str:
    """The media type of the OpenAPI document as served (its ``openapi`` major.minor)."""
    version = request.app.openapi()["openapi"]
    return "application/vnd.oai.openapi+json;version=" + ".".join(version.split(".")[:2])


def landing(request: Request) -> dict:
    """The OGC landing page (``GET /``, JSON), with ``auth``: ``"bearer"`` when requests need a
    token, ``"none"`` when the server runs ``--no-auth`` (the web pages then sign in by
    themselves)."""
    base = base_url(request)
    return {"title": "cpi-cl service",
            "description": "Refocus correlation plenoptic imaging data into 3D volumes",
            "auth": "none" if request.app.state.settings.no_auth else "bearer",
            "links": [
                link(f"{base}/", "self", title="this document"),
                link(f"{base}/?f=html", "alternate", "text/html", title="the web page"),
                link(f"{base}/api", "service-desc", openapi_media_type(request),
                     title="the OpenAPI document"),
                link(f"{base}/docs", "service-doc", "text/html", title="API documentation"),
                link(f"{base}/conformance", REL + "conformance", title="conformance classes"),
                link(f"{base}/processes", REL + "processes", title="processes"),
                link(f"{base}/jobs", REL + "job-list", title="your jobs"),
            ]}


@router.get("/api", tags=["processes"], summary="The OpenAPI document (service-desc)",
            response_class=JSONResponse)
def openapi_document(request: Request) -> Response:
    return JSONResponse(request.app.openapi(), media_type=openapi_media_type(request))


@router.get("/conformance", tags=["processes"], summary="Conformance classes")
def conformance() -> dict:
    return {"conformsTo": CONFORMANCE}


# --- processes ---------------------------------------------------------------------------------
@router.get("/processes", tags=["processes"], summary="List the processes")
def list_processes(request: Request) -> dict:
    base = base_url(request)
    return {"processes": [describe(p, base, summary=True) for p in PROCESSES],
            "links": [link(f"{base}/processes", "self")]}


@router.get("/processes/{process_id}", tags=["processes"], summary="Describe a process")
def get_process(process_id: str, request: Request) -> dict:
    if process_id not in PROCESSES:
        raise not_found("process", process_id)
    return describe(process_id, base_url(request))


def refuse_unsupported(body: RefocusRequest | ReconstructRequest) -> None:
    """``response: raw`` and a ``subscriber`` (Part 1's callback class) are refused with 501,
    the standard's answer for functionality a server does not support: the results are several
    files (the document links them), and the service calls no URL a client names."""
    if body.response == "raw":
        raise Problem(501, "raw-response-not-supported",
                      'response "raw" is not supported: a job has several outputs; ask for '
                      '"document" (the default) and follow its links')
    if body.subscriber is not None:
        raise Problem(501, "callback-not-supported",
                      "subscriber callbacks are not supported; poll the job's status "
                      "(GET /jobs/{jobID})")


def _submit(request: Request, who: Principal, pid: str, body: RefocusRequest | ReconstructRequest,
            idempotency_key: str | None) -> Response:
    store, s = request.app.state.store, request.app.state.settings
    refuse_unsupported(body)
    inputs = body.inputs.model_dump()
    if idempotency_key is not None and not (0 < len(idempotency_key) <= 255):
        raise Problem(400, "invalid-header", "Idempotency-Key must be 1-255 characters")
    ds = store.dataset(inputs["dataset"])
    if not who.owns(ds):
        raise not_found("dataset", inputs["dataset"])
    want = PROCESSES[pid]["kind"]
    if ds["info"]["kind"] != want:
        raise Problem(400, "wrong-dataset-kind",
                      f"process {pid} needs a {want} dataset; {ds['id']} holds "
                      f"{ds['info']['kind']}")
    if not process_available(pid):
        raise Problem(501, "process-unavailable",
                      "reconstruct needs the frame-correlation module (cpi_cl.correlation), which "
                      "this server does not have yet")
    try:
        # the one request and the one plan of this job: planned here against the dataset's
        # header (every plane must have a grid), stored with the job, read by the executors
        # inputs that give no setup and no flip take the dataset's recorded setup (the
        # plan's meta says which: setup_source)
        request_obj = PROCESS_REQUESTS[pid].from_json(body.inputs, info_setup(ds["info"]))
        geometry = header_dataset(ds["info"]) if ds["info"]["kind"] == "gamma" else True
        plan = request_obj.to_plan(geometry)
    except InputError as exc:
        raise Problem(400, exc.kind, str(exc)) from exc
    except DatasetError as exc:  # a setup recorded by older code that this one refuses
        raise Problem(422, "invalid-dataset", str(exc)) from exc
    request_hash = hashlib.sha256(json.dumps([pid, inputs], sort_keys=True).encode()).hexdigest()
    job = {"id": new_id(), "user": who.user, "process": pid, "dataset": ds["id"],
           "inputs": json.dumps(inputs), "max_attempts": s.max_attempts,
           "idem_key": idempotency_key, "request_hash": request_hash,
           "planes_total": len(plan.planes), "plan": plan_to_json(plan)}
    try:
        row, created = store.create_job(job, s.max_active_jobs)
    except QuotaExceeded as exc:
        raise Problem(429, "too-many-jobs",
                      f"{exc.active} of your jobs are accepted or running (limit "
                      f"{s.max_active_jobs}); wait for some to finish",
                      headers={"Retry-After": "5"}) from exc
    if not created and row["request_hash"] != request_hash:
        raise Problem(422, "idempotency-key-reused",
                      "this Idempotency-Key was used for a different request")
    base = base_url(request)
    if created:
        log.info("job accepted", extra={"job_id": row["id"], "user": who.user, "process_id": pid,
                                        "planes": len(plan.planes)})
    return JSONResponse(status_info(row, base), status_code=201 if created else 200,
                        headers={"Location": f"{base}/jobs/{row['id']}"})


_EXEC_RESPONSES = {201: {"description": "job accepted; Location names it"},
                   200: {"description": "the job of an earlier request with this Idempotency-Key"}}


@router.post("/processes/refocus/execution", tags=["processes"], status_code=201,
             summary="Submit a refocus job (asynchronous)", responses=_EXEC_RESPONSES)
def execute_refocus(body: RefocusRequest, request: Request,
                    who: Caller,
                    idempotency_key: Annotated[str | None, Header()] = None) -> Response:
    return _submit(request, who, "refocus", body, idempotency_key)


@router.post("/processes/reconstruct/execution", tags=["processes"], status_code=201,
             summary="Submit a reconstruct job (asynchronous)", responses=_EXEC_RESPONSES)
def execute_reconstruct(body: ReconstructRequest, request: Request,
                        who: Caller,
                        idempotency_key: Annotated[str | None, Header()] = None) -> Response:
    return _submit(request, who, "reconstruct", body, idempotency_key)


@router.post("/processes/{process_id}/execution", tags=["processes"], include_in_schema=False)
def execute_unknown(process_id: str) -> Response:
    raise not_found("process", process_id)


# --- jobs --------------------------------------------------------------------------------------
@router.get("/jobs", tags=["jobs"], summary="List your jobs")
def list_jobs(request: Request, who: Caller,
              status: Annotated[list[Status] | None, Query()] = None,
              processID: Annotated[list[str] | None, Query()] = None,  # noqa: N803 (OGC name)
              limit: Annotated[int, Query(ge=1, le=1000)] = 100,
              offset: Annotated[int, Query(ge=0, le=10**9,
                                           description="jobs to skip (follow next/prev)")] = 0,
              ) -> dict:
    """Newest first, ``limit`` a page; ``next`` and ``prev`` links keep the filters."""
    rows = request.app.state.store.jobs(None if who.admin else who.user, status, processID,
                                        limit + 1, offset)
    base = base_url(request)

    def page(at: int) -> str:
        query = [("status", v) for v in status or ()] + \
                [("processID", v) for v in processID or ()] + [("limit", limit), ("offset", at)]
        return f"{base}/jobs?{urlencode(query)}"

    links = [link(page(offset), "self")]
    if len(rows) > limit:
        links.append(link(page(offset + limit), "next"))
    if offset > 0:
        links.append(link(page(max(offset - limit, 0)), "prev"))
    return {"jobs": [status_info(r, base) for r in rows[:limit]], "links": links}


def _job(request: Request, who: Principal, job_id: str) -> dict:
    job = request.app.state.store.job(job_id)
    if not who.owns(job):
        raise not_found("job", job_id)
    return job


@router.get("/jobs/{job_id}", tags=["jobs"], summary="Status of a job")
def get_job(job_id: str, request: Request, who: Caller) -> dict:
    """statusInfo; a successful job's also has its ``manifest`` (formats, extras, metadata)."""
    job = _job(request, who, job_id)
    manifest = (_with_derived(request, job_id, json.loads(job["results"]))
                if job["status"] == "successful" else None)
    return status_info(job, base_url(request), manifest)


@router.get("/jobs/{job_id}/events", tags=["jobs"], summary="The job's history")
def job_events(job_id: str, request: Request, who: Caller) -> dict:
    _job(request, who, job_id)
    events = request.app.state.store.events(job_id)
    return {"events": [{**e, "ts": iso(e["ts"])} for e in events]}


@router.delete("/jobs/{job_id}", tags=["jobs"],
               summary="Cancel a job (between planes) or remove a finished one")
def dismiss_job(job_id: str, request: Request, who: Caller) -> dict:
    _job(request, who, job_id)
    # the folder is renamed to a trash name under the store's lock, deleted after the commit
    job = request.app.state.store.dismiss(
        job_id, request.app.state.settings.data_dir / "jobs" / job_id)
    log.info("job dismissed", extra={"job_id": job_id, "user": who.user})
    return status_info(job, base_url(request))


def _results_of(request: Request, who: Principal, job_id: str) -> tuple[dict, dict]:
    job = _job(request, who, job_id)
    if job["status"] == "dismissed":
        raise Problem(410, "job-dismissed", f"job {job_id} was dismissed; its results are gone")
    if job["status"] == "failed":
        raise Problem(404, "result-not-ready", f"job {job_id} failed ({job['reason']}): "
                      f"{job['message']}", ogc=True, reason=job["reason"])
    if job["status"] != "successful":
        raise Problem(404, "result-not-ready",
                      f"job {job_id} is {job['status']} ({job['progress']}%)", ogc=True)
    return job, _with_derived(request, job_id, json.loads(job["results"]))


@router.api_route("/jobs/{job_id}/results", methods=["GET", "HEAD"], tags=["jobs"],
                  summary="Results of a job (links), or one format with ?f=")
def get_results(job_id: str, request: Request, who: Caller,
                f: FormatName | None = None) -> Response:
    job, manifest = _results_of(request, who, job_id)
    if f is not None:
        name = FORMATS[f][0]
        if name not in manifest["files"]:
            why = manifest.get("skipped_formats", {}).get(f)
            raise Problem(404, "format-not-available",
                          f"format {f} is not available for this job: "
                          + (why or "no writer on this server")
                          + f" (have {', '.join(manifest['formats'])})")
        return _file(request, job_id, name, _written(request, job_id, manifest, name))
    base = f"{base_url(request)}/jobs/{job_id}/results"
    # the declared outputs only (results.yaml); the other formats, extra images and metadata
    # are in the job's document (``manifest``)
    main = "stack.exr" if "stack.exr" in manifest["files"] else "stack.npz"
    doc = {"stack": _file_link(manifest, base, main),
           "previews": [_file_link(manifest, base, p["name"], z=p["z"])
                        for p in manifest["previews"]]}
    if manifest["depth"] is not None:
        doc["depth"] = _file_link(manifest, base, manifest["depth"])
    return JSONResponse(doc)


@router.api_route("/jobs/{job_id}/results/{name}", methods=["GET", "HEAD"], tags=["jobs"],
                  summary="Download one result file (ETag, Repr-Digest, Range)")
def get_result_file(job_id: str, name: str, request: Request,
                    who: Caller) -> Response:
    _job_row, manifest = _results_of(request, who, job_id)
    meta = manifest["files"].get(name)
    if meta is None:
        known = ", ".join(FORMATS[f][0] for f in available_formats())
        raise Problem(404, "no-such-result", f"job {job_id} has no result {name!r} ({known}, "
                      "preview-NNNN.png, depth.png)")
    return _file(request, job_id, name, _written(request, job_id, manifest, name))


def _written(request: Request, job_id: str, manifest: dict, name: str) -> dict:
    """The file's size, digest and type; a derived file not written yet is written now from
    the job's stack (:func:`cpi_cl.volumes.results.derive`; the endpoint runs in a worker thread,
    and
    concurrent requests for it wait for the one that writes it). A full disk is a 507 (the
    app's handler); a job dismissed meanwhile, a 410."""
    meta = manifest["files"][name]
    if "sha256" in meta:
        return meta
    try:
        return derive(_results_dir(request, job_id), manifest, name)
    except StackError as exc:  # a writer refusing this stack (write_results checks first)
        raise Problem(404, "format-not-available",
                      f"{name} is not available for this job: {exc}") from exc
    except FileNotFoundError as exc:
        if not _results_dir(request, job_id).is_dir():
            raise Problem(410, "job-dismissed",
                          f"the results of job {job_id} are gone") from exc
        raise


def _file(request: Request, job_id: str, name: str, meta: dict) -> Response:
    path = request.app.state.settings.data_dir / "jobs" / job_id / "results" / name
    if not path.is_file():
        raise Problem(410, "job-dismissed", f"the results of job {job_id} are gone")
    etag = f'"{meta["sha256"]}"'
    headers = {"ETag": etag, "Repr-Digest": digest_header(meta["sha256"]),
               "Cache-Control": "private, max-age=0, must-revalidate"}
    inm = request.headers.get("if-none-match")
    if inm is not None and (inm.strip() == "*" or etag in [t.strip().removeprefix("W/")
                                                          for t in inm.split(",")]):
        return Response(status_code=304, headers=headers)
    rng = request.headers.get("range")
    if rng is not None:
        _check_range(rng, meta["bytes"])
    return FileResponse(path, media_type=meta["type"], headers=headers,
                        filename=None if name.endswith(".png") else name)


#: ``first-last`` of a byte range: ASCII digits only (``str.isdigit`` also takes '²', which
#: ``int`` refuses), at most 19 of them (``int`` refuses more than 4300)
_BYTE_RANGE = re.compile(r"([0-9]{0,19})-([0-9]{0,19})")


def _check_range(value: str, size: int) -> None:
    """Refuse an unsatisfiable or malformed single range with a problem body (RFC 9110 section
    15.5.17); other units and multiple ranges are left to the file response."""
    unit, _, spec = value.partition("=")
    if unit.strip() != "bytes" or "," in spec:
        return
    m = _BYTE_RANGE.fullmatch(spec.strip())
    first, last = (m[1], m[2]) if m else ("", "")
    if m and (first and int(first) >= size or (not first and last and int(last) == 0)):
        raise Problem(416, "range-not-satisfiable", f"range {value!r} is outside the "
                      f"{size}-byte file", headers={"Content-Range": f"bytes */{size}"})
    if not m or not (first or last) or (first and last and int(last) < int(first)):
        raise Problem(416, "range-not-satisfiable", f"malformed range {value!r}",
                      headers={"Content-Range": f"bytes */{size}"})


# --- the viewer: one plane, one section, one projection or one value per request ------------
class _ViewCache:
    """The :class:`~cpi_cl.volumes.sections.StackView` of the stacks viewed last, kept while
    they hold at most ``max_bytes`` of pixels together (a larger one is read for each request),
    keyed by the stack file's path, mtime and size. One reader per file at a time: concurrent
    requests for a stack wait for the one reading it."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.views: OrderedDict[tuple, StackView] = OrderedDict()
        self.lock = threading.Lock()
        self.loading: dict[tuple, threading.Lock] = {}

    def get(self, path: Path) -> StackView:
        st = path.stat()
        key = (str(path), st.st_mtime_ns, st.st_size)
        with self.lock:
            view = self.views.get(key)
            if view is not None:
                self.views.move_to_end(key)
                return view
            loading = self.loading.setdefault(key, threading.Lock())
        with loading:
            with self.lock:
                view = self.views.get(key)
            if view is None:
                view = StackView(read_stack(path))
                with self.lock:
                    if view.nbytes <= self.max_bytes:
                        self.views[key] = view
                        while sum(v.nbytes for v in self.views.values()) > self.max_bytes:
                            self.views.popitem(last=False)
            with self.lock:
                self.loading.pop(key, None)
            return view


_VIEWS = _ViewCache(1 << 30)
#: the HTTP status of each kind of :class:`~cpi_cl.volumes.sections.ViewError`
_VIEW_STATUS = {"no-such-plane": 404}
_INDEX_RANGE = re.compile(r"([0-9]{1,9}):([0-9]{1,9})")


def _stack_view(request: Request, who: Principal, job_id: str) -> StackView:
    """The view of a successful job's stack (the EXR, else the npz), as its other results
    are authorised and refused (404/410)."""
    _job_row, manifest = _results_of(request, who, job_id)
    name = "stack.exr" if "stack.exr" in manifest["files"] else "stack.npz"
    try:
        return _VIEWS.get(_results_dir(request, job_id) / name)
    except FileNotFoundError as exc:
        raise Problem(410, "job-dismissed", f"the results of job {job_id} are gone") from exc


@contextmanager
def _view_problems():
    """A :class:`~cpi_cl.volumes.sections.ViewError` as the problem of its kind."""
    try:
        yield
    except ViewError as exc:
        raise Problem(_VIEW_STATUS.get(exc.kind, 400), exc.kind, str(exc)) from exc


def _axis_header(a: Axis | None) -> str:
    return "" if a is None else f"{a.first!r} {a.step!r} {a.n}"


def _npy(values: np.ndarray, headers: dict[str, str]) -> Response:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(values, dtype="<f4"), allow_pickle=False)
    return Response(buf.getvalue(), media_type="application/octet-stream",
                    headers={"Cache-Control": "private, max-age=300", **headers})


def _index_range(name: str, text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    m = _INDEX_RANGE.fullmatch(text)
    if m is None:
        raise Problem(400, "invalid-parameter", f"{name} must be START:STOP (pixel indices), "
                      f"got {text!r}")
    return int(m[1]), int(m[2])


@router.get("/jobs/{job_id}/view", tags=["viewer"],
            summary="The viewer's table of contents: planes, extent, shared contrast limits")
def view_document(job_id: str, request: Request, who: Caller) -> dict:
    """Every plane's z and grid (``first``, ``step``, ``n`` of its pixel centres), the extent
    of the volume, the contrast limits every plane shares (min, max and the 0.5/99.5 %
    percentiles), the projection angles and colour maps, and the routes of the views.
    """
    view = _stack_view(request, who, job_id)
    base = f"{base_url(request)}/jobs/{job_id}/view"
    return {**view.describe(), "links": {
        "plane": f"{base}/planes/{{index}}", "section": f"{base}/section",
        "projection": f"{base}/projection", "value": f"{base}/value"}}


@router.get("/jobs/{job_id}/view/planes/{index}", tags=["viewer"],
            summary="One plane, or a window of it, as float32 .npy (at most 1024 per side)",
            response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}}})
def view_plane(job_id: str, index: int, request: Request, who: Caller,
               step: Annotated[int | None, Query(ge=1, le=1 << 20)] = None,
               rows: Annotated[str | None, Query(description="START:STOP")] = None,
               cols: Annotated[str | None, Query(description="START:STOP")] = None
               ) -> Response:
    """``values[y, x]`` (``[x]`` for a 2D Gamma), each pixel the mean of ``step`` x ``step``
    plane pixels (by default the smallest step that fits 1024 per side). ``X-Axis-X`` and
    ``X-Axis-Y`` give the centres of the returned pixels: ``first step n``."""
    view = _stack_view(request, who, job_id)
    with _view_problems():
        w = view.plane(index, step, _index_range("rows", rows), _index_range("cols", cols))
    return _npy(w.values, {"X-Axis-X": _axis_header(w.x), "X-Axis-Y": _axis_header(w.y),
                           "X-Step": str(w.step), "X-Plane": str(index)})


@router.get("/jobs/{job_id}/view/section", tags=["viewer"],
            summary="The xz or yz section through a point as float32 .npy [plane, u]",
            response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}}})
def view_section(job_id: str, request: Request, who: Caller,
                 axis: Literal["xz", "yz"] = "xz", x: float | None = None,
                 y: float | None = None,
                 width: Annotated[int, Query(ge=2, le=MAX_SIDE)] = MAX_SIDE) -> Response:
    """Row k is plane k at its own z (non-uniform z kept: the rows are the planes, not a
    resampled z axis); u is x (the xz section, at ``y``) or y (the yz section, at ``x``) on a
    regular grid over every plane, ``X-Axis-U`` = ``first step n``."""
    view = _stack_view(request, who, job_id)
    at = y if axis == "xz" else x
    with _view_problems():
        sec = view.section(axis, at, width)
    return _npy(sec.values, {"X-Axis-U": _axis_header(sec.u), "X-Planes": str(len(sec.z))})


@router.get("/jobs/{job_id}/view/projection", tags=["viewer"],
            summary="A maximum-intensity projection turned about y: one PNG frame (or .npy)",
            response_class=Response,
            responses={200: {"content": {"image/png": {}, "application/octet-stream": {}}}})
def view_projection(job_id: str, request: Request, who: Caller,
                    angle: float = 0.0,
                    size: Annotated[int, Query(ge=8, le=MAX_FRAME)] = FRAME_SIZE,
                    cmap: Literal[tuple(COLORMAPS)] = "gray",  # type: ignore[valid-type]
                    lo: float | None = None, hi: float | None = None,
                    f: Literal["png", "npy"] = "png") -> Response:
    """Rays at ``angle`` degrees from the z axis towards +x; columns u = (x - x_c) cos +
    (z - z_c) sin, rows y (row 0 the smallest), square pixels in the stack's unit, the same
    size for every angle (the x-z diagonal spans ``size`` pixels). PNG: ``cmap`` from ``lo`` to
    ``hi`` (default: the stack's shared limits), dark grey where no ray meets the volume."""
    view = _stack_view(request, who, job_id)
    with _view_problems():
        frame = view.projection(angle, size)
    headers = {"X-Axis-U": _axis_header(frame.u), "X-Axis-Y": _axis_header(frame.y),
               "X-Angle": repr(frame.angle)}
    if f == "npy":
        return _npy(frame.values, headers)
    limits = view.limits()
    lo = limits["lo"] if lo is None else lo
    hi = limits["hi"] if hi is None else hi
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise Problem(400, "invalid-parameter", f"lo and hi must be finite numbers, lo < hi; "
                      f"got {lo!r}, {hi!r}")
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(colour(frame.values, lo, hi, cmap), "RGB").save(buf, format="PNG")
    return Response(buf.getvalue(), media_type="image/png",
                    headers={"Cache-Control": "private, max-age=300", **headers})


@router.get("/jobs/{job_id}/view/value", tags=["viewer"],
            summary="The value of the pixel of a plane that holds a point")
def view_value(job_id: str, request: Request, who: Caller,
               plane: Annotated[int, Query(ge=0, le=10**9)], x: float,
               y: float | None = None) -> dict:
    """The pixel of plane ``plane`` whose box holds ``(x, y)``: ``value``, row ``i``, column
    ``j``, its centre ``x``, ``y`` and the plane's ``z``."""
    view = _stack_view(request, who, job_id)
    with _view_problems():
        return view.value(plane, x, y)


JOB_STATUS_VALUES = JOB_STATUSES
