"""The ``/live`` routes (see the package's docstring for the protocol)."""

from __future__ import annotations

import asyncio
import json

import anyio
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse
from starlette.requests import ClientDisconnect

from cpi_cl.request.schema import RefocusInputs

from ..auth import Caller, Principal
from ..guard import Guard
from ..problems import Problem
from ..urls import base_url
from .acquisition import Acquisition, not_receiving
from .inputs import FinishRequest, LiveRequest, refocus_inputs
from .manager import MAX_BODY_BYTES, LiveManager
from .moments import finish_gamma
from .previews import Preview, depth_png, npy_bytes, plane_png

router = APIRouter(tags=["live"])

FRAMES_PATH = "/frames"
KEEP_ALIVE_SECONDS = 15.0  #: an idle event stream sends a comment this often


class LiveGuard(Guard):
    """:class:`.guard.Guard` that lets a frames block (``POST /live/{id}/frames``) be as
    large as :data:`MAX_BODY_BYTES` (and ``--max-upload-bytes``); the route bounds each block to
    its acquisition's ``max_block_frames``."""

    def limit(self, scope) -> int:
        path = scope.get("path", "")
        if scope.get("method") == "POST" and path.startswith("/live/") and \
                path.endswith(FRAMES_PATH):
            return min(MAX_BODY_BYTES, self.settings.max_upload_bytes)
        return super().limit(scope)


def start(app) -> None:
    """Make the manager (``app.state.live``) and resume the acquisitions on disk."""
    app.state.live = LiveManager(app)
    app.state.live.start()


def stop(app) -> None:
    live = getattr(app.state, "live", None)
    if live is not None:
        live.stop()


# ------------------------------------------------------------------------------------------------
def _manager(request: Request) -> LiveManager:
    return request.app.state.live


def _int_header(request: Request, name: str) -> int | None:
    raw = request.headers.get(name)
    if raw is None:
        return None
    if not (raw.isascii() and raw.isdigit() and len(raw) <= 19):
        raise Problem(400, "invalid-header", f"{name} must be a non-negative integer, got {raw!r}")
    return int(raw)


@router.post("/live", status_code=201, summary="Start a live acquisition")
def create_live(body: LiveRequest, request: Request, who: Caller) -> Response:
    acq = _manager(request).create(who, body)
    base = base_url(request)
    return JSONResponse(acq.describe(base), status_code=201,
                        headers={"Location": f"{base}/live/{acq.id}"})


@router.get("/live", summary="List your live acquisitions")
def list_live(request: Request, who: Caller) -> dict:
    base = base_url(request)
    acqs = [a for a in _manager(request).acqs.values() if who.owns({"user": a.user})]
    for a in acqs:
        a.check_expiry()
    return {"live": [a.describe(base) for a in sorted(acqs, key=lambda a: -a.created)]}


@router.get("/live/{acq_id}", summary="Status of a live acquisition")
def get_live(acq_id: str, request: Request, who: Caller) -> dict:
    return _manager(request).get(who, acq_id).describe(base_url(request))


@router.post("/live/{acq_id}/frames", summary="Push a block of frames (raw bytes)",
             openapi_extra={"requestBody": {"content": {"application/octet-stream": {
                 "schema": {"type": "string", "format": "binary"}}}}})
async def push_frames(acq_id: str, request: Request, who: Caller) -> dict:
    """Body: N frames of D_A then N of D_B (see the module docstring)."""
    acq = await anyio.to_thread.run_sync(_manager(request).get, who, acq_id)
    if acq.state != "receiving":
        raise not_receiving(acq)
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/octet-stream":
        raise Problem(415, "unsupported-media-type",
                      "frames are pushed as Content-Type: application/octet-stream")
    offset = _int_header(request, "live-frame-offset")
    declared = _int_header(request, "content-length")
    limit, pair = acq.max_body(), acq.pair_bytes()
    if declared is not None:
        _check_size(acq, declared, limit, pair)
    if acq.busy:
        raise Problem(423, "live-busy", "another block of this acquisition is being received")
    acq.busy = True
    try:
        data = await _read_body(request, limit, acq)
        _check_size(acq, len(data), limit, pair)
        out = await anyio.to_thread.run_sync(acq.push, data, offset)
    finally:
        acq.busy = False
    return out


