"""What every prepared refocus operator shares, whatever runs its contractions (the OpenCL
device or the host's threads): the geometry it keeps of a dataset, Gamma read in slabs along
axis 0, the memory plan that chooses in-core or slabs, the correction and :meth:`finish`.

Axes: a 4D Gamma is ``gamma[ya, xa, yb, xb]`` and a 2D one ``gamma[xa, xb]``; slabs cut axis 0
(``ya``, or ``xa`` in 2D) into consecutive rows ``[a0, a1)``. Sizes are bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from cpi_cl.engines.budget import MemoryPlan
from cpi_cl.engines.partial import Stage1Partial
from cpi_cl.errors import CPIError, ResourceLimitError
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.geometry import DetectorAxis
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import PlaneLayout, aperture_coordinate_sq
from cpi_cl.model.sampling import AxisWeights, grid_key
from cpi_cl.system.pages import release_pages

#: Bytes of Gamma per piece of an in-core read (small enough to be in cache for the hash)
UPLOAD_PIECE_BYTES = 8 << 20


def size_text(nbytes: int) -> str:
    """``nbytes`` in KiB, MiB or GiB for messages."""
    for unit, shift in (("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if nbytes >= 1 << shift:
            return f"{nbytes / (1 << shift):.1f} {unit}"
    return f"{nbytes} bytes"


class Geometry:
    """What an operator keeps of a dataset: Gamma's shape, its stored chunks along axis 0 and
    the detector axes (never Gamma's values)."""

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


def geometry_key(geom: Geometry, plan: RefocusPlan, layouts: list[PlaneLayout]) -> tuple:
    """A value key of what an operator depends on: shape, detector axes, every plane's grids,
    interpolation, correction, aperture (an engine adds its own options)."""
    m = plan.interpolation
    lays = tuple(
        (grid_key(lay.gx, geom.axis_a("x"), geom.axis_b("x"), m),
         None if lay.gy is None else grid_key(lay.gy, geom.axis_a("y"), geom.axis_b("y"), m))
        for lay in layouts)
    return (geom.key(), m, plan.correction, repr(plan.aperture), lays)


def slab_bounds(n0: int, slab_rows: int) -> list[tuple[int, int]]:
    """``[(a0, a1), ...]``: axis 0 cut into slabs of ``slab_rows`` rows (the last may be
    shorter)."""
    return [(a, min(a + slab_rows, n0)) for a in range(0, n0, max(1, slab_rows))]


def touched_slabs(ops: list[AxisWeights], batches: list[list[int]], slab_rows: int,
                  n_slabs: int) -> Callable[[int], np.ndarray]:
    """``touched(b)``: which slabs of ``slab_rows`` rows the planes of batch ``b`` read (bool
    per slab), from the axis-0 indices of their weights ``ops``."""
    def touched(b: int) -> np.ndarray:
        hit = np.zeros(n_slabs, bool)
        for p in batches[b]:
            if ops[p].nnz:
                hit[np.unique(ops[p].ia) // slab_rows] = True
        return hit
    return touched


def page_releaser(gamma) -> Callable[[np.ndarray], None]:
    """How to let go of a read's pages once used: a mapped lazy Gamma's ``release``
    (:class:`cpi_cl.files.chunked.MappedGamma`), else :func:`cpi_cl.system.pages.release_pages`
    (a no-op unless the ndarray lies in a file map)."""
    release = getattr(gamma, "release", None)
    if callable(release):
        return release
    return lambda view: release_pages(view) if isinstance(view, np.ndarray) else None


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


class SlabReader:
    """Reads slabs of Gamma in a thread, one ahead of the consumer: :meth:`get` hands back
    slab ``s`` (reading and dropping any listed before it, e.g. slabs no plane needs that are
    read only to be hashed) and starts reading the next one (``np.asarray(g[a0:a1])`` of a
    lazy Gamma; a copy of an ndarray's, so that a mapped file's pages are read here).
    ``order``: the slabs to read, by index into ``bounds``; ``hasher``: updated with every
    slab in that order."""

    def __init__(self, gamma, order: list[int], bounds: list[tuple[int, int]],
                 hasher=None) -> None:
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
        """Slab ``s`` as float32 ``[a1 - a0, ...]``."""
        while True:
            if self.future is None:
                raise RuntimeError(f"slab {s} was not listed for reading")
            raw, here = self.future.result(), self.order[self.k]
            self.k += 1
            self.future = (self.pool.submit(self._read, self.order[self.k])
                           if self.k < len(self.order) else None)
            if here == s:
                return raw
            page_releaser(self.gamma)(raw)  # read only to be hashed: its pages go now

    def drain(self) -> None:
        """Read (and hash) the listed slabs not asked for yet."""
        while self.future is not None:
            self.get(self.order[-1])

    def close(self) -> None:
        if self.future is not None:
            self.future.cancel()
        self.pool.shutdown(wait=True)


class SlabOperator:
    """The device-independent half of a prepared operator, for subclasses that set
    :attr:`engine` (with ``slab_rows`` and ``loop_order``), :attr:`geom`, :attr:`plan`,
    :attr:`layouts`, :attr:`shape` and define ``divisors()`` (the correction's divisor per
    plane, or None without correction)."""

    engine: object
    geom: Geometry
    plan: RefocusPlan
    layouts: list[PlaneLayout]
    shape: tuple[int, ...]

    def divisors(self) -> list[np.ndarray] | None:  # pragma: no cover - every subclass has one
        raise NotImplementedError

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
                f"a memory budget of {size_text(budget)} is too small for this refocus: it "
                f"needs {size_text(fixed + per_row)} with slabs of one row of gamma "
                f"({size_text(fixed)} for operators, H and the stack)")
        rows = min(int(rows), n0)
        c0 = self.geom.chunk0
        if forced is None and c0 > 1 and rows >= c0:
            rows -= rows % c0  # each stored chunk decoded once
        slabs = slab_bounds(n0, rows)
        touched = touched_slabs(ops, batches, rows, len(slabs))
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

    def _check_gamma(self, gamma) -> None:
        shape = tuple(int(n) for n in getattr(gamma, "shape", ()))
        if shape != self.shape:
            raise CPIError(f"this operator was prepared for gamma of shape {self.shape}, "
                           f"got {shape}")

    def _correct(self, images: list[np.ndarray]) -> list[np.ndarray]:
        divs = self.divisors()
        if divs is None:
            return images
        return [(img / np.maximum(div, 1.0)).astype(np.float32)
                for img, div in zip(images, divs, strict=True)]

    def _masked_2d(self, raw: np.ndarray, a0: int) -> np.ndarray:
        """Rows ``a0 ...`` of a 2D Gamma as float32 with the aperture cut applied."""
        ap = self.plan.aperture
        if ap is None:
            return np.ascontiguousarray(raw, dtype=np.float32)
        ux = aperture_coordinate_sq(self.geom, ap, "x")[a0 : a0 + raw.shape[0]]
        return np.where(ux <= ap.radius**2, raw, np.float32(0)).astype(np.float32)

    def finish(self, partial: Stage1Partial) -> list[np.ndarray]:
        """Float32 images from the sum of the partials of every row of Gamma (the correction
        applied here)."""
        if partial.rows.shape != (self.shape[0],) or len(partial.images) != len(self.layouts):
            raise CPIError("this partial belongs to another refocus operator")
        partial.check_complete()
        images = [np.asarray(img, dtype=np.float32) for img in partial.images]
        return self._correct(images)
