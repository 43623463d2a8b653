"""``/live``: acquisitions whose frames are pushed while they are taken, with live previews.

``POST /live`` (JSON :class:`LiveRequest`: detector shapes, frame dtype, pitches, unit, ROIs,
binning, kappa, optics and planes as for ``refocus``) creates an acquisition; its id names it in
every other route. Frames are pushed in blocks::

    POST /live/{id}/frames
    Content-Type: application/octet-stream
    Live-Frame-Offset: K            (optional: index of the block's first frame, 0-based)
    body: N frames of D_A, then N frames of D_B

Each detector's frames are C-order ``[N, h, w]`` (``[N, w]`` for 1D detectors) of the declared
dtype, little-endian, full sensor (the ROI and binning are applied by the server), so the body
has ``N * (frame_bytes_a + frame_bytes_b)`` bytes (``GET /live/{id}`` gives both sizes and the
largest block, ``max_block_frames``). ``dtype: "bit1"`` declares bit-packed 1-bit frames: each
row of ``w`` pixels is ``ceil(w / 8)`` bytes, most significant bit first, padded to a whole byte
(``np.packbits(frames, axis=-1)``, the layout ``cpi-cl correlate --bit-packed`` reads); they are
counted exactly by AND + popcount (:class:`~cpi_cl.correlation.binary.BinaryCorrelator`) and
Gamma is the float64 definition rounded once (:mod:`.live_state`). With ``shape_b``
omitted (null), D_A and D_B are ``roi_a`` and ``roi_b`` of the one sensor ``shape_a``: the body
is N frames of that sensor, pushed once (``frame_bytes_b`` is 0).

A block is appended to the acquisition's journal in the data folder (fsynced), merged into the
running moments exactly as ``cpi-cl correlate`` merges a chunk (:mod:`.live_state`), and
only then acknowledged; every ``checkpoint_seconds`` the moments are checkpointed atomically and
the journal emptied. An acknowledged frame survives a killed server, which resumes every
acquisition from its checkpoint and journal at start-up. With ``Live-Frame-Offset`` a retried
block is never counted twice: an offset equal to the frame count appends, a block that lies
wholly below it is acknowledged again without being added (``duplicate: true``), anything else
is 409 with the count.

Every ``preview_every`` frames (and, with ``preview_seconds``, also when that many seconds
passed since the last preview and frames came in since) the current Gamma is refocused at the
planes with one prepared operator per acquisition (:mod:`.live_preview`), with a per-plane
noise estimate from the two interleaved half-sums (even and odd blocks of ``noise_block``
frames) and a depth map; ``GET /live/{id}/events`` (Server-Sent Events) announces each one
(``event: preview``, JSON data) and every change of state (``event: state``). The images
download as ``/live/{id}/planes/{k}.png`` or ``.npy``, ``/live/{id}/depth.png`` / ``.npy``, the
current Gamma as ``/live/{id}/gamma.npy``.

``POST /live/{id}/finish`` writes the HDF5 dataset file (``cpi-cl correlate``'s layout, its
diagnostics included) and registers it as a dataset with the acquisition's id, optionally
submitting a refocus job at the acquisition's planes. An acquisition that gets no frames for
``expire_seconds`` expires: it takes no more frames but keeps its moments, and can still be
finished. An expired or finished acquisition is removed ``retention_seconds`` (default 7 days)
after it expired or finished: its folder under ``data_dir/live`` (moments checkpoint, journal,
state) is deleted and it leaves ``GET /live`` (a finished one's dataset stays). ``GET /live``
lists the caller's acquisitions, newest first. Auth as every route (another user's acquisition
is a 404); quota and free space are checked when it is created (its dataset's size is known from
the geometry) and again at finish."""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import threading
import time
from pathlib import Path
from typing import Annotated, Literal

import anyio
import numpy as np
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.requests import ClientDisconnect

from cpi_cl.correlation import ArraySource, Binning, DetectorLayout, Roi, resolve_layout
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset_files import header_dataset, inspect, validated_bytes
from cpi_cl.request.requests import InputError, build_plan
from cpi_cl.request.schema import RefocusInputs
from cpi_cl.system.atomic import atomic_path
from cpi_cl.system.hashing import sha256_file

from . import logs
from .auth import Caller, Principal
from .guard import Guard
from .live_preview import (
    Preview,
    Previewer,
    depth_of,
    depth_png,
    noise_of,
    npy_bytes,
    plane_png,
)
from .live_state import (
    Moments,
    finish_gamma,
    half_difference,
    remove_checkpoint,
    result_of,
)
from .problems import Problem, not_found
from .store import OverQuota, new_id, now
from .times import rfc3339
from .urls import base_url

router = APIRouter(tags=["live"])
log = logs.get("live")

