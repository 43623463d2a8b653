"""The Dask executor: the service's jobs run as chunk tasks on a Dask cluster.

``cpi-cl serve --dask tcp://HOST:8786`` replaces the local worker pool by this executor. Job
state stays in the service's store exactly as with local workers: a dispatcher thread *claims*
accepted jobs under a lease (its heartbeats keep it), splits each into chunks of planes submitted
as Dask tasks (:mod:`cpi_cl.distributed.tasks`), records progress as chunks finish, and commits the
results with the same fenced :meth:`~cpi_cl.server.store.Store.finish`. A cancelled job (``DELETE
/jobs/ID``) no longer matches the dispatcher's fence: it sets the job's ``distributed.Event``,
which running chunks check between planes, and cancels the queued tasks. A lost Dask worker's
chunks are rerun by the scheduler; a lost service loses its leases, and the jobs are requeued
for the next one.

A ``reconstruct`` job first correlates its frame stack in frame-range tasks (each writes the
partial co-moment of its frames), merged exactly, in frame order, into Gamma by one task; the
refocus chunks then read that Gamma. Its progress counts the frame-range tasks first, then the
planes (``planes_done``/``planes_total`` are then in those units).

The service's data folder (and ``--shared-root``) must be on storage that every Dask worker
mounts at the same path: datasets are read and results written there by the workers.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from cpi_cl.errors import CPIError
from cpi_cl.system import atomic

from . import logs
from .config import Settings
from .store import Store, job_plan

log = logs.get("dask-executor")

DEFAULT_CHUNK_PLANES = 8


@dataclass
class _Run:
    """A job in flight on the cluster."""

    job: dict
    folder: Path
    cancel: str
    total: int
    chunks: list = field(default_factory=list)  # (future, planes)
    frame_chunks: list = field(default_factory=list)  # correlation futures, one unit each
    others: list = field(default_factory=list)  # correlation + results futures
    slabs: list = field(default_factory=list)  # slab futures of one dataset split into slabs
    final: object = None
    done: int = -1
    beat: float = 0.0

    @property
    def id(self) -> str:
        return self.job["id"]

    @property
    def attempt(self) -> int:
        return self.job["attempt"]

    @property
    def units(self) -> int:
        """Progress units: frame-range tasks, then planes."""
        return len(self.frame_chunks) + self.total

    def futures(self) -> list:
        return [f for f, _ in self.chunks] + self.frame_chunks + self.slabs + self.others


class DaskExecutor:
    """Runs the store's jobs on the Dask scheduler at ``address`` (see the module docstring).

    ``chunk_planes``: planes per task; ``retries``: reruns of a task that raised; ``resource``:
    a worker resource (e.g. ``GPU``) chunks require; ``max_jobs``: jobs in flight at once
    (default twice the number of workers); ``chunk_frames``: frames per correlation task of a
    ``reconstruct`` job (default: :func:`cpi_cl.distributed.tasks.frame_chunk_size`).
    """

    def __init__(self, settings: Settings, address: str, *,
                 chunk_planes: int = DEFAULT_CHUNK_PLANES, retries: int = 2,
                 resource: str | None = None, max_jobs: int | None = None,
                 connect_timeout: float = 30.0, device: str | None = None,
                 chunk_frames: int | None = None,
                 slab_threshold: int | None = None) -> None:
        self.settings = settings
        self.address = address
        self.chunk_planes = max(1, int(chunk_planes))
        self.chunk_frames = None if chunk_frames is None else max(1, int(chunk_frames))
        self.retries = int(retries)
        # a refocus of an HDF5/Zarr Gamma above this many bytes is split into slabs of Gamma
        # across the workers (cpi_cl.distributed.slabs; None: never)
        self.slab_threshold = slab_threshold
        self.resources = {resource: 1} if resource else None
        self.max_jobs = max_jobs
        self.connect_timeout = connect_timeout
        self.device = device
        self.id = f"dask-{uuid.uuid4().hex[:8]}"
        self.roots = tuple(str(Path(r).resolve()) for r in
                           (settings.data_dir, settings.shared_root) if r is not None)
        self.client = None
        self.runs: dict[str, _Run] = {}
        self.workers: dict[str, dict] = {}
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="dask-executor", daemon=True)
        self.count = 0  # for the service's start-up log line

    # -- Executor interface ------------------------------------------------------------------
    def start(self) -> None:
        """Connect to the scheduler, register the OpenCL worker plugin, start dispatching."""
        from distributed import Client

        from cpi_cl.distributed.plugin import OpenCLPlugin

        self.client = Client(self.address, timeout=self.connect_timeout)
        self.client.register_plugin(OpenCLPlugin(device=self.device))
        self._refresh_workers(Store(self.settings.db_path))
        log.info("dask executor connected", extra={"scheduler": self.address,
                                                    "workers": len(self.workers)})
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Give the jobs in flight back to the queue, drop the worker rows, disconnect."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        if self.client is not None:
            with contextlib.suppress(Exception):
                self.client.close(timeout=max(1.0, timeout))

    def describe(self) -> list[dict]:
        with self._lock:
            return [{"index": k, "worker": addr, "pid": w.get("pid"), "alive": True,
                     "device": w.get("device"), "scheduler": self.address}
                    for k, (addr, w) in enumerate(sorted(self.workers.items()))]

    # -- the dispatcher ------------------------------------------------------------------------
    def _loop(self) -> None:
        store = Store(self.settings.db_path)
        last_refresh = time.monotonic()
        try:
            while not self._stopping.wait(0.1):
                try:
                    if time.monotonic() - last_refresh > 1.0:
                        self._refresh_workers(store)
                        last_refresh = time.monotonic()
                    self._claim(store)
                    for run in list(self.runs.values()):
                        self._poll(store, run)
                except Exception:  # a busy store or a scheduler hiccup: try again
                    log.exception("dask executor loop failed; retrying")
                    time.sleep(0.5)
        finally:
            self._shutdown(store)

    def _capacity(self) -> int:
        if self.max_jobs is not None:
            return self.max_jobs
        return 2 * len(self.workers)

    def _claim(self, store: Store) -> None:
        while len(self.runs) < self._capacity():
            job = store.claim_if_any(self.id, self.settings.lease_seconds)
            if job is None:
                return
            try:
                self._launch(store, job)
            except CPIError as exc:
                self._fail(store, job, "bad-input", str(exc))
            except Exception as exc:
                log.exception("could not submit job", extra={"job_id": job["id"]})
                self._fail(store, job, "system-error", f"{type(exc).__name__}: {exc}")

    def _launch(self, store: Store, job: dict) -> None:
        from cpi_cl.distributed.tasks import (
            ChunkSpec,
            FrameChunkSpec,
            chunk_name,
            chunk_ranges,
            correlate_frame_chunk,
            frame_chunk_size,
            merge_frame_chunks,
            partial_name,
            refocus_chunk,
            write_service_results,
        )

        jid, attempt = job["id"], job["attempt"]
        row = store.dataset(job["dataset"])
        if row is None:
            raise CPIError(f"dataset {job['dataset']} no longer exists")
        info, inputs = row["info"], json.loads(job["inputs"])
        four_d = True if job["process"] == "reconstruct" else len(info["shape"]) == 4
        plan = job_plan(job, four_d)  # built once at submission, stored with the job
        folder = self.settings.data_dir / "jobs" / jid / f"attempt-{attempt}"
        chunks = folder / "chunks"
        chunks.mkdir(parents=True, exist_ok=True)
        run = _Run(job, folder, f"cpi-cl-job-{jid}-{attempt}", len(plan.planes))
        tag = f"{jid}-a{attempt}"
        submit = self.client.submit
        if job["process"] == "reconstruct":
            n_frames = int(info["shape"][0])
            for start, stop in chunk_ranges(n_frames, frame_chunk_size(n_frames,
                                                                       self.chunk_frames)):
                fspec = FrameChunkSpec(row["path"], info, inputs, start, stop,
                                       str(chunks / partial_name(start, stop)), self.roots,
                                       run.cancel)
                run.frame_chunks.append(submit(
                    correlate_frame_chunk, fspec, key=f"cpi-frames-{tag}-{start}",
                    retries=self.retries, resources=self.resources, pure=False))
            gamma = submit(merge_frame_chunks, run.frame_chunks, row["path"], info, inputs,
                           str(chunks / "gamma.npz"), self.roots, n_frames, run.cancel,
                           key=f"cpi-merge-{tag}", retries=self.retries, pure=False)
            run.others.append(gamma)
            dataset, ds_info = gamma, None
        else:
            dataset, ds_info = row["path"], info
            from cpi_cl.distributed.slabs import start_refocus_distributed, use_slabs

            if use_slabs(info=info, threshold_bytes=self.slab_threshold):
                srun = start_refocus_distributed(
                    self.client, row["path"], plan, unit=inputs.get("unit"), roots=self.roots,
                    info=info, header={"shape": info["shape"]}, cancel=run.cancel,
                    finish="results", results_folder=str(folder), gamma_sha256=True,
                    retries=self.retries, resources=self.resources)
                run.slabs = list(srun.slab_futures)
                run.others.extend(srun.futures[len(srun.slab_futures):])  # sums, final
                run.final = srun.final
                self.runs[jid] = run
                log.info("job submitted to dask in slabs of gamma",
                         extra={"job_id": jid, "attempt": attempt, "planes": run.total,
                                "slabs": len(run.slabs)})
                return
        futures = []
        for start, stop in chunk_ranges(run.total, self.chunk_planes):
            spec = ChunkSpec(row["path"], plan, start, stop, str(chunks / chunk_name(start, stop)),
                             self.roots, run.cancel, ds_info, unit=inputs.get("unit"))
            fut = submit(refocus_chunk, spec, dataset, key=f"cpi-chunk-{tag}-{start}",
                         retries=self.retries, resources=self.resources, pure=False)
            futures.append(fut)
            run.chunks.append((fut, stop - start))
        run.final = submit(write_service_results, futures, str(folder), self.roots, run.total,
                           run.cancel, key=f"cpi-results-{tag}", retries=self.retries, pure=False)
        run.others.append(run.final)
        self.runs[jid] = run
        log.info("job submitted to dask", extra={"job_id": jid, "attempt": attempt,
                                                 "planes": run.total, "chunks": len(futures),
                                                 "frame_chunks": len(run.frame_chunks)})

    def _owned(self, store: Store, run: _Run) -> bool:
        row = store.job(run.id)
        return (row is not None and row["status"] == "running"
                and row["attempt"] == run.attempt and row["lease_owner"] == self.id)

    def _poll(self, store: Store, run: _Run) -> None:
        if not self._owned(store, run):
            self._abort(store, run, "cancelled or requeued")
            return
        failed = next((f for f in run.futures() if f.status == "error"), None)
        if failed is not None:
            exc = failed.exception()
            reason = "bad-input" if isinstance(exc, CPIError) else "system-error"
            self._drop(run)
            self._fail(store, run.job, reason, str(exc) if reason == "bad-input"
                       else f"{type(exc).__name__}: {exc}", run.folder)
            return
        if run.final.status == "finished":
            self._commit(store, run)
            return
        lost = next((f.status for f in run.futures() if f.status in ("cancelled", "lost")),
                    None)
        if lost is not None:  # someone else's cancel, or the scheduler forgot them
            self._drop(run)
            store.release(run.id, run.attempt, self.id, f"its dask tasks were {lost}")
            shutil.rmtree(run.folder, ignore_errors=True)
            return
        done = (sum(1 for f in run.frame_chunks if f.status == "finished")
                + sum(n for f, n in run.chunks if f.status == "finished")
                + (run.total * sum(1 for f in run.slabs if f.status == "finished")
                   // max(1, len(run.slabs))))  # slabs: each a share of every plane
        now = time.monotonic()
        if done != run.done or now - run.beat > self.settings.lease_seconds / 3:
            ok = store.heartbeat(run.id, run.attempt, self.id, self.settings.lease_seconds,
                                 done, run.units)
            run.done, run.beat = done, now
            if not ok:
                self._abort(store, run, "fenced out")

    def _commit(self, store: Store, run: _Run) -> None:
        manifest = run.final.result()
        chunk_results = [f.result() for f, _ in run.chunks]
        frame_results = [f.result() for f in run.frame_chunks]
        manifest["compute_seconds"] = round(sum(r["seconds"] for r in
                                                chunk_results + frame_results), 4)
        results = run.folder.parent / "results"

        def commit() -> None:
            if results.exists():
                shutil.rmtree(results)
            atomic.replace(run.folder, results)  # durable before the store says successful

        self.runs.pop(run.id, None)
        if store.finish(run.id, run.attempt, self.id, "successful", results=manifest,
                        message=f"{run.total} planes", commit_files=commit):
            log.info("job successful", extra={"job_id": run.id, "attempt": run.attempt,
                                              "chunks": len(run.chunks),
                                              "workers": sorted({r["worker"] for r in
                                                                 chunk_results})})
            for p in run.folder.parent.glob("attempt-*"):
                shutil.rmtree(p, ignore_errors=True)
        else:
            store.add_event(run.id, run.attempt, "stopped", "finished after being fenced out")
            shutil.rmtree(run.folder, ignore_errors=True)

    def _drop(self, run: _Run) -> None:
        """Stop a run's tasks: running chunks see the Event, queued tasks are cancelled."""
        from distributed import Event

        self.runs.pop(run.id, None)
        with contextlib.suppress(Exception):
            Event(run.cancel, client=self.client).set()
        pending = [f for f in run.futures() if not f.done()]
        if pending:
            with contextlib.suppress(Exception):
                self.client.cancel(pending)

    def _abort(self, store: Store, run: _Run, why: str) -> None:
        done = max(run.done, 0)
        self._drop(run)
        what = "planes" if not run.frame_chunks else "units (frame ranges, then planes)"
        store.add_event(run.id, run.attempt, "stopped", f"after {done} of {run.units} {what} "
                        f"({why}); dask tasks cancelled")
        log.info("job stopped on dask", extra={"job_id": run.id, "attempt": run.attempt,
                                               "planes_done": done, "why": why})
        shutil.rmtree(run.folder, ignore_errors=True)

    def _fail(self, store: Store, job: dict, reason: str, message: str,
              folder: Path | None = None) -> None:
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)
        if store.finish(job["id"], job["attempt"], self.id, "failed", reason=reason,
                        message=message):
            log.info("job failed", extra={"job_id": job["id"], "reason": reason,
                                          "detail": message})

    def _refresh_workers(self, store: Store) -> None:
        """Mirror the scheduler's workers into the store's worker rows (``/readyz``)."""
        from cpi_cl.distributed.plugin import describe_worker

        try:
            info = self.client.scheduler_info(n_workers=-1)
        except TypeError:  # distributed before n_workers existed
            info = self.client.scheduler_info()
        current = info.get("workers", {})
        with self._lock:
            known = dict(self.workers)
        new = [a for a in current if a not in known]
        if new:
            try:
                described = self.client.run(describe_worker, workers=new, wait=True)
            except Exception:
                described = {}
            for addr in new:
                d = described.get(addr) or {}
                device = d.get("device")
                known[addr] = {"pid": d.get("pid") or current[addr].get("pid") or 0,
                               "device": None if device is None else f"{device} (dask {addr})"}
                store.register_worker(self._row(addr), int(known[addr]["pid"]),
                                      known[addr]["device"])
        for addr in [a for a in known if a not in current]:
            store.remove_worker(self._row(addr))
            known.pop(addr)
        for addr in known:
            store.worker_alive(self._row(addr))
        with self._lock:
            self.workers = known
        self.count = len(known)

    @staticmethod
    def _row(addr: str) -> str:
        return f"dask:{addr}"

    def _shutdown(self, store: Store) -> None:
        for run in list(self.runs.values()):
            self._drop(run)
            with contextlib.suppress(Exception):
                store.release(run.id, run.attempt, self.id, "service stopping")
            shutil.rmtree(run.folder, ignore_errors=True)
        with self._lock:
            addrs = list(self.workers)
            self.workers = {}
        for addr in addrs:
            with contextlib.suppress(Exception):
                store.remove_worker(self._row(addr))


def attach(app, address: str, **options) -> None:
    """Make ``app`` (from :func:`cpi_cl.server.app.create_app`, with ``workers=0``) run its jobs on
    the Dask scheduler at ``address``: the executor starts after the app's own start-up and is
    stopped by the app's shutdown like the local pool would be."""
    import anyio

    inner = app.router.lifespan_context

    @contextlib.asynccontextmanager
    async def lifespan(a):
        async with inner(a) as state:
            executor = DaskExecutor(a.state.settings, address, **options)
            await anyio.to_thread.run_sync(executor.start)
            a.state.executor = executor
            try:
                yield state
            finally:
                await anyio.to_thread.run_sync(executor.stop)

    app.router.lifespan_context = lifespan
