"""Streaming co-moments with exact chunk merging (Chan, Golub & LeVeque 1979).

For ``N`` frames of detector pixels ``a_k`` (``P_A`` values) and ``b_k`` (``P_B`` values) the
accumulator holds the centred co-moment ``M = sum_k (a_k - mean_a)(b_k - mean_b)^T`` in float32
``[P_A, P_B]`` and the means in float64. A chunk of ``n`` frames with exact (float64) means
``m_a``, ``m_b`` is uploaded shifted by ``s = float32(m)``, whose residual ``e = m - s`` is known
exactly; then

    C_chunk = sum_k (a_k - s_a)(b_k - s_b)^T - n e_a e_b^T                     (shifted data)
    M      <- M + C_chunk + (N n / (N + n)) d_a d_b^T,   d = m - mean             (Chan et al.)

The two rank-1 terms travel as two extra "frames" of the chunk (rows ``u`` of A and ``v`` of B
with ``u v^T`` the term), so one matrix product per chunk does the whole update on any path. No
large numbers are ever subtracted: every product is of centred values, which is why float32 keeps
~1e-6 relative accuracy where ``<AB> - <A><B>`` in float32 loses everything.

Finally (per row block, in place): ``Gamma = M / N + (1 - kappa) mean_a mean_b^T`` or
``g2 - 1 = M / (N mean_a mean_b^T)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: rows appended to each chunk for the two rank-1 corrections
N_EXTRA = 2


@dataclass
class ChunkTerms:
    """What one chunk needs on the device: float32 shifts and the extra rows ``[2, P]``."""

    n: int
    shift_a: np.ndarray
    shift_b: np.ndarray
    extra_a: np.ndarray
    extra_b: np.ndarray
    mean_a: np.ndarray  # exact chunk means (float64)
    mean_b: np.ndarray


class MomentState:
    """Frame count and float64 running means of both detectors."""

    def __init__(self, p_a: int, p_b: int) -> None:
        self.n = 0
        self.mean_a = np.zeros(p_a, dtype=np.float64)
        self.mean_b = np.zeros(p_b, dtype=np.float64)

    def chunk_terms(self, sum_a: np.ndarray, sum_b: np.ndarray, n: int) -> ChunkTerms:
        """Shifts and correction rows for a chunk with pixel sums ``sum_*`` over ``n`` frames."""
        ma, mb = sum_a / n, sum_b / n
        sa, sb = ma.astype(np.float32), mb.astype(np.float32)
        ea, eb = ma - sa, mb - sb
        extra_a = np.empty((N_EXTRA, ma.size), dtype=np.float32)
        extra_b = np.empty((N_EXTRA, mb.size), dtype=np.float32)
        root_n = np.sqrt(float(n))
        extra_a[0], extra_b[0] = root_n * ea, -root_n * eb
        if self.n:
            w = np.sqrt(self.n * n / (self.n + n))
            extra_a[1], extra_b[1] = w * (ma - self.mean_a), w * (mb - self.mean_b)
        else:
            extra_a[1], extra_b[1] = 0.0, 0.0
        return ChunkTerms(n, sa, sb, extra_a, extra_b, ma, mb)

    def commit(self, t: ChunkTerms) -> None:
        """Fold the chunk's means in (after its product has been accumulated)."""
        total = self.n + t.n
        self.mean_a += (t.mean_a - self.mean_a) * (t.n / total)
        self.mean_b += (t.mean_b - self.mean_b) * (t.n / total)
        self.n = total


def merge_states(m1: np.ndarray, s1: MomentState, m2: np.ndarray, s2: MomentState) -> None:
    """Merge the co-moment ``m2`` of a second, disjoint set of frames into ``m1`` (in place;
    Chan et al.'s pairwise formula). ``s1`` becomes the state of the union."""
    from scipy.linalg import blas

    if s2.n == 0:
        return
    if s1.n == 0:
        m1[...] = m2
    else:
        n = s1.n + s2.n
        m1 += m2
        da, db = s2.mean_a - s1.mean_a, s2.mean_b - s1.mean_b
        w = s1.n * s2.n / n
        # rank-1 update without a [P_A, P_B] temporary: M^T (Fortran order) += w db da^T
        blas.sger(w, db.astype(np.float32), da.astype(np.float32), a=m1.T, overwrite_a=1)
    total = s1.n + s2.n
    s1.mean_a += (s2.mean_a - s1.mean_a) * (s2.n / total)
    s1.mean_b += (s2.mean_b - s1.mean_b) * (s2.n / total)
    s1.n = total


@dataclass
class Finalized:
    """Pseudo-ghost images of Gamma (always of Gamma with ``kappa``, also when g2 is stored):
    ``ghost_a[r_a] = sum_rb Gamma``, ``ghost_b[r_b] = sum_ra Gamma``; ``undefined`` counts g2
    pixel pairs with a zero mean product (set to 0)."""

    ghost_a: np.ndarray
    ghost_b: np.ndarray
    undefined: int


def finalize_inplace(m: np.ndarray, state: MomentState, kappa: int, quantity: str,
                     block_rows: int = 256) -> Finalized:
    """Turn the co-moment ``m`` [P_A, P_B] into Gamma (``quantity="gamma"``) or g2 - 1
    (``"g2-1"``) in place, row block by row block (float64 temporaries of ``block_rows`` rows)."""
    n = state.n
    ma, mb = state.mean_a, state.mean_b
    ghost_a = np.empty(ma.size, dtype=np.float64)
    ghost_b = np.zeros(mb.size, dtype=np.float64)
    undefined = 0
    for r0 in range(0, m.shape[0], block_rows):
        r1 = min(r0 + block_rows, m.shape[0])
        blk = m[r0:r1].astype(np.float64)
        blk /= n
        if kappa == 0:
            outer = np.multiply.outer(ma[r0:r1], mb)
            blk += outer
        ghost_a[r0:r1] = blk.sum(axis=1)
        ghost_b += blk.sum(axis=0)
        if quantity == "g2-1":
            if kappa == 0:
                blk -= outer
            denom = np.multiply.outer(ma[r0:r1], mb)
            zero = denom == 0
            undefined += int(np.count_nonzero(zero))
            np.divide(blk, denom, out=blk, where=~zero)
            blk[zero] = 0.0
        m[r0:r1] = blk
    return Finalized(ghost_a, ghost_b, undefined)
