"""The OpenCL engine: float32 sparse contractions on any OpenCL 1.2 device.

Per plane and axis the host builds the sparse weights of ``cpi_cl.sampling`` in float64 (cheap:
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

from cpi_cl.dataset import Dataset, release_pages
from cpi_cl.errors import DeviceError, ResourceLimitError
from cpi_cl.opencl_runtime import Runtime, default_runtime
from cpi_cl.optics import RefocusPlan
from cpi_cl.planes import PlaneLayout, aperture_coordinate_sq, aperture_mask
from cpi_cl.sampling import AxisWeights, cached_axis_weights

KERNELS = "refocus.cl"
GATHER_ROWS = 8  # rows per stage-2 work-item, the kernel's default
INT32_MAX = 2**31 - 1


@dataclass
class Profile:
    """Seconds spent per phase of the last refocus (device times from OpenCL events)."""

    host_weights: float = 0.0
    upload: float = 0.0
    kernels: dict[str, float] = field(default_factory=dict)
    total: float = 0.0

    def add(self, name: str, event) -> None:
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
    idx = [index_of(op) for op in ops]
    return _Csr(
        np.concatenate(row_ptr).astype(np.int32),
        np.concatenate(idx).astype(np.int32) if idx else np.zeros(0, np.int32),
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
    """:func:`_host_operators`, kept on disk (:mod:`cpi_cl.diskcache`) when every operator
    carries its geometry key: a second process with the same geometry loads it. A loaded entry
    is used only if its every device index is in range and each order is a permutation."""
    from cpi_cl import diskcache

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
        if not (row_ptr.dtype == index.dtype == np.int32 and weight.dtype == np.float32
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

        from cpi_cl import diskcache, sampling

        _FINGERPRINT = diskcache.source_fingerprint(sys.modules[__name__], sampling)
    return _FINGERPRINT


class OpenCLEngine:
    """Refocus on an OpenCL device. ``h_budget_bytes`` bounds the stage-1 intermediate."""

    name = "opencl"

    def __init__(
        self,
        runtime: Runtime | None = None,
        *,
        h_budget_bytes: int = 256 << 20,
        local_rows: int | None = None,
        vectors: int | None = None,
        stage1: str | None = None,
    ) -> None:
        self.rt = runtime or default_runtime()
        self.h_budget_bytes = int(h_budget_bytes)
        self.local_rows = local_rows or (8 if self.rt.is_cpu else 32)
        self.vectors = vectors
        # CPU devices: explicit float16 blocks per work-item; GPUs: one column per work-item
        self.stage1 = stage1 or ("blocks" if self.rt.is_cpu else "lanes")
        if self.stage1 not in ("blocks", "lanes"):
            raise ValueError(f"stage1 must be 'blocks' or 'lanes', got {self.stage1!r}")
        self.profile = Profile()
        self._pool: dict[str, object] = {}
        self._prepared: tuple | None = None

    def device_description(self) -> str:
        return self.rt.describe()

    def device_choice(self) -> str:
        """Why this device (provenance ``device_choice``)."""
        return self.rt.choice

    # local sizes: wanted sizes per kernel, capped by what the compiled kernel allows on the
    # device (cpi_cl.opencl_runtime.Runtime.local_size)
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

    # ----------------------------------------------------------------------------------------
    def refocus(
        self,
        ds: Dataset,
        plan: RefocusPlan,
        layouts: list[PlaneLayout],
        progress: Callable[[int], None] | None = None,
    ) -> list[np.ndarray]:
        """Refocus every layout; returns float32 images. ``progress(k)`` after plane k."""
        import pyopencl as cl

        t0 = time.perf_counter()
        self.profile = Profile()
        try:
            if ds.four_d:
                images = self._refocus_4d(ds, plan, layouts, progress)
            else:
                images = self._refocus_2d(ds, plan, layouts, progress)
        except cl.MemoryError as exc:
            raise ResourceLimitError(f"the OpenCL device ran out of memory: {exc}") from exc
        except cl.Error as exc:
            raise DeviceError(f"OpenCL failure on {self.rt.describe()}: {exc}") from exc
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
            self._pool[role] = buf
        return buf

    def release(self) -> None:
        """Free the device buffers and operators kept between calls."""
        self._pool.clear()
        self._prepared = None

    def _buffer(self, host: np.ndarray | None = None, nbytes: int = 0):
        import pyopencl as cl

        mf = cl.mem_flags
        if host is not None:
            return cl.Buffer(self.rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)
        return cl.Buffer(self.rt.context, mf.READ_WRITE, size=max(int(nbytes), 4))

    def _check_alloc(self, nbytes: int, what: str) -> None:
        limit = int(self.rt.device.max_mem_alloc_size)
        if nbytes > limit:
            raise ResourceLimitError(
                f"{what} needs {nbytes / 2**20:.0f} MiB in one buffer; the device allows "
                f"{limit / 2**20:.0f} MiB ({self.rt.describe()})"
            )

    def _weights(self, ds: Dataset, layouts: list[PlaneLayout], axis: str, method: str):
        da, db = ds.axis_a(axis), ds.axis_b(axis)
        return [
            cached_axis_weights(lay.gx if axis == "x" else lay.gy, da, db, method)
            for lay in layouts
        ]

    def _gather_all(
        self, layouts, csr_x: _Csr, bufs_x, h_buf, h_rows, h_stride, out_buf, out_offsets, planes
    ) -> None:
        """Stage 2 for ``planes`` (indices), reading H rows starting at ``h_rows[p]``."""
        knl = self.rt.kernel(KERNELS, "gather_rows")
        for p in planes:
            lay = layouts[p]
            n_x = lay.gx.n_x
            n_y = 1 if lay.gy is None else lay.gy.n_x
            lx = self._gather_local(knl)
            gsize = (-(-n_x // lx) * lx, -(-n_y // GATHER_ROWS))
            ev = knl(
                self.rt.queue,
                gsize,
                (lx, 1),
                np.int32(n_x),
                np.int32(n_y),
                np.int32(csr_x.row0[p]),
                *bufs_x,
                h_buf,
                np.int32(h_rows[p]),
                np.int32(h_stride),
                out_buf,
                np.int32(out_offsets[p]),
            )
            self.profile.add("gather_rows", ev)

    def _read_images(self, out_buf, layouts, out_offsets, total) -> list[np.ndarray]:
        import pyopencl as cl

        host = np.empty(total, dtype=np.float32)
        cl.enqueue_copy(self.rt.queue, host, out_buf)
        return [
            host[o : o + int(np.prod(lay.shape))].reshape(lay.shape).copy()
            for lay, o in zip(layouts, out_offsets, strict=True)
        ]

    def _csr_buffers(self, csr: _Csr):
        return (self._buffer(csr.row_ptr), self._buffer(csr.index), self._buffer(csr.weight))

    @staticmethod
    def _offsets(layouts) -> tuple[list[int], int]:
        sizes = [int(np.prod(lay.shape)) for lay in layouts]
        offs = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        if offs[-1] > INT32_MAX:
            raise ResourceLimitError("stack output exceeds 2^31 pixels; refocus fewer planes")
        return [int(o) for o in offs[:-1]], int(offs[-1])

    # ----------------------------------------------------------------------------------------
    def _refocus_2d(self, ds, plan, layouts, progress):
        t = time.perf_counter()
        wx = self._weights(ds, layouts, "x", plan.interpolation)
        nxb = ds.gamma.shape[1]
        csr_x = _concat(wx, lambda op: op.ia * nxb + op.ib)
        self.profile.host_weights = time.perf_counter() - t
        g = ds.gamma
        mask = None
        if plan.aperture is not None:
            mask = aperture_mask(ds, plan.aperture)
            g = np.where(mask, g, np.float32(0))
        t = time.perf_counter()
        g_buf = self._buffer(np.ascontiguousarray(g, dtype=np.float32))
        bufs_x = self._csr_buffers(csr_x)
        out_offsets, total = self._offsets(layouts)
        out_buf = self._buffer(nbytes=4 * total)
        self.profile.upload = time.perf_counter() - t
        for p in range(len(layouts)):
            self._gather_all(layouts, csr_x, bufs_x, g_buf, [0] * len(layouts), 0, out_buf,
                             out_offsets, [p])
            if progress is not None:
                self.rt.queue.finish()
                progress(p + 1)  # a cancel raised here stops after this plane
        images = self._read_images(out_buf, layouts, out_offsets, total)
        self.profile.settle()
        if plan.correction:
            for k, op in enumerate(wx):
                div = op.row_sums() if mask is None else op.apply(mask.astype(np.float64))
                images[k] = (images[k] / np.maximum(div, 1.0)).astype(np.float32)
        return images

    # ----------------------------------------------------------------------------------------
    def _upload_gamma_4d(self, ds: Dataset, plan: RefocusPlan, pitch: int):
        """Gamma in a device buffer as ``[ya, xa, yb, pitch]``: xb rows zero-padded to ``pitch``,
        the aperture cut applied slab by slab (no full-size masked copy on the host)."""
        import pyopencl as cl

        g = ds.gamma
        nya, nxa, nyb, nxb = g.shape
        nbytes = 4 * nya * nxa * nyb * pitch
        self._check_alloc(nbytes, "gamma")
        buf = self._scratch("gamma", nbytes)
        # Filled through a write-invalidate map: zero-copy on CPU devices (no second host copy
        # of gamma), one staging copy on discrete GPUs.
        mapped, _ = cl.enqueue_map_buffer(
            self.rt.queue,
            buf,
            cl.map_flags.WRITE_INVALIDATE_REGION,
            0,
            (nya, nxa, nyb, pitch),
            np.float32,
            is_blocking=True,
        )
        try:
            mapped[..., nxb:] = 0.0
            if plan.aperture is not None:
                r2 = plan.aperture.radius**2
                ux = aperture_coordinate_sq(ds, plan.aperture, "x")  # [xa, xb]
                vy = aperture_coordinate_sq(ds, plan.aperture, "y")  # [ya, yb]
            # slab by slab, so that a file-mapped gamma keeps one slab resident
            for ya in range(nya):
                if plan.aperture is None:
                    mapped[ya, ..., :nxb] = g[ya]
                else:
                    keep = vy[ya][None, :, None] <= (r2 - ux)[:, None, :]
                    np.multiply(g[ya], keep, out=mapped[ya, ..., :nxb])
                release_pages(g[ya])
        finally:
            mapped.base.release()
        return buf

    def _mask_ranks(self, ds: Dataset, plan: RefocusPlan, pitch: int):
        """Ranks of the y aperture coordinates and per-(xa, xb) thresholds (exact disk test);
        thresholds are ``[xa, pitch]`` with 0 (nothing inside) in the padding."""
        r2 = plan.aperture.radius**2
        vy = aperture_coordinate_sq(ds, plan.aperture, "y")
        ux = aperture_coordinate_sq(ds, plan.aperture, "x")
        levels = np.unique(vy)
        rank = np.searchsorted(levels, vy).astype(np.int32)  # [ya, yb]
        thr = np.zeros((ux.shape[0], pitch), np.int32)
        thr[:, : ux.shape[1]] = np.searchsorted(levels, r2 - ux, side="right")
        return rank, thr.reshape(-1)

    def _refocus_4d(self, ds, plan, layouts, progress):
        g = ds.gamma
        nya, nxa, nyb, nxb = g.shape
        nv = self.vectors or (choose_vector_count(nxb) if self.stage1 == "blocks" else 1)
        pitch = -(-nxb // (16 * nv)) * 16 * nv
        stride_ya = nxa * nyb * pitch
        if nya * stride_ya > INT32_MAX:
            raise ResourceLimitError(f"gamma has {g.size} elements; at most 2^31 are supported")
        t = time.perf_counter()
        wy = self._weights(ds, layouts, "y", plan.interpolation)
        wx = self._weights(ds, layouts, "x", plan.interpolation)
        n_cols = nxa * pitch
        prep = self._prepare_operators(wy, wx, layouts, (nya, nxa, nyb, nxb), pitch)
        csr_y, csr_x, bufs_y, bufs_x, batches, orders = prep
        self.profile.host_weights = time.perf_counter() - t

        opts = (f"-DNV={nv}", *self.rt.alignment_options())
        t = time.perf_counter()
        g_buf = self._upload_gamma_4d(ds, plan, pitch)
        out_offsets, total = self._offsets(layouts)
        out_buf = self._scratch("out", 4 * total)
        self.profile.upload = time.perf_counter() - t

        max_rows = max(sum(layouts[p].gy.n_x for p in b) for b in batches)
        self._check_alloc(4 * max_rows * n_cols, "the stage-1 intermediate")
        h_buf = self._scratch("h", 4 * max_rows * n_cols)
        dummy = self._buffer(nbytes=4)

        mask_pass = plan.correction and plan.aperture is not None
        if mask_pass:
            rank, thr = self._mask_ranks(ds, plan, pitch)
            rank_of_entry = np.concatenate([rank[op.ia, op.ib] for op in wy]).astype(np.int32)
            rank_bufs = (bufs_y[0], self._buffer(rank_of_entry), bufs_y[2])
            thr_buf = self._buffer(thr)
            div_buf = self._scratch("divisor", 4 * total)
        lanes = self.stage1 == "lanes"
        name = "contract_pairs_lanes" if lanes else "contract_pairs"

        def stage1(options, y_bufs, data_buf, threshold_buf, batch, order) -> None:
            knl = self.rt.kernel(KERNELS, name, options)
            n_rows = sum(layouts[p].gy.n_x for p in batch)
            common = (np.int32(n_rows), np.int32(csr_y.row0[batch[0]]), np.int32(pitch),
                      np.int32(nyb * pitch))
            if lanes:
                ln = self._stage1_local(name, knl)
                ev = knl(self.rt.queue, (-(-n_cols // ln) * ln, n_rows), (ln, 1), *common,
                         np.int32(n_cols), order, *y_bufs, data_buf, threshold_buf, h_buf)
            else:
                lr = self._stage1_local(name, knl)
                gsize = (-(-n_rows // lr) * lr, nxa, pitch // (16 * nv))
                ev = knl(self.rt.queue, gsize, (lr, 1, 1), *common, order, *y_bufs, data_buf,
                         threshold_buf, h_buf)
            self.profile.add(name, ev)

        def stage2(batch, out, report: bool) -> None:
            rows = np.cumsum([0] + [layouts[p].gy.n_x for p in batch[:-1]]).tolist()
            h_rows = dict(zip(batch, rows, strict=True))
            for p in batch:
                self._gather_all(layouts, csr_x, bufs_x, h_buf, h_rows, n_cols, out,
                                 out_offsets, [p])
                if report and progress is not None:
                    # per plane, so that a cancel raised from progress stops within one plane
                    self.rt.queue.finish()
                    progress(p + 1)

        # Batches are consecutive planes. Each batch makes one pass over gamma for all its
        # planes (and, with the aperture correction, one over the mask); progress is reported
        # per plane after its last gather.
        for batch, order in zip(batches, orders, strict=True):
            stage1(opts, bufs_y, g_buf, dummy, batch, order)
            stage2(batch, out_buf, report=not mask_pass)
            if mask_pass:
                stage1(opts + ("-DMASK_FROM_RANKS",), rank_bufs, dummy, thr_buf, batch, order)
                stage2(batch, div_buf, report=True)
            self.rt.queue.finish()
        images = self._read_images(out_buf, layouts, out_offsets, total)
        if plan.correction:
            if mask_pass:
                divisors = self._read_images(div_buf, layouts, out_offsets, total)
            else:
                divisors = [np.outer(oy.row_sums(), ox.row_sums())
                            for oy, ox in zip(wy, wx, strict=True)]
            for k, div in enumerate(divisors):
                images[k] = (images[k] / np.maximum(div, 1.0)).astype(np.float32)
        self.profile.settle()
        return images

    def _prepare_operators(self, wy, wx, layouts, shape, pitch: int):
        """Device CSR operators, batches and stage-1 visiting orders for these planes; kept for
        the next call when the operators are the same (a repeated geometry: the operator cache
        hands back the same objects), so a live-imaging loop skips this host work."""
        nya, nxa, nyb, nxb = shape
        key = (tuple(map(id, wy)), tuple(map(id, wx)), shape, pitch, self.h_budget_bytes)
        if self._prepared is not None and self._prepared[0] == key:
            return self._prepared[2]
        batches = self._batches([lay.gy.n_x for lay in layouts], nxa * pitch)
        host = _host_operators_cached(wy, wx, shape, pitch, batches)
        csr_y, csr_x, order_arrays = host
        orders = [self._buffer(o) for o in order_arrays]
        prep = (csr_y, csr_x, self._csr_buffers(csr_y), self._csr_buffers(csr_x), batches, orders)
        # the operators are held too, so their ids cannot be reused while the key is alive
        self._prepared = (key, (wy, wx), prep)
        return prep

    def _batches(self, rows_per_plane: list[int], n_cols: int) -> list[list[int]]:
        """Group consecutive planes so that each batch's H fits ``h_budget_bytes``."""
        limit = max(1, self.h_budget_bytes // (4 * n_cols))
        batches, current, used = [], [], 0
        for p, r in enumerate(rows_per_plane):
            if current and used + r > limit:
                batches.append(current)
                current, used = [], 0
            current.append(p)
            used += r
        batches.append(current)
        return batches
