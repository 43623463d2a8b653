"""One dataset on many Dask workers: Gamma split into slabs along axis 0, each refocused where
it is read, the stage-1 partials summed by a tree reduction, stage 2 on one worker.

Gamma is never shipped through the scheduler. Every task gets a :class:`SlabJob` (the dataset's
*path* on shared storage, the plan, engine options: a few kB) and the bounds ``a0:a1`` of its
slab along axis 0 (``ya`` of ``gamma[ya, xa, yb, xb]`` in 4D, ``xa`` of ``gamma[xa, xb]`` in 2D);
it opens the dataset lazily itself (:func:`cpi_cl.files.dataset.load_dataset` ``lazy=True``,
contract
C1), reads only rows ``a0:a1``, and refocuses them with the worker's prepared operator
(contract C2: ``engine.prepare(ds, plan, layouts, memory_budget=)`` once per worker and
geometry, then ``op.partial(slab, a0)``). What travels between workers are the
:class:`~cpi_cl.engines.partial.Stage1Partial` results (float64 images, one per plane: the size
of the output stack, not of Gamma), summed ``fan_in`` at a time (2-8) until one is left; the
finish task applies the correction (``op.finish``), builds the :class:`~cpi_cl.volumes.stack.Stack`
and optionally writes it (:func:`cpi_cl.volumes.outputs.write_stack`) on shared storage.

The worker's engine is the one of its :class:`~cpi_cl.distributed.plugin.OpenCLPlugin` (the
device the plugin assigned; tasks of one worker take turns on it through the plugin's lock); a
job may ask for the ``reference`` engine instead (float64 on the host, for tests).

Progress counts finished slabs (``progress(done, total)`` in the caller's thread; an exception
raised from it cancels the run, as :func:`cpi_cl.refocus.refocus_stack`'s does). Cancelling
(:meth:`SlabRefocus.cancel`) sets a ``distributed.Event`` that every slab task checks before it
reads its slab (and again before it computes when the read took long), and releases every
queued task. A lost worker's slabs are
recomputed by Dask from their small inputs (``retries`` reruns failed ones).

Units: the images are in the dataset's intensity units; lengths (``x``, ``y``, ``z``) in the
dataset's length unit (or the job's ``unit`` override), as with ``refocus_stack``.
"""

from __future__ import annotations

import math
import os
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import CancelledError
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cpi_cl import __version__
from cpi_cl.engines.partial import Stage1Partial
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import Dataset, load_dataset
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.refocus import stack_of

#: partials summed per reduction task unless told otherwise
DEFAULT_FAN_IN = 4
#: slabs per worker aimed at when ``slab_rows`` is not given: load balance and a lost worker's
#: share vs. the per-slab cost of ``op.partial`` (stage 1 visits every row of a batch and stage
#: 2 runs once per slab: 4 slabs cost 1.3-1.6x one in-core pass, 8 slabs 1.9-2.1x, 96^4 Gamma,
#: 50 planes, PoCL)
SLABS_PER_WORKER = 2
#: a slab task whose read took longer than this (seconds) checks the cancel Event again
RECHECK_AFTER_READ_S = 0.5
#: largest slab read by one task when ``slab_rows`` is not given (float32 bytes)
DEFAULT_SLAB_BYTES = 256 << 20


class SlabsCancelled(CPIError):
    """The distributed refocus was cancelled (:meth:`SlabRefocus.cancel`, or an exception from
    the progress callback); ``done`` of ``total`` slabs had finished."""

    def __init__(self, done: int = 0, total: int = 0, message: str | None = None) -> None:
        super().__init__(message or f"distributed refocus cancelled after {done} of {total} "
                         "slabs")
        self.done, self.total = done, total


