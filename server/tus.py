"""Uploads: tus 1.0 (core, creation, termination, checksum, expiration) at ``/uploads``.

Bytes are streamed to ``uploads/<id>.part`` in bounded buffers and the committed offset is kept in
the store (after an fsync), so an upload resumes after a dropped connection or a server restart.
When the last byte arrives the whole file's sha256 is checked against the ``sha256`` metadata
(when given), the header is validated, the file is moved under ``datasets/<id>/`` and the dataset
row is written in the same transaction that closes the upload: a dataset is either fully
registered or not at all. The upload id is the dataset id.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import email.utils
import hashlib
import json
import os
import shutil
from pathlib import Path

import anyio
from fastapi import APIRouter, Request, Response
from starlette.requests import ClientDisconnect

from cpi_cl.errors import DatasetError
from server import logs
from server.auth import Caller, Principal
from server.datasets import check_metadata, extension, inspect, kind_of
from server.problems import Problem, not_found
from server.store import new_id, now

TUS_VERSION = "1.0.0"
EXTENSIONS = "creation,termination,checksum,expiration"
CHECKSUMS = {"sha256": hashlib.sha256, "sha1": hashlib.sha1, "md5": hashlib.md5}
BUFFER = 4 << 20  #: bytes held in memory per PATCH before they are written

router = APIRouter(tags=["uploads"])
log = logs.get("tus")


def tus_headers(**extra: str) -> dict[str, str]:
    return {"Tus-Resumable": TUS_VERSION, **extra}


def http_date(t: float) -> str:
    return email.utils.formatdate(t, usegmt=True)


def _require_tus(request: Request) -> None:
    if request.headers.get("tus-resumable") != TUS_VERSION:
        raise Problem(412, "unsupported-tus-version",
                      f"Tus-Resumable must be {TUS_VERSION}, got "
                      f"{request.headers.get('tus-resumable')!r}",
                      headers={"Tus-Version": TUS_VERSION})


def _int_header(request: Request, name: str) -> int | None:
    raw = request.headers.get(name)
    if raw is None:
        return None
    if not raw.isdigit() or len(raw) > 19:
        raise Problem(400, "invalid-header", f"{name} must be a non-negative integer, got {raw!r}")
    return int(raw)


def parse_metadata(raw: str | None) -> dict[str, str]:
    """``Upload-Metadata``: comma-separated ``key base64(value)`` pairs."""
    out: dict[str, str] = {}
    if not raw:
        return out
    for part in raw.split(","):
        bits = part.strip().split(" ")
        if not bits[0] or len(bits) > 2 or bits[0] in out:
            raise Problem(400, "invalid-metadata", f"malformed Upload-Metadata pair {part!r}")
        try:
            out[bits[0]] = base64.b64decode(bits[1], validate=True).decode() if len(bits) == 2 \
                else ""
        except (binascii.Error, UnicodeDecodeError):
            raise Problem(400, "invalid-metadata",
                          f"Upload-Metadata value of {bits[0]!r} is not base64 UTF-8") from None
    return out


def _expected_sha256(meta: dict[str, str]) -> str | None:
    v = meta.get("sha256") or meta.get("checksum")
    if not v:
        return None
    v = v.removeprefix("sha256:").strip()
    if len(v) == 64 and all(c in "0123456789abcdefABCDEF" for c in v):
        return v.lower()
    try:
        raw = base64.b64decode(v, validate=True)
    except binascii.Error:
        raw = b""
    if len(raw) != 32:
        raise Problem(400, "invalid-metadata", "metadata sha256 must be 64 hex digits or base64")
    return raw.hex()


def _part(request: Request, upload_id: str) -> Path:
    return request.app.state.settings.data_dir / "uploads" / f"{upload_id}.part"


def _load(request: Request, who: Principal, upload_id: str) -> dict:
    up = request.app.state.store.upload(upload_id)
    if not who.owns(up) or up["state"] == "terminated":
        raise not_found("upload", upload_id)
    if up["state"] == "uploading" and up["expires"] < now():
        expire(request.app, up)
        up["state"] = "expired"
    if up["state"] in ("expired", "rejected"):
        raise Problem(410, f"upload-{up['state']}",
                      f"upload {upload_id} is {up['state']}" +
                      (f": {up['error']}" if up.get("error") else "") + "; start a new one")
    return up


def location(request: Request, upload_id: str) -> str:
    return f"{str(request.base_url).rstrip('/')}/uploads/{upload_id}"


@router.options("/uploads", include_in_schema=False)
@router.options("/uploads/{upload_id}", include_in_schema=False)
def options(request: Request) -> Response:
    """Discovery: version, extensions, checksum algorithms, maximum size."""
    s = request.app.state.settings
    return Response(status_code=204, headers=tus_headers(
        **{"Tus-Version": TUS_VERSION, "Tus-Extension": EXTENSIONS,
           "Tus-Max-Size": str(s.max_upload_bytes),
           "Tus-Checksum-Algorithm": ",".join(CHECKSUMS)}))


@router.post("/uploads", status_code=201, summary="Create an upload (tus creation)",
             responses={201: {"description": "created; Location names the upload"}})
def create(request: Request, who: Caller) -> Response:
    _require_tus(request)
    s, store = request.app.state.settings, request.app.state.store
    if request.headers.get("upload-defer-length") is not None:
        raise Problem(400, "invalid-header", "Upload-Defer-Length is not supported")
    length = _int_header(request, "upload-length")
    if length is None:
        raise Problem(400, "invalid-header", "Upload-Length is required")
    if length == 0:
        raise Problem(400, "invalid-header", "an empty file is not a dataset")
    if length > s.max_upload_bytes:
        raise Problem(413, "upload-too-large",
                      f"Upload-Length {length} exceeds the maximum of {s.max_upload_bytes} bytes",
                      max_bytes=s.max_upload_bytes)
    free = shutil.disk_usage(s.data_dir).free
    if free - length < s.min_free_bytes:
        raise Problem(413, "insufficient-storage",
                      f"the server has {free} bytes free and keeps {s.min_free_bytes} in "
                      f"reserve; {length} bytes do not fit")
    used = store.user_bytes(who.user)
    if used + length > s.quota_bytes:
        raise Problem(413, "quota-exceeded",
                      f"user {who.user} uses {used} of {s.quota_bytes} bytes; {length} more "
                      "would exceed the quota")
    raw_meta = request.headers.get("upload-metadata")
    meta = parse_metadata(raw_meta)
    filename = meta.get("filename")
    if not filename:
        raise Problem(400, "invalid-metadata",
                      "Upload-Metadata must include filename (its extension names the format)")
    try:
        ext = extension(filename)
        kind = kind_of(ext, meta)
        extra = check_metadata(ext, kind, meta)
    except DatasetError as exc:
        raise Problem(400, "invalid-metadata", str(exc)) from exc
    _expected_sha256(meta)
    upload_id = new_id()
    t = now()
    row = {"id": upload_id, "user": who.user, "filename": Path(filename).name, "kind": kind,
           "length": length, "metadata": json.dumps({"raw": raw_meta or "", "meta": meta,
                                                     "extra": extra}),
           "created": t, "expires": t + s.upload_expiry_seconds}
    _part(request, upload_id).touch()
    store.create_upload(row)
    log.info("upload created", extra={"upload": upload_id, "user": who.user, "bytes": length})
    return Response(status_code=201, headers=tus_headers(
        Location=location(request, upload_id), **{"Upload-Expires": http_date(row["expires"])}))


@router.head("/uploads/{upload_id}", summary="Offset of an upload (tus core)")
def head(upload_id: str, request: Request, who: Caller) -> Response:
    _require_tus(request)
    up = _load(request, who, upload_id)
    headers = tus_headers(**{"Upload-Offset": str(up["offset"]),
                             "Upload-Length": str(up["length"]), "Cache-Control": "no-store"})
    raw = json.loads(up["metadata"])["raw"]
    if raw:
        headers["Upload-Metadata"] = raw
    if up["state"] == "uploading":
        headers["Upload-Expires"] = http_date(up["expires"])
    return Response(status_code=200, headers=headers)


@router.delete("/uploads/{upload_id}", status_code=204, summary="Terminate an upload")
def terminate(upload_id: str, request: Request, who: Caller) -> Response:
    _require_tus(request)
    up = _load(request, who, upload_id)
    if up["state"] == "complete":
        raise Problem(409, "upload-complete",
                      f"upload {upload_id} is complete; delete the dataset with "
                      f"DELETE /datasets/{upload_id}")
    request.app.state.store.end_upload(upload_id, "terminated")
    with contextlib.suppress(FileNotFoundError):
        _part(request, upload_id).unlink()
    request.app.state.hashers.pop(upload_id, None)
    return Response(status_code=204, headers=tus_headers())


def _checksum(request: Request):
    raw = request.headers.get("upload-checksum")
    if raw is None:
        return None
    alg, _, value = raw.strip().partition(" ")
    if alg not in CHECKSUMS:
        raise Problem(400, "unsupported-checksum-algorithm",
                      f"checksum algorithm {alg!r} is not supported; use one of "
                      f"{', '.join(CHECKSUMS)}")
    try:
        digest = base64.b64decode(value, validate=True)
    except binascii.Error:
        raise Problem(400, "invalid-header", "Upload-Checksum value must be base64") from None
    return CHECKSUMS[alg](), digest


@router.patch("/uploads/{upload_id}", status_code=204, summary="Append bytes (tus core)",
              openapi_extra={"requestBody": {"content": {"application/offset+octet-stream": {
                  "schema": {"type": "string", "format": "binary"}}}}})
async def patch(upload_id: str, request: Request,
                who: Caller) -> Response:
    _require_tus(request)
    app = request.app
    up = await anyio.to_thread.run_sync(_load, request, who, upload_id)
    if request.headers.get("content-type", "").split(";")[0].strip() != \
            "application/offset+octet-stream":
        raise Problem(415, "unsupported-media-type",
                      "PATCH bodies must be Content-Type: application/offset+octet-stream")
    offset = _int_header(request, "upload-offset")
    if offset is None:
        raise Problem(400, "invalid-header", "Upload-Offset is required")
    check = _checksum(request)
    lock = app.state.upload_locks.setdefault(upload_id, asyncio.Lock())
    if lock.locked():
        raise Problem(423, "upload-locked", "another PATCH to this upload is in progress")
    async with lock:
        up = await anyio.to_thread.run_sync(_load, request, who, upload_id)
        if offset != up["offset"]:
            raise Problem(409, "offset-mismatch",
                          f"Upload-Offset {offset} does not match the upload's offset "
                          f"{up['offset']}", headers=tus_headers(
                              **{"Upload-Offset": str(up["offset"])}))
        declared = _int_header(request, "content-length")
        if declared is not None and offset + declared > up["length"]:
            raise Problem(400, "exceeds-upload-length",
                          f"{declared} bytes at offset {offset} go past Upload-Length "
                          f"{up['length']}")
        new_offset = await _receive(request, up, check)
        if new_offset == up["length"]:
            try:
                await anyio.to_thread.run_sync(finalize, app, up)
            finally:
                app.state.upload_locks.pop(upload_id, None)
    return Response(status_code=204, headers=tus_headers(**{
        "Upload-Offset": str(new_offset), "Upload-Expires": http_date(up["expires"])}))


async def _receive(request: Request, up: dict, check) -> int:
    """Stream the body to the part file; returns the new committed offset."""
    app = request.app
    s = app.state.settings
    path = _part(request, up["id"])
    start = up["offset"]
    cached = app.state.hashers.get(up["id"])
    whole = cached[1].copy() if cached is not None and cached[0] == start else None
    if whole is None and start == 0:
        whole = hashlib.sha256()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    written = 0
    disconnected = timed_out = False
    buf = bytearray()

    def flush() -> None:
        nonlocal written
        os.pwrite(fd, bytes(buf), start + written)
        written += len(buf)
        buf.clear()

    try:
        stream = request.stream().__aiter__()
        while True:
            try:
                chunk = await asyncio.wait_for(stream.__anext__(), s.request_timeout)
            except StopAsyncIteration:
                break
            except ClientDisconnect:
                disconnected = True
                break
            except asyncio.TimeoutError:
                timed_out = True
                break
            if start + written + len(buf) + len(chunk) > up["length"]:
                raise Problem(400, "exceeds-upload-length",
                              f"the body goes past Upload-Length {up['length']}")
            if check is not None:
                check[0].update(chunk)
            if whole is not None:
                whole.update(chunk)
            buf += chunk
            if len(buf) >= BUFFER:
                await anyio.to_thread.run_sync(flush)
        await anyio.to_thread.run_sync(flush)
        if check is not None:
            if disconnected or timed_out:
                raise Problem(408 if timed_out else 400, "incomplete-body",
                              "the chunk did not arrive whole; its bytes were not kept")
            if check[0].digest() != check[1]:
                raise Problem(460, "checksum-mismatch",
                              "the chunk's Upload-Checksum does not match its bytes",
                              headers=tus_headers(**{"Upload-Offset": str(start)}))
        await anyio.to_thread.run_sync(os.ftruncate, fd, start + written)
        await anyio.to_thread.run_sync(os.fsync, fd)
    except BaseException:
        # nothing of a rejected chunk is kept: the offset stays where it was
        with contextlib.suppress(OSError):
            os.ftruncate(fd, start)
        raise
    finally:
        os.close(fd)
    new = start + written
    if written:
        ok = await anyio.to_thread.run_sync(app.state.store.advance_upload, up["id"], start, new)
        if not ok:
            raise Problem(409, "offset-mismatch", "the upload moved on concurrently")
        app.state.metrics.upload_bytes.inc(written)
    if whole is not None:
        app.state.hashers[up["id"]] = (new, whole)
    else:  # after a restart the running hash is gone: rebuild it once from the disk
        await anyio.to_thread.run_sync(_rehash_prefix, app, up["id"], path, new)
    if timed_out:  # the bytes that did arrive are kept: HEAD tells where to resume
        raise Problem(408, "request-timeout",
                      f"the body stalled for {s.request_timeout:g} s; {written} bytes were kept",
                      headers=tus_headers(**{"Upload-Offset": str(new)}))
    return new


def _rehash_prefix(app, upload_id: str, path: Path, upto: int) -> None:
    """Seed the running sha256 from the bytes already on disk (after a restart)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        left = upto
        while left:
            block = fh.read(min(left, 1 << 20))
            if not block:
                break
            h.update(block)
            left -= len(block)
    app.state.hashers[upload_id] = (upto, h)


