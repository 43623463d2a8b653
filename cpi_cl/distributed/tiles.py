"""Correlation of one large frame stack across Dask workers: Gamma's tiles x frame ranges.

A *tile* is a block of binned rows of D_A times a block of binned rows of D_B
(:func:`cpi_cl.correlation.tiled.sub_layout`: each block is a smaller ROI of the same sensor);
every (tile, frame range) pair is one task, which opens the frame files itself from shared
storage (:func:`cpi_cl.correlation.sources.open_frames`), computes the tile's partial co-moment
of those frames (:func:`cpi_cl.correlation.partial.correlate_range`, on the worker plugin's
OpenCL device) and saves it next to the output (a tile-sized file). One task per tile merges its
frame ranges in frame order (exact, Chan et al.), finalises the tile's Gamma and saves it; the
last task writes the dataset file from the tiles - HDF5 (layout of
:mod:`cpi_cl.correlation.h5file`, Gamma chunked by :func:`~cpi_cl.files.chunked.gamma_chunks`
or contiguous) or ``.npz``, as ``cpi-cl correlate`` writes them - with the
diagnostics assembled as :func:`cpi_cl.correlation.tiled.correlate_tiled` assembles them (means
of a detector from the tiles of the other's first block, pseudo-ghost images and per-frame sums
summed over blocks). Nothing Gamma-sized goes through the scheduler or between workers: tasks
get paths, layouts and bounds, and return file names and per-detector diagnostics.

Gamma and g2 - 1 (``quantity``), ``kappa`` 0 or 1, and the differential Gamma
(``differential=True``, ``kappa=1``): its buckets ``S_A``, ``S_B`` are per-frame sums of the
*whole* ROIs: one task per frame range computes them (:func:`frame_sums_range`, the whole
frames read once, saved in the scratch folder) and every (tile, frame range) task gets them
(``correlate_range(..., bucket_layouts=(layout_a, layout_b), bucket_sums=...)``, so it reads
only its tile's pixels of a memory-mapped stack) and carries the bucket moments in its
partial; they merge exactly across frame ranges with the co-moment, and the bucket images
(``k_*``, ``cov_*_bucket``) are assembled like the means, the scalars (``mean_bucket_*``,
``cov_buckets``) taken from the first tile. The result equals the single-process
``cpi-cl correlate --differential`` to float32 rounding. Differential tiles do not run on the
popcount path (1-bit frames): ``path="auto"`` then takes ``"opencl"`` (``"popcount"`` is
refused).
"""

from __future__ import annotations

import math
import os
import shutil
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from cpi_cl.correlation.sources import RawSpec
from cpi_cl.errors import CPIError
from cpi_cl.model.layout import DetectorLayout
from cpi_cl.system.atomic import atomic_path


@dataclass(frozen=True)
class TileJob:
    """What every task of one distributed correlation gets (small: paths and layouts).

    ``frames_a``/``frames_b``: frame-file specs (:func:`~cpi_cl.correlation.sources.open_frames`;
    ``frames_b`` None: two ROIs of one stack); ``scratch``: folder for the partial and tile files
    (removed at the end); ``output``: the ``.h5`` dataset file; pitches/offsets in ``unit``."""

    frames_a: str
    frames_b: str | None
    layout_a: DetectorLayout
    layout_b: DetectorLayout
    scratch: str
    output: str
    n_frames: int
    kappa: int = 1
    quantity: str = "gamma"
    path: str = "auto"
    chunk_frames: int | None = None
    memory_budget: int | None = None
    offset_a: tuple[float, float] = (0.0, 0.0)
    offset_b: tuple[float, float] = (0.0, 0.0)
    unit: str | None = None
    roots: tuple[str, ...] = ()
    overwrite: bool = False
    #: a service frame-stack description: frames read by its loader
    #: (:func:`cpi_cl.files.dataset_files.load_frames`, two ROIs of one stack), not open_frames
    frames_info: dict | None = None
    #: a differential Gamma (buckets of the whole ROIs in every task; ``kappa`` must be 1)
    differential: bool = False
    #: a headerless binary frame file (:class:`~cpi_cl.correlation.sources.RawSpec`)
    raw: RawSpec | None = None
    #: npy/npz/h5 frames stored as uint8 bit-packed rows of this many pixels
    packed_width: int | None = None
    #: ``.h5`` output: Gamma stored contiguously (a file that can be memory-mapped), not in
    #: chunks of whole rows along its first axis
    contiguous: bool = False