@dataclass(frozen=True)
class SlabJob:
    """Everything a slab task needs besides its bounds; small by construction (no array).

    ``dataset``: path of an HDF5 file or Zarr v3 group (or ``.npz``, read whole) on storage
    every worker mounts at the same place; ``roots``: shared-storage roots the path must resolve
    inside (empty: not checked); ``engine``: ``None`` = the worker plugin's engine, or an engine
    name for :func:`cpi_cl.engines.make_engine` (``reference``); ``memory_budget``: bytes, given
    to ``engine.prepare``; ``unit``: override of the dataset's length unit; ``cancel``: name of
    the ``distributed.Event`` that cancels the run; ``output``: where the finish task writes the
    stack (None: not written); ``overwrite``: may replace it; ``info``: a service dataset
    description (its checked loader, :func:`cpi_cl.files.dataset_files.load_gamma`, opens the
    file)."""

    dataset: str
    plan: RefocusPlan
    roots: tuple[str, ...] = ()
    engine: str | None = None
    memory_budget: int | None = None
    unit: str | None = None
    cancel: str | None = None
    output: str | None = None
    overwrite: bool = False
    info: dict | None = None


# --- worker side ------------------------------------------------------------------------------
#: lazily opened datasets kept per worker process (a handle and a header each, no Gamma)
MAX_OPEN_DATASETS = 4
_DATASETS: dict[tuple, Dataset] = {}
_DATASETS_LOCK = threading.Lock()
_ENGINES: dict[str, object] = {}


def _path(job: SlabJob, path: str | None = None) -> Path:
    p = path if path is not None else job.dataset
    if job.roots:
        from cpi_cl.distributed.paths import inside

        return inside(p, job.roots)
    return Path(p)


def open_dataset(job: SlabJob) -> Dataset:
    """The job's dataset opened lazily (Gamma stays on disk), kept per process while the file
    is unchanged (path, mtime, size; the last :data:`MAX_OPEN_DATASETS`); the job's unit
    override applied."""
    p = _path(job)
    try:
        st = p.stat()
    except OSError as exc:  # a service's dataset is named without the server's folders
        shown = p.name if job.info is not None else str(p)
        raise CPIError(f"dataset not readable on worker {_where()}: {shown} "
                       f"({exc.strerror or type(exc).__name__})") from exc
    key = (str(p), st.st_mtime_ns, st.st_size, repr(sorted((job.info or {}).items())))
    with _DATASETS_LOCK:
        ds = _DATASETS.pop(key, None)
        if ds is None:
            if job.info is None:
                ds = load_dataset(p, lazy=True)
            else:
                from cpi_cl.files.dataset_files import load_gamma

                ds = load_gamma(p, job.info, lazy=True)
        _DATASETS[key] = ds  # most recent last
        while len(_DATASETS) > MAX_OPEN_DATASETS:  # the oldest is closed when collected
            _DATASETS.pop(next(iter(_DATASETS)))
    return ds if job.unit is None else ds.with_unit(job.unit)


def _engine(job: SlabJob):
    """``(engine, lock)``: the worker plugin's engine and device lock, or a process-wide engine
    named by the job."""
    from cpi_cl.distributed.plugin import current_plugin

    if job.engine is None:
        plugin = current_plugin()
        return plugin.get_engine(), plugin.lock
    with _DATASETS_LOCK:
        if job.engine not in _ENGINES:
            from cpi_cl.engines import make_engine

            _ENGINES[job.engine] = make_engine(job.engine)
        return _ENGINES[job.engine], _ENGINE_LOCK


_ENGINE_LOCK = threading.Lock()


def _operator(engine, ds: Dataset, job: SlabJob):
    """The prepared operator (the engine keeps its last one for an equal geometry, so every
    slab of a job on one worker reuses it). Call with the engine's lock held."""
    return engine.prepare(ds, job.plan, memory_budget=job.memory_budget)


def _where() -> str:
    from cpi_cl.distributed.tasks import _where as where

    return where()


_EVENTS: dict[str, object] = {}


def _check_cancel(job: SlabJob, a0: int, a1: int) -> None:
    """SlabsCancelled when the job's Event is set (one scheduler round trip; the Event object
    is kept per process)."""
    if job.cancel is None:
        return
    from distributed import Event

    try:
        ev = _EVENTS.get(job.cancel)
        if ev is None:
            if len(_EVENTS) > 64:
                _EVENTS.clear()
            ev = _EVENTS[job.cancel] = Event(job.cancel)
        is_set = ev.is_set()
    except ValueError:  # not inside a worker (a direct call): nothing to check
        return
    if is_set:
        raise SlabsCancelled(message=f"distributed refocus cancelled: slab {a0}:{a1} not "
                             "refocused")


