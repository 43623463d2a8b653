"""Out-of-core correlation: Gamma larger than the memory budget, computed tile by tile straight
into a chunked HDF5 dataset file.

A tile is a block of binned rows of D_A (``ya`` rows of ``gamma[ya, xa, yb, xb]``; ``xa``
columns of a 1D ``gamma[xa, xb]``) times a block of binned rows of D_B: each block is itself a
detector layout (a smaller ROI of the same sensor, same binning), so a tile is an ordinary
streaming :class:`~cpi_cl.correlation.correlator.Correlator` - same centred co-moments, exact
Chan et al. merging across chunks, same finalisation - whose per-frame sums (the diagnostics and
the buckets ``S_A``, ``S_B`` of a differential Gamma) are taken over the *whole* ROIs. One tile
is computed per pass over the frames and written into ``/gamma`` at its place (after the first
pass the per-frame sums are known, so a pass over a memory-mapped stack - ``.npy``, raw, stored
``.npz`` - reads only the tile's rows of D_A); the diagnostics
are assembled from the tiles (means and bucket images of a detector from the tiles of its first
block of the other detector, pseudo-ghost images summed over the other detector's blocks).

Tiles are as large as the budget allows: all of D_B's rows when one row of D_A times all of
D_B fits, and as many rows of D_A as then fit (rounded down to whole output chunks). So each
frame file is read ``passes = ceil(n_a / rows_a) * ceil(n_b / rows_b)`` times (``n_*`` binned
rows, ``rows_*`` per tile), which is ``ceil(Gamma bytes / tile bytes)`` up to the rounding to
whole rows: the fewest a budget-sized accumulator allows. The in-core path is a single tile.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from cpi_cl.correlation.correlator import (
    DEFAULT_MAX_CHUNK,
    MARGIN_BYTES,
    CorrelationResult,
    Correlator,
    _FileHasher,
    _inputs,
    _paired_sources,
    feed_frames,
    memory_needs,
)
from cpi_cl.correlation.opencl_path import DEFAULT_BAND_BYTES, OpenCLAccumulator, choose_path
from cpi_cl.correlation.sources import FrameSource
from cpi_cl.correlation.streaming import run_stats, runtime_factory
from cpi_cl.errors import CPIError, FramesError, ResourceLimitError
from cpi_cl.model.layout import DetectorLayout, Roi
from cpi_cl.model.units import parse_unit
from cpi_cl.system.atomic import atomic_path
from cpi_cl.system.memory import current_rss, default_budget

#: frames per chunk a tile must leave room for (fewer would make each pass slow)
MIN_TILE_FRAMES = 32
#: fraction of the free budget a tile plans to use
TILE_ROOM = 0.95
#: bytes a tile plan leaves free besides: the process grows over the passes (HDF5's buffers of
#: the written chunks, allocator arenas) and every tile checks the budget against its memory
#: then — 12 MB of growth were seen at 64x64 ROIs, so 4 MB made a later tile fail
TILE_SLACK = 24 << 20


def sub_layout(layout: DetectorLayout, r0: int, r1: int) -> DetectorLayout:
    """Binned rows ``[r0, r1)`` of ``layout`` (1D detectors: binned columns) as a layout of its
    own: the ROI narrowed to those sensor rows (columns), same binning and pitch."""
    r = layout.roi
    if not 0 <= r0 < r1 <= layout.shape[0]:
        raise CPIError(f"rows [{r0}, {r1}) outside the {layout.shape[0]} binned rows")
    if layout.ndim == 1:
        roi = Roi(r.x + r0 * layout.bx, 0, (r1 - r0) * layout.bx, 1)
    else:
        roi = Roi(r.x, r.y + r0 * layout.by, r.w, (r1 - r0) * layout.by)
    return replace(layout, roi=roi, requested_roi=None)


@dataclass(frozen=True)
class TilePlan:
    """Rows of D_A and D_B per tile (binned, along each image's first axis), the frames per
    chunk, and what that costs: ``passes`` over the frame files, ``tile_bytes`` (float32 Gamma
    of the largest tile)."""

    n_a: int
    n_b: int
    rows_a: int
    rows_b: int
    chunk_frames: int
    tile_bytes: int
    gamma_bytes: int

    @property
    def tiles_a(self) -> int:
        return -(-self.n_a // self.rows_a)

    @property
    def tiles_b(self) -> int:
        return -(-self.n_b // self.rows_b)

    @property
    def passes(self) -> int:
        """Reads of each frame file: one per tile."""
        return self.tiles_a * self.tiles_b

    def tiles(self):
        """``(a0, a1, b0, b1)`` of every tile, D_A's blocks outer."""
        for a0 in range(0, self.n_a, self.rows_a):
            for b0 in range(0, self.n_b, self.rows_b):
                yield a0, min(a0 + self.rows_a, self.n_a), b0, min(b0 + self.rows_b, self.n_b)

    def describe(self) -> dict:
        return {"tiles": [self.tiles_a, self.tiles_b], "tile_rows": [self.rows_a, self.rows_b],
                "frame_passes": self.passes, "tile_bytes": self.tile_bytes,
                "gamma_bytes": self.gamma_bytes, "chunk_frames": self.chunk_frames}


def plan_tiles(la: DetectorLayout, lb: DetectorLayout, dtype_a, dtype_b, *, path: str,
               runtime, memory_budget: int, n_frames: int, differential: bool = False,
               extra_frame_bytes: int = 0, chunk_frames: int | None = None,
               max_tile_bytes: int | None = None, chunk_rows: int = 1,
               band_bytes: int = DEFAULT_BAND_BYTES) -> TilePlan:
    """The largest tiles that fit ``memory_budget`` (bytes of the whole process, as for the
    in-core path) with room for ``chunk_frames`` (default: up to ``MIN_TILE_FRAMES``) frames
    per chunk; ``max_tile_bytes`` caps a tile's float32 Gamma; ``chunk_rows``: rows of D_A per
    output chunk (tiles are evened out and aligned to whole chunks when that costs no extra
    pass). ``path`` is ``"numpy"`` or
    ``"opencl"`` (with ``runtime``). ResourceLimitError when not even one row pair fits."""
    # some of the room is left free: the process grows a little between this plan and each
    # tile's own budget check (the output file, the input hasher, allocator arenas)
    room = int(TILE_ROOM * (int(memory_budget) - current_rss() - MARGIN_BYTES)) - TILE_SLACK
    frames = chunk_frames or min(n_frames, MIN_TILE_FRAMES)
    na, nb = la.shape[0], lb.shape[0]
    device_cap = None
    if path == "opencl" and runtime is not None and not runtime.is_cpu:
        device_cap = int(0.9 * int(runtime.device.global_mem_size))

    def slack(ra: int, rb: int) -> tuple[int, int]:
        lat, lbt = sub_layout(la, 0, ra), sub_layout(lb, 0, rb)
        fixed, per = memory_needs(lat, lbt, dtype_a, dtype_b, path, runtime, differential,
                                  band_bytes, extra_frame_bytes, (la, lb))
        left = (room - fixed) // max(1, per)
        if device_cap is not None:
            acc, fix_d, per_d = OpenCLAccumulator.device_bytes(
                lat, lbt, np.dtype(dtype_a).itemsize, np.dtype(dtype_b).itemsize)
            left = min(left, (device_cap - acc - fix_d) // max(1, per_d))
        return int(left), 4 * lat.n_pix * lbt.n_pix

    def fits(ra: int, rb: int) -> bool:
        left, tile = slack(ra, rb)
        return left >= frames and (max_tile_bytes is None or tile <= max_tile_bytes)

    def largest(n: int, ok) -> int:  # the largest r in [1, n] with ok(r), ok monotone
        if not ok(1):
            return 0
        lo, hi = 1, n
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if ok(mid):
                lo = mid
            else:
                hi = mid - 1
        return lo

    rb = nb if fits(1, nb) else largest(nb, lambda r: fits(1, r))
    if rb == 0:
        fixed, per = memory_needs(sub_layout(la, 0, 1), sub_layout(lb, 0, 1), dtype_a, dtype_b,
                                  path, runtime, differential, band_bytes, extra_frame_bytes,
                                  (la, lb))
        raise ResourceLimitError(
            f"even one row of D_A times one row of D_B needs {(fixed + frames * per) / 2**20:.0f}"
            f" MiB with {frames} frames per chunk, and the process already uses "
            f"{current_rss() / 2**20:.0f} MiB: more than the memory budget of "
            f"{memory_budget / 2**20:.0f} MiB (raise --memory-budget or bin more)")
    ra = largest(na, lambda r: fits(r, rb)) if rb == nb else 1
    # the same number of passes with even tiles, aligned to whole output chunks when that
    # costs no pass (a tile across chunk boundaries is still correct: HDF5 merges the chunk)
    passes_a = -(-na // ra)
    even = -(-na // passes_a)
    aligned = -(-even // chunk_rows) * chunk_rows if chunk_rows > 1 else even
    ra = aligned if aligned <= ra else even
    left, tile = slack(ra, rb)
    cf = chunk_frames or int(min(max(frames, left // 2), DEFAULT_MAX_CHUNK, n_frames))
    return TilePlan(na, nb, ra, rb, max(1, cf), tile, 4 * la.n_pix * lb.n_pix)


def fits_in_core(la: DetectorLayout, lb: DetectorLayout, dtype_a, dtype_b, *, path: str,
                 runtime, memory_budget: int, differential: bool = False,
                 extra_frame_bytes: int = 0) -> bool:
    """Whether the in-core :class:`Correlator` fits ``memory_budget`` with >= 1 frame per
    chunk (the condition under which it does not raise ResourceLimitError)."""
    try:
        plan = plan_tiles(la, lb, dtype_a, dtype_b, path=path, runtime=runtime,
                          memory_budget=memory_budget, n_frames=1, differential=differential,
                          extra_frame_bytes=extra_frame_bytes, chunk_frames=1)
    except ResourceLimitError:
        return False
    return plan.passes == 1


def correlate_tiled(
    source_a: FrameSource,
    source_b: FrameSource | None,
    layout_a: DetectorLayout,
    layout_b: DetectorLayout,
    output: str | Path,
    *,
    kappa: int = 1,
    quantity: str = "gamma",
    differential: bool = False,
    path: str = "auto",
    memory_budget: int | None = None,
    chunk_frames: int | None = None,
    max_frames: int | None = None,
    device: str | None = None,
    runtime=None,
    offset_a=(0.0, 0.0),
    offset_b=(0.0, 0.0),
    hash_inputs: bool = True,
    progress: Callable[[int, int], None] | None = None,
    unit: str | None = None,
    max_tile_bytes: int | None = None,
    overwrite: bool = False,
    setup=None,
) -> CorrelationResult:
    """Correlate as :func:`~cpi_cl.correlation.correlator.correlate_sources` does, tile by tile
    into the HDF5 dataset file ``output`` (written under a temporary name, renamed when
    complete; layout of :mod:`~cpi_cl.correlation.h5file`, Gamma chunked by
    :func:`~cpi_cl.files.chunked.gamma_chunks`). Returns the result with ``gamma`` a lazy
    :class:`~cpi_cl.files.chunked.ChunkedGamma` over the written file and ``stats["out_of_core"]``
    (:meth:`TilePlan.describe`). ``progress(done, total)`` counts frames over all passes;
    ``setup`` (a :class:`~cpi_cl.model.setups.RecordedSetup`) is recorded in the file."""
    import h5py

    from cpi_cl.correlation.h5file import output_kind, write_h5_metadata
    from cpi_cl.files.chunked import gamma_chunks, open_gamma

    if output_kind(output) != "h5":
        raise CPIError("out-of-core correlation writes an HDF5 dataset file (.h5): Gamma does "
                       "not fit in memory, and .npz is written from memory")
    unit = parse_unit(unit)
    same, sb, n, raw_bytes = _paired_sources(source_a, source_b, max_frames)
    if layout_a.ndim != layout_b.ndim:
        raise FramesError("both detectors must be 1D ([frame, x]) or both image sensors")
    budget = int(memory_budget) if memory_budget else default_budget()
    chosen, reason, calibration, rt = choose_path(path, layout_a.n_pix, layout_b.n_pix,
                                                  runtime_factory(runtime, device))
    tile_path = "opencl" if chosen == "opencl" else "numpy"
    shape = (*layout_a.shape, *layout_b.shape)
    chunks = gamma_chunks(shape)
    la, lb = layout_a, layout_b

    def make(a0: int, a1: int, b0: int, b1: int, plan: TilePlan, sums=None) -> Correlator:
        def tile(frames: int | None) -> Correlator:
            return Correlator(
                sub_layout(la, a0, a1), sub_layout(lb, b0, b1), source_a.dtype, sb.dtype,
                kappa=kappa, quantity=quantity, path=tile_path, memory_budget=budget,
                chunk_frames=frames, runtime=rt, extra_frame_bytes=2 * raw_bytes,
                differential=differential, bucket_layouts=None if sums else (la, lb),
                bucket_sums=sums)

        try:
            return tile(plan.chunk_frames)
        except ResourceLimitError:
            # the process grew since the plan (the output file, the allocator): a tile takes
            # the frames per chunk that fit now, unless the caller fixed them
            if chunk_frames is not None:
                raise
            return tile(None)

    if tile_path == "numpy":  # load the BLAS before the plan measures the process's memory
        from scipy.linalg import blas  # noqa: F401
    # the first tile's own budget check (on the process's memory now) is the authority: when
    # the process grew since the plan, plan again from what it uses now (nothing written yet)
    for attempt in range(4):
        plan = plan_tiles(la, lb, source_a.dtype, sb.dtype, path=tile_path, runtime=rt,
                          memory_budget=budget, n_frames=n, differential=differential,
                          extra_frame_bytes=2 * raw_bytes, chunk_frames=chunk_frames,
                          max_tile_bytes=max_tile_bytes, chunk_rows=chunks[0])
        try:
            first_corr: Correlator | None = make(*next(plan.tiles()), plan)
            break
        except ResourceLimitError:
            if attempt == 3 or chunk_frames is not None:
                raise
            max_tile_bytes = max(4, plan.tile_bytes // 2)
    files = [s.file for s in (source_a, sb) if s.file is not None]
    hasher = _FileHasher(files).start() if hash_inputs else None
    mean_a, mean_b = np.zeros(la.shape), np.zeros(lb.shape)
    ghost_a, ghost_b = np.zeros(la.shape), np.zeros(lb.shape)
    bucket_arrays = {"k_a": np.zeros(la.shape), "cov_a_bucket": np.zeros(la.shape),
                     "k_b": np.zeros(lb.shape), "cov_b_bucket": np.zeros(lb.shape)}
    first: CorrelationResult | None = None
    undefined, seconds, product_s = 0, 0.0, 0.0
    t_start = time.perf_counter()
    out = Path(output)
    ok = False
    try:
        with atomic_path(out, overwrite=overwrite) as tmp:
            with h5py.File(tmp, "w") as f:
                g = f.create_dataset("gamma", shape=shape, dtype=np.float32, chunks=chunks)
                for i, (a0, a1, b0, b1) in enumerate(plan.tiles()):
                    # after the first tile the whole ROIs' per-frame sums are known: later
                    # passes touch only their tile's rows (a mapped file reads only those)
                    corr = first_corr if i == 0 else make(
                        a0, a1, b0, b1, plan, (first.frame_sums_a, first.frame_sums_b))
                    first_corr = None

                    def tile_progress(done: int, _total: int, base=i * n) -> None:
                        if progress is not None:
                            progress(base + done, plan.passes * n)

                    try:
                        feed_frames(corr, source_a, None if same else sb, 0, n, tile_progress)
                        res = corr.result(copy=False)
                    finally:
                        corr.close()
                    # no reference to this tile's accumulator may outlive its writing: the next
                    # tile's budget check counts the process's memory when it starts
                    corr = None
                    if la.ndim == 2:
                        g[a0:a1, :, b0:b1, :] = res.gamma
                    else:
                        g[a0:a1, b0:b1] = res.gamma
                    ghost_a[a0:a1] += res.pseudo_ghost_a
                    ghost_b[b0:b1] += res.pseudo_ghost_b
                    if b0 == 0:
                        mean_a[a0:a1] = res.mean_a
                        for k in ("k_a", "cov_a_bucket"):
                            if res.buckets:
                                bucket_arrays[k][a0:a1] = res.buckets[k]
                    if a0 == 0:
                        mean_b[b0:b1] = res.mean_b
                        for k in ("k_b", "cov_b_bucket"):
                            if res.buckets:
                                bucket_arrays[k][b0:b1] = res.buckets[k]
                    undefined += res.g2_undefined
                    seconds += res.stats["seconds"]
                    product_s += res.stats["product_seconds"]
                    res.gamma = None  # the tile is written: keep only its diagnostics
                    if first is None:
                        first = res
                    del res
                assert first is not None
                wall = time.perf_counter() - t_start
                buckets = {}
                if differential:
                    buckets = {**bucket_arrays, **{k: first.buckets[k] for k in
                                                   ("mean_bucket_a", "mean_bucket_b",
                                                    "cov_buckets")}}
                stats = {**run_stats(wall, product_s, la.n_pix * lb.n_pix, n,
                                     plan.chunk_frames, budget),
                         "out_of_core": plan.describe()}
                digests = hasher.result() if hasher is not None else {}
                result = CorrelationResult(
                    gamma=np.broadcast_to(np.float32(0), shape),  # placeholder: ndim, shape
                    quantity=quantity, kappa=int(kappa), n_frames=n,
                    mean_a=mean_a, mean_b=mean_b, pseudo_ghost_a=ghost_a,
                    pseudo_ghost_b=ghost_b, frame_sums_a=first.frame_sums_a,
                    frame_sums_b=first.frame_sums_b, layout_a=la.describe(),
                    layout_b=lb.describe(), pitch_a=la.pitch, pitch_b=lb.pitch,
                    offset_a=(float(offset_a[0]), float(offset_a[1])),
                    offset_b=(float(offset_b[0]), float(offset_b[1])),
                    compute_path=tile_path if tile_path == "opencl" else "numpy-blas",
                    path_reason=reason,
                    device=first.device, calibration=calibration,
                    inputs=_inputs(source_a, sb, same, digests, n), stats=stats,
                    g2_undefined=undefined,
                    created=datetime.now(UTC).isoformat(timespec="seconds"),
                    differential=bool(differential), buckets=buckets, unit=unit,
                    setup=setup)
                write_h5_metadata(f, g, result)
        ok = True
    finally:
        if not ok and hasher is not None:
            hasher.stop()
    result.gamma = open_gamma(out, kind="hdf5")
    return result
