"""The Dask tasks: correlate a range of frames, merge the ranges into Gamma, refocus a chunk of
planes, assemble chunks into an output.

Every argument and result is small (a plan, paths, counters): Gamma is read by the worker from
shared storage and each chunk's planes are written back there (atomically), so nothing large goes
through the scheduler. A task given a cancel ``Event`` name checks it between planes and stops
with :class:`Cancelled`; a chunk file that already exists is reused, which makes every task safe
to rerun (Dask reruns the tasks of a lost worker, ``retries=`` reruns failed ones).

Correlation splits the same way: :func:`correlate_frame_chunk` writes the partial co-moment of
frames ``start:stop`` (:mod:`cpi_cl.correlation.partial`) to a file, checking the cancel Event
between chunks of frames, and :func:`merge_frame_chunks` merges the partials in frame order
(exact: Chan et al.) into the Gamma dataset file that the refocus chunks read.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from cpi_cl import __version__
from cpi_cl.distributed.chunks import assemble, load_chunk, save_chunk
from cpi_cl.distributed.paths import inside, tree_sha256
from cpi_cl.distributed.plugin import current_plugin
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.system.atomic import atomic_path

DONE_SUFFIX = ".cpi-done.json"
DONE_FORMAT = "cpi-cl-done/1"


class Cancelled(Exception):
    """The job was cancelled; raised between planes."""

    def __init__(self, done: int = 0, total: int = 0) -> None:
        super().__init__(f"cancelled after plane {done} of {total}")
        self.done, self.total = done, total


@dataclass(frozen=True)
class ChunkSpec:
    """Planes ``start:stop`` of ``plan`` for the dataset at ``dataset``, written to ``output``.

    ``roots``: the shared-storage roots every path must lie in; ``cancel``: name of a
    ``distributed.Event`` that cancels the job; ``info``: a service dataset description (its
    loader is used), None for a plain ``.npz``/``.h5`` dataset; ``unit``: the request's
    override of the dataset's length unit (a canonical id, :mod:`cpi_cl.model.units`), None to keep
    the dataset's. ``plan`` is the job's plan as built once (never rebuilt by a task).
    """

    dataset: str
    plan: RefocusPlan
    start: int
    stop: int
    output: str
    roots: tuple[str, ...]
    cancel: str | None = None
    info: dict | None = None
    unit: str | None = None

    @property
    def planes(self) -> int:
        return self.stop - self.start


def chunk_ranges(total: int, size: int) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` covering ``range(total)`` in pieces of at most ``size``."""
    size = max(1, int(size))
    return [(s, min(total, s + size)) for s in range(0, total, size)]


def chunk_name(start: int, stop: int) -> str:
    return f"chunk-{start:05d}-{stop:05d}.npz"


class CancelCheck:
    """Raises :class:`Cancelled` once the Event is set; asks the scheduler at most every
    ``interval`` seconds (and always on the first call)."""

    def __init__(self, name: str | None, interval: float = 0.1) -> None:
        self.name, self.interval, self.last = name, interval, -1e9
        self._event = None

    def __call__(self, done: int = 0, total: int = 0) -> None:
        if self.name is None:
            return
        now = time.monotonic()
        if now - self.last < self.interval:
            return
        self.last = now
        if self._event is None:
            from distributed import Event

            self._event = Event(self.name)
        if self._event.is_set():
            raise Cancelled(done, total)


@dataclass(frozen=True)
class FrameChunkSpec:
    """Frames ``start:stop`` of the service frame stack at ``frames`` (dataset description
    ``info``, job ``inputs``), correlated into the partial file ``output``."""

    frames: str
    info: dict
    inputs: dict
    start: int
    stop: int
    output: str
    roots: tuple[str, ...]
    cancel: str | None = None
    #: the correlation's compute path (:data:`cpi_cl.correlation.opencl_path.PATHS`)
    path: str = "auto"


#: a frame stack is split into this many correlation tasks unless told otherwise
DEFAULT_FRAME_TASKS = 4
#: ... but no task gets fewer frames than this (each partial is a Gamma-sized file)
MIN_TASK_FRAMES = 64