def describe_dataset(job: SlabJob) -> dict:
    """Shape, stored chunk shape and bytes of one row of the job's Gamma (read from the file's
    header on a worker: the client need not see the shared storage)."""
    ds = open_dataset(job)
    g = ds.gamma
    shape = tuple(int(n) for n in g.shape)
    chunks = tuple(int(c) for c in getattr(g, "chunks", (1, *shape[1:])))
    return {"shape": shape, "chunks": chunks, "row_bytes": 4 * math.prod(shape[1:]),
            "lazy": bool(getattr(g, "is_lazy", False)), "worker": _where()}


def slab_partial(job: SlabJob, a0: int, a1: int) -> Stage1Partial:
    """Stage 1 of rows ``a0:a1`` of Gamma along axis 0, read here from shared storage."""
    ds = open_dataset(job)
    n0 = int(ds.gamma.shape[0])
    if not 0 <= a0 < a1 <= n0:
        raise CPIError(f"slab rows {a0}:{a1} outside axis 0 of size {n0}")
    _check_cancel(job, a0, a1)
    t = time.monotonic()
    slab = np.asarray(ds.gamma[a0:a1], dtype=np.float32)  # only these rows are read
    if time.monotonic() - t > RECHECK_AFTER_READ_S:  # a long read: asked again before computing
        _check_cancel(job, a0, a1)
    engine, lock = _engine(job)
    with lock:  # one task per device at a time
        op = _operator(engine, ds, job)
        return op.partial(slab, a0)


def add_partials(*parts: Stage1Partial) -> Stage1Partial:
    """The sum of some partials (one node of the tree reduction)."""
    if not parts:
        raise CPIError("nothing to add")
    total = parts[0]
    for p in parts[1:]:
        total = total + p
    return total


def gamma_digest(job: SlabJob) -> str:
    """SHA-256 of Gamma's float32 bytes (as :attr:`cpi_cl.files.dataset.Dataset.sha256`), read slab
    by slab on a worker."""
    return open_dataset(job).sha256


def _finished(job: SlabJob, partial: Stage1Partial, dataset_sha256: str | None,
              extra: dict | None):
    ds = open_dataset(job)
    engine, lock = _engine(job)
    with lock:
        op = _operator(engine, ds, job)
        images = op.finish(partial)
        layouts = list(op.layouts)
    return stack_of(ds, job.plan, layouts, images, engine, dataset_sha256, extra)


def finish_stack(job: SlabJob, partial: Stage1Partial, dataset_sha256: str | None = None,
                 extra: dict | None = None):
    """Stage 2 of the summed partial (the correction), as a :class:`~cpi_cl.volumes.stack.Stack`
    with
    the provenance of :func:`cpi_cl.refocus.refocus_stack` (plus ``extra``); written to
    ``job.output`` when set."""
    stack = _finished(job, partial, dataset_sha256, extra)
    if job.output is not None:
        from cpi_cl.volumes.outputs import write_stack

        write_stack(_path(job, job.output), stack, overwrite=job.overwrite)
    return stack


def finish_output(job: SlabJob, partial: Stage1Partial, dataset_sha256: str | None = None,
                  extra: dict | None = None, record: dict | None = None) -> dict:
    """Stage 2, the stack written to ``job.output`` and its sidecar ``OUTPUT.cpi-done.json``
    exactly as :func:`cpi_cl.distributed.tasks.write_output` writes them (what ``cpi-cl
    batch`` checks to skip a complete output); returns write_output's summary."""
    import json

    from cpi_cl.distributed.paths import tree_sha256
    from cpi_cl.distributed.tasks import DONE_FORMAT, done_path
    from cpi_cl.system.atomic import atomic_path
    from cpi_cl.volumes.outputs import write_stack

    if job.output is None:
        raise CPIError("finish_output needs the job's output path")
    t0 = time.time()
    stack = _finished(job, partial, dataset_sha256, extra)
    out = _path(job, job.output)
    write_stack(out, stack, overwrite=job.overwrite)
    digest = tree_sha256(out)
    doc = {"format": DONE_FORMAT, "output": out.name, "output_sha256": digest,
           "planes": len(stack), "software": f"cpi-cl {__version__}",
           "device": stack.meta.get("device"), "finished": time.time(), **(record or {})}
    with atomic_path(done_path(out)) as tmp:
        tmp.write_text(json.dumps(doc, indent=1, sort_keys=True))
    return {"output": str(out), "output_sha256": digest, "planes": len(stack),
            "seconds": round(time.time() - t0, 4), "worker": _where()}


