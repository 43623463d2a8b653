"""The host path: binning and centring with NumPy, the product with the host BLAS (SGEMM).

``M [P_A, P_B]`` (C order, float32) is updated in place as ``M^T += X_b^T X_a`` through
``scipy.linalg.blas.sgemm`` on Fortran-order views, so no copy of ``M`` or of the chunk is made.
"""

from __future__ import annotations

import time

import numpy as np

from cpi_cl.correlation.moments import N_EXTRA, ChunkTerms
from cpi_cl.model.layout import DetectorLayout


class HostAccumulator:
    """Co-moment accumulator on the host (float32, NumPy's BLAS)."""

    name = "numpy-blas"

    def __init__(self, layout_a: DetectorLayout, layout_b: DetectorLayout, max_frames: int) -> None:
        self.la, self.lb = layout_a, layout_b
        self.m = np.zeros((layout_a.n_pix, layout_b.n_pix), dtype=np.float32)
        rows = max_frames + N_EXTRA
        self._xa = np.empty((rows, layout_a.n_pix), dtype=np.float32)
        self._xb = np.empty((rows, layout_b.n_pix), dtype=np.float32)
        self.product_seconds = 0.0

    @staticmethod
    def buffer_bytes(layout_a: DetectorLayout, layout_b: DetectorLayout, max_frames: int) -> int:
        """Host bytes of the chunk buffers (besides the accumulator)."""
        return 4 * (max_frames + N_EXTRA) * (layout_a.n_pix + layout_b.n_pix)

    def add(self, chunk_a: np.ndarray, chunk_b: np.ndarray, t: ChunkTerms) -> None:
        """Accumulate one chunk of storage frames (``[n, ...]``, full sensor)."""
        from scipy.linalg import blas

        n = t.n
        xa, xb = self._xa[: n + N_EXTRA], self._xb[: n + N_EXTRA]
        self.la.binned_into(self.la.pixels(chunk_a), t.shift_a, xa[:n])
        self.lb.binned_into(self.lb.pixels(chunk_b), t.shift_b, xb[:n])
        xa[n:], xb[n:] = t.extra_a, t.extra_b
        t0 = time.perf_counter()
        out = blas.sgemm(1.0, xb.T, xa.T, beta=1.0, c=self.m.T, trans_b=1, overwrite_c=1)
        self.product_seconds += time.perf_counter() - t0
        if not np.shares_memory(out, self.m):  # pragma: no cover - BLAS wrapper copied
            self.m[...] = out.T

    def comoment(self, *, copy: bool) -> np.ndarray:
        """The accumulated co-moment; ``copy=False`` hands over the buffer (no more updates)."""
        if copy:
            return self.m.copy()
        m = self.m
        self.release()
        return m

    def release(self) -> None:
        self._xa = self._xb = None
