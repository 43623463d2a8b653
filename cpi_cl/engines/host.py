"""The host engine: the OpenCL engine's float32 refocus with NumPy/SciPy on the host's cores.

The same separable formulation as :mod:`cpi_cl.engines.opencl`, with the same per-plane, per-axis
sparse weights (:func:`cpi_cl.model.sampling.cached_axis_weights`)::

    image[y, x] = sum W_y[y; ya, yb] W_x[x; xa, xb] gamma[ya, xa, yb, xb]

Gamma's x pixel pairs are cut into column blocks of a few ``xa`` (:data:`BLOCK_COLUMNS` floats
wide). Each worker thread takes one block at a time: it copies the block of the current slab of
Gamma (axis 0) into ``X[(ya, yb), (xa, xb)]`` (the aperture cut applied in the same copy),
contracts the y pairs of every plane at once with one float32 CSR product ``H = W_y X`` (rows in
the OpenCL engine's :func:`~cpi_cl.engines.csr.execution_order`, so that rows reading the same
pixel pairs run one after the other), and adds that block's share of the x contraction of every
plane to its own images. Blocks share nothing, so the threads never wait for each other; SciPy's
sparse products and NumPy's copies release the GIL. Gamma is read once, in order, slab by slab
(one slab when it fits the memory budget).

The correction divides by the refocused characteristic function, as the OpenCL engine does:
separable row sums without an aperture; with one, the mask is refocused once per prepared
operator from the geometry alone (ranks of the aperture coordinate, as ``MASK_FROM_RANKS`` in
``kernels/refocus.cl``, in float64) and kept.
"""

from __future__ import annotations

import hashlib
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp

from cpi_cl.engines.budget import MemoryPlan, default_memory_budget
from cpi_cl.engines.csr import execution_order
from cpi_cl.engines.partial import Stage1Partial, slab_rows
from cpi_cl.engines.prepared import (
    UPLOAD_PIECE_BYTES,
    Geometry,
    SlabOperator,
    SlabReader,
    geometry_key,
    page_releaser,
    settled_digest,
    slab_bounds,
    touched_slabs,
)
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import PlaneLayout, aperture_coordinate_sq, aperture_mask, plan_layouts
from cpi_cl.model.sampling import AxisWeights, cached_axis_weights
from cpi_cl.system.pages import release_pages

try:  # the kernel behind ``csr @ dense``, called directly: it adds into a buffer we keep
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover - a SciPy without it: the public product
    _csr_matvecs = None

#: Floats of Gamma's (xa, xb) columns per block (whole ``xa`` rows). CLM case, 2 threads:
#: 190 -> 3.06 s, 380 -> 2.70 s, 760 -> 2.70 s; narrow blocks keep a block of X in L2/L3,
#: wide ones amortise the per-block stage 2
BLOCK_COLUMNS = 384


def _add_product(a: sp.csr_matrix, x: np.ndarray, out: np.ndarray) -> None:
    """``out += a @ x`` for a float32 CSR ``a`` and C-contiguous float32 ``x`` and ``out``
    (2D), without the product's temporary (a fresh, page-faulting allocation per call)."""
    if _csr_matvecs is None:  # pragma: no cover
        out += a @ x
        return
    _csr_matvecs(a.shape[0], a.shape[1], x.shape[1], a.indptr, a.indices, a.data,
                 x.reshape(-1), out.reshape(-1))


def _csr(ops: list[AxisWeights], n_b: int, n_cols: int, dtype=np.float32) -> sp.csr_matrix:
    """The operators of ``ops`` stacked (rows of each in turn), columns ``ia * n_b + ib``."""
    ptr = [np.zeros(1, np.int64)]
    off = 0
    for op in ops:
        ptr.append(op.row_ptr[1:] + off)
        off += op.nnz
    cols = (np.concatenate([op.ia * n_b + op.ib for op in ops]) if ops
            else np.zeros(0, np.int64))
    w = np.concatenate([op.weight for op in ops]) if ops else np.zeros(0)
    idx = np.int32 if max(n_cols, off) < 2**31 else np.int64
    m = sp.csr_matrix((w.astype(dtype), cols.astype(idx), np.concatenate(ptr).astype(idx)),
                      shape=(sum(op.n_rows for op in ops), n_cols))
    m.sort_indices()
    return m