def finish_results(job: SlabJob, partial: Stage1Partial, dataset_sha256: str | None = None,
                   extra: dict | None = None, folder: str | None = None) -> dict:
    """Stage 2 and a service job's result files in the attempt ``folder``
    (:func:`cpi_cl.volumes.results.write_results`); returns the results manifest."""
    from cpi_cl.volumes.results import write_results

    if folder is None:
        raise CPIError("finish_results needs the attempt folder")
    stack = _finished(job, partial, dataset_sha256, extra)
    return write_results(stack, _path(job, folder))


#: the final task of a run, by :func:`start_refocus_distributed`'s ``finish``
FINISHERS = {"stack": finish_stack, "output": finish_output, "results": finish_results}


# --- client side ------------------------------------------------------------------------------
#: Gamma above this many float32 bytes is refocused in slabs by the batch and service hooks
#: (:func:`use_slabs`) unless they are told otherwise
DEFAULT_SLAB_THRESHOLD = 2 << 30
#: dataset formats read lazily by slabs (service descriptions' ``format``)
LAZY_FORMATS = (".h5", ".hdf5", ".cpi", ".zarr", ".zip")  # .zip: a Zarr v3 group upload


def use_slabs(dataset: str | os.PathLike | None = None, *, info: dict | None = None,
              threshold_bytes: int | None = DEFAULT_SLAB_THRESHOLD) -> bool:
    """Whether a dataset should be refocused in slabs across workers: its Gamma is stored so
    that slabs can be read alone (HDF5, Zarr v3) and is larger than ``threshold_bytes``
    (float32; None: never; 0: always when it can). From a service description ``info``
    (``format``, ``shape``) or else the file's header (read here, Gamma untouched)."""
    if threshold_bytes is None:
        return False
    if info is not None:
        fmt = str(info.get("format", "")).lower()
        if info.get("kind", "gamma") != "gamma" or not any(fmt.endswith(f)
                                                           for f in LAZY_FORMATS):
            return False
        shape = [int(n) for n in info.get("shape", ())]
        return len(shape) in (2, 4) and 4 * math.prod(shape) > int(threshold_bytes)
    if dataset is None:
        raise CPIError("use_slabs needs a dataset path or a description")
    p = Path(dataset)
    if p.suffix.lower() == ".npz":
        return False
    ds = load_dataset(p, lazy=True)
    g = ds.gamma
    lazy = bool(getattr(g, "is_lazy", False))
    if lazy:
        g.close()
    return lazy and 4 * math.prod(g.shape) > int(threshold_bytes)


def slab_bounds(n0: int, rows: int) -> list[tuple[int, int]]:
    """``[(a0, a1), ...]`` covering ``range(n0)`` in slabs of ``rows`` (the last may be
    shorter)."""
    rows = max(1, int(rows))
    return [(a, min(n0, a + rows)) for a in range(0, n0, rows)]