def _p(job: TileJob, path: str) -> Path:
    if job.roots:
        from cpi_cl.distributed.paths import inside

        return inside(path, job.roots)
    return Path(path)


def _sources(job: TileJob):
    from cpi_cl.correlation.sources import open_frames

    if job.frames_info is not None:
        from cpi_cl.correlation.sources import ArraySource
        from cpi_cl.files.dataset_files import load_frames

        frames = load_frames(_p(job, job.frames_a), job.frames_info)
        return ArraySource(np.asarray(frames), name="frames_a"), None
    opts = {"raw": job.raw, "packed_width": job.packed_width}
    sa = open_frames(str(_p(job, job.frames_a)), **opts)
    sb = None if job.frames_b is None else open_frames(str(_p(job, job.frames_b)), **opts)
    return sa, sb


def count_frames(job: TileJob) -> int:
    """Frames both detectors have (read on a worker)."""
    sa, sb = _sources(job)
    n = sa.n_frames
    if sb is not None and sb.n_frames != n:
        from cpi_cl.errors import FramesError

        raise FramesError(f"D_A has {n} frames and D_B {sb.n_frames}: the detectors must have "
                          "the same number of frames")
    return n


def tile_layouts(job: TileJob, tile: tuple[int, int, int, int]):
    from cpi_cl.correlation.tiled import sub_layout

    a0, a1, b0, b1 = tile
    return sub_layout(job.layout_a, a0, a1), sub_layout(job.layout_b, b0, b1)


def _tile_name(tile) -> str:
    return "tile-" + "-".join(f"{v:06d}" for v in tile)


#: bytes of frames one read of :func:`frame_sums_range` takes at most
SUMS_READ_BYTES = 64 << 20


def refusal(exc: CPIError, f0: int, f1: int) -> dict:
    """A task's answer for an input its frames ``f0:f1`` cannot give (a NaN frame, a budget
    too small): the error travels back as a value, so that Dask neither reruns a task whose
    input will not change nor logs it as a failure; :func:`raise_refusal` raises it again."""
    return {"refused": f"in frames {f0}:{f1} of the stack (frame numbers below count from "
                       f"{f0}): {exc}", "error": type(exc).__name__, "start": f0, "stop": f1}


def raise_refusal(answer: dict) -> None:
    """Raise the :class:`CPIError` (the task's own subclass) of a refused task's answer;
    nothing for any other answer."""
    if not isinstance(answer, dict) or not answer.get("refused"):
        return
    from cpi_cl import errors

    cls = getattr(errors, str(answer.get("error")), CPIError)
    if not (isinstance(cls, type) and issubclass(cls, CPIError)):
        cls = CPIError
    raise cls(answer["refused"])


def _refused(answers: Sequence) -> dict | None:
    return next((a for a in answers if isinstance(a, dict) and a.get("refused")), None)


def frame_sums_range(job: TileJob, f0: int, f1: int) -> dict:
    """:func:`_frame_sums_range`, an input error answered as :func:`refusal`."""
    try:
        return _frame_sums_range(job, f0, f1)
    except CPIError as exc:
        return refusal(exc, f0, f1)


