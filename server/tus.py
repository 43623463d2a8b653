"""Uploads: tus 1.0 (core, creation, termination, checksum, expiration) at ``/uploads``.

Bytes are streamed to ``uploads/<id>.part`` in bounded buffers, written whole (a short write is
resumed; a full disk is a 507 problem that keeps nothing of the chunk) and fsynced before the
committed offset moves in the store, so an upload resumes after a dropped connection, a full disk
or a server restart. A PATCH whose body stalls (the guard's deadlines, or ``request_timeout``
here) commits the bytes that arrived before it is answered 408 with their ``Upload-Offset``.
The running sha256 is fed from the bytes read back from the file, never from the bytes
received. The quota and the free space are reserved when the upload is created, in the
transaction that accepts it. When the last byte arrives the file's sha256 is checked against the
``sha256`` metadata (when given), the file is validated (any failure: a 422 problem and a
rejected upload), moved under ``datasets/<id>/``, and the dataset row is written in the same
transaction that closes the upload and re-checks the quota against the uncompressed Gamma: a
dataset is either fully registered or not at all. The upload id is the dataset id.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import email.utils
import errno
import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import anyio
from fastapi import APIRouter, Request, Response
from starlette.requests import ClientDisconnect

from cpi_cl.errors import DatasetError
from cpi_cl.files.dataset_files import (
    check_metadata,
    display_name,
    extension,
    kind_of,
    validated_bytes,
)
from cpi_cl.files.isolated import UnsafeFileError, inspect_isolated
from cpi_cl.system import atomic
from cpi_cl.system.hashing import sha256_file

from . import logs
from .auth import Caller, Principal
from .guard import body_stalled
from .problems import Problem, not_found
from .protocols import TUS_VERSION
from .store import NO_SPACE, UploadRefused, disk_full, new_id, now
from .urls import base_url

EXTENSIONS = "creation,termination,checksum,expiration"
CHECKSUMS = {"sha256": hashlib.sha256, "sha1": hashlib.sha1, "md5": hashlib.md5}
BUFFER = 4 << 20  #: bytes held in memory per PATCH before they are written
READ_BLOCK = 1 << 20  #: bytes per read when hashing what is on disk
#: a tus integer header: ASCII digits only (``str.isdigit`` also takes '²', which ``int`` refuses)
_DECIMAL = re.compile(r"[0-9]{1,19}")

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


def _header(request: Request, name: str) -> str | None:
    """The one value of header ``name`` (None when absent). A tus header given twice is a 400:
    taking the first, as the parser does, would let two readers of one request disagree."""
    values = request.headers.getlist(name)
    if len(values) > 1:
        raise Problem(400, "invalid-header", f"{name} is given {len(values)} times")
    return values[0] if values else None


def _int_header(request: Request, name: str) -> int | None:
    raw = _header(request, name)
    if raw is None:
        return None
    if not _DECIMAL.fullmatch(raw):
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
    return f"{base_url(request)}/uploads/{upload_id}"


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
    raw_meta = _header(request, "upload-metadata")
    meta = parse_metadata(raw_meta)
    filename = display_name(meta.get("filename") or "")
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
    row = {"id": upload_id, "user": who.user, "filename": filename, "kind": kind,
           "length": length, "metadata": json.dumps({"raw": raw_meta or "", "meta": meta,
                                                     "extra": extra}),
           "created": t, "expires": t + s.upload_expiry_seconds}
    part = _part(request, upload_id)
    part.touch()  # before the row: a PATCH never has to create it
    try:
        store.create_upload(row, quota_bytes=s.quota_bytes, min_free_bytes=s.min_free_bytes,
                            free_bytes=lambda: shutil.disk_usage(s.data_dir).free,
                            promised_bytes=_live_promised(request.app, who.user))
    except BaseException as exc:
        part.unlink(missing_ok=True)
        if isinstance(exc, UploadRefused):
            raise Problem(413, exc.kind, exc.detail) from exc
        raise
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
    request.app.state.upload_locks.pop(upload_id, None)
    return Response(status_code=204, headers=tus_headers())


def _checksum(request: Request):
    raw = _header(request, "upload-checksum")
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
    declared = _int_header(request, "content-length")
    check = _checksum(request)
    lock = app.state.upload_locks.setdefault(upload_id, asyncio.Lock())
    if lock.locked():
        raise Problem(423, "upload-locked", "another PATCH to this upload is in progress")
    async with lock:
        up = await anyio.to_thread.run_sync(_load, request, who, upload_id)
        if up["state"] == "complete":
            app.state.upload_locks.pop(upload_id, None)
            return _patch_complete(up, offset, declared)
        if offset != up["offset"]:
            raise Problem(409, "offset-mismatch",
                          f"Upload-Offset {offset} does not match the upload's offset "
                          f"{up['offset']}", headers=tus_headers(
                              **{"Upload-Offset": str(up["offset"])}))
        if declared is not None and offset + declared > up["length"]:
            raise Problem(400, "exceeds-upload-length",
                          f"{declared} bytes at offset {offset} go past Upload-Length "
                          f"{up['length']}")
        if offset == up["length"]:  # all bytes are in; closing failed before (a full disk)
            new_offset = offset
        else:
            new_offset = await _receive(request, up, check)
        if new_offset == up["length"]:
            try:
                await anyio.to_thread.run_sync(finalize, app, up)
            finally:
                app.state.upload_locks.pop(upload_id, None)
    return Response(status_code=204, headers=tus_headers(**{
        "Upload-Offset": str(new_offset), "Upload-Expires": http_date(up["expires"])}))


def _patch_complete(up: dict, offset: int, declared: int | None) -> Response:
    """A PATCH to a complete upload writes nothing and leaves its dataset alone: an empty one at
    the end (a client retrying its last PATCH) is answered 204, anything else 409."""
    headers = tus_headers(**{"Upload-Offset": str(up["length"])})
    if offset == up["length"] and declared == 0:
        return Response(status_code=204, headers=headers)
    raise Problem(409, "upload-complete",
                  f"upload {up['id']} is complete ({up['length']} bytes, dataset {up['id']}); "
                  "it takes no more bytes", headers=headers)


def _write_all(fd: int, data: memoryview, pos: int) -> None:
    """``os.pwrite`` until every byte of ``data`` is at ``pos``: a short write goes on where it
    stopped, a write that makes no progress is a full disk (ENOSPC)."""
    while data:
        n = os.pwrite(fd, data, pos)
        if n <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        data = data[n:]
        pos += n


def _hash_range(fd: int, h, start: int, stop: int) -> None:
    """Feed ``h`` the bytes ``[start, stop)`` of ``fd`` as the file holds them."""
    pos = start
    while pos < stop:
        block = os.pread(fd, min(READ_BLOCK, stop - pos), pos)
        if not block:
            raise OSError(errno.EIO, f"the file ends at {pos}, not {stop}")
        h.update(block)
        pos += len(block)


async def _receive(request: Request, up: dict, check) -> int:
    """Stream the body to the part file; returns the new committed offset. The bytes are written
    whole and fsynced, and the running sha256 is fed from what the file then holds, before the
    offset moves; on any failure (a full disk: 507) the file is cut back to the old offset."""
    app = request.app
    s = app.state.settings
    path = _part(request, up["id"])
    start = up["offset"]
    cached = app.state.hashers.get(up["id"])
    whole = cached[1].copy() if cached is not None and cached[0] == start else None
    try:
        fd = os.open(path, os.O_RDWR)  # never O_CREAT: the part file exists while uploading
    except FileNotFoundError:
        raise not_found("upload", up["id"]) from None
    written = 0
    disconnected = False
    stalled: str | None = None  #: why the body stopped coming, when it stalled
    buf = bytearray()

    def flush() -> None:
        nonlocal written
        with memoryview(buf) as view:
            _write_all(fd, view, start + written)
        written += len(buf)
        buf.clear()

    def settle() -> None:
        nonlocal whole
        os.ftruncate(fd, start + written)
        os.fsync(fd)
        if whole is None:  # after a restart the running hash is gone: rebuild it from the disk
            whole = hashlib.sha256()
            _hash_range(fd, whole, 0, start + written)
        else:
            _hash_range(fd, whole, start, start + written)

    try:
        stream = request.stream().__aiter__()
        while True:
            try:
                chunk = await asyncio.wait_for(stream.__anext__(), s.request_timeout)
            except StopAsyncIteration:
                break
            except ClientDisconnect:
                # the guard cuts a body that is too slow as if the client had gone
                stalled = body_stalled(request.scope)
                disconnected = stalled is None
                break
            except TimeoutError:
                stalled = f"the body stalled for {s.request_timeout:g} s"
                break
            if start + written + len(buf) + len(chunk) > up["length"]:
                raise Problem(400, "exceeds-upload-length",
                              f"the body goes past Upload-Length {up['length']}")
            if check is not None:
                check[0].update(chunk)
            buf += chunk
            if len(buf) >= BUFFER:
                await anyio.to_thread.run_sync(flush)
        await anyio.to_thread.run_sync(flush)
        if check is not None:
            if stalled is not None:
                raise Problem(408, "incomplete-body", f"{stalled}; the chunk did not arrive "
                              "whole and its bytes were not kept", headers=tus_headers(**{
                                  "Upload-Offset": str(start), "Connection": "close"}))
            if disconnected:
                raise Problem(400, "incomplete-body",
                              "the chunk did not arrive whole; its bytes were not kept")
            if check[0].digest() != check[1]:
                raise Problem(460, "checksum-mismatch",
                              "the chunk's Upload-Checksum does not match its bytes",
                              headers=tus_headers(**{"Upload-Offset": str(start)}))
        await anyio.to_thread.run_sync(settle)
    except BaseException as exc:
        # nothing of a rejected chunk is kept: the offset stays where it was
        with contextlib.suppress(OSError):
            os.ftruncate(fd, start)
        if isinstance(exc, OSError) and exc.errno in NO_SPACE:
            raise Problem(507, "insufficient-storage",
                          f"the server's disk is full; none of this chunk's bytes were kept "
                          f"(the upload stays at offset {start}): retry later",
                          headers=tus_headers(**{"Upload-Offset": str(start),
                                                 "Retry-After": "60"})) from exc
        raise
    finally:
        os.close(fd)
    new = start + written
    if written:
        ok = await anyio.to_thread.run_sync(app.state.store.advance_upload, up["id"], start, new)
        if not ok:
            raise Problem(409, "offset-mismatch", "the upload moved on concurrently")
        app.state.metrics.upload_bytes.inc(written)
    app.state.hashers[up["id"]] = (new, whole)
    if stalled is not None:
        # the bytes that did arrive are committed: the upload resumes at Upload-Offset; the
        # rest of the body is never read, so the connection closes
        raise Problem(408, "request-timeout", f"{stalled}; {written} bytes were kept",
                      headers=tus_headers(**{"Upload-Offset": str(new), "Connection": "close"}))
    return new


def finalize(app, up: dict) -> None:
    """Check the whole file, validate it, register the dataset (or reject the upload).

    Every refusal closes the upload as rejected and raises a problem: 410 (the stored bytes
    are incomplete), 460 (sha256 mismatch), 422 (not a valid dataset, whatever the reader
    raised), 413 (its uncompressed Gamma exceeds the owner's quota)."""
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
    try:
        size = src.stat().st_size
    except FileNotFoundError:
        size = 0
    if size != up["length"]:
        why = f"the server holds {size} of its {up['length']} bytes"
        _reject(app, up, src, why)
        raise Problem(410, "upload-lost", f"upload {up['id']}: {why}; start a new one",
                      headers=tus_headers())
    if cached is not None and cached[0] == up["length"]:
        digest = cached[1].hexdigest()  # fed from the file's bytes as each PATCH wrote them
    else:
        digest = sha256_file(src)
    want = _expected_sha256(meta["meta"])
    if want is not None and want != digest:
        _reject(app, up, src, f"the file's sha256 {digest} is not the declared {want}")
        raise Problem(460, "checksum-mismatch",
                      f"whole-file sha256 {digest} does not match the declared {want}",
                      headers=tus_headers())
    info = _validate(app, up, src, ext, meta["extra"])
    folder.mkdir(parents=True, exist_ok=True)
    if src != final:
        atomic.replace(src, final)  # the bytes were fsynced per PATCH; now the name is too
    outcome = store.register_upload({
        "id": up["id"], "user": up["user"], "kind": up["kind"], "filename": up["filename"],
        "path": str(final), "source": "upload", "bytes": up["length"], "sha256": digest,
        "info": info, "created": now()}, s.quota_bytes, _live_promised(app, up["user"]))
    if outcome != "registered":
        shutil.rmtree(folder, ignore_errors=True)
        log.info("upload rejected", extra={"upload": up["id"], "reason": outcome})
        if outcome == "over-quota":
            raise Problem(413, "quota-exceeded",
                          f"{up['filename']} holds {info['data_bytes']} bytes of data "
                          f"uncompressed, which exceed the quota of {s.quota_bytes} bytes of "
                          f"user {up['user']} (beside what the user's datasets and live "
                          "acquisitions hold)", headers=tus_headers())
        raise not_found("upload", up["id"])
    log.info("dataset registered", extra={"dataset": up["id"], "user": up["user"],
                                          "kind": up["kind"], "shape": info["shape"]})


def _live_promised(app, user: str) -> int:
    """Quota bytes ``user``'s live acquisitions reserve (0 before the live manager starts)."""
    live = getattr(app.state, "live", None)
    return live.promised_bytes(user) if live is not None else 0


def _validate(app, up: dict, src: Path, ext: str, extra: dict) -> dict:
    """The dataset's ``info``; whatever the reader raises rejects the upload with a 422: a
    hostile file must never become a 500 (nor an upload left half-closed for the next start)."""
    try:
        info = inspect_isolated(src, ext, up["kind"], extra,
                                max_data_bytes=app.state.settings.max_dataset_bytes,
                                limits=app.state.settings.validator_limits)
    except Exception as exc:
        if isinstance(exc, UnsafeFileError):
            log.warning("upload refused: its parser did not finish safely", extra={
                "upload": up["id"], "reason": str(exc)})
        if isinstance(exc, DatasetError):
            why = str(exc)
        else:  # a reader bug: the client learns the file was refused, the log says why
            log.warning("dataset reader failed", exc_info=True, extra={"upload": up["id"]})
            why = f"the file cannot be read as {ext} ({type(exc).__name__})"
        _reject(app, up, src, why)
        raise Problem(422, "invalid-dataset", f"{up['filename']}: {why}",
                      headers=tus_headers()) from exc
    info["data_bytes"] = validated_bytes(info)  # what the quota counts
    return info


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
    app.state.upload_locks.pop(up["id"], None)


def recover(app) -> None:
    """At start-up: expire the stale uploads, cut part files back to their committed offsets,
    and finish uploads whose last byte arrived before a crash. One bad record never stops the
    start: it is rejected (or, on a full disk, left for the next try) and the rest go on."""
    store, s = app.state.store, app.state.settings

    def cut(app, up: dict) -> None:
        part = s.data_dir / "uploads" / f"{up['id']}.part"
        if part.exists() and part.stat().st_size > up["offset"]:
            os.truncate(part, up["offset"])

    for up in store.expired_uploads(now()):
        _recover_one(app, up, expire)
    for up in store.all("SELECT * FROM uploads WHERE state = 'uploading'"):
        _recover_one(app, up, cut)
    for up in store.pending_complete_uploads():
        _recover_one(app, up, finalize)


def _recover_one(app, up: dict, step) -> None:
    try:
        step(app, up)
    except Problem:
        pass  # finalize closed the upload (rejected) and logged why
    except Exception as exc:
        if disk_full(exc):  # not the upload's fault: it stays as it is for the next start
            log.warning("upload recovery postponed: the disk is full",
                        extra={"upload": up["id"]})
            return
        log.exception("upload recovery failed; rejecting it", extra={"upload": up["id"]})
        with contextlib.suppress(Exception):
            app.state.store.end_upload(up["id"], "rejected",
                                       error=f"start-up recovery failed ({type(exc).__name__})")