def choose_slab_rows(shape: Sequence[int], chunks: Sequence[int], workers: int, *,
                     slab_bytes: int = DEFAULT_SLAB_BYTES,
                     slabs_per_worker: int = SLABS_PER_WORKER) -> int:
    """Rows per slab: about ``slabs_per_worker`` slabs per worker, no slab over ``slab_bytes``
    (float32), whole stored chunks along axis 0 when a chunk's rows fit (each chunk then
    decoded by one task only)."""
    n0 = int(shape[0])
    row_bytes = 4 * math.prod(int(n) for n in shape[1:])
    rows = -(-n0 // max(1, int(workers) * int(slabs_per_worker)))
    rows = max(1, min(rows, int(slab_bytes) // max(1, row_bytes)))
    c0 = max(1, int(chunks[0]))
    if rows >= c0:
        rows -= rows % c0
    elif c0 * row_bytes <= slab_bytes and n0 >= c0 * max(1, int(workers)):
        rows = c0  # never split a stored chunk between tasks when whole chunks can go round
    return max(1, min(rows, n0))


def tree_reduce(client, futures: list, fan_in: int = DEFAULT_FAN_IN, *, prefix: str = "cpi-sum",
                retries: int = 2, created: list | None = None):
    """One future of the sum of ``futures`` (Stage1Partial), ``fan_in`` inputs per task;
    Dask runs each sum where most of its inputs are. ``created`` collects every sum's future,
    leaves first (keep them: a cancel must name them, see :meth:`SlabRefocus.cancel`)."""
    fan_in = int(fan_in)
    if not 2 <= fan_in <= 64:
        raise CPIError(f"fan_in must be between 2 and 64, got {fan_in}")
    if not futures:
        raise CPIError("nothing to reduce")
    level, nodes = 0, list(futures)
    while len(nodes) > 1:
        nxt = []
        for i in range(0, len(nodes), fan_in):
            group = nodes[i : i + fan_in]
            if len(group) == 1:
                nxt.append(group[0])
                continue
            fut = client.submit(add_partials, *group, key=f"{prefix}-{level}-{i}",
                                retries=retries, pure=False)
            nxt.append(fut)
            if created is not None:
                created.append(fut)
        nodes, level = nxt, level + 1
    return nodes[0]


class SlabRefocus:
    """A running distributed refocus of one dataset (:func:`start_refocus_distributed`).

    ``slabs``: ``[(a0, a1), ...]``; ``slab_futures``: one per slab (their results are
    Stage1Partial: leave them on the workers); ``final``: the future of the finish task (a
    Stack, or a summary dict, see ``finish``); ``futures``: every future of the run;
    :meth:`result` waits (progress per slab), :meth:`cancel` stops it."""

    def __init__(self, client, job: SlabJob, shape: tuple[int, ...], chunks: tuple[int, ...],
                 slabs: list[tuple[int, int]], *, fan_in: int, retries: int,
                 gamma_sha256: bool | str | None, run_id: str, resources: dict | None,
                 finish: str = "stack", finish_args: tuple = (), own_cancel: bool = True
                 ) -> None:
        if finish not in FINISHERS:
            raise CPIError(f"finish must be one of {', '.join(FINISHERS)}, got {finish!r}")
        self.client, self.job, self.shape, self.chunks = client, job, shape, chunks
        self.own_cancel = own_cancel
        self.slabs, self.run_id = slabs, run_id
        self.fan_in = int(fan_in)
        self.cancelled = False
        submit = client.submit
        self.task_args = [(job, a0, a1) for a0, a1 in slabs]  # what each slab task is given
        self.slab_futures = [
            submit(slab_partial, job, a0, a1, key=f"cpi-slab-{run_id}-{a0:09d}-{a1:09d}",
                   retries=retries, pure=False, resources=resources)
            for a0, a1 in slabs]
        self.sums: list = []  # every reduction task, leaves first
        self.total = tree_reduce(client, self.slab_futures, fan_in, prefix=f"cpi-sum-{run_id}",
                                 retries=retries, created=self.sums)
        if gamma_sha256 is True:
            digest = submit(gamma_digest, job, key=f"cpi-sha-{run_id}",
                            retries=retries, pure=False)
        else:
            digest = gamma_sha256 or None
        self.digest = digest
        extra = {"distributed_slabs": len(slabs),
                 "distributed_slab_rows": slabs[0][1] - slabs[0][0],
                 "distributed_fan_in": self.fan_in}
        self.final = submit(FINISHERS[finish], job, self.total, digest, extra, *finish_args,
                            key=f"cpi-finish-{run_id}", retries=retries, pure=False)
        self.futures = [*self.slab_futures, *self.sums, self.final]
        if not isinstance(digest, (str, type(None))):
            self.futures.append(digest)
        self._done: set[str] = set()

    @property
    def slabs_done(self) -> int:
        """Slabs whose partial is finished (seen by :meth:`result` or right now)."""
        return len(self._done | {f.key for f in self.slab_futures if f.status == "finished"})

    def cancel(self) -> None:
        """Stop the run: running slab tasks stop before their next read or compute (the
        Event), queued ones are released."""
        from distributed import Event

        self.cancelled = True
        if self.job.cancel is not None and self.own_cancel:  # a caller's Event is its own
            Event(self.job.cancel, client=self.client).set()
        # every node of the tree is held (self.sums) and cancelled alone, root first: the
        # scheduler (distributed 2026.11) cancels a key's dependents with it and fails an
        # assertion (the client loses its connection) when one of them is held by no client
        digest = [] if isinstance(self.digest, (str, type(None))) else [self.digest]
        for f in [self.final, *digest, *reversed(self.sums), *self.slab_futures]:
            if not f.done():
                self.client.cancel(f)

    def result(self, timeout: float | None = None,
               progress: Callable[[int, int], None] | None = None):
        """Wait for the stack (a :class:`~cpi_cl.volumes.stack.Stack`); ``progress(done, total)``
        after
        each finished slab, in this thread (an exception from it cancels the run and is
        raised). SlabsCancelled after :meth:`cancel`; a slab's error is raised as it is (the
        other tasks cancelled); TimeoutError after ``timeout`` seconds (the run continues)."""
        from distributed import wait

        deadline = None if timeout is None else time.monotonic() + float(timeout)
        n = len(self.slab_futures)
        pending = [f for f in self.slab_futures if f.key not in self._done]
        while pending:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise TimeoutError(f"{len(self._done)} of {n} slabs done after {timeout} s")
            try:
                done, not_done = wait(pending, timeout=left, return_when="FIRST_COMPLETED")
            except TimeoutError:
                continue
            except CancelledError:  # FuturesCancelledError: a slab was cancelled
                self.cancel()
                raise SlabsCancelled(len(self._done), n) from None
            for f in done:
                if f.status == "error":
                    self.cancel()
                    f.result()  # raises the slab's error
                if f.status == "cancelled" or self.cancelled:
                    raise SlabsCancelled(len(self._done), n)
                if f.status == "finished" and f.key not in self._done:
                    self._done.add(f.key)
                    if progress is not None:
                        try:
                            progress(len(self._done), n)
                        except BaseException:
                            self.cancel()
                            raise
            pending = [f for f in not_done if f.key not in self._done]
        left = None if deadline is None else max(0.0, deadline - time.monotonic())
        if self.cancelled:
            raise SlabsCancelled(len(self._done), n)
        try:
            return self.final.result(timeout=left)
        except (CancelledError, Exception):
            if self.cancelled or self.final.status == "cancelled":
                raise SlabsCancelled(len(self._done), n) from None
            raise


def start_refocus_distributed(
    client,
    dataset_path: str | os.PathLike,
    plan: RefocusPlan,
    *,
    slab_rows: int | None = None,
    fan_in: int = DEFAULT_FAN_IN,
    engine: str | None = None,
    memory_budget: int | None = None,
    unit: str | None = None,
    roots: Sequence[str | os.PathLike] = (),
    output: str | os.PathLike | None = None,
    overwrite: bool = False,
    gamma_sha256: bool | str | None = True,
    retries: int = 2,
    resources: dict | None = None,
    slab_bytes: int = DEFAULT_SLAB_BYTES,
    header: dict | None = None,
    cancel: str | None = None,
    info: dict | None = None,
    finish: str = "stack",
    record: dict | None = None,
    results_folder: str | os.PathLike | None = None,
) -> SlabRefocus:
    """Submit the slab tasks, the tree reduction and the finish task; returns at once.

    See :func:`refocus_dataset_distributed` for the arguments; and: ``header``: Gamma's
    ``shape`` (and stored ``chunks``, default one row) when the caller knows them (a service
    dataset's description), else :func:`describe_dataset` runs on a worker first; ``cancel``:
    the name of a caller's ``distributed.Event`` the slab tasks check (a batch's; default one of
    the run's own, set by :meth:`SlabRefocus.cancel`); ``info``: a service dataset description
    (the dataset is opened by its checked loader); ``finish``: the final task, ``"stack"``
    (returns the Stack, writes ``output`` if given), ``"output"`` (writes ``output`` and its
    ``.cpi-done.json`` sidecar with ``record``, returns the summary of
    :func:`cpi_cl.distributed.tasks.write_output`) or ``"results"`` (a service job's result
    files in ``results_folder``, returns their manifest)."""
    if slab_rows is not None and int(slab_rows) < 1:
        raise CPIError(f"slab_rows must be at least 1, got {slab_rows}")
    run_id = uuid.uuid4().hex[:12]
    if finish == "output" and output is None:
        raise CPIError("finish='output' needs an output path")
    if finish == "results" and results_folder is None:
        raise CPIError("finish='results' needs results_folder")
    job = SlabJob(str(dataset_path), plan, tuple(str(r) for r in roots), engine,
                  None if memory_budget is None else int(memory_budget), unit,
                  cancel or f"cpi-cl-slabs-cancel-{run_id}",
                  None if output is None else str(output), bool(overwrite), info)
    # the header is read on a worker: the client needs no access to the shared storage
    if header is None:
        header = client.submit(describe_dataset, replace(job, cancel=None),
                               key=f"cpi-describe-{run_id}", pure=False).result()
    shape = tuple(int(n) for n in header["shape"])
    chunks = tuple(int(c) for c in header.get("chunks") or (1, *shape[1:]))
    if len(shape) not in (2, 4) or min(shape) < 1:
        raise CPIError(f"gamma of shape {shape} cannot be refocused (2D or 4D, no empty axis)")
    if slab_rows is None:
        workers = max(1, len(client.scheduler_info(n_workers=-1)["workers"]))
        rows = choose_slab_rows(shape, chunks, workers, slab_bytes=slab_bytes)
    else:
        rows = min(int(slab_rows), shape[0])
    finish_args: tuple = {"stack": (), "output": (record,),
                          "results": (None if results_folder is None else str(results_folder),)
                          }.get(finish, ())
    return SlabRefocus(client, job, shape, chunks, slab_bounds(shape[0], rows), fan_in=fan_in,
                       retries=retries, gamma_sha256=gamma_sha256, run_id=run_id,
                       resources=resources, finish=finish, finish_args=finish_args,
                       own_cancel=cancel is None)


def refocus_dataset_distributed(
    client,
    dataset_path: str | os.PathLike,
    plan: RefocusPlan,
    *,
    slab_rows: int | None = None,
    fan_in: int = DEFAULT_FAN_IN,
    engine: str | None = None,
    memory_budget: int | None = None,
    unit: str | None = None,
    roots: Sequence[str | os.PathLike] = (),
    output: str | os.PathLike | None = None,
    overwrite: bool = False,
    gamma_sha256: bool | str | None = True,
    progress: Callable[[int, int], None] | None = None,
    timeout: float | None = None,
    retries: int = 2,
    resources: dict | None = None,
    slab_bytes: int = DEFAULT_SLAB_BYTES,
    info: dict | None = None,
    header: dict | None = None,
):
    """Refocus one (large) dataset across the workers of ``client``; returns the
    :class:`~cpi_cl.volumes.stack.Stack` (the images equal ``engine.refocus`` in one process to
    float32
    rounding: the slabs' sums are added in float64).

    ``dataset_path``: HDF5 / Zarr v3 Gamma on storage every worker mounts at the same path
    (resolved inside ``roots`` when given); ``slab_rows``: rows of axis 0 per task (default:
    :func:`choose_slab_rows`, about 2 slabs per worker, at most ``slab_bytes``, whole stored
    chunks); ``fan_in``: partials per reduction task (2-8 sensible); ``engine``: None = each
    worker plugin's engine (its OpenCL device), or ``"reference"``; ``memory_budget``: bytes per
    worker's operator (``engine.prepare``); ``unit``: length-unit override; ``output``: write the
    stack there from the finishing worker (format by suffix,
    :func:`cpi_cl.volumes.outputs.write_stack`);
    ``gamma_sha256``: True = hash Gamma in one more task for the provenance (reads the file once
    more), a known digest, or None; ``progress(done, total)`` per finished slab (raise to
    cancel); ``timeout``: seconds to wait (TimeoutError; the run is cancelled); ``info``,
    ``header``: as :func:`start_refocus_distributed`."""
    run = start_refocus_distributed(
        client, dataset_path, plan, slab_rows=slab_rows, fan_in=fan_in, engine=engine,
        memory_budget=memory_budget, unit=unit, roots=roots, output=output,
        overwrite=overwrite, gamma_sha256=gamma_sha256, retries=retries, resources=resources,
        slab_bytes=slab_bytes, info=info, header=header)
    try:
        return run.result(timeout=timeout, progress=progress)
    except BaseException:  # a timeout, a failed slab, an interrupt: stop what is left
        run.cancel()
        raise