def default_threads() -> int:
    """The cores this process may run on (its affinity mask), else ``os.cpu_count()``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class HostEngine:
    """Refocus with NumPy/SciPy float32 on ``threads`` host threads (default: the cores this
    process may use). ``memory_budget`` (bytes, default
    :func:`~cpi_cl.engines.budget.default_memory_budget`) decides in-core or slabs of Gamma
    along axis 0; ``slab_rows`` forces slabs of that many rows (tests, benchmarks);
    ``block_columns`` is the width of a stage-1 column block (:data:`BLOCK_COLUMNS`);
    ``choice`` is why this engine runs (``device_choice``, e.g. the reason ``auto`` fell back
    to it)."""

    name = "host"
    #: the OpenCL engine's streaming options that :class:`HostOperator`'s plan reads: Gamma is
    #: always read once, slab after slab, so no loop order is forced
    loop_order = None

    def __init__(self, *, memory_budget: int | None = None, threads: int | None = None,
                 choice: str = "", slab_rows: int | None = None,
                 block_columns: int = BLOCK_COLUMNS) -> None:
        self.memory_budget = None if memory_budget is None else int(memory_budget)
        self.threads = max(1, int(threads)) if threads else default_threads()
        self.choice = choice
        self.slab_rows = None if slab_rows is None else max(1, int(slab_rows))
        self.block_columns = max(1, int(block_columns))
        self._last: tuple[tuple, HostOperator] | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._pool: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()

    def device_description(self) -> str:
        n = self.threads
        return f"host CPU (NumPy/SciPy float32, {n} thread{'s' if n != 1 else ''})"

    def device_choice(self) -> str:
        """Why this engine (provenance ``device_choice``)."""
        return self.choice or "requested (--engine host)"

    def memory_budget_choice(self, memory_budget: int | None = None) -> tuple[int, str]:
        """``(bytes, why)`` of the budget a prepare would use."""
        if memory_budget is not None:
            return int(memory_budget), "given"
        if self.memory_budget is not None:
            return self.memory_budget, "given"
        return default_memory_budget()

    @property
    def last_memory_plan(self) -> MemoryPlan | None:
        """The memory plan of the operator prepared last (None before any)."""
        return None if self._last is None else self._last[1].memory

    def prepare(self, ds: Dataset, plan: RefocusPlan, layouts: list[PlaneLayout] | None = None,
                *, memory_budget: int | None = None) -> HostOperator:
        """The operator for this geometry (never reads Gamma); the last one is kept and handed
        back for an equal geometry (as :meth:`OpenCLEngine.prepare
        <cpi_cl.engines.opencl.OpenCLEngine.prepare>`), so a live loop builds it once."""
        if layouts is None:
            layouts = plan_layouts(ds, plan)
        geom = Geometry(ds)
        key = (*geometry_key(geom, plan, layouts),
               memory_budget if memory_budget is not None else self.memory_budget,
               self.slab_rows, self.block_columns)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        self._last = None
        budget, source = self.memory_budget_choice(memory_budget)
        op = HostOperator(self, geom, plan, layouts, budget, source)
        self._last = (key, op)
        return op

    def refocus(self, ds: Dataset, plan: RefocusPlan, layouts: list[PlaneLayout],
                progress: Callable[[int], None] | None = None) -> list[np.ndarray]:
        """Refocus every layout; float32 images (``[y, x]``, or ``[x]`` for a 2D Gamma);
        ``progress(k)`` after plane k."""
        return self.prepare(ds, plan, layouts).apply(ds.gamma, progress)

    def release(self) -> None:
        """Free the kept operator, buffers and threads."""
        self._last = None
        self._pool.clear()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def close(self) -> None:
        """:meth:`release`, by the name every engine has (the OpenCL engine's close)."""
        self.release()

    def scratch(self, role: str, n: int) -> np.ndarray:
        """A flat float32 buffer of at least ``n`` elements kept between calls: a repeat refocus
        skips the first-touch page faults of a fresh allocation (seconds per GB in a VM)."""
        with self._lock:
            buf = self._pool.get(role)
            if buf is None or buf.size < n:
                self._pool.pop(role, None)
                buf = self._pool[role] = np.empty(max(int(n), 1), np.float32)
        return buf[:n]

    def run_workers(self, fn: Callable[[int], None], n_workers: int) -> None:
        """``fn(worker)`` for ``worker`` in ``range(n_workers)`` on the engine's threads; the
        first exception is raised once all have returned."""
        if n_workers <= 1:
            fn(0)
            return
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.threads, thread_name_prefix="cpi-cl-host")
        futures = [self._executor.submit(fn, w) for w in range(n_workers)]
        errors = [f.exception() for f in futures]
        for exc in errors:
            if exc is not None:
                raise exc


