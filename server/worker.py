"""A worker process: claims jobs from the store, refocuses them, writes results per attempt.

Run by the local executor as ``python -m cpi_cl.server.worker --settings FILE --index K`` with
``PYOPENCL_CTX`` naming its device. Everything it knows about a job lives in the store: the lease
it holds, the attempt number that fences it, progress, and cancellation (a cancelled job simply
stops matching the worker's fenced updates, which aborts the run at the next plane).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import shutil
import signal
import sqlite3
import sys
import threading
import time
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.files.dataset_files import frame_parameters, load_frames, load_gamma
from cpi_cl.refocus import make_engine
from cpi_cl.system.atomic import replace_many
from cpi_cl.system.processes import stop_with_parent
from cpi_cl.volumes.results import write_results

from . import logs
from .config import SERVER_PID_ENV, Settings
from .store import Store, job_plan

log = logs.get("worker")

#: Progress (and the lease with it) is written to the store at most this often, seconds (and
#: after the last plane, while the results are written); between writes each plane only *reads*
#: whether the attempt still owns the job, so a cancel still stops it within one plane while the
#: store's write lock is taken a few times a second at most.
PROGRESS_SECONDS = 0.25
#: How long a progress write waits for the store's write lock before it is skipped (tried
#: again PROGRESS_SECONDS later; the heartbeat thread keeps the lease either way).
PROGRESS_BUSY_SECONDS = 0.5


# an absolute path of two or more components (not a URL, not a ratio like 3/4)
_ABS_PATH = re.compile(r"(?<![\w.:/~-])/(?:[^\s'\"/:,;()\[\]]+/)+([^\s'\"/:,;()\[\]]*)")


def _spellings(path: str | os.PathLike) -> list[str]:
    """``path`` as given and resolved, longest first (both may appear in a message)."""
    p = Path(path)
    return sorted({str(p), str(p.resolve())}, key=len, reverse=True)


def public_message(message: str, settings: Settings, dataset: dict | None) -> str:
    """A failed job's message as its owner may see it, without the server's absolute paths:
    the dataset's file becomes ``dataset <id>``, other files under the data dir (or the shared
    root) their path relative to it, and any other absolute path its last component. (The
    server's log keeps the full message.)"""
    if dataset is not None:
        for text in _spellings(dataset["path"]):
            message = message.replace(text, f"dataset {dataset['id']}")
    for root in (settings.data_dir, settings.shared_root):
        if root is not None:
            for text in _spellings(root):
                if os.path.isabs(text):  # a relative one could match inside a word
                    message = message.replace(text.rstrip(os.sep) + os.sep, "")
    return _ABS_PATH.sub(r"\1", message)


class Fenced(Exception):
    """This attempt no longer owns the job (cancelled, requeued after a lost lease, finished)."""


class Shutdown(Exception):
    """The worker was asked to stop; the job goes back to the queue."""


class Heartbeat(threading.Thread):
    """Extends the lease every lease/3 seconds; flags ``lost`` once the attempt is fenced."""

    def __init__(self, store: Store, job: dict, worker: str, lease: float) -> None:
        super().__init__(daemon=True)
        self.store, self.job, self.worker, self.lease = store, job, worker, lease
        self.done = threading.Event()
        self.lost = threading.Event()

    def run(self) -> None:
        while not self.done.wait(self.lease / 3):
            try:
                ok = self.store.heartbeat(self.job["id"], self.job["attempt"], self.worker,
                                          self.lease)
            except Exception:  # a busy store: try again next beat
                log.exception("heartbeat failed", extra={"job_id": self.job["id"]})
                continue
            if not ok:
                self.lost.set()
                return


class Worker:
    def __init__(self, settings: Settings, index: int) -> None:
        self.settings = settings
        self.store = Store(settings.db_path)
        self.id = f"w{index}-{os.getpid()}"
        self.stop = threading.Event()
        # the one engine factory; the OpenCL engine reports progress after every plane (and a
        # cancel raised from that report stops it there) while it reads gamma once per batch
        options = {} if settings.engine == "reference" else \
            {"memory_budget": settings.memory_budget}
        self.engine = make_engine(settings.engine, **options)

    def serve(self) -> None:
        device = self.engine.device_description()
        self.store.register_worker(self.id, os.getpid(), device)
        log.info("worker ready", extra={"worker": self.id, "device": device})
        last_alive = 0.0
        try:
            while not self.stop.is_set():
                try:
                    self.store.requeue_expired_if_any()
                    job = self.store.claim_if_any(self.id, self.settings.lease_seconds)
                    if job is None:
                        if time.time() - last_alive > 1.0:
                            self.store.worker_alive(self.id)
                            last_alive = time.time()
                        self.stop.wait(self.settings.poll_seconds)
                        continue
                    self.run(job)
                except sqlite3.OperationalError:
                    # the store stayed locked past the busy timeout (another process frozen
                    # inside a transaction): try again; a job left running is requeued when
                    # its lease expires
                    log.exception("store unavailable", extra={"worker": self.id})
                    self.stop.wait(1.0)
        finally:
            with contextlib.suppress(sqlite3.OperationalError):
                self.store.remove_worker(self.id)
            log.info("worker stopped", extra={"worker": self.id})

    # -------------------------------------------------------------------------------------
    def run(self, job: dict) -> None:
        jid, attempt = job["id"], job["attempt"]
        ctx = {"job_id": jid, "attempt": attempt, "worker": self.id}
        folder = self.settings.data_dir / "jobs" / jid / f"attempt-{attempt}"
        hb = Heartbeat(self.store, job, self.id, self.settings.lease_seconds)
        hb.start()
        state = {"done": 0, "written": -float("inf")}

        def progress(done: int, total: int) -> None:
            state["done"] = done
            if self.stop.is_set():
                raise Shutdown()
            if hb.lost.is_set():
                raise Fenced()
            t = time.monotonic()
            if t - state["written"] < PROGRESS_SECONDS and done < total:
                if not self.store.holds(jid, attempt, self.id):
                    raise Fenced()
                return
            try:
                ok = self.store.heartbeat(jid, attempt, self.id, self.settings.lease_seconds,
                                          done, total, busy_seconds=PROGRESS_BUSY_SECONDS)
            except sqlite3.OperationalError:
                # the store is busy (or held by a frozen process): keep computing, fence by a
                # read, and try again PROGRESS_SECONDS later, not at every plane
                log.warning("progress not recorded (store busy)", extra=ctx)
                ok = self.store.holds(jid, attempt, self.id)
            state["written"] = time.monotonic()  # after the wait for the lock, if any
            if not ok:
                raise Fenced()

        log.info("job started", extra=ctx)
        t0 = time.perf_counter()
        try:
            stack = self.compute(job, progress)
            t_refocus = time.perf_counter() - t0
            if hb.lost.is_set():
                raise Fenced()
            manifest = write_results(stack, folder)
            manifest["compute_seconds"] = round(time.perf_counter() - t0, 4)
            manifest["refocus_seconds"] = round(t_refocus, 4)
            results = folder.parent / "results"
            replaced = folder.parent / f"replaced-{attempt}"

            def commit() -> None:
                # renames only (and one fsync of the job folder, so that the results are on
                # disk before the store says successful): this runs under the store's write lock
                moves: list[tuple[Path, Path]] = []
                if results.exists():  # left by an attempt that crashed inside finish()
                    moves.append((results, replaced))
                replace_many([*moves, (folder, results)])

            if self.store.finish(jid, attempt, self.id, "successful", results=manifest,
                                 message=f"{len(stack)} planes", commit_files=commit):
                log.info("job successful", extra={**ctx, "seconds": manifest["compute_seconds"]})
                self._clean_attempts(folder.parent)
            else:
                raise Fenced()
        except Fenced:
            self.store.add_event(jid, attempt, "stopped", f"after plane {state['done']}")
            log.info("attempt fenced out", extra={**ctx, "plane": state["done"]})
            shutil.rmtree(folder, ignore_errors=True)
        except Shutdown:
            self.store.release(jid, attempt, self.id, f"worker {self.id} shutting down")
            shutil.rmtree(folder, ignore_errors=True)
        except CPIError as exc:
            self._fail(job, "bad-input", str(exc), folder, ctx)
        except Exception as exc:  # device failures and bugs: the job fails, the worker lives
            log.exception("job failed", extra=ctx)
            self._fail(job, "system-error", f"{type(exc).__name__}: {exc}", folder, ctx)
        finally:
            hb.done.set()

    def _fail(self, job: dict, reason: str, message: str, folder: Path, ctx: dict) -> None:
        shutil.rmtree(folder, ignore_errors=True)
        message = public_message(message, self.settings, self.store.dataset(job["dataset"])
                                 if job["dataset"] else None)
        if self.store.finish(job["id"], job["attempt"], self.id, "failed", reason=reason,
                             message=message):
            log.info("job failed", extra={**ctx, "reason": reason, "detail": message})

    @staticmethod
    def _clean_attempts(job_dir: Path) -> None:
        for pattern in ("attempt-*", "replaced-*"):
            for p in job_dir.glob(pattern):
                shutil.rmtree(p, ignore_errors=True)

    def _streamed(self, info: dict) -> bool:
        """Whether the job's Gamma is opened lazily and refocused in slabs: stored chunked (HDF5
        or Zarr) and larger than the engine's memory budget (``serve --memory-budget``)."""
        choice = getattr(self.engine, "memory_budget_choice", None)
        if choice is None or info.get("format") not in (".h5", ".hdf5", ".zip"):
            return False
        return _gamma_bytes(info) > choice()[0]

    def compute(self, job: dict, progress):
        from cpi_cl.refocus import refocus_stack

        inputs = json.loads(job["inputs"])
        row = self.store.dataset(job["dataset"])
        if row is None:
            raise CPIError(f"dataset {job['dataset']} no longer exists")
        info = row["info"]
        if job["process"] == "reconstruct":
            ds = correlate(load_frames(row["path"], info), info, inputs)
        elif self._streamed(info):
            ds = load_gamma(row["path"], info, lazy=True)  # read slab by slab, never whole
        else:
            ds = load_mapped_gamma(row["path"], info)
        if inputs.get("unit"):  # the job's override of the dataset's length unit
            ds = ds.with_unit(inputs["unit"])
        # the plan built once when the job was submitted (an older job's: built now)
        plan = job_plan(job, ds)
        stack = refocus_stack(ds, plan, self.engine, progress=progress)
        memory = getattr(self.engine, "last_memory_plan", None)
        if memory is not None:
            log.info("refocus memory plan", extra={
                "job": job["id"], "in_core": memory.in_core, "slabs": memory.n_slabs,
                "gamma_lazy": bool(getattr(ds.gamma, "is_lazy", False)),
                "budget": memory.budget, "peak_bytes": memory.peak_bytes})
        return stack


def _gamma_bytes(info: dict) -> int:
    return 4 * math.prod(int(n) for n in info.get("shape", ()))


def load_mapped_gamma(path: str | os.PathLike, info: dict):
    """The job's dataset as :func:`cpi_cl.files.dataset_files.load_gamma` reads it (the file read
    again as untrusted), with an HDF5 Gamma stored contiguously *mapped* as ``cpi-cl refocus``
    does: no copy of Gamma in the worker, finiteness and the provenance hash in one pass over the
    file's pages."""
    return load_gamma(path, info, mmap=True)


def correlate(frames, info: dict, inputs: dict):
    """Gamma of a frame stack (two ROIs of one sensor) through :mod:`cpi_cl.correlation`."""
    from cpi_cl.correlation.correlator import correlate_arrays

    roi_a, roi_b, binning, pitch = frame_parameters(info, inputs)
    result = correlate_arrays(np.asarray(frames), roi_a=roi_a, roi_b=roi_b, bin_a=binning,
                              bin_b=binning, pitch_a=pitch, pitch_b=pitch,
                              unit=info.get("unit"))  # the pitch's unit, from the upload
    return result.to_dataset()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cpi_cl.server.worker")
    ap.add_argument("--settings", required=True, help="settings JSON written by the server")
    ap.add_argument("--index", type=int, default=0)
    args = ap.parse_args(argv)
    settings = Settings.from_json(Path(args.settings).read_text())
    logs.setup()
    # the server dies, even by kill -9: this worker stops too; a server that died while this
    # worker was still importing sends no signal, so the parent is checked once here
    server_pid = int(os.environ.get(SERVER_PID_ENV, "0") or 0) or None
    if not stop_with_parent(server_pid):
        log.warning("worker exits: its server is gone", extra={"server_pid": server_pid})
        return 0
    try:
        worker = Worker(settings, args.index)
    except Exception:
        log.exception("worker could not start")
        return 3

    def on_term(signum, frame) -> None:
        if server_pid is not None and os.getppid() != server_pid:
            # the server is gone (the parent-death signal): no one will take this job's result,
            # its lease expires and a new server requeues it; finishing it first kept workers
            # running for the rest of their job after a kill -9
            os._exit(0)
        worker.stop.set()

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    worker.serve()
    # skip the interpreter's teardown: an OpenCL runtime's exit handlers (its thread pools)
    # can hold a stopped worker for seconds; everything it owns is written and closed
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