MAX_BODY_BYTES = 64 << 20  #: bytes of one frames block (also bounded by --max-upload-bytes)
MAX_JOURNAL_BYTES = 256 << 20  #: a checkpoint is written once the journal holds this much
MAX_GAMMA_BYTES = 256 << 20  #: float32 Gamma of one acquisition (it is held ~5 times)
#: environment variable that raises (or lowers) MAX_GAMMA_BYTES for one server (bytes)
MAX_GAMMA_ENV = "CPI_CL_LIVE_MAX_GAMMA_BYTES"
MAX_SENSOR_SIDE = 16384
MAX_PER_USER = 4  #: acquisitions receiving frames, per user
MAX_TOTAL = 32  #: acquisitions held by the server
READ_CHUNK_TIMEOUT = 60.0
#: what the correlation reads (cpi_cl.correlation); ``bit1``: bit-packed 1-bit frames
DTYPES = ("uint8", "uint16", "float32", "bit1")
STATE_FILE = "acquisition.json"
FRAMES_PATH = "/frames"


class LiveRequest(RefocusInputs):
    """``POST /live``: the acquisition's geometry, the planes of its previews, and its pace.

    Lengths (pitches, offsets, optics, z) are in ``unit``. Shapes are the full sensors in
    pixels, ``[h, w]`` for image sensors or ``[w]`` for 1D detectors (both detectors alike)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    dataset: Annotated[None, Field(description="not used: the acquisition becomes the "
                                   "dataset")] = None
    shape_a: Annotated[list[Annotated[int, Field(ge=1, le=MAX_SENSOR_SIDE)]],
                       Field(min_length=1, max_length=2)]
    shape_b: Annotated[list[Annotated[int, Field(ge=1, le=MAX_SENSOR_SIDE)]] | None,
                       Field(min_length=1, max_length=2, description="D_B's sensor; null: "
                             "D_A and D_B are roi_a and roi_b of the one sensor shape_a, "
                             "whose frames are pushed once")] = None
    dtype: Literal[DTYPES] = "uint16"  # type: ignore[valid-type]
    pitch_a: Annotated[float, Field(gt=0)] | Annotated[
        list[Annotated[float, Field(gt=0)]], Field(min_length=2, max_length=2)] = 1.0
    pitch_b: Annotated[float, Field(gt=0)] | Annotated[
        list[Annotated[float, Field(gt=0)]], Field(min_length=2, max_length=2)] = 1.0
    offset_a: float | Annotated[list[float], Field(min_length=2, max_length=2)] = 0.0
    offset_b: float | Annotated[list[float], Field(min_length=2, max_length=2)] = 0.0
    roi_a: Annotated[list[int] | None, Field(min_length=4, max_length=4,
                                             description="[x, y, w, h] of D_A")] = None
    roi_b: Annotated[list[int] | None, Field(min_length=4, max_length=4,
                                             description="[x, y, w, h] of D_B")] = None
    binning: Annotated[int | None, Field(ge=1, le=64)] = None
    kappa: Literal[0, 1] = 1
    preview_every: Annotated[int, Field(ge=1, le=10**9, description="frames between "
                                        "previews")] = 256
    preview_seconds: Annotated[float | None, Field(gt=0, le=86400, description="also a "
                               "preview when this many seconds passed since the last one and "
                               "frames came in since")] = None
    retention_seconds: Annotated[float, Field(ge=0, le=365 * 86400, description="an expired "
                                 "or finished acquisition is removed this long after it "
                                 "expired or finished (its files too; a finished one's "
                                 "dataset stays)")] = 7 * 86400.0
    noise_block: Annotated[int, Field(ge=1, le=10**6, description="frames per block of the "
                                      "even/odd half-sums")] = 32
    expire_seconds: Annotated[float, Field(gt=0, le=30 * 86400)] = 600.0
    max_block_frames: Annotated[int | None, Field(ge=1, le=10**7)] = None
    checkpoint_seconds: Annotated[float, Field(ge=0, le=86400, description="seconds between "
                                  "checkpoints of the moments (0: after every block); blocks "
                                  "in between are journalled before they are acknowledged")
                                  ] = 30.0


class FinishRequest(BaseModel):
    """``POST /live/{id}/finish``: ``refocus`` also submits a refocus job at the planes."""

    model_config = ConfigDict(extra="forbid")
    refocus: bool = False


def _refocus_inputs(req: LiveRequest, dataset: str) -> dict:
    """The ``refocus`` inputs of ``req``'s planes for dataset ``dataset``."""
    fields = set(RefocusInputs.model_fields) - {"dataset"}
    return {**req.model_dump(include=fields, exclude_none=True), "dataset": dataset}


def _plan(req: LiveRequest):
    return build_plan(_refocus_inputs(req, "live"), four_d=len(req.shape_a) == 2)


def _pair(v) -> tuple[float, float]:
    return (float(v[0]), float(v[1])) if isinstance(v, list) else (float(v), float(v))


def storage_shape(shape: list[int], dtype: str) -> tuple[int, ...]:
    """One frame's storage shape: ``shape``, or for ``bit1`` the rows packed to
    ``ceil(w / 8)`` bytes (MSB first, as :mod:`cpi_cl.correlation.sources` reads them)."""
    if dtype != "bit1":
        return tuple(shape)
    from cpi_cl.correlation.sources import packed_row_bytes

    return (*shape[:-1], packed_row_bytes(shape[-1]))


