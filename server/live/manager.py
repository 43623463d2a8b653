"""Every live acquisition of a server: creation within the limits and the quota, the preview
and expiry threads, finishing into a dataset, removal after the retention time.

Sizes are bytes; times seconds.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

from cpi_cl.correlation import DetectorLayout
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset_files import header_dataset, inspect, validated_bytes
from cpi_cl.request.requests import InputError
from cpi_cl.system.hashing import sha256_file
from cpi_cl.system.memory import default_budget

from .. import logs
from ..auth import Principal
from ..problems import Problem, not_found
from ..store import OverQuota, new_id, now
from ..times import rfc3339
from .acquisition import STATE_FILE, Acquisition
from .inputs import LiveRequest, layouts_of, pair, plan_of, setup_of
from .moments import remove_checkpoint, result_of

log = logs.get("live")

MAX_BODY_BYTES = 64 << 20  #: bytes of one frames block (also bounded by --max-upload-bytes)
MAX_PER_USER = 4  #: acquisitions receiving frames, per user
MAX_TOTAL = 32  #: acquisitions held by the server
#: Gamma-sized float32 arrays an acquisition holds while previews run (two halves, their
#: snapshot, the merged copy, the half difference)
GAMMA_COPIES = 5


class LiveManager:
    """Every acquisition of the server, the preview thread and the expiry thread."""

    def __init__(self, app) -> None:
        self.app = app
        s = app.state.settings
        self.settings = s
        self.root: Path = s.data_dir / "live"
        self.engine = s.engine
        self.max_body = min(MAX_BODY_BYTES, s.max_upload_bytes)
        #: host memory the live acquisitions may hold together, and one acquisition's Gamma
        self.memory = s.live_memory_bytes or s.memory_budget or default_budget()
        self.max_gamma = self.memory // GAMMA_COPIES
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
        la, lb = layouts_of(req)
        gamma_bytes = 4 * la.n_pix * lb.n_pix
        limit = min(self.max_gamma, s.max_dataset_bytes)
        if gamma_bytes > limit:
            raise Problem(413, "gamma-too-large",
                          f"Gamma {la.shape} x {lb.shape} would take {gamma_bytes} bytes, held "
                          f"about {GAMMA_COPIES} times while previews run; this server gives "
                          f"live acquisitions {self.memory} bytes of memory, so one Gamma holds "
                          f"at most {limit} (bin more or use smaller ROIs; the server's "
                          "--live-memory or --memory-budget raises the limit)",
                          max_bytes=limit, live_memory_bytes=self.memory)
        try:
            plan = plan_of(req)
            from cpi_cl.model.planes import plan_layouts

            plan_layouts(header_dataset({
                "shape": [*la.shape, *lb.shape], "pitch_a": list(la.pitch),
                "pitch_b": list(lb.pitch), "offset_a": list(pair(req.offset_a)),
                "offset_b": list(pair(req.offset_b))}), plan)
        except InputError as exc:
            raise Problem(400, exc.kind, str(exc)) from exc
        except CPIError as exc:
            raise Problem(400, "no-valid-plane", f"no valid plane for this geometry: {exc}") \
                from exc
        reserved = charge(la, lb)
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
            held = sum(GAMMA_COPIES * 4 * a.la.n_pix * a.lb.n_pix for a in self.acqs.values()
                       if a.state != "finished")
            if held + GAMMA_COPIES * gamma_bytes > self.memory:
                raise Problem(503, "live-memory",
                              f"the live acquisitions held now take about {held} of the "
                              f"{self.memory} bytes this server gives them; this one needs "
                              f"about {GAMMA_COPIES * gamma_bytes} more: finish one, or retry "
                              "later", headers={"Retry-After": "60"},
                              live_memory_bytes=self.memory, held_bytes=held)
            pending = self._promised(who.user)
            used = store.user_bytes(who.user)
            if used + pending + reserved > s.quota_bytes:
                raise Problem(413, "quota-exceeded",
                              f"user {who.user} uses {used} of {s.quota_bytes} bytes (and "
                              f"{pending} are promised to live acquisitions); this one's dataset "
                              f"would take {reserved} more")
            free = shutil.disk_usage(s.data_dir).free
            if free - 3 * (reserved + pending) < s.min_free_bytes:
                raise Problem(413, "insufficient-storage",
                              f"the server has {free} bytes free and keeps {s.min_free_bytes} "
                              f"in reserve; this acquisition needs about {3 * reserved}")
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
        datasets will count (:func:`charge`). Uploads are checked against the quota beside
        them (``.tus``), so an acquisition created within the quota finishes within it."""
        with self._mutex:
            return self._promised(user)

    def _promised(self, user: str) -> int:
        return sum(charge(a.la, a.lb) for a in self.acqs.values()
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
                acq.changed()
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
        """Remove an acquisition past its retention (see :meth:`remove`)."""
        was = acq.state
        self.remove(acq)
        log.info("live acquisition removed after its retention",
                 extra={"live": acq.id, "state": was, "frames": acq.frames})

    def remove(self, acq: Acquisition) -> None:
        """Remove an acquisition: its folder (moments, journal, state) and its entry; a
        finished acquisition's dataset is not touched."""
        with acq.lock:
            acq.release()
            acq.state = "finished" if acq.dataset else "deleted"
            acq.changed()
            self.acqs.pop(acq.id, None)
            shutil.rmtree(acq.folder, ignore_errors=True)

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
            res = result_of(snap, acq.la, acq.lb, kappa=r.kappa, offset_a=pair(r.offset_a),
                            offset_b=pair(r.offset_b),
                            meta={"compute_path": "live", "device": "live acquisition",
                                  "path_reason": "frames pushed to POST /live/{id}/frames"})
            res.unit = acq.template.unit
            res.setup = setup_of(r)  # the dataset records the setup the frames came from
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
            acq.release()
            remove_checkpoint(acq.folder)
            acq.changed()
        log.info("live acquisition finished", extra={"live": acq.id, "frames": acq.frames})


#: HDF5 structure of a finished acquisition's file beyond its arrays (superblock, groups,
#: attributes, provenance: 23 KB measured for a 16 x 16 pair) and a chunk index allowance per
#: Gamma byte, so that the quota an acquisition reserves covers the dataset it registers
H5_OVERHEAD_BYTES = 64 << 10
H5_INDEX_FRACTION = 1 / 256


def charge(la: DetectorLayout, lb: DetectorLayout) -> int:
    """Bytes the finished dataset will take (its quota charge, reserved at creation): Gamma,
    its float64 diagnostics images and the HDF5 file's own structure."""
    gamma = 4 * la.n_pix * lb.n_pix
    return (gamma + 8 * 4 * (la.n_pix + lb.n_pix) + H5_OVERHEAD_BYTES
            + int(gamma * H5_INDEX_FRACTION))
