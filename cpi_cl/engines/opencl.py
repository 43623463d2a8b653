"""The OpenCL engine: float32 sparse contractions on any OpenCL 1.2 device.

Per plane and axis the host builds the sparse weights of ``cpi_cl.model.sampling`` in float64
(cheap:
about one entry per detector pixel pair) and uploads them once as float32 CSR. The device then
runs ``kernels/refocus.cl``: stage 1 contracts the y pixel pairs of gamma for every plane of a
batch in one pass over gamma, stage 2 contracts the x pairs. The aperture cut is applied to gamma
once, while it is uploaded; the correction of an unmasked dataset is separable and computed on
the host from the row sums, the aperture-mask correction runs on the device without storing the
mask (see ``MASK_FROM_RANKS`` in the kernel).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cpi_cl.engines.budget import MemoryPlan, default_memory_budget
from cpi_cl.engines.kernel_args import ContractPairsArgs, ContractPairsLanesArgs, GatherRowsArgs
from cpi_cl.engines.partial import Stage1Partial, slab_rows
from cpi_cl.errors import CPIError, DeviceError, ResourceLimitError
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.geometry import DetectorAxis
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import PlaneLayout, aperture_coordinate_sq, aperture_mask, plan_layouts
from cpi_cl.model.sampling import AxisWeights, cached_axis_weights, grid_key
from cpi_cl.opencl.runtime import Runtime, default_runtime
from cpi_cl.system.pages import release_pages

KERNELS = "refocus.cl"
GATHER_ROWS = 8  # rows per stage-2 work-item, the kernel's default
INT32_MAX = 2**31 - 1
#: Bytes of Gamma per piece of the in-core upload (small enough to be in cache for the hash)
UPLOAD_PIECE_BYTES = 8 << 20
#: Threads copying Gamma into the device layout when there is nothing to hash
UPLOAD_THREADS = 2
#: Hash the upload's pieces in a thread beside the copy (else after each piece's copy)
HASH_IN_THREAD = True
HUGE_PAGE_BYTES = 2 << 20


@dataclass
class Profile:
    """Seconds spent per phase of the last refocus. Device times per kernel (from OpenCL
    events) only when the engine was made with ``profile=True`` (its queue then profiles)."""

    host_weights: float = 0.0
    upload: float = 0.0
    kernels: dict[str, float] = field(default_factory=dict)
    total: float = 0.0
    enabled: bool = False

    def add(self, name: str, event) -> None:
        if not self.enabled:
            return
        self.kernels.setdefault(name, 0.0)
        self._pending = getattr(self, "_pending", [])
        self._pending.append((name, event))

    def settle(self) -> None:
        for name, ev in getattr(self, "_pending", []):
            self.kernels[name] += (ev.profile.end - ev.profile.start) * 1e-9
        self._pending = []


#: Relative stage-1 throughput per column by float16 vectors per work-item (PoCL, 2-core
#: Xeon, 64^4 and CLM runs): more vectors = more independent accumulators per loaded index.
VECTOR_EFFICIENCY = {1: 0.5, 2: 0.75, 3: 0.9, 4: 0.95, 6: 1.0, 8: 1.0}


def choose_vector_count(n_xb: int) -> int:
    """float16 vectors per stage-1 work-item: the least padded-columns / efficiency cost (at the
    CLM size 95 -> 6 vectors = one padded row of 96, measured 11 % faster than 3)."""
    def cost(nv: int) -> tuple[float, int]:
        return (-(-n_xb // (16 * nv)) * 16 * nv / VECTOR_EFFICIENCY[nv], -nv)

    return min(VECTOR_EFFICIENCY, key=cost)


def execution_order(ops: list[AxisWeights]) -> np.ndarray:
    """Order in which stage 1 visits the rows of a batch (int32 row indices).

    Rows of different planes whose lines cross the same (ya, yb) pixel pairs read the same gamma
    slabs; visiting them one after the other keeps those slabs in cache. Rows are sorted by the
    weighted centroid of their pairs, D_A index first (measured about 2x faster at the CLM size
    than plane-major order, see BENCHMARKS.md).
    """
    ia = np.concatenate([op.ia for op in ops])
    ib = np.concatenate([op.ib for op in ops])
    w = np.concatenate([op.weight for op in ops])
    rows = np.concatenate(
        [
            op.rows() + off
            for op, off in zip(ops, np.cumsum([0] + [op.n_rows for op in ops[:-1]]), strict=True)
        ]
    )
    n = sum(op.n_rows for op in ops)
    total = np.bincount(rows, weights=w, minlength=n)
    total[total == 0] = 1.0
    centre_a = np.bincount(rows, weights=w * ia, minlength=n) / total
    centre_b = np.bincount(rows, weights=w * ib, minlength=n) / total
    return np.lexsort((centre_b, np.round(centre_a))).astype(np.int32)


@dataclass(frozen=True)
class _Csr:
    row_ptr: np.ndarray  # int32, all planes concatenated
    index: np.ndarray  # int32 gamma offset (stage 1) or H column (stage 2)
    weight: np.ndarray  # float32
    row0: list[int]  # first row of each plane


def _concat(ops: list[AxisWeights], index_of: Callable[[AxisWeights], np.ndarray]) -> _Csr:
    row_ptr = [np.zeros(1, dtype=np.int64)]
    row0, offset, rows = [], 0, 0
    for op in ops:
        row0.append(rows)
        row_ptr.append(op.row_ptr[1:] + offset)
        offset += op.nnz
        rows += op.n_rows
    if offset > INT32_MAX:
        raise ResourceLimitError(f"{offset} sparse weights exceed the 32-bit index range")
    idx = np.concatenate([index_of(op) for op in ops]) if ops else np.zeros(0, np.int64)
    # int32 offsets where they fit (half the index bandwidth), int64 past 2^31 (issue 14)
    small = idx.size == 0 or int(idx.max()) <= INT32_MAX
    return _Csr(
        np.concatenate(row_ptr).astype(np.int32),
        idx.astype(np.int32 if small else np.int64),
        np.concatenate([op.weight for op in ops]).astype(np.float32),
        row0,
    )


def _host_operators(wy: list[AxisWeights], wx: list[AxisWeights], shape, pitch: int,
                    batches: list[list[int]]) -> tuple[_Csr, _Csr, list[np.ndarray]]:
    """The concatenated stage-1 (y) and stage-2 (x) CSR operators and each batch's stage-1
    visiting order (:func:`execution_order`)."""
    nya, nxa, nyb, nxb = shape
    csr_y = _concat(wy, lambda op: op.ia * (nxa * nyb * pitch) + op.ib * pitch)
    csr_x = _concat(wx, lambda op: op.ia * pitch + op.ib)
    return csr_y, csr_x, [execution_order([wy[p] for p in b]) for b in batches]


DISK_NAMESPACE = "opencl-operators"


def _host_operators_cached(wy, wx, shape, pitch: int, batches):
    """:func:`_host_operators`, kept on disk (:mod:`cpi_cl.system.diskcache`) when every operator
    carries its geometry key: a second process with the same geometry loads it. A loaded entry
    is used only if its every device index is in range and each order is a permutation."""
    from cpi_cl.system import diskcache

    if not _fingerprint() or not all(op.key for op in (*wy, *wx)):
        return _host_operators(wy, wx, shape, pitch, batches)
    digest = [diskcache.key_digest(op.key) for op in (*wy, *wx)]
    key = f"{_fingerprint()}\0{digest}\0{len(wy)}\0{tuple(shape)}\0{pitch}\0{batches}"
    z = diskcache.load(DISK_NAMESPACE, key)
    if z is not None:
        loaded = _checked_host_operators(z, wy, wx, shape, pitch, batches)
        if loaded is not None:
            return loaded
    csr_y, csr_x, orders = _host_operators(wy, wx, shape, pitch, batches)
    diskcache.store(DISK_NAMESPACE, key, {
        **{f"y_{k}": getattr(csr_y, k) for k in ("row_ptr", "index", "weight")},
        **{f"x_{k}": getattr(csr_x, k) for k in ("row_ptr", "index", "weight")},
        "orders": np.concatenate(orders)})
    return csr_y, csr_x, orders


def _checked_host_operators(z: dict, wy, wx, shape, pitch: int, batches):
    """The operators of a cache entry ``z``, or None if anything could make the device read
    outside its buffers (or is not the shape these planes need)."""
    nya, nxa, nyb, nxb = shape

    def csr(prefix, ops, valid_index) -> _Csr | None:
        names = [f"{prefix}_{k}" for k in ("row_ptr", "index", "weight")]
        if not all(n in z for n in names):
            return None
        row_ptr, index, weight = (z[n] for n in names)
        n_rows, nnz = sum(op.n_rows for op in ops), sum(op.nnz for op in ops)
        if not (row_ptr.dtype == np.int32 and index.dtype in (np.int32, np.int64)
                and weight.dtype == np.float32
                and row_ptr.shape == (n_rows + 1,) and index.shape == weight.shape == (nnz,)):
            return None
        if not (row_ptr[0] == 0 and row_ptr[-1] == nnz and np.all(np.diff(row_ptr) >= 0)
                and (nnz == 0 or bool(valid_index(index)))):
            return None
        row0 = np.cumsum([0] + [op.n_rows for op in ops[:-1]]).tolist()
        return _Csr(row_ptr, index, weight, row0)

    # bounds that keep every read in its buffer: a stage-1 index starts a (ya, yb) row whose
    # columns reach (nxa - 1) * nyb * pitch + pitch - 1 further; a stage-2 index is an H column
    y_last = nya * nxa * nyb * pitch - ((nxa - 1) * nyb + 1) * pitch

    def y_ok(i):
        return i.min() >= 0 and i.max() <= y_last

    def x_ok(i):
        return i.min() >= 0 and i.max() < nxa * pitch

    csr_y, csr_x = csr("y", wy, y_ok), csr("x", wx, x_ok)
    if csr_y is None or csr_x is None or "orders" not in z:
        return None
    flat = z["orders"]
    sizes = [sum(wy[p].n_rows for p in b) for b in batches]
    if flat.dtype != np.int32 or flat.shape != (sum(sizes),):
        return None
    orders = np.split(flat, np.cumsum(sizes)[:-1])
    if not all(o.size == 0 or (o.min() >= 0 and o.max() < o.size
                              and np.bincount(o, minlength=o.size).max() == 1) for o in orders):
        return None
    return csr_y, csr_x, orders


_FINGERPRINT: str | None = None


def _fingerprint() -> str:
    global _FINGERPRINT
    if _FINGERPRINT is None:
        import sys

        from cpi_cl.model import sampling
        from cpi_cl.system import diskcache

        _FINGERPRINT = diskcache.source_fingerprint(sys.modules[__name__], sampling)
    return _FINGERPRINT


def _size(nbytes: int) -> str:
    """``nbytes`` in KiB, MiB or GiB for messages."""
    for unit, shift in (("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if nbytes >= 1 << shift:
            return f"{nbytes / (1 << shift):.1f} {unit}"
    return f"{nbytes} bytes"


class _Geometry:
    """What an operator keeps of a dataset: its detector axes (never Gamma)."""

    def __init__(self, ds: Dataset) -> None:
        self.four_d = ds.four_d
        self.shape = tuple(int(n) for n in ds.gamma.shape)
        chunks = getattr(ds.gamma, "chunks", None)  # a lazy Gamma's stored chunks (C1)
        self.chunk0 = int(chunks[0]) if chunks else 1
        axes = ("x", "y") if ds.four_d else ("x",)
        self._a = {ax: ds.axis_a(ax) for ax in axes}
        self._b = {ax: ds.axis_b(ax) for ax in axes}

    def axis_a(self, axis: str) -> DetectorAxis:
        return self._a[axis]

    def axis_b(self, axis: str) -> DetectorAxis:
        return self._b[axis]

    def key(self) -> tuple:
        return (self.shape, tuple(sorted(self._a.items())), tuple(sorted(self._b.items())))


def slab_bounds(n0: int, slab_rows: int) -> list[tuple[int, int]]:
    """``[(a0, a1), ...]``: axis 0 cut into slabs of ``slab_rows`` rows (the last may be
    shorter)."""
    return [(a, min(a + slab_rows, n0)) for a in range(0, n0, max(1, slab_rows))]


def slab_csr(row_ptr: np.ndarray, index: np.ndarray, weight: np.ndarray, stride: int,
             a0: int, a1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part of a CSR operator over Gamma (offsets ``index = a * stride + rest`` with ``a``
    the axis-0 index) that reads rows ``a0 <= a < a1``, with offsets into that slab
    (``index - a0 * stride``, int64); same rows, so ``row_ptr`` keeps its length."""
    index = np.asarray(index, dtype=np.int64)
    a = index // stride
    keep = (a >= a0) & (a < a1)
    n_rows = row_ptr.size - 1
    rows = np.repeat(np.arange(n_rows), np.diff(row_ptr))
    counts = np.bincount(rows[keep], minlength=n_rows)
    ptr = np.zeros(n_rows + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    return ptr.astype(np.int32), index[keep] - a0 * stride, weight[keep]


def _releaser(gamma) -> Callable[[np.ndarray], None]:
    """How to let go of a read's pages once used: a mapped lazy Gamma's ``release``
    (:class:`cpi_cl.files.chunked.MappedGamma`), else :func:`cpi_cl.system.pages.release_pages` (a
    no-op
    unless the ndarray lies in a file map)."""
    release = getattr(gamma, "release", None)
    if callable(release):
        return release
    return lambda view: release_pages(view) if isinstance(view, np.ndarray) else None


def _index_array(index: np.ndarray, long: bool) -> np.ndarray:
    return np.ascontiguousarray(index, dtype=np.int64 if long else np.int32)


class OpenCLEngine:
    """Refocus on an OpenCL device.

    ``h_budget_bytes`` bounds the stage-1 intermediate of one batch of planes;
    ``memory_budget`` (bytes, default :func:`cpi_cl.engines.budget.default_memory_budget`)
    bounds everything the refocus allocates, and decides in-core or slabs; ``slab_rows`` forces
    slabs of that many rows of Gamma along axis 0 (tests, benchmarks); ``profile=True`` times
    every kernel with OpenCL events (its own profiling queue); ``index_base_offset`` is a test
    aid (see ``GAMMA_OFFSET`` in ``kernels/refocus.cl``); ``loop_order`` forces
    ``batch-outer`` or ``slab-outer`` when streaming (default: the one that reads Gamma the
    fewest times, :class:`~cpi_cl.engines.budget.MemoryPlan`); ``huge_pages=True`` asks for
    transparent huge pages under the large buffers on CPU devices (see
    :meth:`_advise_huge_pages`: faster stage 1, slower first fill)."""

    name = "opencl"

    def __init__(
        self,
        runtime: Runtime | None = None,
        *,
        h_budget_bytes: int = 256 << 20,
        local_rows: int | None = None,
        vectors: int | None = None,
        stage1: str | None = None,
        memory_budget: int | None = None,
        slab_rows: int | None = None,
        profile: bool = False,
        index_base_offset: int = 0,
        loop_order: str | None = None,
        huge_pages: bool = False,
    ) -> None:
        import pyopencl as cl

        self.rt = runtime or default_runtime()
        self.h_budget_bytes = int(h_budget_bytes)
        self.local_rows = local_rows or (8 if self.rt.is_cpu else 32)
        self.vectors = vectors
        # CPU devices: explicit float16 blocks per work-item; GPUs: one column per work-item
        self.stage1 = stage1 or ("blocks" if self.rt.is_cpu else "lanes")
        if self.stage1 not in ("blocks", "lanes"):
            raise ValueError(f"stage1 must be 'blocks' or 'lanes', got {self.stage1!r}")
        self.memory_budget = None if memory_budget is None else int(memory_budget)
        self.slab_rows = None if slab_rows is None else max(1, int(slab_rows))
        self.profiling = bool(profile)
        self.index_base_offset = int(index_base_offset)
        if loop_order not in (None, "batch-outer", "slab-outer"):
            raise ValueError(f"loop_order must be batch-outer or slab-outer, got {loop_order!r}")
        self.loop_order = loop_order
        self.huge_pages = bool(huge_pages)
        if self.index_base_offset % 64:
            raise ValueError("index_base_offset must be a multiple of 64 floats (alignment)")
        # profiling only when asked: the runtime's shared queue may profile, this one not
        props = cl.command_queue_properties.PROFILING_ENABLE if self.profiling else 0
        try:
            self.queue = cl.CommandQueue(self.rt.context, self.rt.device, properties=props)
        except cl.Error as exc:
            raise DeviceError(f"cannot open a queue on {self.rt.describe()}: {exc}") from exc
        self.profile = Profile(enabled=self.profiling)
        self._pool: dict[str, object] = {}
        self._last: tuple[tuple, OpenCLOperator] | None = None

    def device_description(self) -> str:
        return self.rt.describe()

    def device_choice(self) -> str:
        """Why this device (provenance ``device_choice``)."""
        return self.rt.choice

    # local sizes: wanted sizes per kernel, capped by what the compiled kernel allows on the
    # device (cpi_cl.opencl.runtime.Runtime.local_size)
    def _gather_local(self, knl) -> int:
        return self.rt.local_size("gather_rows", knl, 8 if self.rt.is_cpu else 64)

    def _stage1_local(self, name: str, knl) -> int:
        return self.rt.local_size(name, knl, 64 if name == "contract_pairs_lanes"
                                  else self.local_rows)

    def work_sizes(self) -> dict:
        """The local sizes this engine uses on its device, per kernel (built with the default
        options; ``cpi-cl devices --json``)."""
        name = "contract_pairs_lanes" if self.stage1 == "lanes" else "contract_pairs"
        self._stage1_local(name, self.rt.kernel(KERNELS, name, ("-DNV=1",) if self.stage1 ==
                                                "lanes" else ()))
        self._gather_local(self.rt.kernel(KERNELS, "gather_rows"))
        return {k: v for k, v in self.rt.work_sizes.items() if k in (name, "gather_rows")}

    def memory_budget_choice(self, memory_budget: int | None = None) -> tuple[int, str]:
        """``(bytes, why)`` of the budget a prepare would use."""
        if memory_budget is not None:
            return int(memory_budget), "given"
        if self.memory_budget is not None:
            return self.memory_budget, "given"
        return default_memory_budget(self.rt)

    @property
    def last_memory_plan(self) -> MemoryPlan | None:
        """The memory plan of the operator prepared last (None before any)."""
        return None if self._last is None else self._last[1].memory

    # ----------------------------------------------------------------------------------------
    def prepare(self, ds: Dataset, plan: RefocusPlan, layouts: list[PlaneLayout] | None = None,
                *, memory_budget: int | None = None) -> OpenCLOperator:
        """The operator for this geometry (never reads Gamma). The last one is kept and handed
        back for an equal geometry (a value key: shape, detector axes, every plane's grids,
        interpolation, aperture, correction, budget), so a live-imaging loop builds it once."""
        if layouts is None:
            layouts = plan_layouts(ds, plan)
        geom = _Geometry(ds)
        key = self._geometry_key(geom, plan, layouts, memory_budget)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        self._last = None  # free the old operator's buffers before building the next
        budget, source = self.memory_budget_choice(memory_budget)
        with _DeviceErrors(self.rt):
            op = OpenCLOperator(self, geom, plan, layouts, budget, source)
        self._last = (key, op)
        return op

    def _geometry_key(self, geom: _Geometry, plan: RefocusPlan, layouts, memory_budget) -> tuple:
        m = plan.interpolation
        lays = tuple(
            (grid_key(lay.gx, geom.axis_a("x"), geom.axis_b("x"), m),
             None if lay.gy is None else grid_key(lay.gy, geom.axis_a("y"), geom.axis_b("y"), m))
            for lay in layouts)
        return (geom.key(), m, plan.correction, repr(plan.aperture), lays,
                memory_budget if memory_budget is not None else self.memory_budget,
                self.h_budget_bytes, self.slab_rows, self.loop_order)

    def refocus(
        self,
        ds: Dataset,
        plan: RefocusPlan,
        layouts: list[PlaneLayout],
        progress: Callable[[int], None] | None = None,
    ) -> list[np.ndarray]:
        """Refocus every layout; returns float32 images. ``progress(k)`` after plane k."""
        t0 = time.perf_counter()
        self.profile = Profile(enabled=self.profiling)
        op = self.prepare(ds, plan, layouts)
        images = op.apply(ds.gamma, progress)
        self.profile.total = time.perf_counter() - t0
        return images

    # ----------------------------------------------------------------------------------------
    def _scratch(self, role: str, nbytes: int):
        """A device buffer for ``role`` kept between calls and grown on demand: a repeat refocus
        skips the allocation and the first-touch page faults (0.9 GB of gamma at the CLM size).
        :meth:`release` frees them."""
        buf = self._pool.get(role)
        if buf is None or buf.size < nbytes:
            self._pool.pop(role, None)
            buf = self._buffer(nbytes=nbytes)
            self._advise_huge_pages(buf, nbytes)
            self._pool[role] = buf
        return buf

    def _advise_huge_pages(self, buf, nbytes: int) -> None:
        """With ``huge_pages`` on a CPU device (its buffers are host memory): ask the kernel for
        transparent huge pages under a large new buffer before anything touches it
        (``MADV_HUGEPAGE``; THP is often in ``madvise`` mode), so stage 1's scattered reads of
        Gamma miss the TLB less. Opt-in: measured here (4 A/B pairs), stage 1 of the warm CLM
        engine 0.80, 0.99, 0.73, 0.98 s vs 1.07, 1.21, 1.05, 0.95 s (not conclusive), and the
        first fill of the buffer 1.4-2.7 s vs 0.55-1.0 s (the kernel compacts memory to find
        huge pages), so at most for a long-lived engine (service, live imaging). Best effort:
        nothing happens where it is not available."""
        import mmap

        if not (self.huge_pages and self.rt.is_cpu and nbytes >= 8 * HUGE_PAGE_BYTES
                and hasattr(mmap, "MADV_HUGEPAGE")):
            return
        import ctypes

        import pyopencl as cl

        try:
            mapped, _ = cl.enqueue_map_buffer(self.queue, buf,
                                              cl.map_flags.WRITE_INVALIDATE_REGION, 0,
                                              (int(nbytes),), np.uint8, is_blocking=True)
        except cl.Error:
            return
        try:
            addr = mapped.ctypes.data
            lo = -(-addr // HUGE_PAGE_BYTES) * HUGE_PAGE_BYTES
            hi = (addr + int(nbytes)) // HUGE_PAGE_BYTES * HUGE_PAGE_BYTES
            if hi > lo:
                libc = ctypes.CDLL(None, use_errno=True)
                libc.madvise(ctypes.c_void_p(lo), ctypes.c_size_t(hi - lo),
                             ctypes.c_int(mmap.MADV_HUGEPAGE))
        except (OSError, AttributeError):
            pass
        finally:
            mapped.base.release()

    def release(self) -> None:
        """Free the device buffers and operators kept between calls."""
        self._pool.clear()
        self._last = None

    def _buffer(self, host: np.ndarray | None = None, nbytes: int = 0):
        import pyopencl as cl

        mf = cl.mem_flags
        if host is not None:
            if host.nbytes == 0:
                host = np.zeros(1, host.dtype)
            return cl.Buffer(self.rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)
        return cl.Buffer(self.rt.context, mf.READ_WRITE, size=max(int(nbytes), 4))

    def _check_alloc(self, nbytes: int, what: str) -> None:
        limit = int(self.rt.device.max_mem_alloc_size)
        if nbytes > limit:
            raise ResourceLimitError(
                f"{what} needs {nbytes / 2**20:.0f} MiB in one buffer; the device allows "
                f"{limit / 2**20:.0f} MiB ({self.rt.describe()})"
            )

    def _batches(self, rows_per_plane: list[int], n_cols: int,
                 h_bytes: int | None = None) -> list[list[int]]:
        """Group consecutive planes so that each batch's H fits ``h_bytes`` (default
        ``h_budget_bytes``)."""
        budget = self.h_budget_bytes if h_bytes is None else int(h_bytes)
        limit = max(1, budget // (4 * n_cols))
        batches, current, used = [], [], 0
        for p, r in enumerate(rows_per_plane):
            if current and used + r > limit:
                batches.append(current)
                current, used = [], 0
            current.append(p)
            used += r
        batches.append(current)
        return batches


class _DeviceErrors:
    """OpenCL errors as the package's typed errors."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt

    def __enter__(self):
        return self

    def __exit__(self, et, exc, tb):
        import pyopencl as cl

        if exc is None or not isinstance(exc, cl.Error):
            return False
        if isinstance(exc, cl.MemoryError):
            raise ResourceLimitError(f"the OpenCL device ran out of memory: {exc}") from exc
        raise DeviceError(f"OpenCL failure on {self.rt.describe()}: {exc}") from exc


def settled_digest(gamma, hasher, known: str | None) -> str | None:
    """The SHA-256 of Gamma after an apply: the hash of what it read (``hasher``, handed to a
    lazy Gamma's ``record_sha256`` so its file need not be hashed again), else the digest
    already ``known`` (None when neither)."""
    if hasher is None:
        return known
    digest = hasher.hexdigest()
    record = getattr(gamma, "record_sha256", None)
    if callable(record):
        record(digest)
    return digest


class _Reader:
    """Reads slabs of Gamma in a thread, one ahead of the consumer: :meth:`get` hands back
    slab ``s`` (reading and dropping any listed before it, e.g. slabs no plane needs that are
    read only to be hashed) and starts reading the next one (``np.asarray(g[a0:a1])`` of a
    lazy Gamma; a copy of an ndarray's, so that a mapped file's pages are read here).
    ``hasher``: updated with every slab in the listed order."""

    def __init__(self, gamma, order: list[int], bounds: list[tuple[int, int]],
                 hasher=None) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.gamma, self.order, self.bounds, self.hasher = gamma, order, bounds, hasher
        self.k = 0
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cpi-cl-slab")
        self.future = self.pool.submit(self._read, order[0]) if order else None

    def _read(self, s: int) -> np.ndarray:
        g = self.gamma
        a0, a1 = self.bounds[s]
        if isinstance(g, np.ndarray):
            view = g[a0:a1]
            out = np.array(view, dtype=np.float32, order="C", copy=True)
            release_pages(view)
        else:
            out = np.ascontiguousarray(g[a0:a1], dtype=np.float32)
        if self.hasher is not None:  # slabs in order: the digest of all of Gamma's bytes
            self.hasher.update(out)
        return out

    def get(self, s: int) -> np.ndarray:
        while True:
            if self.future is None:
                raise RuntimeError(f"slab {s} was not listed for reading")
            raw, here = self.future.result(), self.order[self.k]
            self.k += 1
            self.future = (self.pool.submit(self._read, self.order[self.k])
                           if self.k < len(self.order) else None)
            if here == s:
                return raw
            _releaser(self.gamma)(raw)  # read only to be hashed: its pages go now

    def drain(self) -> None:
        """Read (and hash) the listed slabs not asked for yet."""
        while self.future is not None:
            self.get(self.order[-1])

    def close(self) -> None:
        if self.future is not None:
            self.future.cancel()
        self.pool.shutdown(wait=True)


class OpenCLOperator:
    """A refocus built once from geometry (:meth:`OpenCLEngine.prepare`), applied to any Gamma
    of its shape (:meth:`apply`), or slab by slab (:meth:`partial`, :meth:`finish`).

    Named device buffers (:attr:`buffers`): ``y_row_ptr``, ``y_index``, ``y_weight`` (stage 1,
    the whole of axis 0), ``x_row_ptr``, ``x_col``, ``x_weight`` (stage 2), ``order<b>`` (the
    visiting order of batch b), per slab ``y<s>_row_ptr``... when streaming, and the mask
    pass's ``rank`` and ``threshold``; Gamma, H and the stack live in the engine's pool
    (``gamma``, ``h``, ``out``, ``divisor``). :attr:`memory` is the memory plan."""

    def __init__(self, engine: OpenCLEngine, geom: _Geometry, plan: RefocusPlan,
                 layouts: list[PlaneLayout], budget: int, budget_source: str) -> None:
        self.engine, self.rt, self.geom, self.plan = engine, engine.rt, geom, plan
        self.layouts = list(layouts)
        self.shape = geom.shape
        self.four_d = geom.four_d
        self.mask_pass = plan.correction and plan.aperture is not None and geom.four_d
        self.buffers: dict[str, object] = {}
        self._divisors: list[np.ndarray] | None = None
        self._aperture_sq: tuple[np.ndarray, np.ndarray] | None = None
        #: SHA-256 of the Gamma the last ``apply(..., sha256=True)`` read, when it read every
        #: row once in order (else None)
        self.last_sha256: str | None = None
        sizes = [int(np.prod(lay.shape)) for lay in self.layouts]
        offs = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        if offs[-1] > INT32_MAX:
            raise ResourceLimitError("stack output exceeds 2^31 pixels; refocus fewer planes")
        self.out_offsets, self.total = [int(o) for o in offs[:-1]], int(offs[-1])
        t = time.perf_counter()
        if self.four_d:
            self._prepare_4d(budget, budget_source)
        else:
            self._prepare_2d(budget, budget_source)
        engine.profile.host_weights = time.perf_counter() - t

    # -- geometry ------------------------------------------------------------------------------
    def _weights(self, axis: str) -> list[AxisWeights]:
        da, db = self.geom.axis_a(axis), self.geom.axis_b(axis)
        m = self.plan.interpolation
        return [cached_axis_weights(lay.gx if axis == "x" else lay.gy, da, db, m)
                for lay in self.layouts]

    def _plan_slabs(self, budget: int, source: str, fixed: int, per_row: int, h_bytes: int,
                    row_raw: int, in_core_extra: int, ops: list[AxisWeights],
                    batches: list[list[int]]) -> MemoryPlan:
        """In-core when everything fits ``budget`` (and no slab size is forced), else the
        largest slabs that fit (whole stored chunks of a lazy Gamma when a chunk fits), and the
        loop order that reads Gamma the fewest times."""
        n0 = self.shape[0]
        gamma_bytes = n0 * row_raw
        forced = self.engine.slab_rows
        if (forced is None or forced >= n0) and fixed + in_core_extra <= budget:
            return MemoryPlan(budget, source, True, n0, n0, 1, len(batches), "batch-outer",
                              fixed, per_row, h_bytes, gamma_bytes, gamma_bytes,
                              fixed + in_core_extra)
        rows = forced if forced is not None else (budget - fixed) // per_row
        if rows < 1:
            raise ResourceLimitError(
                f"a memory budget of {_size(budget)} is too small for this refocus: it needs "
                f"{_size(fixed + per_row)} with slabs of one row of gamma ({_size(fixed)} for "
                "operators, H and the stack)")
        rows = min(int(rows), n0)
        c0 = self.geom.chunk0
        if forced is None and c0 > 1 and rows >= c0:
            rows -= rows % c0  # each stored chunk decoded once
        slabs = slab_bounds(n0, rows)
        touched = self._touched(ops, batches, rows, len(slabs))
        t = np.array([touched(b) for b in range(len(batches))]).reshape(len(batches), -1)
        nbytes = np.array([(a1 - a0) * row_raw for a0, a1 in slabs], np.int64)
        batch_outer = int((t * nbytes).sum())
        slab_outer = int((t.any(axis=0) * nbytes).sum())
        order = self.engine.loop_order or ("slab-outer" if slab_outer < batch_outer
                                           else "batch-outer")
        return MemoryPlan(budget, source, False, n0, rows, len(slabs), len(batches), order,
                          fixed, per_row, h_bytes, gamma_bytes,
                          slab_outer if order == "slab-outer" else batch_outer,
                          fixed + rows * per_row)

    def _touched(self, ops: list[AxisWeights], batches: list[list[int]], slab_rows: int,
                 n_slabs: int) -> Callable[[int], np.ndarray]:
        def touched(b: int) -> np.ndarray:
            hit = np.zeros(n_slabs, bool)
            for p in batches[b]:
                if ops[p].nnz:
                    hit[np.unique(ops[p].ia) // slab_rows] = True
            return hit
        return touched

    # -- 4D ------------------------------------------------------------------------------------
    def _prepare_4d(self, budget: int, source: str) -> None:
        eng = self.engine
        nya, nxa, nyb, nxb = self.shape
        self.nv = eng.vectors or (choose_vector_count(nxb) if eng.stage1 == "blocks" else 1)
        self.pitch = pitch = -(-nxb // (16 * self.nv)) * 16 * self.nv
        self.stride_ya = nxa * nyb * pitch
        self.n_cols = n_cols = nxa * pitch
        wy, wx = self._weights("y"), self._weights("x")
        self.wy, self.wx = wy, wx
        rows_per_plane = [lay.gy.n_x for lay in self.layouts]
        nnz_y, nnz_x = sum(op.nnz for op in wy), sum(op.nnz for op in wx)
        n_rows = sum(rows_per_plane)
        # bytes of the operators (device + the host copy while uploading) and of the stack
        # (device out [+ divisor], host copy and the images)
        ops_bytes = 2 * (4 * (n_rows + 1) + 12 * nnz_y + 4 * (sum(lay.gx.n_x for lay in
                                                                   self.layouts) + 1)
                         + 8 * nnz_x + 4 * n_rows)
        out_bytes = 4 * self.total * (3 + (1 if self.mask_pass else 0))
        row_dev = 4 * nxa * nyb * pitch
        row_raw = 4 * nxa * nyb * nxb
        # one slab on the device, the next one and the current one (raw) on the host; a device
        # with its own memory also stages the mapped slab on the host
        per_row = row_dev + 2 * row_raw + (0 if self.rt.is_cpu else row_dev)
        h_limit = eng.h_budget_bytes

        def fixed_for(h_lim: int):
            batches = eng._batches(rows_per_plane, n_cols, h_lim)
            h = 4 * n_cols * max(sum(rows_per_plane[p] for p in b) for b in batches)
            return batches, h, ops_bytes + out_bytes + h

        batches, h, fixed = fixed_for(h_limit)
        in_core_extra = nya * row_dev + min(nya, 8) * row_raw
        if fixed + in_core_extra > budget or eng.slab_rows is not None:
            # streaming: the batch size trades two device-memory streams. Each batch reads
            # every slab (B x Gamma); each slab rewrites the H rows it touches, about all of
            # them (S x H of all planes, read and written). Bigger batches mean fewer batches
            # but less room for slabs; and with several batches (slab-outer) stage 2 reads H
            # once per slab. Take the H cap with the least B * G + 3 * S * H_all (all planes
            # in one batch when that is least)
            room = budget - ops_bytes - out_bytes
            one_plane = 4 * n_cols * max(rows_per_plane)
            h_all = 4 * n_cols * n_rows
            best = None
            for cap in (h_limit, room // 2, int(room * 0.3), room // 6, one_plane):
                cand = fixed_for(max(one_plane, min(cap, h_limit)))
                rows = eng.slab_rows or (budget - cand[2]) // per_row
                if rows < 1:
                    continue
                n_slabs = -(-nya // min(rows, nya))
                cost = len(cand[0]) * nya * row_dev + (
                    2 if len(cand[0]) == 1 else 3) * n_slabs * h_all
                if best is None or cost < best[0]:
                    best = (cost, cand)
            if best is not None:
                batches, h, fixed = best[1]
        plan = self._plan_slabs(budget, source, fixed, per_row, h, row_raw, in_core_extra, wy,
                                batches)
        self.memory = plan
        self.batches = batches
        host = _host_operators_cached(wy, wx, (nya, nxa, nyb, nxb), pitch, batches)
        self.csr_y, self.csr_x, order_arrays = host
        self.batch_rows = [sum(rows_per_plane[p] for p in b) for b in batches]
        self.slabs = slab_bounds(nya, plan.slab_rows)
        off = eng.index_base_offset
        slab_elems = plan.slab_rows * self.stride_ya
        self.long_index = slab_elems + off > INT32_MAX
        b = self.buffers
        b["x_row_ptr"] = eng._buffer(self.csr_x.row_ptr)
        b["x_col"] = eng._buffer(self.csr_x.index.astype(np.int32))
        b["x_weight"] = eng._buffer(self.csr_x.weight)
        for k, o in enumerate(order_arrays):
            b[f"order{k}"] = eng._buffer(o)
        if plan.in_core:
            b["y_row_ptr"] = eng._buffer(self.csr_y.row_ptr)
            b["y_index"] = eng._buffer(_index_array(self.csr_y.index.astype(np.int64) + off,
                                                    self.long_index))
            b["y_weight"] = eng._buffer(self.csr_y.weight)
            self.slab_touch = [[0] for _ in batches]
        else:
            tbl = self._touched(wy, batches, plan.slab_rows, len(self.slabs))
            self.slab_touch = [list(np.flatnonzero(tbl(k))) for k in range(len(batches))]
            # per slab: its part of the y operator, and per batch the rows it touches (in the
            # batch's visiting order): stage 1 of a slab computes and writes only those rows
            self.sub_rows: dict[tuple[int, int], int] = {}
            for s in sorted({s for t in self.slab_touch for s in t}):
                a0, a1 = self.slabs[s]
                ptr, idx, w = slab_csr(self.csr_y.row_ptr, self.csr_y.index, self.csr_y.weight,
                                       self.stride_ya, a0, a1)
                b[f"y{s}_row_ptr"] = eng._buffer(ptr)
                b[f"y{s}_index"] = eng._buffer(_index_array(idx + off, self.long_index))
                b[f"y{s}_weight"] = eng._buffer(w)
                rows_hit = np.diff(ptr) > 0
                for k, batch in enumerate(batches):
                    if s in self.slab_touch[k]:
                        o = order_arrays[k]
                        sub = o[rows_hit[self.csr_y.row0[batch[0]] + o]]
                        b[f"order{k}_{s}"] = eng._buffer(np.ascontiguousarray(sub, np.int32))
                        self.sub_rows[(k, s)] = int(sub.size)
            # every row empty: stage 1 with it writes zeros (clears the rows it visits)
            b["zero_row_ptr"] = eng._buffer(np.zeros(self.csr_y.row_ptr.size, np.int32))
        self.stage1_name = "contract_pairs_lanes" if eng.stage1 == "lanes" else "contract_pairs"
        self.options = (f"-DNV={self.nv}", *self.rt.alignment_options())
        # work sizes asked from the compiled kernels
        self.stage1_local = eng._stage1_local(
            self.stage1_name, self.rt.kernel(KERNELS, self.stage1_name, self._opts()))
        self.gather_local = eng._gather_local(self.rt.kernel(KERNELS, "gather_rows"))

    def _opts(self, *, accumulate: bool = False, mask: bool = False) -> tuple[str, ...]:
        opts = self.options
        if mask:
            return (*opts, "-DMASK_FROM_RANKS")
        if self.long_index:
            opts = (*opts, "-DINDEX_T=long")
        if self.engine.index_base_offset:
            opts = (*opts, f"-DGAMMA_OFFSET={self.engine.index_base_offset}L")
        if accumulate:
            opts = (*opts, "-DACCUMULATE")
        return opts

    def _stage1(self, batch_index: int, y_bufs: tuple, data_buf, threshold_buf, h_buf,
                options: tuple[str, ...], slab: int | None = None) -> None:
        """Stage 1 of one batch: every row, or (``slab``) the rows slab ``slab`` touches."""
        eng, name = self.engine, self.stage1_name
        batch = self.batches[batch_index]
        knl = self.rt.kernel(KERNELS, name, options)
        if slab is None:
            n_rows, order = self.batch_rows[batch_index], self.buffers[f"order{batch_index}"]
        else:
            n_rows = self.sub_rows[(batch_index, slab)]
            order = self.buffers[f"order{batch_index}_{slab}"]
        if n_rows == 0:
            return
        row0 = self.csr_y.row0[batch[0]]
        row_ptr, base, weight = y_bufs
        if name == "contract_pairs_lanes":
            ln, n_cols = self.stage1_local, self.n_cols
            args = ContractPairsLanesArgs(n_rows, row0, self.pitch, self.shape[2] * self.pitch,
                                          n_cols, order, row_ptr, base, weight, data_buf,
                                          threshold_buf, h_buf)
            ev = knl(eng.queue, (-(-n_cols // ln) * ln, n_rows), (ln, 1), *args.positional())
        else:
            lr = self.stage1_local
            gsize = (-(-n_rows // lr) * lr, self.shape[1], self.pitch // (16 * self.nv))
            args = ContractPairsArgs(n_rows, row0, self.pitch, self.shape[2] * self.pitch,
                                     order, row_ptr, base, weight, data_buf, threshold_buf,
                                     h_buf)
            ev = knl(eng.queue, gsize, (lr, 1, 1), *args.positional())
        eng.profile.add(name, ev)

    def _gather(self, planes, h_buf, h_rows, h_stride: int, out_buf, *, col=None,
                accumulate: bool = False, options: tuple[str, ...] = (),
                progress: Callable[[int], None] | None = None) -> None:
        """Stage 2 for ``planes``, plane p reading H rows from ``h_rows[p]``."""
        eng = self.engine
        opts = (*options, "-DACCUMULATE") if accumulate else tuple(options)
        knl = self.rt.kernel(KERNELS, "gather_rows", opts)
        row_ptr, col_buf, weight = col or (self.buffers["x_row_ptr"], self.buffers["x_col"],
                                           self.buffers["x_weight"])
        lx = self.gather_local
        for p in planes:
            lay = self.layouts[p]
            n_x, n_y = lay.gx.n_x, 1 if lay.gy is None else lay.gy.n_x
            args = GatherRowsArgs(n_x, n_y, self.csr_x.row0[p], row_ptr, col_buf, weight, h_buf,
                                  h_rows[p], h_stride, out_buf, self.out_offsets[p])
            ev = knl(eng.queue, (-(-n_x // lx) * lx, -(-n_y // GATHER_ROWS)), (lx, 1),
                     *args.positional())
            eng.profile.add("gather_rows", ev)
            if progress is not None:
                # per plane, so that a cancel raised from progress stops within one plane
                eng.queue.finish()
                progress(p + 1)

    def _h_rows(self, batch: list[int]) -> dict[int, int]:
        rows = np.cumsum([0] + [self.layouts[p].gy.n_x for p in batch[:-1]]).tolist()
        return dict(zip(batch, rows, strict=True))

    def _fill(self, buf, nbytes: int) -> None:
        import pyopencl as cl

        cl.enqueue_fill_buffer(self.engine.queue, buf, np.float32(0), 0, int(nbytes))

    def _read_out(self, out_buf) -> list[np.ndarray]:
        import pyopencl as cl

        host = np.empty(self.total, dtype=np.float32)
        cl.enqueue_copy(self.engine.queue, host, out_buf)
        return [host[o : o + int(np.prod(lay.shape))].reshape(lay.shape).copy()
                for lay, o in zip(self.layouts, self.out_offsets, strict=True)]

    def _pack(self, mapped: np.ndarray, raw: np.ndarray, a0: int) -> None:
        """Rows ``a0...`` of Gamma (``raw``) into a mapped ``[rows, xa, yb, pitch]`` slab:
        xb padded with zeros, the aperture cut applied row by row."""
        nxb = self.shape[3]
        mapped[..., nxb:] = 0.0
        ap = self.plan.aperture
        if ap is None:
            mapped[..., :nxb] = raw
            return
        r2 = ap.radius**2
        self._pack_prepare()
        ux, vy = self._aperture_sq
        for i in range(raw.shape[0]):
            keep = vy[a0 + i][None, :, None] <= (r2 - ux)[:, None, :]
            np.multiply(raw[i], keep, out=mapped[i, ..., :nxb])

    def _pack_prepare(self) -> None:
        """What :meth:`_pack` needs of the geometry, computed once (before threads pack)."""
        ap = self.plan.aperture
        if ap is not None and self._aperture_sq is None:  # [xa, xb] and [ya, yb]
            self._aperture_sq = (aperture_coordinate_sq(self.geom, ap, "x"),
                                 aperture_coordinate_sq(self.geom, ap, "y"))

    def _map_slab(self, buf, rows: int):
        import pyopencl as cl

        _, nxa, nyb, _ = self.shape
        mapped, _ = cl.enqueue_map_buffer(self.engine.queue, buf,
                                          cl.map_flags.WRITE_INVALIDATE_REGION, 0,
                                          (rows, nxa, nyb, self.pitch), np.float32,
                                          is_blocking=True)
        return mapped

    def _upload_in_core(self, gamma, hasher=None):
        """All of Gamma into the device buffer ``gamma`` as ``[ya, xa, yb, pitch]``, through a
        write-invalidate map (zero-copy on CPU devices, one staging copy on GPUs), read in
        pieces of a few rows (one slab of a file-mapped or lazy Gamma resident at a time)."""
        eng = self.engine
        nya, nxa, nyb, nxb = self.shape
        nbytes = 4 * nya * self.stride_ya
        eng._check_alloc(nbytes, "gamma")
        buf = eng._scratch("gamma", nbytes)
        mapped = self._map_slab(buf, nya)
        release = _releaser(gamma)
        # pieces of ~8 MiB (still in cache for the hash after the pack); the hash runs in a
        # thread one piece behind (hashlib releases the GIL), a piece's pages are released once
        # both are done with it, at most a few pieces resident (issue 13)
        step = max(1, UPLOAD_PIECE_BYTES // (4 * nxa * nyb * nxb))
        from concurrent.futures import ThreadPoolExecutor

        pool = pending = None
        if hasher is None and UPLOAD_THREADS > 1 and nya > step:
            # nothing to hash (or its digest known): pieces copied by several threads (numpy
            # releases the GIL), each one's pages released after it
            self._pack_prepare()

            def one(a0: int) -> None:
                raw = gamma[a0 : min(a0 + step, nya)]
                self._pack(mapped[a0 : a0 + raw.shape[0]], raw, a0)
                release(raw)

            try:
                with ThreadPoolExecutor(UPLOAD_THREADS, thread_name_prefix="cpi-cl-pack") as ex:
                    for f in [ex.submit(one, a0) for a0 in range(0, nya, step)]:
                        f.result()
            finally:
                mapped.base.release()
            return buf
        if hasher is not None and HASH_IN_THREAD:
            from collections import deque

            pool, pending = ThreadPoolExecutor(1, thread_name_prefix="cpi-cl-hash"), deque()
        try:
            for a0 in range(0, nya, step):
                a1 = min(a0 + step, nya)
                raw = gamma[a0:a1]
                self._pack(mapped[a0:a1], raw, a0)
                if pool is None:
                    if hasher is not None:  # the piece is still in cache
                        hasher.update(np.ascontiguousarray(raw, dtype=np.float32))
                    release(raw)
                    continue
                raw = np.ascontiguousarray(raw, dtype=np.float32)
                pending.append((pool.submit(hasher.update, raw), raw))
                while len(pending) > 3:
                    done, piece = pending.popleft()
                    done.result()
                    release(piece)
            while pending:
                done, piece = pending.popleft()
                done.result()
                release(piece)
        finally:
            mapped.base.release()
            if pool is not None:
                pool.shutdown(wait=True)
        return buf

    # -- divisors (geometry only: computed once per operator) ----------------------------------
    def divisors(self) -> list[np.ndarray] | None:
        """The correction's divisor per plane (None without correction): from the axis row
        sums when there is no aperture, else the aperture mask refocused on the device (one
        pass, kept for the operator's life)."""
        if not self.plan.correction:
            return None
        if self._divisors is None:
            with _DeviceErrors(self.rt):
                self._divisors = self._compute_divisors()
        return self._divisors

    def _compute_divisors(self) -> list[np.ndarray]:
        if not self.four_d:
            if self.plan.aperture is None:
                return [op.row_sums() for op in self.wx]
            mask = aperture_mask(self.geom, self.plan.aperture).astype(np.float64)
            return [op.apply(mask) for op in self.wx]
        if not self.mask_pass:
            return [np.outer(oy.row_sums(), ox.row_sums())
                    for oy, ox in zip(self.wy, self.wx, strict=True)]
        eng = self.engine
        ap = self.plan.aperture
        r2 = ap.radius**2
        vy = aperture_coordinate_sq(self.geom, ap, "y")
        ux = aperture_coordinate_sq(self.geom, ap, "x")
        levels = np.unique(vy)
        rank = np.searchsorted(levels, vy).astype(np.int32)  # [ya, yb]
        thr = np.zeros((ux.shape[0], self.pitch), np.int32)
        thr[:, : ux.shape[1]] = np.searchsorted(levels, r2 - ux, side="right")
        rank_of_entry = np.concatenate([rank[op.ia, op.ib] for op in self.wy]).astype(np.int32)
        b = self.buffers
        row_ptr = b["y_row_ptr"] if "y_row_ptr" in b else eng._buffer(self.csr_y.row_ptr)
        weight = b["y_weight"] if "y_weight" in b else eng._buffer(self.csr_y.weight)
        bufs = (row_ptr, eng._buffer(rank_of_entry), weight)
        thr_buf = eng._buffer(thr.reshape(-1))
        h_buf = self._h_buffer()
        div_buf = eng._scratch("divisor", 4 * self.total)
        dummy = eng._buffer(nbytes=4)
        for k, batch in enumerate(self.batches):
            self._stage1(k, bufs, dummy, thr_buf, h_buf, self._opts(mask=True))
            self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, div_buf)
        eng.queue.finish()
        return self._read_out(div_buf)

    def _h_buffer(self):
        nbytes = 4 * max(self.batch_rows) * self.n_cols
        self.engine._check_alloc(nbytes, "the stage-1 intermediate")
        return self.engine._scratch("h", nbytes)

    def _correct(self, images: list[np.ndarray]) -> list[np.ndarray]:
        divs = self.divisors()
        if divs is None:
            return images
        return [(img / np.maximum(div, 1.0)).astype(np.float32)
                for img, div in zip(images, divs, strict=True)]

    # -- apply -----------------------------------------------------------------------------------
    def _check_gamma(self, gamma) -> None:
        shape = tuple(int(n) for n in getattr(gamma, "shape", ()))
        if shape != self.shape:
            raise CPIError(f"this operator was prepared for gamma of shape {self.shape}, "
                           f"got {shape}")

    def apply(self, gamma, progress: Callable[[int], None] | None = None, *,
              sha256: bool = False) -> list[np.ndarray]:
        """Refocus ``gamma`` (the prepared shape; an ndarray or a lazy array sliced along axis
        0); float32 images, ``progress(k)`` after plane k (an exception raised from it stops
        the run). ``sha256``: also hash Gamma's float32 C-order bytes while reading them (the
        digest of :func:`cpi_cl.system.hashing.array_sha256`), into :attr:`last_sha256`, when this
        pass reads every row once in order (else it is None): a lazy Gamma is then read once
        for both."""
        import hashlib

        self._check_gamma(gamma)
        self.last_sha256 = None
        # a digest remembered for this unchanged file (cpi_cl.files.chunked.MappedGamma): no hashing
        known = getattr(gamma, "known_sha256", None) if sha256 else None
        known = known() if callable(known) else None
        hasher = (hashlib.sha256() if sha256 and known is None and self._hashable_reads()
                  else None)
        with _DeviceErrors(self.rt):
            if not self.four_d:
                images = self._apply_2d(gamma, progress, hasher)
            elif self.memory.in_core:
                images = self._apply_4d_in_core(gamma, progress, hasher)
            else:
                images = self._apply_4d_slabs(gamma, progress, hasher)
        self.last_sha256 = settled_digest(gamma, hasher, known)
        return images

    def _read_sequence(self) -> list[int]:
        """The slabs one apply reads, in order (a slab used by consecutive steps read once)."""
        if self.memory.in_core:
            return [0]
        if self.memory.loop_order == "batch-outer":
            seq = [s for t in self.slab_touch for s in t]
        else:
            seq = sorted({s for t in self.slab_touch for s in t})
        return [s for i, s in enumerate(seq) if i == 0 or seq[i - 1] != s]

    def _hashable_reads(self) -> bool:
        """Whether one pass reads each slab at most once, in order: then hashing all of
        Gamma costs only the slabs no plane needs."""
        seq = self._read_sequence()
        return all(a < b for a, b in zip(seq, seq[1:], strict=False))

    def _reader(self, gamma, hasher) -> _Reader:
        order = list(range(len(self.slabs))) if hasher is not None else self._read_sequence()
        return _Reader(gamma, order, self.slabs, hasher)

    def _apply_4d_in_core(self, gamma, progress, hasher=None) -> list[np.ndarray]:
        eng = self.engine
        self.divisors()  # before the pass over gamma: the mask pass shares H
        t = time.perf_counter()
        g_buf = self._upload_in_core(gamma, hasher)
        out_buf = eng._scratch("out", 4 * self.total)
        eng.profile.upload = time.perf_counter() - t
        h_buf = self._h_buffer()
        dummy = eng._buffer(nbytes=4)
        bufs = (self.buffers["y_row_ptr"], self.buffers["y_index"], self.buffers["y_weight"])
        # Batches are consecutive planes. Each batch makes one pass over gamma for all its
        # planes; progress is reported per plane after its gather.
        for k, batch in enumerate(self.batches):
            self._stage1(k, bufs, g_buf, dummy, h_buf, self._opts())
            self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, out_buf,
                         progress=progress)
        eng.queue.finish()
        images = self._read_out(out_buf)
        eng.profile.settle()
        return self._correct(images)

    def _slab_bufs(self, s: int) -> tuple:
        b = self.buffers
        return (b[f"y{s}_row_ptr"], b[f"y{s}_index"], b[f"y{s}_weight"])

    def _apply_4d_slabs(self, gamma, progress, hasher=None) -> list[np.ndarray]:
        """Gamma streamed in slabs (see :class:`cpi_cl.engines.budget.MemoryPlan`):
        ``batch-outer``: per batch, every slab it touches adds its stage 1 into H, then stage
        2; ``slab-outer``: per slab, every batch's stage 1 and stage 2, added to the stack."""
        eng = self.engine
        self.divisors()
        h_buf = self._h_buffer()
        out_buf = eng._scratch("out", 4 * self.total)
        slab_bytes = 4 * self.memory.slab_rows * self.stride_ya
        eng._check_alloc(slab_bytes, "a slab of gamma")
        g_buf = eng._scratch("gamma", slab_bytes)
        dummy = eng._buffer(nbytes=4)
        h_bytes = 4 * max(self.batch_rows) * self.n_cols
        if self.memory.loop_order == "batch-outer":
            sequence = [(k, s) for k, t in enumerate(self.slab_touch) for s in t]
        else:
            sequence = [(k, s) for s in sorted({s for t in self.slab_touch for s in t})
                        for k, t in enumerate(self.slab_touch) if s in t]
        reader = self._reader(gamma, hasher)
        release = _releaser(gamma)
        t_read = 0.0
        try:
            batch_done = [not t for t in self.slab_touch]
            reported = 0
            if self.memory.loop_order == "slab-outer":
                self._fill(out_buf, 4 * self.total)
                self._fill(h_buf, h_bytes)
            current, last_of = None, {}
            for i, (k, _) in enumerate(sequence):
                last_of[k] = i
            for i, (k, s) in enumerate(sequence):
                if s != current:
                    t = time.perf_counter()
                    raw = reader.get(s)
                    t_read += time.perf_counter() - t
                    a0, a1 = self.slabs[s]
                    mapped = self._map_slab(g_buf, a1 - a0)  # waits for the previous kernels
                    try:
                        self._pack(mapped, raw, a0)
                    finally:
                        mapped.base.release()
                    release(raw)
                    del raw
                    current = s
                batch = self.batches[k]
                if self.memory.loop_order == "batch-outer":
                    if i == 0 or sequence[i - 1][0] != k:
                        self._fill(h_buf, h_bytes)
                    self._stage1(k, self._slab_bufs(s), g_buf, dummy, h_buf,
                                 self._opts(accumulate=True), slab=s)
                    if last_of[k] == i:
                        self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, out_buf)
                        batch_done[k] = True
                else:
                    # H is zero outside the rows this slab touches: write those, add the
                    # images, clear them again
                    y_bufs = self._slab_bufs(s)
                    self._stage1(k, y_bufs, g_buf, dummy, h_buf, self._opts(), slab=s)
                    self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, out_buf,
                                 accumulate=True)
                    self._stage1(k, (self.buffers["zero_row_ptr"], *y_bufs[1:]), g_buf, dummy,
                                 h_buf, self._opts(), slab=s)
                    if last_of[k] == i:
                        batch_done[k] = True
                reported = self._report(batch_done, reported, progress)
            # batches no slab touches (batch-outer): H zero, stage 2 gives zeros
            for k, t in enumerate(self.slab_touch):
                if not t and self.memory.loop_order == "batch-outer":
                    self._fill(h_buf, h_bytes)
                    self._gather(self.batches[k], h_buf, self._h_rows(self.batches[k]),
                                 self.n_cols, out_buf)
            reader.drain()
            self._report([True] * len(self.batches), reported, progress)
        finally:
            reader.close()
        eng.queue.finish()
        eng.profile.upload = t_read
        images = self._read_out(out_buf)
        eng.profile.settle()
        return self._correct(images)

    def _report(self, batch_done: list[bool], reported: int, progress) -> int:
        """Report planes of the finished leading batches (in order); returns planes reported."""
        if progress is None:
            return reported
        k = 0
        while k < len(self.batches) and batch_done[k]:
            k += 1
        upto = self.batches[k - 1][-1] + 1 if k else 0
        if upto > reported:
            self.engine.queue.finish()
            for p in range(reported, upto):
                progress(p + 1)
        return max(reported, upto)

    # -- 2D --------------------------------------------------------------------------------------
    def _prepare_2d(self, budget: int, source: str) -> None:
        eng = self.engine
        nxa, nxb = self.shape
        self.wx = wx = self._weights("x")
        self.wy = []
        self.csr_x = _concat(wx, lambda op: op.ia * nxb + op.ib)
        self.batches = [list(range(len(self.layouts)))]
        nnz = sum(op.nnz for op in wx)
        row_raw = 4 * nxb
        fixed = 2 * (4 * (self.total + len(self.layouts)) + 12 * nnz) + 3 * 4 * self.total
        per_row = 3 * row_raw
        self.memory = self._plan_slabs(budget, source, fixed, per_row, 0, row_raw,
                                       2 * nxa * row_raw, wx, self.batches)
        self.slabs = slab_bounds(nxa, self.memory.slab_rows)
        off = 0
        self.long_index = self.memory.slab_rows * nxb > INT32_MAX
        self.options = ()
        b = self.buffers
        b["x_row_ptr"] = eng._buffer(self.csr_x.row_ptr)
        b["x_weight"] = eng._buffer(self.csr_x.weight)
        if self.memory.in_core:
            b["x_col"] = eng._buffer(_index_array(self.csr_x.index, self.long_index))
            self.slab_touch = [[0]]
        else:
            tbl = self._touched(wx, self.batches, self.memory.slab_rows, len(self.slabs))
            self.slab_touch = [list(np.flatnonzero(tbl(0)))]
            for s in self.slab_touch[0]:
                a0, a1 = self.slabs[s]
                ptr, idx, w = slab_csr(self.csr_x.row_ptr, self.csr_x.index, self.csr_x.weight,
                                       nxb, a0, a1)
                b[f"x{s}_row_ptr"] = eng._buffer(ptr)
                b[f"x{s}_col"] = eng._buffer(_index_array(idx + off, self.long_index))
                b[f"x{s}_weight"] = eng._buffer(w)
        self.gather_local = eng._gather_local(self.rt.kernel(KERNELS, "gather_rows",
                                                             self._opts_2d()))

    def _opts_2d(self) -> tuple[str, ...]:
        return ("-DINDEX_T=long",) if self.long_index else ()

    def _masked_2d(self, raw: np.ndarray, a0: int) -> np.ndarray:
        ap = self.plan.aperture
        if ap is None:
            return np.ascontiguousarray(raw, dtype=np.float32)
        ux = aperture_coordinate_sq(self.geom, ap, "x")[a0 : a0 + raw.shape[0]]
        return np.where(ux <= ap.radius**2, raw, np.float32(0)).astype(np.float32)

    def _apply_2d(self, gamma, progress, hasher=None) -> list[np.ndarray]:
        eng = self.engine
        zeros = [0] * len(self.layouts)
        out_buf = eng._buffer(nbytes=4 * self.total)
        opts = self._opts_2d()
        if self.memory.in_core:
            t = time.perf_counter()
            whole = np.ascontiguousarray(gamma[0 : self.shape[0]], dtype=np.float32)
            if hasher is not None:
                hasher.update(whole)
            g_buf = eng._buffer(self._masked_2d(whole, 0))
            eng.profile.upload = time.perf_counter() - t
            self._gather(range(len(self.layouts)), g_buf, zeros, 0, out_buf, options=opts,
                         progress=progress)
        else:
            self._fill(out_buf, 4 * self.total)
            reads = self.slab_touch[0]
            reader = self._reader(gamma, hasher)
            try:
                for s in reads:
                    a0, _ = self.slabs[s]
                    g_buf = eng._buffer(self._masked_2d(reader.get(s), a0))
                    b = self.buffers
                    self._gather(range(len(self.layouts)), g_buf, zeros, 0, out_buf,
                                 col=(b[f"x{s}_row_ptr"], b[f"x{s}_col"], b[f"x{s}_weight"]),
                                 accumulate=True, options=opts)
                reader.drain()
            finally:
                reader.close()
            self._report([True], 0, progress)
        eng.queue.finish()
        images = self._read_out(out_buf)
        eng.profile.settle()
        return self._correct(images)

    # -- partials ----------------------------------------------------------------------------------
    def partial(self, gamma_slab: np.ndarray, start: int) -> Stage1Partial:
        """The uncorrected images of rows ``start ... start + len(gamma_slab) - 1`` of Gamma
        along axis 0 alone (float64): add the partials of disjoint slabs covering axis 0, then
        :meth:`finish`."""
        g = np.ascontiguousarray(gamma_slab, dtype=np.float32)
        a0, rows = int(start), slab_rows(self.shape, g.shape, start)
        with _DeviceErrors(self.rt):
            images = self._partial_4d(g, a0) if self.four_d else self._partial_2d(g, a0)
        return Stage1Partial([img.astype(np.float64) for img in images], rows)

    def _partial_4d(self, g: np.ndarray, a0: int) -> list[np.ndarray]:
        eng = self.engine
        n = g.shape[0]
        off = eng.index_base_offset
        ptr, idx, w = slab_csr(self.csr_y.row_ptr, self.csr_y.index, self.csr_y.weight,
                               self.stride_ya, a0, a0 + n)
        long_index = n * self.stride_ya + off > INT32_MAX
        saved, self.long_index = self.long_index, long_index
        try:
            bufs = (eng._buffer(ptr), eng._buffer(_index_array(idx + off, long_index)),
                    eng._buffer(w))
            nbytes = 4 * n * self.stride_ya
            eng._check_alloc(nbytes, "a slab of gamma")
            g_buf = eng._scratch("gamma", nbytes)
            mapped = self._map_slab(g_buf, n)
            try:
                self._pack(mapped, g, a0)
            finally:
                mapped.base.release()
            h_buf = self._h_buffer()
            out_buf = eng._scratch("out", 4 * self.total)
            dummy = eng._buffer(nbytes=4)
            for k, batch in enumerate(self.batches):
                self._stage1(k, bufs, g_buf, dummy, h_buf, self._opts())
                self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, out_buf)
            eng.queue.finish()
        finally:
            self.long_index = saved
        return self._read_out(out_buf)

    def _partial_2d(self, g: np.ndarray, a0: int) -> list[np.ndarray]:
        eng = self.engine
        n, nxb = g.shape
        ptr, idx, w = slab_csr(self.csr_x.row_ptr, self.csr_x.index, self.csr_x.weight, nxb,
                               a0, a0 + n)
        long_index = n * nxb > INT32_MAX
        opts = ("-DINDEX_T=long",) if long_index else ()
        col = (eng._buffer(ptr), eng._buffer(_index_array(idx, long_index)), eng._buffer(w))
        out_buf = eng._buffer(nbytes=4 * self.total)
        g_buf = eng._buffer(self._masked_2d(g, a0))
        self._gather(range(len(self.layouts)), g_buf, [0] * len(self.layouts), 0, out_buf,
                     col=col, options=opts)
        eng.queue.finish()
        return self._read_out(out_buf)

    def finish(self, partial: Stage1Partial) -> list[np.ndarray]:
        """Float32 images from the sum of the partials of every row of Gamma (the correction
        applied here)."""
        if partial.rows.shape != (self.shape[0],) or len(partial.images) != len(self.layouts):
            raise CPIError("this partial belongs to another refocus operator")
        partial.check_complete()
        images = [np.asarray(img, dtype=np.float32) for img in partial.images]
        return self._correct(images)
