"""Sparse per-axis resampling weights (cpi-notes Sec. 4), built on the host in float64.

For one axis of one plane, ``W[x_j; n_a, n_b] = sum_t w_a(n_a; x_j, t) * w_b(n_b; x_j, t)`` is the
sum over the t grid of the interpolation weights of the samples ``A @ (x_j, t)``. Linear
interpolation weights factorise over axes, so a 4D refocus is
``image[y, x] = sum W_y[y; ya, yb] W_x[x; xa, xb] gamma[ya, xa, yb, xb]`` exactly.

Only the t samples whose interpolation support lies on the detectors are visited: the per-x
extremes of eqs. (10)-(12), taken on the outermost pixel centres, give each row's t range.
"""

from __future__ import annotations

import sys
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from cpi_cl.errors import ResourceLimitError
from cpi_cl.model.geometry import EDGE_TOLERANCE, AxisGrid, DetectorAxis, line_t_interval
from cpi_cl.model.interpolation import stencil

#: Refuse a single axis operator with more non-zeros than this (~16 bytes each on the host).
MAX_AXIS_NNZ = 100_000_000


@dataclass(frozen=True)
class AxisWeights:
    """CSR operator of one axis: rows are output pixels, columns pixel pairs ``(ia, ib)``."""

    row_ptr: np.ndarray  # int64 [n_rows + 1]
    ia: np.ndarray  # int64 [nnz] pixel index on D_A
    ib: np.ndarray  # int64 [nnz] pixel index on D_B
    weight: np.ndarray  # float64 [nnz]
    n_samples: int  # t samples visited (inside the per-x extremes)
    #: Identifies the geometry it was built for (set by :func:`cached_axis_weights`; "" when
    #: unknown): a key for caches of what is derived from it.
    key: str = field(default="", compare=False)

    @property
    def n_rows(self) -> int:
        return int(self.row_ptr.size - 1)

    @property
    def nnz(self) -> int:
        return int(self.weight.size)

    def rows(self) -> np.ndarray:
        """Row index of each non-zero."""
        return np.repeat(np.arange(self.n_rows), np.diff(self.row_ptr))

    def row_sums(self) -> np.ndarray:
        """Sum of each row's weights: the refocused image of an all-ones Gamma on this axis."""
        return np.bincount(self.rows(), weights=self.weight, minlength=self.n_rows)

    def apply(self, values: np.ndarray) -> np.ndarray:
        """``sum_k w_k values[ia_k, ib_k]`` per row (float64, host)."""
        prod = self.weight * values[self.ia, self.ib]
        return np.bincount(self.rows(), weights=prod, minlength=self.n_rows)


def t_index_ranges(
    grid: AxisGrid, da: DetectorAxis, db: DetectorAxis
) -> tuple[np.ndarray, np.ndarray]:
    """Per-row ``[first, last]`` t indices whose samples may fall on the detectors.

    The range is widened by one sample on each side; the exact in/out test is the stencil's.
    """
    tol_a, tol_b = EDGE_TOLERANCE * da.pitch, EDGE_TOLERANCE * db.pitch
    t_lo, t_hi = line_t_interval(
        grid.a,
        grid.x,
        da.first_centre - tol_a,
        da.first_centre + (da.n - 1) * da.pitch + tol_a,
        db.first_centre - tol_b,
        db.first_centre + (db.n - 1) * db.pitch + tol_b,
    )
    t0 = grid.t[0]
    with np.errstate(invalid="ignore"):
        first = np.ceil((t_lo - t0) / grid.dt) - 1
        last = np.floor((t_hi - t0) / grid.dt) + 1
    first = np.where(np.isfinite(first), first, 0)
    last = np.where(np.isfinite(last), last, grid.n_t - 1)
    first = np.clip(first, 0, grid.n_t).astype(np.int64)
    last = np.clip(last, -1, grid.n_t - 1).astype(np.int64)
    empty = (t_lo > t_hi) | (last < first)
    return np.where(empty, 0, first), np.where(empty, -1, last)


def axis_weights(grid: AxisGrid, da: DetectorAxis, db: DetectorAxis, method: str) -> AxisWeights:
    """Build ``W`` for one axis (rows ``grid.x``), summing duplicates exactly in float64."""
    first, last = t_index_ranges(grid, da, db)
    counts = np.maximum(last - first + 1, 0)
    n_samples = int(counts.sum())
    n_stencil = 4 if method == "linear" else 1
    if n_samples * n_stencil > MAX_AXIS_NNZ:
        raise ResourceLimitError(
            f"axis operator would have {n_samples * n_stencil} entries (limit {MAX_AXIS_NNZ})"
        )
    rows = np.repeat(np.arange(grid.n_x), counts)
    ti = (
        np.arange(n_samples)
        - np.repeat(np.cumsum(counts) - counts, counts)
        + np.repeat(first, counts)
    )
    x, t = grid.x[rows], grid.t[ti]
    xa = grid.a[0, 0] * x + grid.a[0, 1] * t
    xb = grid.a[1, 0] * x + grid.a[1, 1] * t
    parts_r, parts_a, parts_b, parts_w = [], [], [], []
    for ia, wa in stencil(xa, da, method):
        for ib, wb in stencil(xb, db, method):
            w = wa * wb
            keep = w != 0.0
            parts_r.append(rows[keep])
            parts_a.append(ia[keep])
            parts_b.append(ib[keep])
            parts_w.append(w[keep])
    r = np.concatenate(parts_r)
    key = (r * da.n + np.concatenate(parts_a)) * db.n + np.concatenate(parts_b)
    uniq, inverse = np.unique(key, return_inverse=True)
    weight = np.bincount(inverse, weights=np.concatenate(parts_w), minlength=uniq.size)
    urow, rem = np.divmod(uniq, da.n * db.n)
    ia, ib = np.divmod(rem, db.n)
    row_ptr = np.zeros(grid.n_x + 1, dtype=np.int64)
    np.cumsum(np.bincount(urow, minlength=grid.n_x), out=row_ptr[1:])
    return AxisWeights(row_ptr, ia, ib, weight, n_samples)