class HostOperator(SlabOperator):
    """A host refocus built once from geometry (:meth:`HostEngine.prepare`), applied to any
    Gamma of its shape (:meth:`apply`), or slab by slab (:meth:`partial`, :meth:`finish`).
    :attr:`memory` is the memory plan; Gamma is always read once, in order."""

    def __init__(self, engine: HostEngine, geom: Geometry, plan: RefocusPlan,
                 layouts: list[PlaneLayout], budget: int, budget_source: str) -> None:
        self.engine, self.geom, self.plan = engine, geom, plan
        self.layouts = list(layouts)
        self.shape = geom.shape
        self.four_d = geom.four_d
        self._divisors: list[np.ndarray] | None = None
        self._cols: dict[tuple[int, int], sp.csr_matrix] = {}
        #: SHA-256 of the Gamma the last ``apply(..., sha256=True)`` read (every row, in order)
        self.last_sha256: str | None = None
        ap = plan.aperture
        self._ux = None if ap is None else aperture_coordinate_sq(geom, ap, "x")  # [xa, xb]
        self._vy = (None if ap is None or not geom.four_d
                    else aperture_coordinate_sq(geom, ap, "y"))  # [ya, yb]
        m = plan.interpolation
        ax = ("x", "y") if self.four_d else ("x",)
        self.w = {a: [cached_axis_weights(lay.gx if a == "x" else lay.gy, geom.axis_a(a),
                                          geom.axis_b(a), m) for lay in self.layouts]
                  for a in ax}
        if self.four_d:
            self._prepare_4d(budget, budget_source)
        else:
            self._prepare_2d(budget, budget_source)
        self.slabs = slab_bounds(self.shape[0], self.memory.slab_rows)
        touched = touched_slabs(self.w["y" if self.four_d else "x"], [list(range(len(
            self.layouts)))], self.memory.slab_rows, len(self.slabs))
        self.slab_used = touched(0)

    # -- prepare ---------------------------------------------------------------------------------
    def _prepare_4d(self, budget: int, source: str) -> None:
        eng = self.engine
        nya, nxa, nyb, nxb = self.shape
        wy, wx = self.w["y"], self.w["x"]
        bx = max(1, min(nxa, round(eng.block_columns / nxb)))
        self.blocks = [(x0, min(x0 + bx, nxa)) for x0 in range(0, nxa, bx)]
        self.block_cols = bx * nxb
        # stage 1: all planes' y rows in the visiting order; plane p's rows of H at rows_of[p]
        order = execution_order(wy)
        self.wy_csr = _csr(wy, nyb, nya * nyb)[order]
        inverse = np.empty(order.size, np.int64)
        inverse[order] = np.arange(order.size)
        row0 = np.cumsum([0] + [op.n_rows for op in wy])
        self.rows_of = [inverse[row0[p] : row0[p + 1]] for p in range(len(wy))]
        self.n_rows = int(order.size)
        # stage 2: per block, per plane, the x operator on that block's columns (xa - x0, xb)
        self.wx_blocks = []
        full = [_csr([op], nxb, nxa * nxb) for op in wx]
        for x0, x1 in self.blocks:
            self.wx_blocks.append([m[:, x0 * nxb : x1 * nxb].tocsr() for m in full])
        nnz_y, nnz_x = sum(op.nnz for op in wy), sum(op.nnz for op in wx)
        out = 8 * sum(int(np.prod(lay.shape)) for lay in self.layouts)
        workers = min(eng.threads, len(self.blocks))
        # operators (stage 1, stage 2 per block), images per worker and their sum, divisors;
        # per worker H of one block and a plane's transposed rows of it
        fixed = (8 * (nnz_y + self.n_rows) + 8 * (nnz_x + len(self.blocks) * sum(
            op.n_rows for op in wx)) + out * (workers + 2)
                 + workers * 4 * self.block_cols * (self.n_rows + max(
                     lay.gy.n_x for lay in self.layouts)))
        row_raw = 4 * nxa * nyb * nxb
        x_row = workers * 4 * nyb * self.block_cols  # each worker's block of X, per row
        # slabs: the one read and the next one read ahead; in core: Gamma read whole (a lazy
        # one; an ndarray is used in place) and a piece read ahead
        per_row = 2 * row_raw + x_row
        in_core_extra = nya * (row_raw + x_row) + min(nya, 8) * row_raw
        self.memory = self._plan_slabs(budget, source, fixed, per_row, 0, row_raw,
                                       in_core_extra, wy, [list(range(len(self.layouts)))])

    def _prepare_2d(self, budget: int, source: str) -> None:
        nxa, nxb = self.shape
        wx = self.w["x"]
        self.wx_csr = _csr(wx, nxb, nxa * nxb, np.float64)
        self.row0 = np.cumsum([0] + [op.n_rows for op in wx])
        nnz = sum(op.nnz for op in wx)
        row_raw = 4 * nxb
        fixed = 16 * (nnz + self.wx_csr.shape[0]) + 24 * int(self.row0[-1])
        self.memory = self._plan_slabs(budget, source, fixed, 4 * row_raw, 0, row_raw,
                                       3 * nxa * row_raw, wx, [list(range(len(self.layouts)))])

    def _wy_rows(self, a0: int, a1: int) -> sp.csr_matrix:
        """Stage 1's operator on a slab ``ya in [a0, a1)`` (its columns ``(ya - a0, yb)``)."""
        key = (a0, a1)
        m = self._cols.get(key)
        if m is None:
            nyb = self.shape[2]
            m = self.wy_csr if (a0, a1) == (0, self.shape[0]) else (
                self.wy_csr[:, a0 * nyb : a1 * nyb].tocsr())
            m.sort_indices()
            if len(self._cols) < len(self.slabs) + 1:  # planned slabs; partials' are not kept
                self._cols[key] = m
        return m

    # -- the contraction of one slab -------------------------------------------------------------
    def _add_slab_4d(self, raw: np.ndarray, a0: int, acc: list[list[np.ndarray]]) -> None:
        """Add the images of Gamma's rows ``a0 ... a0 + len(raw) - 1`` (``raw[ya, xa, yb, xb]``)
        to the workers' accumulators ``acc[worker][plane]`` (float32, ``[x, y]``)."""
        eng = self.engine
        n = raw.shape[0]
        _, _, nyb, nxb = self.shape
        wy = self._wy_rows(a0, a0 + n)
        hit = np.diff(wy.indptr) > 0
        planes = [p for p, rows in enumerate(self.rows_of) if rows.size and hit[rows].any()]
        if not planes:
            return
        ap = self.plan.aperture
        blocks = iter(range(len(self.blocks)))
        lock = threading.Lock()
        failed = threading.Event()
        x_buf = [eng.scratch(f"x{w}", n * nyb * self.block_cols) for w in range(len(acc))]
        h_buf = [eng.scratch(f"h{w}", self.n_rows * self.block_cols) for w in range(len(acc))]

        def work(w: int) -> None:
            try:
                while not failed.is_set():
                    with lock:
                        k = next(blocks, None)
                    if k is None:
                        return
                    x0, x1 = self.blocks[k]
                    cols = (x1 - x0) * nxb
                    x = x_buf[w][: n * nyb * cols].reshape(n, nyb, x1 - x0, nxb)
                    src = raw[:, x0:x1].transpose(0, 2, 1, 3)
                    if ap is None:
                        np.copyto(x, src)
                    else:  # the cut of eq. (15), as the OpenCL engine's pack (NaN * 0 = NaN)
                        keep = (self._vy[a0 : a0 + n, :, None, None]
                                <= (ap.radius**2 - self._ux)[None, None, x0:x1, :])
                        np.multiply(src, keep, out=x)
                    h = h_buf[w][: self.n_rows * cols].reshape(self.n_rows, cols)
                    h.fill(0.0)
                    _add_product(wy, x.reshape(n * nyb, cols), h)
                    for p in planes:
                        ht = np.ascontiguousarray(h[self.rows_of[p]].T)  # [(xa, xb), y]
                        _add_product(self.wx_blocks[k][p], ht, acc[w][p])
            except BaseException:
                failed.set()
                raise

        eng.run_workers(work, len(acc))

    def _new_acc(self) -> list[list[np.ndarray]]:
        workers = min(self.engine.threads, len(self.blocks))
        return [[np.zeros(lay.shape[::-1], np.float32) for lay in self.layouts]
                for _ in range(workers)]

    def _sum_acc(self, acc: list[list[np.ndarray]]) -> list[np.ndarray]:
        return [np.ascontiguousarray(sum(a[p].astype(np.float64) for a in acc).T)
                for p in range(len(self.layouts))]

    def _slab_2d(self, raw: np.ndarray, a0: int) -> list[np.ndarray]:
        """Float64 images of Gamma's rows ``a0 ...`` (``raw[xa, xb]``), the rest taken as 0."""
        nxb = self.shape[1]
        g = self._masked_2d(raw, a0).reshape(-1).astype(np.float64)
        m = self.wx_csr[:, a0 * nxb : (a0 + raw.shape[0]) * nxb]
        v = m @ g
        return [v[self.row0[p] : self.row0[p + 1]] for p in range(len(self.layouts))]

    # -- reading Gamma ---------------------------------------------------------------------------
    def _read(self, gamma, hasher) -> Iterator[tuple[int, np.ndarray]]:
        """``(a0, rows)`` of the slabs a pass computes, in order: views of an ndarray; a lazy
        Gamma read one slab ahead (whole into a kept buffer when in core). ``hasher`` (if any)
        is updated with every row of Gamma, in order."""
        if isinstance(gamma, np.ndarray):
            yield from self._read_array(gamma, hasher)
            return
        if self.memory.in_core:
            yield 0, self._read_whole(gamma, hasher)
            return
        order = [s for s in range(len(self.slabs)) if hasher is not None or self.slab_used[s]]
        release = page_releaser(gamma)
        reader = SlabReader(gamma, order, self.slabs, hasher)
        try:
            for s in order:
                raw = reader.get(s)
                if self.slab_used[s]:
                    yield self.slabs[s][0], raw
                release(raw)
                del raw
        finally:
            reader.close()

    def _read_array(self, gamma: np.ndarray, hasher) -> Iterator[tuple[int, np.ndarray]]:
        pool = ThreadPoolExecutor(1, thread_name_prefix="cpi-cl-hash") if hasher else None
        try:
            for s, (a0, a1) in enumerate(self.slabs):
                view = gamma[a0:a1]
                done = (pool.submit(hasher.update, np.ascontiguousarray(view, np.float32))
                        if pool is not None else None)
                if self.slab_used[s]:
                    yield a0, view
                if done is not None:
                    done.result()
                release_pages(view)
        finally:
            if pool is not None:
                pool.shutdown(wait=True)

    def _read_whole(self, gamma, hasher) -> np.ndarray:
        """A lazy Gamma into the engine's kept buffer, in pieces of whole stored chunks (one
        piece read ahead, hashed by the reader)."""
        n0 = self.shape[0]
        row = int(np.prod(self.shape[1:]))
        step = max(1, UPLOAD_PIECE_BYTES // (4 * row))
        c0 = self.geom.chunk0
        step = -(-step // c0) * c0 if c0 > 1 else step
        bounds = slab_bounds(n0, step)
        whole = self.engine.scratch("gamma", n0 * row).reshape(self.shape)
        release = page_releaser(gamma)
        reader = SlabReader(gamma, list(range(len(bounds))), bounds, hasher)
        try:
            for s, (a0, a1) in enumerate(bounds):
                piece = reader.get(s)
                whole[a0:a1] = piece
                release(piece)
        finally:
            reader.close()
        return whole

    # -- correction ------------------------------------------------------------------------------
    def divisors(self) -> list[np.ndarray] | None:
        """The correction's divisor per plane (None without correction): the refocused
        characteristic function of Gamma's support, from the geometry alone (computed once)."""
        if not self.plan.correction:
            return None
        if self._divisors is None:
            self._divisors = self._compute_divisors()
        return self._divisors

    def _compute_divisors(self) -> list[np.ndarray]:
        ap = self.plan.aperture
        wx = self.w["x"]
        if not self.four_d:
            if ap is None:
                return [op.row_sums() for op in wx]
            mask = aperture_mask(self.geom, ap).astype(np.float64)
            return [op.apply(mask) for op in wx]
        wy = self.w["y"]
        if ap is None:
            return [np.outer(oy.row_sums(), ox.row_sums()) for oy, ox in zip(wy, wx, strict=True)]
        # the mask is rank[ya, yb] < thr[xa, xb] (ranks among the distinct v^2): stage 1 of a
        # row is its cumulative weight over ranks, read at each column's threshold
        nxa, nxb = self.shape[1], self.shape[3]
        levels = np.unique(self._vy)
        rank = np.searchsorted(levels, self._vy)
        thr = np.searchsorted(levels, ap.radius**2 - self._ux, side="right").reshape(-1)
        out: list[np.ndarray | None] = [None] * len(wy)
        planes = iter(range(len(wy)))
        lock = threading.Lock()

        def work(_: int) -> None:
            while True:
                with lock:
                    p = next(planes, None)
                if p is None:
                    return
                oy, ox = wy[p], wx[p]
                by_rank = np.zeros((oy.n_rows, levels.size + 1))
                np.add.at(by_rank, (oy.rows(), 1 + rank[oy.ia, oy.ib]), oy.weight)
                cum = np.ascontiguousarray(np.cumsum(by_rank, axis=1).T)  # [rank, y]
                h_t = cum[thr]  # [(xa, xb), y]
                out[p] = (_csr([ox], nxb, nxa * nxb, np.float64) @ h_t).T

        self.engine.run_workers(work, min(self.engine.threads, len(wy)))
        return out

    # -- apply -----------------------------------------------------------------------------------
    def apply(self, gamma, progress: Callable[[int], None] | None = None, *,
              sha256: bool = False) -> list[np.ndarray]:
        """Refocus ``gamma`` (the prepared shape; an ndarray or a lazy array sliced along axis
        0): float32 images, ``[y, x]`` in 4D and ``[x]`` in 2D; ``progress(k)`` after plane k
        (an exception raised from it stops the run). ``sha256``: also hash Gamma's float32
        C-order bytes as they are read (:func:`cpi_cl.system.hashing.array_sha256`'s digest) into
        :attr:`last_sha256`."""
        self._check_gamma(gamma)
        self.last_sha256 = None
        known = getattr(gamma, "known_sha256", None) if sha256 else None
        known = known() if callable(known) else None
        hasher = hashlib.sha256() if sha256 and known is None else None
        self.divisors()
        if self.four_d:
            acc = self._new_acc()
            for a0, raw in self._read(gamma, hasher):
                self._add_slab_4d(raw, a0, acc)
            images = self._sum_acc(acc)
        else:
            images = [np.zeros(lay.shape) for lay in self.layouts]
            for a0, raw in self._read(gamma, hasher):
                for img, part in zip(images, self._slab_2d(raw, a0), strict=True):
                    img += part
        images = [np.asarray(img, np.float32) for img in self._correct(images)]
        self.last_sha256 = settled_digest(gamma, hasher, known)
        if progress is not None:
            for p in range(len(images)):
                progress(p + 1)
        return images

    def partial(self, gamma_slab: np.ndarray, start: int) -> Stage1Partial:
        """The uncorrected images of rows ``start ... start + len(gamma_slab) - 1`` of Gamma
        along axis 0 alone (float64): add the partials of disjoint slabs covering axis 0, then
        :meth:`finish`."""
        g = np.asarray(gamma_slab)
        a0, rows = int(start), slab_rows(self.shape, g.shape, start)
        if self.four_d:
            acc = self._new_acc()
            self._add_slab_4d(g, a0, acc)
            images = self._sum_acc(acc)
        else:
            images = self._slab_2d(g, a0)
        return Stage1Partial([np.asarray(img, np.float64) for img in images], rows)