def frame_chunk_size(n_frames: int, chunk_frames: int | None = None) -> int:
    """Frames per correlation task: ``chunk_frames`` if given, else enough for
    :data:`DEFAULT_FRAME_TASKS` tasks (at least :data:`MIN_TASK_FRAMES` frames each)."""
    if chunk_frames is not None:
        return max(1, int(chunk_frames))
    return max(MIN_TASK_FRAMES, -(-int(n_frames) // DEFAULT_FRAME_TASKS))


def partial_name(start: int, stop: int) -> str:
    return f"frames-{start:09d}-{stop:09d}.npz"


def _where() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except ValueError:
        return socket.gethostname()


def refocus_chunk(spec: ChunkSpec, dataset: str | None = None) -> dict:
    """Refocus one chunk into its file; ``dataset`` (e.g. a future's result) overrides
    ``spec.dataset``. Returns a small summary."""
    t0 = time.time()
    out = inside(spec.output, spec.roots)
    where = _where()
    if out.is_file():  # a rerun after a lost worker or an interrupted batch
        first, st = load_chunk(out)
        if first == spec.start and len(st) == spec.planes:
            return {"chunk": str(out), "first": spec.start, "planes": spec.planes,
                    "seconds": 0.0, "worker": where, "reused": True, "started": t0}
    check = CancelCheck(spec.cancel)
    check(0, spec.planes)
    path = inside(dataset if dataset is not None else spec.dataset, spec.roots)
    plugin = current_plugin()
    ds = plugin.dataset(path, spec.info)
    if spec.unit is not None:  # the request's override of the dataset's length unit
        ds = ds.with_unit(spec.unit)
    sub = replace(spec.plan, planes=spec.plan.planes[spec.start:spec.stop])
    from cpi_cl.refocus import refocus_stack

    try:
        with plugin.lock:
            engine = plugin.get_engine()
            t1 = time.time()
            stack = refocus_stack(ds, sub, engine, progress=check)
    except Cancelled as exc:
        _mark_cancelled(out, exc)
        raise
    save_chunk(out, stack, spec.start)
    return {"chunk": str(out), "first": spec.start, "planes": spec.planes,
            "seconds": round(time.time() - t1, 4), "worker": where, "reused": False,
            "started": t0, "device": stack.meta.get("device")}


def _mark_cancelled(out: Path, exc: Cancelled) -> None:
    """Leave ``chunk-….cancelled.json`` saying where the chunk stopped (if its folder is still
    there: a cancelled service job's folder is removed)."""
    marker = out.with_name(out.name[: -len(".npz")] + ".cancelled.json")
    with contextlib.suppress(OSError):
        with atomic_path(marker) as tmp:
            tmp.write_text(json.dumps({"after_plane": exc.done, "of": exc.total,
                                       "worker": _where(), "time": time.time()}))


def done_path(output: str | os.PathLike) -> Path:
    """The sidecar that records a finished output: ``OUTPUT.cpi-done.json``."""
    p = Path(output)
    return p.with_name(p.name + DONE_SUFFIX)


def write_output(chunks: Sequence[dict], output: str, roots: Sequence[str], total: int,
                 record: dict, scratch: str | None = None, cancel: str | None = None) -> dict:
    """Assemble ``chunks`` (results of :func:`refocus_chunk`) into ``output`` (the extension
    picks the format), then write its sidecar with the output's sha256 and ``record``, and
    remove the scratch folder. Replaces an existing output (the client decided it may)."""
    from cpi_cl.volumes.outputs import write_stack

    CancelCheck(cancel)()
    t0 = time.time()
    out = inside(output, roots)
    stack = assemble([inside(c["chunk"], roots) for c in chunks], total)
    write_stack(out, stack, overwrite=True)
    digest = tree_sha256(out)
    doc = {"format": DONE_FORMAT, "output": out.name, "output_sha256": digest,
           "planes": len(stack), "software": f"cpi-cl {__version__}",
           "device": stack.meta.get("device"), "finished": time.time(), **record}
    with atomic_path(done_path(out)) as tmp:
        tmp.write_text(json.dumps(doc, indent=1, sort_keys=True))
    if scratch is not None:
        shutil.rmtree(inside(scratch, roots), ignore_errors=True)
    return {"output": str(out), "output_sha256": digest, "planes": len(stack),
            "seconds": round(time.time() - t0, 4), "worker": _where()}


def write_service_results(chunks: Sequence[dict], folder: str, roots: Sequence[str],
                          total: int, cancel: str | None = None) -> dict:
    """Assemble a service job's chunks and write its result files into the attempt ``folder``
    (:func:`cpi_cl.volumes.results.write_results`); returns the results manifest."""
    from cpi_cl.volumes.results import write_results

    CancelCheck(cancel)()
    dest = inside(folder, roots)
    stack = assemble([inside(c["chunk"], roots) for c in chunks], total)
    manifest = write_results(stack, dest)
    shutil.rmtree(dest / "chunks", ignore_errors=True)
    return manifest


def _frame_setup(frames: str, info: dict, inputs: dict, roots: Sequence[str]):
    """``(source, layout_a, layout_b)`` of a service frame stack: two ROIs of one sensor, the
    ROIs, binning and pitch read as :func:`cpi_cl.server.worker.correlate` reads them."""
    import numpy as np

    from cpi_cl.correlation.sources import ArraySource
    from cpi_cl.files.dataset_files import frame_parameters, load_frames
    from cpi_cl.model.layout import resolve_layout

    roi_a, roi_b, binning, pitch = frame_parameters(info, inputs)
    src = ArraySource(np.asarray(load_frames(inside(frames, roots), info)), name="frames_a")
    la = resolve_layout("a", src, roi_a, binning, (pitch, pitch))
    lb = resolve_layout("b", src, roi_b, binning, (pitch, pitch))
    return src, la, lb


def correlate_frame_chunk(spec: FrameChunkSpec) -> dict:
    """Correlate frames ``spec.start:spec.stop`` into a partial-moment file (reused when it is
    already there); the cancel Event is checked between chunks of frames."""
    from cpi_cl.correlation.partial import correlate_range, read_partial_header, save_partial
    from cpi_cl.errors import CPIError

    t0 = time.time()
    out = inside(spec.output, spec.roots)
    where = _where()
    if out.is_file():  # a rerun after a lost worker
        with contextlib.suppress(CPIError):
            h = read_partial_header(out)
            if (h["start"], h["stop"]) == (spec.start, spec.stop):
                return {"partial": str(out), "start": spec.start, "stop": spec.stop,
                        "seconds": 0.0, "worker": where, "reused": True, "started": t0}
    check = CancelCheck(spec.cancel)
    n = spec.stop - spec.start
    check(0, n)
    src, la, lb = _frame_setup(spec.frames, spec.info, spec.inputs, spec.roots)
    plugin = current_plugin()
    runtime = plugin.runtime()  # the device the plugin assigned to this worker
    with plugin.lock:  # one task per device at a time
        t1 = time.time()
        part = correlate_range(src, None, la, lb, spec.start, spec.stop, path=spec.path,
                               runtime=runtime, progress=check)
    save_partial(out, part)
    return {"partial": str(out), "start": spec.start, "stop": spec.stop,
            "seconds": round(time.time() - t1, 4), "worker": where, "reused": False,
            "started": t0, "device": part.meta.get("device")}


def merge_frame_chunks(parts: Sequence[dict], frames: str, info: dict, inputs: dict,
                       output: str, roots: Sequence[str], total: int,
                       cancel: str | None = None) -> str:
    """Merge the partials (results of :func:`correlate_frame_chunk`) in frame order into Gamma,
    saved as an ``.npz`` dataset at ``output``; returns its path (the refocus chunks' dataset).
    ``total``: frames expected (a missing range is an error)."""
    from cpi_cl.correlation.partial import finalize_partial, merge_partial_files
    from cpi_cl.errors import CPIError
    from cpi_cl.files.dataset import save_dataset_npz

    CancelCheck(cancel)()
    out = inside(output, roots)
    if out.is_file():
        return str(out)
    merged = merge_partial_files([inside(p["partial"], roots) for p in parts])
    if (merged.start, merged.stop) != (0, total):
        raise CPIError(f"the partials cover frames {merged.start}:{merged.stop}, "
                       f"expected 0:{total}")
    _src, la, lb = _frame_setup(frames, info, inputs, roots)
    res = finalize_partial(merged, la, lb)
    save_dataset_npz(out, res.to_dataset())
    return str(out)
