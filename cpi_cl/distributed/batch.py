"""Run a planned batch on a Dask cluster: chunk tasks per dataset, one output task each.

The client only submits small task descriptions and collects small summaries; workers read the
datasets and write chunk files and outputs on shared storage. Chunk files live in
``SCRATCH/<inputs hash>-<output name>/`` and are reused by a rerun, so an interrupted batch
resumes at chunk granularity; the folder is removed once the output and its sidecar are written.
Tasks get every path (and root) as the workers see it: each job's ``worker_paths``, the
manifest's mapping of the client's folders to the workers'.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cpi_cl.distributed.manifest import BatchJob
from cpi_cl.distributed.paths import inside
from cpi_cl.distributed.tasks import (
    ChunkSpec,
    chunk_name,
    chunk_ranges,
    refocus_chunk,
    write_output,
)

DEFAULT_CHUNK_PLANES = 8


@dataclass
class Outcome:
    """What happened to one job: ``done``, ``skipped``, ``failed`` or ``cancelled``."""

    job: BatchJob
    status: str
    chunks: int = 0
    chunks_done: int = 0
    chunks_reused: int = 0
    planes_done: int = 0
    compute_seconds: float = 0.0
    workers: set[str] = field(default_factory=set)
    error: str = ""
    output_sha256: str = ""

    def row(self) -> dict:
        """A JSON-friendly summary row."""
        return {"name": self.job.name, "dataset": str(self.job.dataset),
                "output": str(self.job.output), "planes": self.job.planes,
                "status": self.status, "chunks": self.chunks, "chunks_done": self.chunks_done,
                "chunks_reused": self.chunks_reused, "planes_done": self.planes_done,
                "compute_seconds": round(self.compute_seconds, 4),
                "workers": sorted(self.workers), "error": self.error,
                "output_sha256": self.output_sha256}


class BatchRunner:
    """Submits the pending jobs of a batch and follows them to the end (or a cancel)."""

    def __init__(self, client, jobs: Sequence[BatchJob], *, roots: Sequence[str | Path],
                 scratch: str | Path, chunk_planes: int = DEFAULT_CHUNK_PLANES,
                 retries: int = 2, resource: str | None = None,
                 slab_threshold: int | None = None, slab_rows: int | None = None) -> None:
        self.client = client
        self.jobs = list(jobs)
        self.roots = tuple(str(r) for r in roots)
        self.scratch = Path(scratch)
        self.chunk_planes = max(1, int(chunk_planes))
        self.retries = int(retries)
        self.resources = {resource: 1} if resource else None
        self.run_id = uuid.uuid4().hex[:12]
        self.cancel_name = f"cpi-cl-batch-cancel-{self.run_id}"
        self.outcomes: list[Outcome] = []
        self._by_key: dict[str, tuple[str, Outcome]] = {}
        self.futures: list = []
        # one dataset across the workers (cpi_cl.distributed.slabs): Gamma above this many
        # bytes, stored in HDF5/Zarr, is refocused in slabs (None: never)
        self.slab_threshold, self.slab_rows = slab_threshold, slab_rows
        self.slab_runs: list = []  # kept: their futures (reduction nodes too) stay wanted

    def scratch_of(self, job: BatchJob) -> Path:
        return self.scratch / f"{job.inputs_sha256[:24]}-{job.output.name}"

    def submit(self) -> None:
        """Submit every pending job's chunks and output task (skipped jobs only get a row)."""
        for job in self.jobs:
            if job.status == "skipped":
                self.outcomes.append(Outcome(job, "skipped"))
                continue
            from cpi_cl.distributed.slabs import start_refocus_distributed, use_slabs

            on_worker = job.worker_paths.to_worker
            roots = job.worker_paths.roots(self.roots)
            if use_slabs(job.dataset, threshold_bytes=self.slab_threshold):
                run = start_refocus_distributed(
                    self.client, on_worker(job.dataset), job.plan, slab_rows=self.slab_rows,
                    unit=job.unit, roots=roots, output=on_worker(job.output), overwrite=True,
                    finish="output", record=job.record(), cancel=self.cancel_name,
                    retries=self.retries, resources=self.resources)
                oc = Outcome(job, "pending", chunks=len(run.slabs))
                self.outcomes.append(oc)
                self.slab_runs.append(run)
                for f in run.slab_futures:
                    self._by_key[f.key] = ("slab", oc)
                self._by_key[run.final.key] = ("output", oc)
                self.futures.extend([*run.slab_futures, run.final])
                continue
            folder = inside(self.scratch_of(job), self.roots)
            folder.mkdir(parents=True, exist_ok=True)
            ranges = chunk_ranges(job.planes, self.chunk_planes)
            oc = Outcome(job, "pending", chunks=len(ranges))
            self.outcomes.append(oc)
            chunk_futures = []
            for start, stop in ranges:
                spec = ChunkSpec(on_worker(job.dataset), job.plan, start, stop,
                                 on_worker(folder / chunk_name(start, stop)), roots,
                                 self.cancel_name, unit=job.unit)
                key = f"cpi-chunk-{self.run_id}-{job.index}-{start}"
                fut = self.client.submit(refocus_chunk, spec, key=key, retries=self.retries,
                                         resources=self.resources, pure=False)
                chunk_futures.append(fut)
                self._by_key[key] = ("chunk", oc)
            key = f"cpi-output-{self.run_id}-{job.index}"
            final = self.client.submit(write_output, chunk_futures, on_worker(job.output),
                                       roots, job.planes, job.record(), on_worker(folder),
                                       self.cancel_name, key=key, retries=self.retries,
                                       pure=False)
            self._by_key[key] = ("output", oc)
            self.futures.extend([*chunk_futures, final])

    def wait(self, on_planes: Callable[[int], None] | None = None,
             on_job: Callable[[Outcome], None] | None = None) -> list[Outcome]:
        """Follow the futures as they finish; ``on_planes(n)`` per finished chunk,
        ``on_job(outcome)`` per finished job."""
        from distributed import as_completed

        queue = as_completed(self.futures)
        for fut in queue:
            kind, oc = self._by_key[fut.key]
            if oc.status in ("failed", "cancelled"):
                continue
            if kind == "slab" and fut.status == "finished":  # a Stage1Partial: leave it there
                oc.chunks_done += 1
                continue
            res = None
            if fut.status == "finished":
                try:
                    res = fut.result()
                except Exception:
                    # its result went with a lost worker while we fetched it; what became of
                    # it (rerun, cancelled, failed) is looked at below
                    if fut.status == "finished":
                        raise
            if res is None and fut.status in ("lost", "pending"):
                # it finished, then its result went with a lost worker (a scancelled SLURM
                # job): Dask computes it again, so wait for it again
                queue.add(fut)
                continue
            if res is not None:
                if kind == "chunk":
                    oc.chunks_done += 1
                    oc.planes_done += res["planes"]
                    oc.chunks_reused += bool(res.get("reused"))
                    oc.compute_seconds += res["seconds"]
                    oc.workers.add(res["worker"])
                    if on_planes is not None:
                        on_planes(res["planes"])
                else:
                    oc.status = "done"
                    if oc.planes_done == 0:  # a slab job: its planes all come at the end
                        oc.planes_done = oc.job.planes
                        if on_planes is not None:
                            on_planes(oc.job.planes)
                    oc.compute_seconds += res["seconds"]
                    oc.output_sha256 = res["output_sha256"]
                    if on_job is not None:
                        on_job(oc)
            elif fut.status == "error":
                exc = fut.exception()
                oc.status = "failed"
                oc.error = f"{type(exc).__name__}: {exc}"
                self._cancel_job(oc)
                if on_job is not None:
                    on_job(oc)
            else:  # cancelled
                oc.status = "cancelled"
        return self.outcomes

    def _cancel_job(self, oc: Outcome) -> None:
        mine = [f for f in self.futures if self._by_key[f.key][1] is oc and not f.done()]
        if mine:
            self.client.cancel(mine)

    def cancel(self) -> None:
        """Stop the batch: running chunks stop at their next plane (the Event), queued tasks
        are released; finished outputs stay."""
        from distributed import Event

        Event(self.cancel_name, client=self.client).set()
        for run in self.slab_runs:  # root first (distributed's cancel of shared dependents)
            run.cancel()
        pending = [f for f in self.futures if not f.done()]
        if pending:
            self.client.cancel(pending)
        for oc in self.outcomes:
            if oc.status == "pending":
                oc.status = "cancelled"


def wait_until_idle(client, prefix: str, timeout: float = 30.0) -> bool:
    """True once no task whose key starts with ``prefix`` is processing on any worker."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        busy = [k for keys in client.processing().values() for k in keys
                if str(k).startswith(prefix)]
        if not busy:
            return True
        time.sleep(0.1)
    return False