#: Total non-zeros kept by :func:`cached_axis_weights` (about 24 bytes each).
CACHE_NNZ = 8_000_000
_CACHE: OrderedDict[tuple, AxisWeights] = OrderedDict()
_CACHE_LOCK = threading.Lock()


def grid_key(grid: AxisGrid, da: DetectorAxis, db: DetectorAxis, method: str) -> tuple:
    """A value key of one axis operator's geometry (hashable; equal keys give equal weights)."""
    return (grid.coefficients, da, db, method, grid.n_x, float(grid.x[0]), grid.dx, grid.n_t,
            float(grid.t[0]), grid.dt)


_grid_key = grid_key  # the name older callers use


def _code_fingerprint() -> str:
    global _FINGERPRINT
    if _FINGERPRINT is None:
        import cpi_cl.model.geometry
        import cpi_cl.model.interpolation
        from cpi_cl.system import diskcache

        _FINGERPRINT = diskcache.source_fingerprint(
            sys.modules[__name__], cpi_cl.model.geometry, cpi_cl.model.interpolation)
    return _FINGERPRINT


_FINGERPRINT: str | None = None
DISK_NAMESPACE = "axis-weights"


def _from_disk(key: str, da: DetectorAxis, db: DetectorAxis, n_rows: int) -> AxisWeights | None:
    """The operator stored under ``key`` if the entry is whole and every index is in range."""
    from cpi_cl.system import diskcache

    z = diskcache.load(DISK_NAMESPACE, key)
    if z is None or set(z) != {"row_ptr", "ia", "ib", "weight", "n_samples"}:
        return None
    row_ptr, ia, ib, w = (z[k] for k in ("row_ptr", "ia", "ib", "weight"))
    if not (row_ptr.shape == (n_rows + 1,) and ia.ndim == ib.ndim == w.ndim == 1
            and ia.size == ib.size == w.size and row_ptr.dtype.kind == ia.dtype.kind
            == ib.dtype.kind == "i" and w.dtype == np.float64 and z["n_samples"].shape == ()):
        return None
    if not (row_ptr[0] == 0 and row_ptr[-1] == w.size and np.all(np.diff(row_ptr) >= 0)):
        return None
    if w.size and not (0 <= ia.min() and ia.max() < da.n and 0 <= ib.min() and ib.max() < db.n
                       and np.isfinite(w).all()):
        return None
    return AxisWeights(row_ptr.astype(np.int64), ia.astype(np.int64), ib.astype(np.int64), w,
                       int(z["n_samples"]), key)


def _to_disk(key: str, op: AxisWeights, da: DetectorAxis, db: DetectorAxis) -> None:
    from cpi_cl.system import diskcache

    small = np.int16 if max(da.n, db.n) < 2**15 else np.int32
    diskcache.store(DISK_NAMESPACE, key, {
        "row_ptr": op.row_ptr, "ia": op.ia.astype(small), "ib": op.ib.astype(small),
        "weight": op.weight, "n_samples": np.asarray(op.n_samples, np.int64)})


def cached_axis_weights(grid: AxisGrid, da: DetectorAxis, db: DetectorAxis,
                        method: str) -> AxisWeights:
    """:func:`axis_weights`, remembered for recent geometries (least recently used first out),
    and on disk (:mod:`cpi_cl.system.diskcache`, keyed by the geometry and this code's source).

    The x and y axes of symmetric setups, and every repeat refocus of the same geometry (live
    imaging: new gamma, same optics), reuse the operator instead of rebuilding it; so does
    another process (the next CLI run, a service worker, a batch task).
    """
    key = grid_key(grid, da, db, method)
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit
    fingerprint = _code_fingerprint()
    disk_key = f"{fingerprint}\0{key!r}" if fingerprint else ""
    op = _from_disk(disk_key, da, db, grid.n_x) if disk_key else None
    if op is None:
        built = axis_weights(grid, da, db, method)
        op = AxisWeights(built.row_ptr, built.ia, built.ib, built.weight, built.n_samples,
                         disk_key)
        if disk_key:
            _to_disk(disk_key, op, da, db)
    with _CACHE_LOCK:
        _CACHE[key] = op
        total = sum(v.nnz for v in _CACHE.values())
        while total > CACHE_NNZ and len(_CACHE) > 1:
            _, old = _CACHE.popitem(last=False)
            total -= old.nnz
    return op