def _frame_sums_range(job: TileJob, f0: int, f1: int) -> dict:
    """The whole ROIs' per-frame sums of frames ``f0:f1`` (the buckets ``S_A``, ``S_B`` of a
    differential Gamma, float64, binned as the layouts bin), saved as a ``[2, f1 - f0]`` ``.npy``
    in the scratch folder; returns ``{"sums": path, "start": f0, "stop": f1}`` (reused when
    already there: safe to rerun). The file is written through
    :func:`cpi_cl.system.atomic.atomic_path`:
    concurrent attempts of the task each write their own temporary, and the file is always one
    attempt's whole output."""
    out = _p(job, str(Path(job.scratch) / f"sums-frames-{f0:09d}-{f1:09d}.npy"))
    if out.is_file():
        try:
            if np.load(out, mmap_mode="r").shape == (2, f1 - f0):
                return {"sums": str(out), "start": f0, "stop": f1, "reused": True}
        except (OSError, ValueError):
            pass
    sa, sb = _sources(job)
    same = sb is None
    src_b = sa if same else sb
    la, lb = job.layout_a, job.layout_b
    step = max(1, SUMS_READ_BYTES // max(1, sa.frame_bytes + (0 if same else sb.frame_bytes)))
    sums = np.empty((2, f1 - f0), dtype=np.float64)
    for k0 in range(f0, f1, step):
        k1 = min(f1, k0 + step)
        ca = sa.read(k0, k1)
        cb = ca if same else src_b.read(k0, k1)
        sums[0, k0 - f0 : k1 - f0] = la.sums(la.pixels(ca))[1]
        sums[1, k0 - f0 : k1 - f0] = lb.sums(lb.pixels(cb))[1]
        del ca, cb
        sa.release(k0, k1)
        if not same:
            sb.release(k0, k1)
    with atomic_path(out, overwrite=True) as tmp, open(tmp, "wb") as fh:
        np.save(fh, sums)
    return {"sums": str(out), "start": f0, "stop": f1, "reused": False}


def correlate_tile_range(job: TileJob, tile: tuple[int, int, int, int], f0: int,
                         f1: int, sums: dict | None = None) -> dict:
    """:func:`_correlate_tile_range`, an input error (its own, or that of the frame sums it
    was given) answered as :func:`refusal`."""
    if sums is not None and sums.get("refused"):
        return sums
    try:
        return _correlate_tile_range(job, tile, f0, f1, sums)
    except CPIError as exc:
        return refusal(exc, f0, f1)


def _correlate_tile_range(job: TileJob, tile: tuple[int, int, int, int], f0: int,
                          f1: int, sums: dict | None = None) -> dict:
    """The partial co-moment of frames ``f0:f1`` for one tile, saved in the scratch folder;
    returns ``{"partial": path, ...}`` (reused when already there: safe to rerun). ``sums``:
    :func:`frame_sums_range`'s answer for these frames (a differential Gamma)."""
    from cpi_cl.correlation.partial import correlate_range, read_partial_header, save_partial
    from cpi_cl.distributed.plugin import current_plugin

    out = _p(job, str(Path(job.scratch) / f"{_tile_name(tile)}-frames-{f0:09d}-{f1:09d}.npz"))
    if out.is_file():
        try:
            h = read_partial_header(out)
            if (h["start"], h["stop"]) == (f0, f1):
                return {"partial": str(out), "start": f0, "stop": f1, "reused": True}
        except CPIError:
            pass
    la, lb = tile_layouts(job, tile)
    sa, sb = _sources(job)
    plugin = current_plugin()
    runtime = plugin.runtime() if job.path != "numpy" else None
    path, options = job.path, {}
    if job.differential:  # whole-ROI buckets (and frame sums) in every tile's partial
        options = {"differential": True, "bucket_layouts": (job.layout_a, job.layout_b)}
        if sums is not None:
            if (sums["start"], sums["stop"]) != (f0, f1):
                raise CPIError(f"frame sums of {sums['start']}:{sums['stop']} for a task of "
                               f"frames {f0}:{f1}")
            known = np.load(_p(job, sums["sums"]))
            options["bucket_sums"] = (known[0], known[1])
        from cpi_cl.correlation.binary import use_popcount

        if path == "auto" and use_popcount(path, sa, sa if sb is None else sb):
            path = "opencl"  # 1-bit frames: the float path takes whole-ROI buckets
    t = time.time()
    with plugin.lock:
        part = correlate_range(sa, sb, la, lb, f0, f1, path=path, runtime=runtime,
                               memory_budget=job.memory_budget, chunk_frames=job.chunk_frames,
                               **options)
    save_partial(out, part)
    return {"partial": str(out), "start": f0, "stop": f1, "reused": False,
            "seconds": round(time.time() - t, 4), "device": part.meta.get("device")}


def finish_tile(job: TileJob, tile: tuple[int, int, int, int], parts: Sequence[dict]) -> dict:
    """Merge a tile's frame ranges in frame order, finalise its Gamma (saved as ``.npy`` in the
    scratch folder); returns the tile's diagnostics (per-detector arrays, not Gamma). Safe to
    run twice at once (a retry, a speculative copy): each attempt writes its own temporary
    (:func:`cpi_cl.system.atomic.atomic_path`) and the tile file is always one attempt's whole
    output. A refused frame range (:func:`refusal`) makes the tile's answer that refusal."""
    from cpi_cl.correlation.partial import finalize_partial, merge_partial_files

    refused = _refused(parts)
    if refused is not None:
        return {**refused, "tile": tuple(tile)}
    la, lb = tile_layouts(job, tile)
    merged = merge_partial_files([_p(job, p["partial"]) for p in parts])
    if (merged.start, merged.stop) != (0, job.n_frames):
        raise CPIError(f"the partials of {_tile_name(tile)} cover frames "
                       f"{merged.start}:{merged.stop}, expected 0:{job.n_frames}")
    res = finalize_partial(merged, la, lb, kappa=job.kappa, quantity=job.quantity,
                           differential=job.differential)
    out = _p(job, str(Path(job.scratch) / f"{_tile_name(tile)}.npy"))
    with atomic_path(out, overwrite=True) as tmp, open(tmp, "wb") as fh:
        np.save(fh, np.ascontiguousarray(res.gamma, dtype=np.float32))
    return {"tile": tuple(tile), "gamma": str(out), "mean_a": res.mean_a, "mean_b": res.mean_b,
            "ghost_a": res.pseudo_ghost_a, "ghost_b": res.pseudo_ghost_b,
            "frame_sums_a": res.frame_sums_a, "frame_sums_b": res.frame_sums_b,
            "g2_undefined": int(res.g2_undefined), "device": res.device,
            "compute_path": res.compute_path, "path_reason": res.path_reason,
            "buckets": res.buckets,
            # a reused partial (a rerun) reports no seconds: its work was done before
            "task_seconds": round(sum(float(p.get("seconds") or 0.0) for p in parts), 4),
            "chunk_frames": merged.meta.get("chunk_frames")}


def _place_tiles(job: TileJob, tiles: Sequence[dict], gamma) -> dict:
    """Copy every tile's Gamma into ``gamma`` (an HDF5 dataset or an ndarray of the whole
    shape) and assemble the per-detector diagnostics from the tiles (module docstring);
    returns them as keyword arguments of :class:`~cpi_cl.correlation.CorrelationResult`."""
    la, lb = job.layout_a, job.layout_b
    mean_a, mean_b = np.zeros(la.shape), np.zeros(lb.shape)
    ghost_a, ghost_b = np.zeros(la.shape), np.zeros(lb.shape)
    sums_a = np.zeros(job.n_frames)
    sums_b = np.zeros(job.n_frames)
    buckets: dict[str, np.ndarray] = {}
    if job.differential:
        buckets = {"k_a": np.zeros(la.shape), "cov_a_bucket": np.zeros(la.shape),
                   "k_b": np.zeros(lb.shape), "cov_b_bucket": np.zeros(lb.shape)}
    for r in tiles:
        a0, a1, b0, b1 = r["tile"]
        tile = np.load(_p(job, r["gamma"]), mmap_mode="r")
        if la.ndim == 2:
            gamma[a0:a1, :, b0:b1, :] = tile
        else:
            gamma[a0:a1, b0:b1] = tile
        del tile
        ghost_a[a0:a1] += r["ghost_a"]
        ghost_b[b0:b1] += r["ghost_b"]
        # differential: every tile's frame sums are the whole ROIs' (take one);
        # otherwise each is its block's, summed over the blocks
        if b0 == 0:
            mean_a[a0:a1] = r["mean_a"]
            if not job.differential:
                sums_a += r["frame_sums_a"]
            for k in ("k_a", "cov_a_bucket") if job.differential else ():
                buckets[k][a0:a1] = r["buckets"][k]
        if a0 == 0:
            mean_b[b0:b1] = r["mean_b"]
            if not job.differential:
                sums_b += r["frame_sums_b"]
            for k in ("k_b", "cov_b_bucket") if job.differential else ():
                buckets[k][b0:b1] = r["buckets"][k]
        if job.differential and a0 == 0 and b0 == 0:
            sums_a[:], sums_b[:] = r["frame_sums_a"], r["frame_sums_b"]
            for k in ("mean_bucket_a", "mean_bucket_b", "cov_buckets"):
                buckets[k] = r["buckets"][k]
    return {"mean_a": mean_a, "mean_b": mean_b, "pseudo_ghost_a": ghost_a,
            "pseudo_ghost_b": ghost_b, "frame_sums_a": sums_a, "frame_sums_b": sums_b,
            "buckets": buckets}


def assemble_tiles(job: TileJob, tiles: Sequence[dict], stats: dict,
                   inputs: Sequence[dict] = ()) -> dict:
    """Write the dataset file from the finished tiles (atomically) and remove the scratch
    folder; returns a summary. The output's suffix picks the form, as for ``cpi-cl
    correlate``: ``.h5`` (Gamma chunked by :func:`~cpi_cl.files.chunked.gamma_chunks`, or
    contiguous with ``job.contiguous``) is written tile by tile; ``.npz`` holds Gamma in
    memory once. ``stats`` go into the file's diagnostics with the tasks' summed correlation
    seconds (``task_seconds``) and frames per chunk added; ``inputs``: the provenance records
    of the frame files (:mod:`cpi_cl.correlation.h5file`). A refused tile (:func:`refusal`)
    is answered as it came, and nothing is written."""
    from cpi_cl.correlation.correlator import CorrelationResult
    from cpi_cl.correlation.h5file import output_kind, write_h5_metadata, write_result
    from cpi_cl.files.chunked import gamma_chunks
    from cpi_cl.model.units import parse_unit

    refused = _refused(tiles)
    if refused is not None:
        return refused
    la, lb = job.layout_a, job.layout_b
    shape = (*la.shape, *lb.shape)
    out = _p(job, job.output)
    t = time.time()
    devices = sorted({str(r["device"]) for r in tiles})
    frames_per_chunk = [int(r["chunk_frames"]) for r in tiles if r.get("chunk_frames")]
    stats = {**stats,
             "task_seconds": round(sum(float(r.get("task_seconds") or 0.0) for r in tiles), 4),
             "chunk_frames": max(frames_per_chunk) if frames_per_chunk else job.chunk_frames}

    def result(gamma: np.ndarray, diagnostics: dict) -> CorrelationResult:
        return CorrelationResult(
            gamma=gamma, quantity=job.quantity, kappa=int(job.kappa), n_frames=job.n_frames,
            **diagnostics, layout_a=la.describe(), layout_b=lb.describe(),
            pitch_a=la.pitch, pitch_b=lb.pitch,
            offset_a=(float(job.offset_a[0]), float(job.offset_a[1])),
            offset_b=(float(job.offset_b[0]), float(job.offset_b[1])),
            compute_path=str(tiles[0]["compute_path"]),
            path_reason=str(tiles[0]["path_reason"]), device="; ".join(devices),
            inputs=[dict(e) for e in inputs], stats=stats,
            g2_undefined=sum(int(r["g2_undefined"]) for r in tiles),
            created=datetime.now(UTC).isoformat(timespec="seconds"),
            unit=parse_unit(job.unit), differential=bool(job.differential))

    if output_kind(out) == "npz":
        gamma = np.zeros(shape, dtype=np.float32)
        write_result(out, result(gamma, _place_tiles(job, tiles, gamma)),
                     overwrite=job.overwrite)
    else:
        import h5py

        with atomic_path(out, overwrite=job.overwrite) as tmp:
            with h5py.File(tmp, "w") as f:
                g = f.create_dataset("gamma", shape=shape, dtype=np.float32,
                                     chunks=None if job.contiguous else gamma_chunks(shape))
                diagnostics = _place_tiles(job, tiles, g)
                # Gamma is in the file already: the result only lends its ndim and shape
                write_h5_metadata(f, g, result(np.broadcast_to(np.float32(0), shape),
                                               diagnostics))
    shutil.rmtree(_p(job, job.scratch), ignore_errors=True)
    return {"output": str(out), "shape": list(shape), "tiles": len(tiles),
            "devices": devices, "seconds": round(time.time() - t, 4)}


def tile_bounds(n_a: int, n_b: int, rows_a: int, rows_b: int) -> list[tuple[int, int, int, int]]:
    """``(a0, a1, b0, b1)`` of every tile, D_A blocks outer."""
    ra, rb = max(1, int(rows_a)), max(1, int(rows_b))
    return [(a, min(n_a, a + ra), b, min(n_b, b + rb))
            for a in range(0, n_a, ra) for b in range(0, n_b, rb)]


class TileCorrelation:
    """A running distributed correlation (:func:`start_correlate_distributed`): ``parts`` (one
    future per tile x frame range), ``tiles`` (one per tile), ``final`` (the assembling task's
    summary; None until :meth:`result` submits it when the run was started with a
    ``provenance``), ``futures`` (all, root first); :meth:`result` waits, :meth:`cancel` stops
    it."""

    def __init__(self, client, job: TileJob, parts: list, tiles: list, final,
                 scratch: Path, *, figures: dict | None = None,
                 provenance: Callable[[], Sequence[dict]] | None = None,
                 assemble: Callable[[dict, Sequence[dict]], object] | None = None,
                 started: float | None = None) -> None:
        self.client, self.job, self.parts, self.tiles, self.final = client, job, parts, tiles, final
        self.scratch = scratch
        self.futures = [*([] if final is None else [final]), *reversed(tiles), *reversed(parts)]
        #: the per-range frame-sum tasks of a differential Gamma (empty otherwise)
        self.sums: list = []
        self.cancelled = False
        #: how the run was split (``stats["dask"]`` of the file)
        self.figures = dict(figures or {})
        self._provenance, self._assemble = provenance, assemble
        self.started = time.perf_counter() if started is None else started

    def cancel(self) -> None:
        """Release every task (root first, one call each, as SlabRefocus.cancel), remove the
        scratch folder."""
        self.cancelled = True
        for f in self.futures:
            if not f.done():
                self.client.cancel(f)
        shutil.rmtree(_p(self.job, str(self.scratch)), ignore_errors=True)

    def _submit_final(self, deadline: float | None) -> None:
        """Once every tile is finished: the run's figures (wall seconds from the submission
        to the last tile, measured here), the provenance, and the assembling task."""
        from distributed import wait

        from cpi_cl.correlation.streaming import run_stats

        left = None if deadline is None else max(0.0, deadline - time.monotonic())
        wait(self.tiles, timeout=left)
        for f in self.tiles:  # a refused range was raised already: tiles answer no other
            if f.status == "error":
                f.result()
        job = self.job
        wall = time.perf_counter() - self.started
        rates = run_stats(wall, 0.0, job.layout_a.n_pix * job.layout_b.n_pix, job.n_frames,
                          job.chunk_frames or 0, job.memory_budget or 0)
        stats = {**{k: rates[k] for k in ("seconds", "gflop", "gflops", "frames_per_s")},
                 "memory_budget": job.memory_budget, "dask": self.figures}
        inputs = list(self._provenance()) if self._provenance is not None else []
        assert self._assemble is not None
        self.final = self._assemble(stats, inputs)
        self.futures.insert(0, self.final)

    def result(self, timeout: float | None = None,
               progress: Callable[[int, int], None] | None = None) -> dict:
        """Wait for the output; ``progress(done, total)`` per finished (tile, frame range)
        task, in this thread. Any error (a task's, a timeout, one raised by ``progress`` or
        by the provenance) cancels the run and is raised."""
        from distributed import wait

        try:
            deadline = None if timeout is None else time.monotonic() + timeout
            pending, seen = list(self.parts), 0
            while pending:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise TimeoutError(f"{seen} of {len(self.parts)} correlation tasks done "
                                       f"after {timeout} s")
                try:
                    done, rest = wait(pending, timeout=left, return_when="FIRST_COMPLETED")
                except TimeoutError:
                    continue
                for f in done:
                    if f.status == "error":
                        f.result()
                    if f.status == "finished":
                        raise_refusal(f.result())
                    seen += 1
                    if progress is not None:
                        progress(seen, len(self.parts))
                pending = list(rest)
            if self.final is None:
                self._submit_final(deadline)
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            summary = self.final.result(timeout=left)
            raise_refusal(summary)
        except BaseException:
            self.cancel()
            raise
        summary["tasks"] = len(self.parts) + len(self.tiles) + len(self.sums) + 1
        return summary


def start_correlate_distributed(
    client,
    frames_a: str | os.PathLike,
    layout_a: DetectorLayout,
    layout_b: DetectorLayout,
    output: str | os.PathLike,
    *,
    frames_b: str | os.PathLike | None = None,
    tile_rows: tuple[int, int] | None = None,
    frames_per_task: int | None = None,
    n_frames: int | None = None,
    kappa: int = 1,
    quantity: str = "gamma",
    differential: bool = False,
    path: str = "auto",
    chunk_frames: int | None = None,
    memory_budget: int | None = None,
    offset_a=(0.0, 0.0),
    offset_b=(0.0, 0.0),
    unit: str | None = None,
    roots: Sequence[str | os.PathLike] = (),
    scratch: str | os.PathLike | None = None,
    overwrite: bool = False,
    retries: int = 2,
    resources: dict | None = None,
    frames_info: dict | None = None,
    raw: RawSpec | None = None,
    packed_width: int | None = None,
    contiguous: bool = False,
    provenance: Callable[[], Sequence[dict]] | None = None,
    record: dict | None = None,
) -> TileCorrelation:
    """Submit every task of :func:`correlate_distributed` and return at once (arguments as
    there; ``n_frames``: the frames to correlate, the first of the stack, when the caller
    knows them, else all, counted on a worker; ``frames_info``: a service frame-stack
    description, see :class:`TileJob`). With ``provenance`` the assembling task is submitted
    by :meth:`TileCorrelation.result` once every tile is finished."""
    from cpi_cl.correlation.result import check_differential
    from cpi_cl.distributed.tasks import chunk_ranges

    if kappa not in (0, 1):
        raise CPIError(f"kappa must be 0 or 1, got {kappa}")
    check_differential(differential, kappa)
    if layout_a.ndim != layout_b.ndim:
        raise CPIError("both detectors must be 1D or both image sensors")
    started = time.perf_counter()
    run = uuid.uuid4().hex[:12]
    out = Path(output)
    folder = Path(scratch) if scratch is not None else out.with_name(f".{out.name}.tiles-{run}")
    job = TileJob(str(frames_a), None if frames_b is None else str(frames_b), layout_a,
                  layout_b, str(folder), str(out), 0, int(kappa), quantity, path, chunk_frames,
                  memory_budget, tuple(offset_a), tuple(offset_b), unit,
                  tuple(str(r) for r in roots), bool(overwrite), frames_info,
                  differential=bool(differential), raw=raw, packed_width=packed_width,
                  contiguous=bool(contiguous))
    if _p(job, str(out)).exists() and not overwrite:
        raise FileExistsError(f"{out.name} exists (use --overwrite to replace it)")
    if n_frames is None:
        n_frames = client.submit(count_frames, job, key=f"cpi-corr-count-{run}",
                                 pure=False).result()
    n = int(n_frames)
    if n < 1:
        raise CPIError("no frames to correlate")
    if frames_per_task is not None and int(frames_per_task) < 1:
        raise CPIError(f"frames per task must be at least 1, got {frames_per_task}")
    job = replace(job, n_frames=n)
    _p(job, str(folder)).mkdir(parents=True, exist_ok=True)
    n_a, n_b = layout_a.shape[0], layout_b.shape[0]
    ra, rb = tile_rows if tile_rows is not None else (n_a, n_b)
    if int(ra) < 1 or int(rb) < 1:
        raise CPIError(f"tile rows must be at least 1, got {tile_rows}")
    tiles = tile_bounds(n_a, n_b, ra, rb)
    per = int(frames_per_task or max(1, math.ceil(n / 4)))
    ranges = chunk_ranges(n, per)
    submit = client.submit
    parts, finals = [], []
    sums: list = [None] * len(ranges)
    if differential and len(tiles) > 1:  # whole-ROI buckets read once per range, not per tile
        sums = [submit(frame_sums_range, job, f0, f1, retries=retries, pure=False,
                       resources=resources, key=f"cpi-corr-sums-{run}-{f0:09d}")
                for f0, f1 in ranges]
    for tile in tiles:
        futs = [submit(correlate_tile_range, job, tile, f0, f1, s, retries=retries, pure=False,
                       resources=resources, key=f"cpi-corr-{run}-{_tile_name(tile)}-{f0:09d}")
                for (f0, f1), s in zip(ranges, sums, strict=True)]
        parts.extend(futs)
        finals.append(submit(finish_tile, job, tile, futs, retries=retries, pure=False,
                             key=f"cpi-corr-tile-{run}-{_tile_name(tile)}"))
    n_sums = sum(s is not None for s in sums)
    figures = {**(record or {}), "frame_ranges": len(ranges), "frames_per_range": min(per, n),
               "tiles": len(tiles), "tile_rows": [int(ra), int(rb)],
               "tasks": len(parts) + len(finals) + n_sums + 1}

    def assemble(stats: dict, inputs: Sequence[dict]):
        return submit(assemble_tiles, job, finals, stats, list(inputs), retries=retries,
                      pure=False, key=f"cpi-corr-assemble-{run}")

    last = None if provenance is not None else assemble({"dask": figures}, [])
    run_ = TileCorrelation(client, job, parts, finals, last, folder, figures=figures,
                           provenance=provenance, assemble=assemble, started=started)
    run_.sums = [f for f in sums if f is not None]
    run_.futures.extend(reversed(run_.sums))
    return run_


def correlate_distributed(
    client,
    frames_a: str | os.PathLike,
    layout_a: DetectorLayout,
    layout_b: DetectorLayout,
    output: str | os.PathLike,
    *,
    timeout: float | None = None,
    progress: Callable[[int, int], None] | None = None,
    **options,
) -> dict:
    """Correlate one frame stack (or two) into the dataset file ``output`` (``.h5``, chunked
    unless ``contiguous``, or ``.npz``) across the workers of ``client``, tiles x frame ranges
    (module docstring); returns the assembling task's summary (``output``, ``shape``,
    ``tiles``, ``devices``) plus ``tasks``.

    ``options`` (:func:`start_correlate_distributed`): ``frames_b`` (None: two ROIs of one
    stack), ``tile_rows`` (binned rows of D_A and of D_B per tile; default whole detectors, one
    tile), ``frames_per_task`` (default: 4 ranges), ``n_frames`` (the first frames only),
    ``kappa``, ``quantity``, ``differential`` (``kappa=1``; module docstring), ``path``,
    ``chunk_frames``, ``memory_budget`` (bytes per worker process), pitches' ``offset_a``/
    ``offset_b`` and ``unit``, frame formats ``raw`` / ``packed_width`` (as
    :func:`~cpi_cl.correlation.sources.open_frames`), ``contiguous``, ``roots``, ``scratch``,
    ``overwrite``, ``retries``, ``resources``; ``provenance()`` (called on this side once
    every tile is finished) gives the frame files' records for the file's provenance;
    ``record``: entries added to the file's ``stats["dask"]`` (where it ran). The file's
    ``stats`` hold ``dask`` (frame ranges, frames per range, tiles, tile rows, tasks),
    ``task_seconds`` (the range tasks' correlation seconds, summed over workers) and, with
    ``provenance``, the wall ``seconds`` from the submission to the last tile with the rates
    (``frames_per_s``, ``gflops``). ``progress(done, total)`` per finished (tile, frame range)
    task (raise to cancel). Layouts as :func:`~cpi_cl.model.layout.resolve_layout` gives
    them."""
    run = start_correlate_distributed(client, frames_a, layout_a, layout_b, output, **options)
    return run.result(timeout=timeout, progress=progress)