def finalize(app, up: dict) -> None:
    """Check the whole file, validate its header, register the dataset (or reject it)."""
    s, store = app.state.settings, app.state.store
    part = s.data_dir / "uploads" / f"{up['id']}.part"
    meta = json.loads(up["metadata"])
    folder = s.data_dir / "datasets" / up["id"]
    ext = Path(up["filename"]).suffix.lower()
    final = folder / f"data{ext}"
    if not part.exists() and final.exists():  # crashed after the move: finish the job
        src = final
    else:
        src = part
    cached = app.state.hashers.pop(up["id"], None)
    if cached is not None and cached[0] == up["length"]:
        digest = cached[1].hexdigest()
    else:
        from server.artifacts import sha256_file

        digest = sha256_file(src)
    want = _expected_sha256(meta["meta"])
    if want is not None and want != digest:
        _reject(app, up, src, f"the file's sha256 {digest} is not the declared {want}")
        raise Problem(460, "checksum-mismatch",
                      f"whole-file sha256 {digest} does not match the declared {want}",
                      headers=tus_headers())
    try:
        info = inspect(src, ext, up["kind"], meta["extra"])
    except DatasetError as exc:
        _reject(app, up, src, str(exc))
        raise Problem(422, "invalid-dataset", f"{up['filename']}: {exc}",
                      headers=tus_headers()) from exc
    folder.mkdir(parents=True, exist_ok=True)
    if src != final:
        os.replace(src, final)
    store.end_upload(up["id"], "complete", dataset={
        "id": up["id"], "user": up["user"], "kind": up["kind"], "filename": up["filename"],
        "path": str(final), "source": "upload", "bytes": up["length"], "sha256": digest,
        "info": info, "created": now()})
    log.info("dataset registered", extra={"dataset": up["id"], "user": up["user"],
                                          "kind": up["kind"], "shape": info["shape"]})


def _reject(app, up: dict, src: Path, why: str) -> None:
    app.state.store.end_upload(up["id"], "rejected", error=why)
    with contextlib.suppress(FileNotFoundError):
        src.unlink()
    log.info("upload rejected", extra={"upload": up["id"], "reason": why})


def expire(app, up: dict) -> None:
    app.state.store.end_upload(up["id"], "expired")
    with contextlib.suppress(FileNotFoundError):
        (app.state.settings.data_dir / "uploads" / f"{up['id']}.part").unlink()
    app.state.hashers.pop(up["id"], None)


def recover(app) -> None:
    """At start-up: cut part files back to their committed offsets, finish uploads whose last
    byte arrived before a crash, and expire the stale ones."""
    store, s = app.state.store, app.state.settings
    for up in store.expired_uploads(now()):
        expire(app, up)
    for up in store.all("SELECT * FROM uploads WHERE state = 'uploading'"):
        part = s.data_dir / "uploads" / f"{up['id']}.part"
        if part.exists() and part.stat().st_size > up["offset"]:
            os.truncate(part, up["offset"])
    for up in store.pending_complete_uploads():
        with contextlib.suppress(Problem):
            finalize(app, up)