def _check_size(acq: Acquisition, size: int, limit: int, pair: int) -> None:
    if size > limit:
        raise Problem(413, "block-too-large",
                      f"a block of acquisition {acq.id} is at most {acq.max_block_frames} frames "
                      f"({limit} bytes); this one has {size} bytes", max_bytes=limit)
    if size == 0 or size % pair:
        raise Problem(400, "invalid-frames-size",
                      f"the body has {size} bytes, not a positive multiple of {pair} (one frame "
                      f"of D_A, {acq.frame_bytes_a} bytes, and one of D_B, "
                      f"{acq.frame_bytes_b} bytes, {acq.request.dtype})",
                      frame_bytes_a=acq.frame_bytes_a, frame_bytes_b=acq.frame_bytes_b)


async def _read_body(request: Request, limit: int, acq: Acquisition) -> bytearray:
    """The body, chunk by chunk, never more than ``limit`` bytes held; a chunk that takes
    longer than the request timeout, or a disconnect, keeps nothing."""
    buf = bytearray()
    timeout = request.app.state.settings.request_timeout
    stream = request.stream().__aiter__()
    while True:
        try:
            chunk = await asyncio.wait_for(stream.__anext__(), timeout)
        except StopAsyncIteration:
            return buf
        except ClientDisconnect:
            raise Problem(400, "incomplete-body", "the block did not arrive whole; none of its "
                          "frames were kept") from None
        except TimeoutError:
            raise Problem(408, "request-timeout", f"the block stalled for {timeout:g} s; none "
                          "of its frames were kept") from None
        if len(buf) + len(chunk) > limit:
            raise Problem(413, "block-too-large", f"a block of acquisition {acq.id} is at most "
                          f"{acq.max_block_frames} frames ({limit} bytes)", max_bytes=limit)
        buf += chunk


@router.get("/live/{acq_id}/events", summary="Server-Sent Events: previews and state changes",
            response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {}}}})
async def live_events(acq_id: str, request: Request, who: Caller) -> StreamingResponse:
    """``event: state`` (the status document) at once and on every change of state or frame
    count, ``event: preview`` (the preview document) for every refreshed preview (the latest
    at once when there is one); a comment every 15 s keeps the connection open. The stream
    ends after a ``finished`` state. The stream waits on the acquisition's changes; nothing
    polls. ``cpi_cl_live_event_streams`` on /metrics counts the streams open."""
    acq = await anyio.to_thread.run_sync(_manager(request).get, who, acq_id)
    base = base_url(request)

    def event(kind: str, ident: int, doc: dict) -> bytes:
        return f"event: {kind}\nid: {ident}\ndata: {json.dumps(doc)}\n\n".encode()

    open_streams = request.app.state.metrics.event_streams

    async def stream():
        open_streams.inc()
        try:
            version, seq = -1, 0
            yield b": cpi-cl live events\nretry: 2000\n\n"
            while True:
                if acq.version != version:
                    version = acq.version
                    acq.check_expiry()
                    doc = acq.describe(base)
                    yield event("state", version,
                                {k: v for k, v in doc.items() if k != "preview"})
                    if acq.preview is not None and acq.preview.seq != seq:
                        seq = acq.preview.seq
                        yield event("preview", seq, doc["preview"])
                    if acq.state in ("finished", "deleted"):
                        return
                else:
                    yield b": keep-alive\n\n"
                if await request.is_disconnected():
                    return
                # woken by the next change (a push, a preview, expiry), else after the interval
                await acq.changes.wait(version, KEEP_ALIVE_SECONDS)
        finally:
            open_streams.dec()

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


@router.get("/live/{acq_id}/preview", summary="The latest preview (JSON)")
def get_preview(acq_id: str, request: Request, who: Caller) -> dict:
    acq = _manager(request).get(who, acq_id)
    doc = acq.preview_doc(base_url(request))
    if doc is None:
        raise Problem(404, "no-preview-yet", f"acquisition {acq_id} has no preview yet (one "
                      f"comes every {acq.request.preview_every} frames)")
    return doc


def _latest(acq: Acquisition) -> Preview:
    if acq.preview is None:
        raise Problem(404, "no-preview-yet", f"acquisition {acq.id} has no preview yet")
    return acq.preview


@router.get("/live/{acq_id}/planes/{name}", summary="One plane of the latest preview "
            "(k.png or k.npy, float32 [y, x])")
