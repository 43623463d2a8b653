"""The refocus's sparse operators as the OpenCL kernels read them, built on the host.

Per plane and axis :mod:`cpi_cl.model.sampling` gives float64 weights (:class:`AxisWeights`);
here they become float32 CSR matrices of every plane of a batch, concatenated (:class:`Csr`):
stage 1 (the y pixel pairs) indexes Gamma in the device layout ``[ya, xa, yb, pitch]`` (float
offsets, int32 where they fit, int64 past 2^31), stage 2 (the x pairs) indexes columns of the
intermediate H. :func:`execution_order` is the order stage 1 visits a batch's rows,
:func:`slab_csr` the part of an operator that reads one slab of Gamma along axis 0. The
operators are kept on disk (:func:`cached_host_operators`), checked against the buffers they
will index before any is used.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cpi_cl.errors import ResourceLimitError
from cpi_cl.model.sampling import AxisWeights

INT32_MAX = 2**31 - 1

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
class Csr:
    """Float32 CSR rows of every plane of a batch, concatenated."""

    row_ptr: np.ndarray  # int32, all planes concatenated
    index: np.ndarray  # int32 gamma offset (stage 1) or H column (stage 2)
    weight: np.ndarray  # float32
    row0: list[int]  # first row of each plane


def concat_csr(ops: list[AxisWeights], index_of: Callable[[AxisWeights], np.ndarray]) -> Csr:
    """The rows of every operator of ``ops`` in turn, entry ``i`` of an operator at device
    index ``index_of(op)[i]``."""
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
    # int32 offsets where they fit: half the index bandwidth
    small = idx.size == 0 or int(idx.max()) <= INT32_MAX
    return Csr(
        np.concatenate(row_ptr).astype(np.int32),
        idx.astype(np.int32 if small else np.int64),
        np.concatenate([op.weight for op in ops]).astype(np.float32),
        row0,
    )


def host_operators(wy: list[AxisWeights], wx: list[AxisWeights], shape, pitch: int,
                   batches: list[list[int]]) -> tuple[Csr, Csr, list[np.ndarray]]:
    """The concatenated stage-1 (y) and stage-2 (x) CSR operators and each batch's stage-1
    visiting order (:func:`execution_order`)."""
    nya, nxa, nyb, nxb = shape
    csr_y = concat_csr(wy, lambda op: op.ia * (nxa * nyb * pitch) + op.ib * pitch)
    csr_x = concat_csr(wx, lambda op: op.ia * pitch + op.ib)
    return csr_y, csr_x, [execution_order([wy[p] for p in b]) for b in batches]


DISK_NAMESPACE = "opencl-operators"


def cached_host_operators(wy, wx, shape, pitch: int, batches):
    """:func:`host_operators`, kept on disk (:mod:`cpi_cl.system.diskcache`) when every operator
    carries its geometry key: a second process with the same geometry loads it. A loaded entry
    is used only if its every device index is in range and each order is a permutation."""
    from cpi_cl.system import diskcache

    if not _fingerprint() or not all(op.key for op in (*wy, *wx)):
        return host_operators(wy, wx, shape, pitch, batches)
    digest = [diskcache.key_digest(op.key) for op in (*wy, *wx)]
    key = f"{_fingerprint()}\0{digest}\0{len(wy)}\0{tuple(shape)}\0{pitch}\0{batches}"
    z = diskcache.load(DISK_NAMESPACE, key)
    if z is not None:
        loaded = _checked_host_operators(z, wy, wx, shape, pitch, batches)
        if loaded is not None:
            return loaded
    csr_y, csr_x, orders = host_operators(wy, wx, shape, pitch, batches)
    diskcache.store(DISK_NAMESPACE, key, {
        **{f"y_{k}": getattr(csr_y, k) for k in ("row_ptr", "index", "weight")},
        **{f"x_{k}": getattr(csr_x, k) for k in ("row_ptr", "index", "weight")},
        "orders": np.concatenate(orders)})
    return csr_y, csr_x, orders


def _checked_host_operators(z: dict, wy, wx, shape, pitch: int, batches):
    """The operators of a cache entry ``z``, or None if anything could make the device read
    outside its buffers (or is not the shape these planes need)."""
    nya, nxa, nyb, nxb = shape

    def csr(prefix, ops, valid_index) -> Csr | None:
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
        return Csr(row_ptr, index, weight, row0)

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


def index_array(index: np.ndarray, long: bool) -> np.ndarray:
    """Device indices as the kernel's ``INDEX_T``: int64 when ``long``, else int32."""
    return np.ascontiguousarray(index, dtype=np.int64 if long else np.int32)

