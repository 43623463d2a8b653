"""One live acquisition: its request, state, moments, journal and checkpoints, and previews.

Times are seconds of ``time.time()`` (``created``, ``last_push``, ``ended``) or of
``time.monotonic()`` (checkpoint and preview pacing); lengths are in the request's unit.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.files.dataset_files import header_dataset
from cpi_cl.system.atomic import atomic_path

from .. import logs
from ..problems import Problem, not_found
from ..store import now
from ..times import rfc3339
from .events import Changes
from .inputs import LiveRequest, layouts_of, pair, plan_of, storage_dtype, storage_shape
from .moments import Moments, finish_gamma, half_difference
from .previews import Preview, Previewer, depth_of, noise_of

if TYPE_CHECKING:
    from .manager import LiveManager

log = logs.get("live")

MAX_JOURNAL_BYTES = 256 << 20  #: a checkpoint is written once the journal holds this much
STATE_FILE = "acquisition.json"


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
        self.la, self.lb = layouts_of(r)
        self.dtype = storage_dtype(r.dtype)
        self.wire = self.dtype.newbyteorder("<")
        self.single = r.shape_b is None  #: one sensor: D_B is roi_b of D_A's frames
        self.store_a = storage_shape(r.shape_a, r.dtype)
        self.store_b = None if self.single else storage_shape(r.shape_b, r.dtype)
        self.frame_bytes_a = int(np.prod(self.store_a)) * self.dtype.itemsize
        self.frame_bytes_b = 0 if self.single else int(np.prod(self.store_b)) * \
            self.dtype.itemsize
        fit = max(1, manager.max_body // (self.frame_bytes_a + self.frame_bytes_b))
        self.max_block_frames = min(fit, r.max_block_frames or fit)
        self.gamma_shape = (*self.la.shape, *self.lb.shape)
        self.plan = plan_of(r)
        self.template = header_dataset({
            "shape": list(self.gamma_shape), "pitch_a": list(self.la.pitch),
            "pitch_b": list(self.lb.pitch), "offset_a": list(pair(r.offset_a)),
            "offset_b": list(pair(r.offset_b))}).with_unit(r.unit)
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
        self.changes = Changes()  #: bumped on every change of state or frame count

    @property
    def version(self) -> int:
        """Bumped on every change of state, frame count or preview."""
        return self.changes.version

    def changed(self) -> None:
        """Announce a change to the event streams."""
        self.changes.bump()

    def release(self) -> None:
        """Close the moments and drop the preview buffers (finished, removed); call with the
        lock held."""
        if self.moments is not None:
            self.moments.close()
            self.moments = None
        self._buffers = None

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
                    self.changed()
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
                raise not_receiving(self)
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
            self.changed()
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
        self.changed()

    def preview_doc(self, base: str) -> dict | None:
        p = self.preview
        if p is None:
            return None
        href = f"{base}/live/{self.id}"
        planes = []
        for k, (pl, nz, sg) in enumerate(zip(p.stack.planes, p.noise, p.signal, strict=True)):
            planes.append({"index": k, "z": pl.z, "shape": list(pl.image.shape),
                           "x": axis_doc(pl.x), "y": None if pl.y is None else axis_doc(pl.y),
                           "signal": finite(sg), "noise": finite(nz),
                           "snr": finite(sg / nz) if nz else None,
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


def not_receiving(acq: Acquisition) -> Problem:
    """The problem of a push to an acquisition that takes no frames (any more)."""
    if acq.state == "deleted":
        return not_found("live-acquisition", acq.id)
    if acq.state == "expired":
        return Problem(410, "live-expired", f"acquisition {acq.id} expired after "
                       f"{acq.request.expire_seconds:g} s without frames; it kept its "
                       f"{acq.frames} frames: finish it (POST /live/{acq.id}/finish)",
                       frames=acq.frames)
    return Problem(409, "live-finished", f"acquisition {acq.id} is finished (dataset "
                   f"{acq.dataset})", frames=acq.frames)


def axis_doc(c) -> dict:
    """A plane's pixel centres as ``{first, step, n}`` (in the acquisition's unit)."""
    return {"first": float(c[0]), "step": float(c[1] - c[0]) if len(c) > 1 else 0.0,
            "n": len(c)}


def finite(v: float | None) -> float | None:
    """``v``, or None when it is missing or not finite (JSON has no NaN)."""
    return None if v is None or not math.isfinite(v) else float(v)