def get_plane(acq_id: str, name: str, request: Request, who: Caller) -> Response:
    acq = _manager(request).get(who, acq_id)
    p = _latest(acq)
    stem, _, ext = name.partition(".")
    if not (stem.isascii() and stem.isdigit()) or ext not in ("png", "npy") \
            or int(stem) >= len(p.images):
        raise Problem(404, "no-such-plane", f"no plane {name!r}: planes are 0.png ... "
                      f"{len(p.images) - 1}.png (or .npy)")
    k = int(stem)
    headers = {"Cache-Control": "no-store", "X-Preview-Seq": str(p.seq),
               "X-Preview-Frames": str(p.frames)}
    if ext == "npy":
        return Response(npy_bytes(p.images[k]), media_type="application/octet-stream",
                        headers=headers)
    png = p.png.get(k)
    if png is None:
        png = p.png[k] = plane_png(p, k)
    return Response(png, media_type="image/png", headers=headers)


@router.get("/live/{acq_id}/depth.{ext}", summary="Depth map of the latest preview "
            "(png, or npy: z of best focus, NaN where untextured)")
def get_depth(acq_id: str, ext: str, request: Request, who: Caller) -> Response:
    acq = _manager(request).get(who, acq_id)
    p = _latest(acq)
    if ext not in ("png", "npy"):
        raise Problem(404, "no-such-file", "the depth map is depth.png or depth.npy")
    if p.depth is None:
        raise Problem(404, "no-depth-map", "a depth map needs a 4D Gamma and at least 2 planes")
    headers = {"Cache-Control": "no-store", "X-Preview-Seq": str(p.seq)}
    if ext == "npy":
        return Response(npy_bytes(p.depth.depth), media_type="application/octet-stream",
                        headers=headers)
    png = p.png.get("depth")
    if png is None:
        png = p.png["depth"] = depth_png(p)
    return Response(png, media_type="image/png", headers=headers)


@router.get("/live/{acq_id}/gamma.npy", summary="Gamma of the frames so far (float32 .npy)")
def get_gamma(acq_id: str, request: Request, who: Caller) -> Response:
    acq = _manager(request).get(who, acq_id)
    with acq.lock:
        if acq.moments is None:
            raise Problem(409, "live-finished", f"acquisition {acq_id} is finished: its Gamma "
                          f"is dataset {acq.dataset}")
        if acq.moments.n == 0:
            raise Problem(409, "no-frames", f"acquisition {acq_id} has no frames yet")
        snap = acq.moments.snapshot()
    m, s = snap.merged()
    gamma = finish_gamma(m, s, acq.request.kappa).reshape(acq.gamma_shape)
    return Response(npy_bytes(gamma), media_type="application/octet-stream",
                    headers={"X-Live-Frames": str(snap.n), "Cache-Control": "no-store"})


@router.post("/live/{acq_id}/finish", summary="Turn the acquisition into a dataset")
def finish_live(acq_id: str, request: Request, who: Caller,
                body: FinishRequest | None = None) -> dict:
    """The dataset (same id as the acquisition) and, with ``refocus``, the job's status."""
    manager = _manager(request)
    acq = manager.get(who, acq_id)
    manager.finish(acq)
    from ..routes_datasets import describe

    base = base_url(request)
    job = _submit_refocus(request, who, acq) if body is not None and body.refocus else None
    out = {"live": acq.describe(base),
           "dataset": describe(request.app.state.store.dataset(acq.id), base)}
    if job is not None:
        out["job"] = job
    return out


def _submit_refocus(request: Request, who: Principal, acq: Acquisition) -> dict:
    from .. import jobs
    from ..processes import RefocusRequest

    body = RefocusRequest(inputs=RefocusInputs(**refocus_inputs(acq.request, acq.id)))
    resp = jobs.execute_refocus(body, request, who, idempotency_key=f"live-{acq.id}")
    job = json.loads(resp.body)
    if acq.job != job["jobID"]:
        with acq.lock:
            acq.job = job["jobID"]
            acq.save()
            acq.changed()
    return job


@router.delete("/live/{acq_id}", status_code=204, summary="Discard a live acquisition")
def delete_live(acq_id: str, request: Request, who: Caller) -> Response:
    """Its moments and previews are removed; a finished acquisition's dataset stays."""
    manager = _manager(request)
    manager.remove(manager.get(who, acq_id))
    return Response(status_code=204)