def storage_dtype(dtype: str) -> np.dtype:
    return np.dtype(np.uint8 if dtype == "bit1" else dtype)


def _layouts(req: LiveRequest) -> tuple[DetectorLayout, DetectorLayout]:
    shape_b = req.shape_a if req.shape_b is None else req.shape_b
    if len(req.shape_a) != len(shape_b):
        raise Problem(400, "invalid-geometry", "shape_a and shape_b must both be [h, w] or "
                      "both [w]")
    out = []
    b = req.binning or 1
    dt = storage_dtype(req.dtype)
    for name, shape, roi, pitch in (("a", req.shape_a, req.roi_a, req.pitch_a),
                                    ("b", shape_b, req.roi_b, req.pitch_b)):
        try:
            probe = ArraySource(np.broadcast_to(np.zeros((), dt),
                                                (1, *storage_shape(shape, req.dtype))),
                                name=f"D_{name.upper()}",
                                packed_width=shape[-1] if req.dtype == "bit1" else None)
            binning = Binning(1 if len(shape) == 1 else b, b)
            r = None if roi is None else (Roi(*roi) if len(shape) == 2 else
                                          Roi(roi[0], 0, roi[2], 1))
            out.append(resolve_layout(name, probe, r, binning, _pair(pitch)))
        except CPIError as exc:
            raise Problem(400, "invalid-geometry", str(exc)) from exc
    return out[0], out[1]


# ------------------------------------------------------------------------------------------------
class Acquisition:
    """One acquisition: its request, state, moments (under ``lock``) and latest preview."""

    def __init__(self, manager: LiveManager, row: dict) -> None:
        self.manager = manager
        self.id: str = row["id"]
        self.user: str = row["user"]
        self.request = LiveRequest.model_validate(row["request"])
        self.created: float = row["created"]
        self.state: str = row["state"]
        self.last_push: float = row.get("last_push") or row["created"]
        self.dataset: str | None = row.get("dataset")
        self.job: str | None = row.get("job")
        #: time it expired or finished (retention counts from it)
        self.ended: float | None = row.get("ended")
        self.folder: Path = manager.root / self.id
        r = self.request
        self.la, self.lb = _layouts(r)
        self.dtype = storage_dtype(r.dtype)
        self.wire = self.dtype.newbyteorder("<")
        self.single = r.shape_b is None  #: one sensor: D_B is roi_b of D_A's frames
        self.store_a = storage_shape(r.shape_a, r.dtype)
        self.store_b = None if self.single else storage_shape(r.shape_b, r.dtype)
        self.frame_bytes_a = int(np.prod(self.store_a)) * self.dtype.itemsize
        self.frame_bytes_b = 0 if self.single else int(np.prod(self.store_b)) * \
            self.dtype.itemsize
        pair = self.frame_bytes_a + self.frame_bytes_b
        fit = max(1, manager.max_body // pair)
        self.max_block_frames = min(fit, r.max_block_frames or fit)
        self.gamma_shape = (*self.la.shape, *self.lb.shape)
        self.plan = _plan(r)
        self.template = header_dataset({
            "shape": list(self.gamma_shape), "pitch_a": list(self.la.pitch),
            "pitch_b": list(self.lb.pitch), "offset_a": list(_pair(r.offset_a)),
            "offset_b": list(_pair(r.offset_b))}).with_unit(r.unit)
        self.previewer = Previewer(manager.engine, self.template, self.plan)
        self.lock = threading.Lock()
        self.busy = False  #: a push is being received or merged
        self.moments: Moments | None = None
        if self.state != "finished":
            self.moments = self._restore()
        self.checkpointed = time.monotonic()
        self.frames = row.get("frames", 0) if self.moments is None else self.moments.n
        self.preview: Preview | None = None
        self.preview_error: str | None = None
        self.seq = 0
        self.asked: float | None = None  #: push time of the first frame not yet previewed
        self.preview_at = time.monotonic()  #: when the last preview was asked for
        self._buffers: tuple[np.ndarray, ...] | None = None  #: the previews' Gamma buffers
        self.version = 0  #: bumped on every change of state or frame count

    # -- persistence -------------------------------------------------------------------------
    def row(self) -> dict:
        return {"format": "cpi-cl-live/1", "id": self.id, "user": self.user,
                "request": self.request.model_dump(mode="json"), "created": self.created,
                "state": self.state, "last_push": self.last_push, "frames": self.frames,
                "dataset": self.dataset, "job": self.job, "ended": self.ended}

    def save(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.folder / STATE_FILE, overwrite=True) as tmp:
            tmp.write_text(json.dumps(self.row()))

    # -- state -------------------------------------------------------------------------------
    @property
    def expires(self) -> float:
        return self.last_push + self.request.expire_seconds

    @property
    def removed_at(self) -> float | None:
        """When an expired or finished acquisition is reaped (``retention_seconds`` after it
        ended); None while it receives frames."""
        if self.state == "expired":
            return (self.ended or self.expires) + self.request.retention_seconds
        if self.state == "finished":
            return (self.ended or self.last_push) + self.request.retention_seconds
        return None

    def preview_due_by_time(self, t: float) -> bool:
        """``preview_seconds`` passed since the last preview was asked for and frames came in
        since (``t``: ``time.monotonic()``)."""
        ps = self.request.preview_seconds
        return ps is not None and self.asked is not None and t - self.preview_at >= ps

    def check_expiry(self, t: float | None = None) -> None:
        if self.state == "receiving" and (t or now()) > self.expires:
            with self.lock:
                if self.state == "receiving":
                    self.state = "expired"
                    self.ended = now()
                    self._buffers = None  # no more previews
                    self.version += 1
                    self.save()
                    log.info("live acquisition expired", extra={"live": self.id,
                                                                "frames": self.frames})

    def pair_bytes(self) -> int:
        return self.frame_bytes_a + self.frame_bytes_b

    def max_body(self) -> int:
        return self.max_block_frames * self.pair_bytes()

    def frames_of(self, data: bytearray) -> tuple[np.ndarray, np.ndarray]:
        n = len(data) // self.pair_bytes()
        flat = np.frombuffer(data, dtype=self.wire)
        split = n * self.frame_bytes_a // self.dtype.itemsize
        a = flat[:split].reshape(n, *self.store_a)
        if not self.wire.isnative:
            a = a.astype(self.dtype)
        if self.single:
            return a, a
        b = flat[split:].reshape(n, *self.store_b)
        if not self.wire.isnative:
            b = b.astype(self.dtype)
        return a, b

    def _restore(self) -> Moments:
        return Moments.restore(self.folder, self.la, self.lb, self.dtype,
                               self.request.noise_block, self.frames_of)

    def checkpoint(self, force: bool = False) -> None:
        """Checkpoint the moments when due (``checkpoint_seconds``, or a journal of
        :data:`MAX_JOURNAL_BYTES`), or now with ``force`` if the journal holds anything; call
        with the lock held. A failure is logged: the journal still holds every block."""
        m = self.moments
        if m is None:
            return
        journal = m.journal_bytes(self.folder)
        due = journal > 0 and (force or journal >= MAX_JOURNAL_BYTES or time.monotonic()
                               - self.checkpointed >= self.request.checkpoint_seconds)
        if not due:
            return
        try:
            m.checkpoint(self.folder)
            self.checkpointed = time.monotonic()
        except Exception:
            log.warning("live checkpoint failed; the journal keeps the frames", exc_info=True,
                        extra={"live": self.id})

    def push(self, data: bytearray, offset: int | None) -> dict:
        """Merge one block (under the lock), journal it, then acknowledge it."""
        n_new = len(data) // self.pair_bytes()
        with self.lock:
            if self.state != "receiving":
                raise _not_receiving(self)
            have = self.moments.n
            if offset is not None and offset != have:
                if offset + n_new <= have:
                    return {"frames": have, "accepted": 0, "duplicate": True}
                raise Problem(409, "frame-offset-mismatch",
                              f"Live-Frame-Offset {offset} does not match the acquisition's "
                              f"{have} frames", frames=have)
            a, b = self.frames_of(data)
            if self.dtype.kind == "f" and not (np.isfinite(a).all() and np.isfinite(b).all()):
                raise Problem(422, "invalid-frames", "the block has NaN or Inf values; none of "
                              "its frames were kept", frames=have)
            before = self.moments.journal(self.folder, data, n_new)
            try:
                self.moments.add(a, b)
            except BaseException:
                # nothing of a refused block is kept: back to the checkpoint and journal
                self.moments.unjournal(self.folder, before)
                self.moments.close()
                self.moments = self._restore()
                raise
            self.checkpoint()
            self.frames = self.moments.n
            t = now()
            self.last_push = t
            self.save()
            self.version += 1
            every = self.request.preview_every
            if self.asked is None:
                self.asked = t
            due = self.frames // every > have // every or \
                self.preview_due_by_time(time.monotonic())
        if due:
            self.manager.ask_preview(self)
        return {"frames": self.frames, "accepted": n_new, "duplicate": False}

    # -- previews ----------------------------------------------------------------------------
    def refresh(self) -> None:
        """Refocus the current Gamma (and the half difference) at every plane."""
        t0 = time.perf_counter()
        shape = (self.la.n_pix, self.lb.n_pix)
        if self._buffers is None and not (self.la.packed and self.lb.packed):
            # even, odd, total: reused by every preview (fresh arrays cost their page faults)
            self._buffers = tuple(np.empty(shape, np.float32) for _ in range(3))
        bufs = self._buffers
        with self.lock:
            if self.moments is None or self.moments.n == 0:
                return
            snap = self.moments.snapshot(None if bufs is None else bufs[:2])
            asked, self.asked = self.asked, None
        kappa = self.request.kappa
        (me, se), (mo, so) = snap.even, snap.odd
        both = se.n > 0 and so.n > 0
        # keep the halves for their difference: merge into a copy (binary: the exact counts)
        m, s = snap.total(None if bufs is None else bufs[2]) if both else snap.merged()
        gamma = finish_gamma(m, s, kappa).reshape(self.gamma_shape)
        images = self.previewer.apply(gamma)
        del m, gamma
        diff = half_difference(me, se, mo, so, kappa) if both else None
        frames = snap.n
        del snap, mo
        diff_images = None if diff is None else self.previewer.apply(
            diff.reshape(self.gamma_shape))
        stack = self.previewer.stack(images)
        try:
            vol, dm = depth_of(stack)
        except CPIError:
            vol, dm = None, None
        noise = noise_of(diff_images, len(images))
        signal = [float(np.std(img, dtype=np.float64)) for img in images]
        self.seq += 1
        self.preview = Preview(self.seq, frames, images, noise, signal, stack, dm, vol,
                               seconds=time.perf_counter() - t0, done=now(), pushed=asked)
        self.preview_error = None
        self.version += 1

    def preview_doc(self, base: str) -> dict | None:
        p = self.preview
        if p is None:
            return None
        href = f"{base}/live/{self.id}"
        planes = []
        for k, (pl, nz, sg) in enumerate(zip(p.stack.planes, p.noise, p.signal, strict=True)):
            planes.append({"index": k, "z": pl.z, "shape": list(pl.image.shape),
                           "signal": _finite(sg), "noise": _finite(nz),
                           "snr": _finite(sg / nz) if nz else None,
                           "png": f"{href}/planes/{k}.png?seq={p.seq}",
                           "npy": f"{href}/planes/{k}.npy?seq={p.seq}"})
        return {"seq": p.seq, "frames": p.frames, "time": rfc3339(p.done),
                "seconds": round(p.seconds, 4),
                "latency_s": None if p.pushed is None else round(p.done - p.pushed, 4),
                "device": self.previewer.device, "operator_builds": self.previewer.builds,
                "planes": planes,
                "depth": None if p.depth is None else {
                    "png": f"{href}/depth.png?seq={p.seq}",
                    "npy": f"{href}/depth.npy?seq={p.seq}"}}

    def describe(self, base: str) -> dict:
        r = self.request
        href = f"{base}/live/{self.id}"
        return {
            "id": self.id, "user": self.user, "state": self.state, "frames": self.frames,
            "created": rfc3339(self.created), "last_push": rfc3339(self.last_push),
            "expires": rfc3339(self.expires) if self.state == "receiving" else None,
            "dtype": r.dtype, "shape_a": r.shape_a, "shape_b": r.shape_b,
            "frame_bytes_a": self.frame_bytes_a, "frame_bytes_b": self.frame_bytes_b,
            "max_block_frames": self.max_block_frames, "max_body_bytes": self.max_body(),
            "gamma_shape": list(self.gamma_shape), "kappa": r.kappa, "unit": self.template.unit,
            "planes": [p.z for p in self.plan.planes], "preview_every": r.preview_every,
            "noise_block": r.noise_block, "expire_seconds": r.expire_seconds,
            "preview_seconds": r.preview_seconds, "retention_seconds": r.retention_seconds,
            "removed_at": None if self.removed_at is None else rfc3339(self.removed_at),
            "single_sensor": self.single, "storage_shape_a": list(self.store_a),
            "storage_shape_b": None if self.store_b is None else list(self.store_b),
            "dataset": self.dataset, "job": self.job, "preview_error": self.preview_error,
            "preview": self.preview_doc(base),
            "links": [{"href": href, "rel": "self"},
                      {"href": f"{href}/events", "rel": "events", "type": "text/event-stream"},
                      {"href": f"{base}/static/live.html#live={self.id}", "rel": "alternate",
                       "type": "text/html"}],
        }


def _not_receiving(acq: Acquisition) -> Problem:
    if acq.state == "deleted":
        return not_found("live-acquisition", acq.id)
    if acq.state == "expired":
        return Problem(410, "live-expired", f"acquisition {acq.id} expired after "
                       f"{acq.request.expire_seconds:g} s without frames; it kept its "
                       f"{acq.frames} frames: finish it (POST /live/{acq.id}/finish)",
                       frames=acq.frames)
    return Problem(409, "live-finished", f"acquisition {acq.id} is finished (dataset "
                   f"{acq.dataset})", frames=acq.frames)


# ------------------------------------------------------------------------------------------------
class LiveManager:
    """Every acquisition of the server, the preview thread and the expiry thread."""

    def __init__(self, app) -> None:
        self.app = app
        s = app.state.settings
        self.settings = s
        self.root: Path = s.data_dir / "live"
        self.engine = s.engine
        self.max_body = min(MAX_BODY_BYTES, s.max_upload_bytes)
        self.max_gamma = _max_gamma_bytes()
        self.acqs: dict[str, Acquisition] = {}
        self._mutex = threading.Lock()
        self._wake = threading.Condition()
        self._queue: dict[str, None] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.tick = 1.0  #: seconds between passes of the expiry thread

    # -- life --------------------------------------------------------------------------------
    def start(self) -> None:
        """Resume every acquisition found under ``data_dir/live`` (from its checkpoint)."""
        self.root.mkdir(mode=0o700, exist_ok=True)
        store = self.app.state.store
        for folder in sorted(self.root.iterdir()):
            file = folder / STATE_FILE
            if not file.is_file():
                continue
            try:
                row = json.loads(file.read_text())
                acq = Acquisition(self, row)
                if acq.state != "finished" and store.dataset(acq.id) is not None:
                    acq.state, acq.dataset = "finished", acq.id  # crashed after registering
                    acq.moments = None
                    acq.save()
                    remove_checkpoint(folder)
            except Exception:
                log.exception("live acquisition not resumed", extra={"live": folder.name})
                continue
            self.acqs[acq.id] = acq
            log.info("live acquisition resumed", extra={"live": acq.id, "frames": acq.frames,
                                                        "state": acq.state})
            if acq.frames and acq.state != "finished":
                self.ask_preview(acq)
        for target in (self._preview_loop, self._expiry_loop):
            t = threading.Thread(target=target, daemon=True, name=f"live-{target.__name__}")
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for t in self._threads:
            t.join(timeout=30)
        for acq in self.acqs.values():
            if acq.moments is not None:
                with acq.lock:
                    acq.checkpoint(force=True)  # a quicker start next time
                    acq.moments.close()

    # -- lookup ------------------------------------------------------------------------------
    def get(self, who: Principal, acq_id: str) -> Acquisition:
        acq = self.acqs.get(acq_id)
        if acq is None or not who.owns({"user": acq.user}):
            raise not_found("live-acquisition", acq_id)
        acq.check_expiry()
        return acq

    def create(self, who: Principal, req: LiveRequest) -> Acquisition:
        s, store = self.settings, self.app.state.store
        la, lb = _layouts(req)
        gamma_bytes = 4 * la.n_pix * lb.n_pix
        limit = min(self.max_gamma, s.max_dataset_bytes)
        if gamma_bytes > limit:
            raise Problem(413, "gamma-too-large",
                          f"Gamma {la.shape} x {lb.shape} would take {gamma_bytes} bytes; a live "
                          f"acquisition holds at most {limit} (bin more or use smaller ROIs; "
                          f"the server's ${MAX_GAMMA_ENV} raises the limit)",
                          max_bytes=limit)
        try:
            plan = _plan(req)
            from cpi_cl.model.planes import plan_layouts

            plan_layouts(header_dataset({
                "shape": [*la.shape, *lb.shape], "pitch_a": list(la.pitch),
                "pitch_b": list(lb.pitch), "offset_a": list(_pair(req.offset_a)),
                "offset_b": list(_pair(req.offset_b))}), plan)
        except InputError as exc:
            raise Problem(400, exc.kind, str(exc)) from exc
        except CPIError as exc:
            raise Problem(400, "no-valid-plane", f"no valid plane for this geometry: {exc}") \
                from exc
        charge = _charge(la, lb)
        with self._mutex:
            mine = [a for a in self.acqs.values() if a.user == who.user and a.state != "finished"]
            if sum(a.state == "receiving" for a in mine) >= MAX_PER_USER:
                raise Problem(429, "too-many-live-acquisitions",
                              f"{MAX_PER_USER} of your acquisitions are receiving frames; "
                              "finish one first", headers={"Retry-After": "5"})
            if sum(a.state != "finished" for a in self.acqs.values()) >= MAX_TOTAL:
                raise Problem(503, "live-capacity", "the server holds its maximum of "
                              f"{MAX_TOTAL} live acquisitions; retry later",
                              headers={"Retry-After": "60"})
            pending = self._promised(who.user)
            used = store.user_bytes(who.user)
            if used + pending + charge > s.quota_bytes:
                raise Problem(413, "quota-exceeded",
                              f"user {who.user} uses {used} of {s.quota_bytes} bytes (and "
                              f"{pending} are promised to live acquisitions); this one's dataset "
                              f"would take {charge} more")
            free = shutil.disk_usage(s.data_dir).free
            if free - 3 * (charge + pending) < s.min_free_bytes:
                raise Problem(413, "insufficient-storage",
                              f"the server has {free} bytes free and keeps {s.min_free_bytes} "
                              f"in reserve; this acquisition needs about {3 * charge}")
            t = now()
            row = {"id": new_id(), "user": who.user, "request": req.model_dump(mode="json"),
                   "created": t, "state": "receiving", "last_push": t, "frames": 0}
            acq = Acquisition(self, row)
            acq.save()
            self.acqs[acq.id] = acq
        log.info("live acquisition created", extra={"live": acq.id, "user": who.user,
                                                    "gamma": list(acq.gamma_shape),
                                                    "planes": len(plan.planes)})
        return acq

    def promised_bytes(self, user: str) -> int:
        """Bytes of quota ``user``'s live acquisitions not finished yet reserve: what their
        datasets will count (:func:`_charge`). Uploads are checked against the quota beside
        them (``.tus``), so an acquisition created within the quota finishes within it."""
        with self._mutex:
            return self._promised(user)

    def _promised(self, user: str) -> int:
        return sum(_charge(a.la, a.lb) for a in self.acqs.values()
                   if a.user == user and a.state != "finished")

    # -- previews ----------------------------------------------------------------------------
    def ask_preview(self, acq: Acquisition) -> None:
        acq.preview_at = time.monotonic()
        with self._wake:
            self._queue[acq.id] = None
            self._wake.notify_all()

    def _preview_loop(self) -> None:
        while not self._stop.is_set():
            with self._wake:
                while not self._queue and not self._stop.is_set():
                    self._wake.wait(1.0)
                if self._stop.is_set():
                    return
                acq_id = next(iter(self._queue))
                del self._queue[acq_id]
            acq = self.acqs.get(acq_id)
            if acq is None:
                continue
            try:
                acq.refresh()
            except Exception as exc:
                acq.preview_error = f"{type(exc).__name__}: {exc}"
                acq.version += 1
                log.exception("live preview failed", extra={"live": acq_id})

    def _expiry_loop(self) -> None:
        """Once a second: expire idle acquisitions, ask for the previews ``preview_seconds``
        made due, reap what outlived its retention."""
        while not self._stop.wait(self.tick):
            t = now()
            for acq in list(self.acqs.values()):
                try:
                    acq.check_expiry(t)
                    if acq.state == "receiving" and acq.preview_due_by_time(time.monotonic()):
                        self.ask_preview(acq)
                    gone = acq.removed_at
                    if gone is not None and t >= gone:
                        self.reap(acq)
                except Exception:
                    log.exception("live expiry failed", extra={"live": acq.id})

    def reap(self, acq: Acquisition) -> None:
        """Remove an acquisition past its retention: its folder (moments, journal, state) and
        its entry; a finished acquisition's dataset is not touched."""
        with acq.lock:
            if acq.moments is not None:
                acq.moments.close()
                acq.moments = None
            acq._buffers = None
            was = acq.state
            acq.state = "finished" if acq.dataset else "deleted"
            acq.version += 1
            self.acqs.pop(acq.id, None)
            shutil.rmtree(acq.folder, ignore_errors=True)
        log.info("live acquisition removed after its retention",
                 extra={"live": acq.id, "state": was, "frames": acq.frames})

    # -- finish ------------------------------------------------------------------------------
    def finish(self, acq: Acquisition) -> None:
        """Write and register the dataset (id = the acquisition's); idempotent."""
        s, store = self.settings, self.app.state.store
        with acq.lock:
            if acq.state == "finished":
                return
            if acq.moments is None or acq.moments.n == 0:
                raise Problem(409, "no-frames", f"acquisition {acq.id} has no frames yet")
            snap = acq.moments.snapshot()
            r = acq.request
            res = result_of(snap, acq.la, acq.lb, kappa=r.kappa, offset_a=_pair(r.offset_a),
                            offset_b=_pair(r.offset_b),
                            meta={"compute_path": "live", "device": "live acquisition",
                                  "path_reason": "frames pushed to POST /live/{id}/frames"})
            res.unit = acq.template.unit
            res.stats = {"live": {"acquisition": acq.id, "frames": snap.n,
                                  "noise_block": r.noise_block,
                                  "created": rfc3339(acq.created)}}
            res.inputs = [{"detector": "a", "source": f"live:{acq.id}", "file": None,
                           "sha256": None, "frames_used": snap.n, "frames_in_file": snap.n,
                           "dtype": r.dtype, "frame_shape": r.shape_a},
                          {"detector": "b", "source": f"live:{acq.id}", "file": None,
                           "sha256": None, "frames_used": snap.n, "frames_in_file": snap.n,
                           "dtype": r.dtype,
                           "frame_shape": r.shape_a if acq.single else r.shape_b}]
            folder = s.data_dir / "datasets" / acq.id
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
            path = folder / "data.h5"
            from cpi_cl.correlation.h5file import write_result

            try:
                write_result(path, res, overwrite=True)
                del res
                info = inspect(path, ".h5", "gamma", {}, max_data_bytes=s.max_dataset_bytes)
                info["data_bytes"] = validated_bytes(info)
                size = path.stat().st_size
                row = {"id": acq.id, "user": acq.user, "kind": "gamma",
                       "filename": f"live-{acq.id}.h5", "path": str(path), "source": "upload",
                       "bytes": size, "sha256": sha256_file(path), "info": info,
                       "created": now()}
                try:
                    # the quota check and the insert in one transaction: an upload registered
                    # or another acquisition finished meanwhile cannot pass the same check
                    store.add_dataset(row, quota_bytes=s.quota_bytes)
                except OverQuota as exc:
                    raise Problem(413, "quota-exceeded",
                                  f"{exc.detail}; delete datasets and finish again (the "
                                  "acquisition is kept)") from exc
            except BaseException:
                shutil.rmtree(folder, ignore_errors=True)
                raise
            acq.state, acq.dataset = "finished", acq.id
            acq.ended = now()
            acq.save()
            acq.moments.close()
            acq.moments = None
            acq._buffers = None
            remove_checkpoint(acq.folder)
            acq.version += 1
        log.info("live acquisition finished", extra={"live": acq.id, "frames": acq.frames})


def _max_gamma_bytes() -> int:
    """The live Gamma limit: ``$CPI_CL_LIVE_MAX_GAMMA_BYTES`` (a positive integer of bytes)
    when set, else :data:`MAX_GAMMA_BYTES`. A live acquisition holds about 5 Gamma-sized
    float32 arrays while previews run (two halves, their snapshot, the merged copy, the half
    difference), so the host needs about 5x this much memory per acquisition."""
    import os

    raw = os.environ.get(MAX_GAMMA_ENV)
    if raw is None or raw.strip() == "":
        return MAX_GAMMA_BYTES
    if not (raw.strip().isascii() and raw.strip().isdigit()) or int(raw) < 1:
        raise CPIError(f"${MAX_GAMMA_ENV} must be a positive number of bytes, got {raw!r}")
    return int(raw)


#: HDF5 structure of a finished acquisition's file beyond its arrays (superblock, groups,
#: attributes, provenance: 23 KB measured for a 16 x 16 pair) and a chunk index allowance per
#: Gamma byte, so that the quota an acquisition reserves covers the dataset it registers
H5_OVERHEAD_BYTES = 64 << 10
H5_INDEX_FRACTION = 1 / 256


def _charge(la: DetectorLayout, lb: DetectorLayout) -> int:
    """Bytes the finished dataset will take (its quota charge, reserved at creation): Gamma,
    its float64 diagnostics images and the HDF5 file's own structure."""
    gamma = 4 * la.n_pix * lb.n_pix
    return (gamma + 8 * 4 * (la.n_pix + lb.n_pix) + H5_OVERHEAD_BYTES
            + int(gamma * H5_INDEX_FRACTION))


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
        raise _not_receiving(acq)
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
    ends after a ``finished`` state."""
    acq = await anyio.to_thread.run_sync(_manager(request).get, who, acq_id)
    base = base_url(request)

    def event(kind: str, ident: int, doc: dict) -> bytes:
        return f"event: {kind}\nid: {ident}\ndata: {json.dumps(doc)}\n\n".encode()

    async def stream():
        version, seq, beat = -1, 0, time.monotonic()
        yield b": cpi-cl live events\nretry: 2000\n\n"
        while True:
            if acq.version != version:
                version = acq.version
                acq.check_expiry()
                doc = acq.describe(base)
                yield event("state", version, {k: v for k, v in doc.items() if k != "preview"})
                if acq.preview is not None and acq.preview.seq != seq:
                    seq = acq.preview.seq
                    yield event("preview", seq, doc["preview"])
                if acq.state in ("finished", "deleted"):
                    return
                beat = time.monotonic()
            elif time.monotonic() - beat > 15:
                beat = time.monotonic()
                yield b": keep-alive\n\n"
            if await request.is_disconnected():
                return
            await asyncio.sleep(0.05)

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
    from .routes_datasets import describe

    base = base_url(request)
    job = _submit_refocus(request, who, acq) if body is not None and body.refocus else None
    out = {"live": acq.describe(base),
           "dataset": describe(request.app.state.store.dataset(acq.id), base)}
    if job is not None:
        out["job"] = job
    return out


def _submit_refocus(request: Request, who: Principal, acq: Acquisition) -> dict:
    from . import jobs
    from .processes import RefocusRequest

    body = RefocusRequest(inputs=RefocusInputs(**_refocus_inputs(acq.request, acq.id)))
    resp = jobs.execute_refocus(body, request, who, idempotency_key=f"live-{acq.id}")
    job = json.loads(resp.body)
    if acq.job != job["jobID"]:
        with acq.lock:
            acq.job = job["jobID"]
            acq.save()
            acq.version += 1
    return job


@router.delete("/live/{acq_id}", status_code=204, summary="Discard a live acquisition")
def delete_live(acq_id: str, request: Request, who: Caller) -> Response:
    """Its moments and previews are removed; a finished acquisition's dataset stays."""
    manager = _manager(request)
    acq = manager.get(who, acq_id)
    with acq.lock:
        if acq.moments is not None:
            acq.moments.close()
            acq.moments = None
            acq._buffers = None
        acq.state = "finished" if acq.dataset else "deleted"
        acq.version += 1
        manager.acqs.pop(acq.id, None)
        shutil.rmtree(acq.folder, ignore_errors=True)
    return Response(status_code=204)


def _finite(v: float | None) -> float | None:
    """``v``, or None when it is missing or not finite (JSON has no NaN)."""
    return None if v is None or not math.isfinite(v) else float(v)
