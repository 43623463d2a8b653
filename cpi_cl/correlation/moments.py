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

Differential correlation (the authors' analysis convention) uses per-frame *buckets*
``S_A = sum_p a_k[p]`` and ``S_B = sum_p b_k[p]`` (sums over the binned ROI pixels that are
correlated), ``k_A = <a> / <S_B>``, ``k_B = <b> / <S_A>`` and

    Gamma_diff = <a b^T> - [k_A <b S_B>^T + <a S_A> k_B^T - k_A k_B^T <S_A S_B>].

Written with centred moments the ``mean_a mean_b^T`` terms cancel exactly:

    Gamma_diff = M / N - k_A c_B^T - c_A k_B^T + c_S k_A k_B^T,
    c_A = Cov(a, S_A) [P_A],  c_B = Cov(b, S_B) [P_B],  c_S = Cov(S_A, S_B),

so :class:`BucketMoments` streams only float64 vector and scalar co-moments with the buckets
(computed on the host from the ROI pixels, on every compute path), merged per chunk with the
same Chan et al. formula, and :func:`finalize_inplace` applies two rank-1 updates per row block
in float64. Common-mode fluctuations cancel: ``a = s u``, ``b = s v`` give ``Gamma_diff = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cpi_cl.errors import CPIError, FramesError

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
    buckets: BucketChunk | None = None  # only when the bucket moments are streamed


@dataclass
class BucketChunk:
    """One chunk's bucket moments, centred on the chunk's own means (float64): mean buckets
    ``mean_sa``, ``mean_sb`` and co-moment sums ``c_a = sum_k (a_k - m_a)(S_A,k - m_SA)``,
    ``c_b`` likewise, ``c_s = sum_k (S_A,k - m_SA)(S_B,k - m_SB)``."""

    mean_sa: float
    mean_sb: float
    c_a: np.ndarray
    c_b: np.ndarray
    c_s: float


def weighted_pixel_sums(px: np.ndarray, w: np.ndarray, shape: tuple[int, ...], by: int,
                        bx: int, scale: float) -> np.ndarray:
    """Float64 ``sum_k w[k] * binned(px[k])`` [P] for ROI pixels ``px`` [n, h, w] (any dtype,
    any strides) binned by ``by x bx`` blocks times ``scale`` into ``shape``."""
    # einsum casts in small buffers and accumulates in float64: no float64 copy of the chunk,
    # and ~25x faster here than tensordot's cast + dgemv (measured, 1024 x 192 x 192 uint16)
    acc = np.einsum("k,khw->hw", w, px)
    hb, wb = (1, shape[0]) if len(shape) == 1 else shape
    out = acc.reshape(hb, by, wb, bx).sum(axis=(1, 3)).reshape(-1)
    if scale != 1.0:
        out *= scale
    return out


def bucket_chunk(px_a: np.ndarray, frame_sums_a: np.ndarray, mean_a: np.ndarray, layout_a,
                 px_b: np.ndarray, frame_sums_b: np.ndarray, mean_b: np.ndarray,
                 layout_b) -> BucketChunk:
    """Bucket moments of one chunk from its ROI pixels ``px_*`` [n, h, w], its per-frame bucket
    values ``frame_sums_*`` [n] and exact pixel means ``mean_*`` [P] (float64); ``layout_*``
    give the binning (:class:`~cpi_cl.model.layout.DetectorLayout`)."""
    msa, msb = float(frame_sums_a.mean()), float(frame_sums_b.mean())
    wa, wb = frame_sums_a - msa, frame_sums_b - msb

    def comoment(px, w, mean, lay):
        c = weighted_pixel_sums(px, w, lay.shape, lay.by, lay.bx, lay.scale)
        # sum_k (x_k - m) w_k = sum_k x_k w_k - m sum_k w_k; sum_k w_k is 0 up to rounding
        c -= mean * w.sum()
        return c

    return BucketChunk(msa, msb, comoment(px_a, wa, mean_a, layout_a),
                       comoment(px_b, wb, mean_b, layout_b), float(wa @ wb))


class BucketMoments:
    """Running bucket moments of :class:`MomentState` (see the module docstring): mean buckets
    and the co-moment sums ``c_a`` [P_A], ``c_b`` [P_B], ``c_s`` (float64, not divided by N)."""

    def __init__(self, p_a: int, p_b: int) -> None:
        self.mean_sa = 0.0
        self.mean_sb = 0.0
        self.c_a = np.zeros(p_a, dtype=np.float64)
        self.c_b = np.zeros(p_b, dtype=np.float64)
        self.c_s = 0.0

    def merge(self, n1: int, mean_a1: np.ndarray, mean_b1: np.ndarray, n2: int,
              mean_a2: np.ndarray, mean_b2: np.ndarray, other: BucketChunk | BucketMoments
              ) -> None:
        """Fold in the moments ``other`` of ``n2`` disjoint frames (Chan et al.); ``n1``,
        ``mean_*1`` are this set's count and pixel means before the merge, ``mean_*2`` the
        other set's."""
        if n2 == 0:
            return
        if n1 == 0:
            self.mean_sa, self.mean_sb = float(other.mean_sa), float(other.mean_sb)
            self.c_a[:], self.c_b[:], self.c_s = other.c_a, other.c_b, float(other.c_s)
            return
        w = n1 * n2 / (n1 + n2)
        dsa, dsb = other.mean_sa - self.mean_sa, other.mean_sb - self.mean_sb
        self.c_a += other.c_a + w * (mean_a2 - mean_a1) * dsa
        self.c_b += other.c_b + w * (mean_b2 - mean_b1) * dsb
        self.c_s += other.c_s + w * dsa * dsb
        f = n2 / (n1 + n2)
        self.mean_sa += dsa * f
        self.mean_sb += dsb * f


class MomentState:
    """Frame count and float64 running means of both detectors; ``buckets`` (the moments a
    differential Gamma needs) when ``buckets=True``, else None."""

    def __init__(self, p_a: int, p_b: int, *, buckets: bool = False) -> None:
        self.n = 0
        self.mean_a = np.zeros(p_a, dtype=np.float64)
        self.mean_b = np.zeros(p_b, dtype=np.float64)
        self.buckets: BucketMoments | None = BucketMoments(p_a, p_b) if buckets else None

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
        if self.buckets is not None:
            if t.buckets is None:
                raise CPIError("this state streams bucket moments: the chunk has none")
            self.buckets.merge(self.n, self.mean_a, self.mean_b, t.n, t.mean_a, t.mean_b,
                               t.buckets)
        total = self.n + t.n
        self.mean_a += (t.mean_a - self.mean_a) * (t.n / total)
        self.mean_b += (t.mean_b - self.mean_b) * (t.n / total)
        self.n = total


def merge_states(m1: np.ndarray, s1: MomentState, m2: np.ndarray, s2: MomentState) -> None:
    """Merge the co-moment ``m2`` of a second, disjoint set of frames into ``m1`` (in place;
    Chan et al.'s pairwise formula). ``s1`` becomes the state of the union; it keeps bucket
    moments only when both states have them."""
    from scipy.linalg import blas

    if s2.n == 0:
        return
    if s1.buckets is not None:
        if s2.buckets is None:
            s1.buckets = None
        else:
            s1.buckets.merge(s1.n, s1.mean_a, s1.mean_b, s2.n, s2.mean_a, s2.mean_b,
                             s2.buckets)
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
    """Pseudo-ghost images of Gamma (always of Gamma with ``kappa``, or of Gamma_diff, also
    when g2 is stored): ``ghost_a[r_a] = sum_rb Gamma``, ``ghost_b[r_b] = sum_ra Gamma``;
    ``undefined`` counts g2 pixel pairs with a zero mean product (set to 0); ``buckets`` the
    differential diagnostics (:func:`bucket_diagnostics`) or None."""

    ghost_a: np.ndarray
    ghost_b: np.ndarray
    undefined: int
    buckets: dict | None = None


def bucket_diagnostics(state: MomentState) -> dict:
    """What a differential Gamma used, per frame (divided by N): ``k_a`` [P_A], ``k_b`` [P_B],
    ``cov_a_bucket = Cov(a, S_A)`` [P_A], ``cov_b_bucket = Cov(b, S_B)`` [P_B] (float64) and
    the scalars ``mean_bucket_a``, ``mean_bucket_b``, ``cov_buckets = Cov(S_A, S_B)``.
    Refuses zero mean buckets (``k`` undefined) with :class:`~cpi_cl.errors.FramesError`."""
    bm = state.buckets
    if bm is None:
        raise CPIError("no bucket moments were streamed (a differential Gamma needs them)")
    for who, v in (("D_A", bm.mean_sa), ("D_B", bm.mean_sb)):
        if not (np.isfinite(v) and v != 0.0):
            raise FramesError(f"the mean bucket (per-frame sum) of {who} is {v:g}: k_A = <I_A>/"
                             "<S_B> and k_B = <I_B>/<S_A> are undefined")
    n = state.n
    return {
        "k_a": state.mean_a / bm.mean_sb,
        "k_b": state.mean_b / bm.mean_sa,
        "cov_a_bucket": bm.c_a / n,
        "cov_b_bucket": bm.c_b / n,
        "mean_bucket_a": float(bm.mean_sa),
        "mean_bucket_b": float(bm.mean_sb),
        "cov_buckets": float(bm.c_s / n),
    }


def finalize_inplace(m: np.ndarray, state: MomentState, kappa: int, quantity: str,
                     block_rows: int = 256, *, differential: bool = False) -> Finalized:
    """Turn the co-moment ``m`` [P_A, P_B] into Gamma (``quantity="gamma"``) or g2 - 1
    (``"g2-1"``) in place, row block by row block (float64 temporaries of ``block_rows`` rows).

    ``differential``: Gamma_diff of the module docstring (``kappa`` must be 1: the mean product
    cancels in it); ``g2 - 1`` is then ``Gamma_diff / (mean_a mean_b^T)``. The bucket checks
    run before ``m`` is touched."""
    n = state.n
    ma, mb = state.mean_a, state.mean_b
    diag = None
    if differential:
        if kappa != 1:
            raise CPIError("the differential Gamma is the kappa = 1 form (its mean products "
                             "cancel); kappa 0 is not defined for it")
        diag = bucket_diagnostics(state)
        # Gamma_diff = M/N - k_A (c_B - c_S k_B)^T - c_A k_B^T: two rank-1 updates per block
        u_b = diag["cov_b_bucket"] - diag["cov_buckets"] * diag["k_b"]
        k_a, c_a, k_b = diag["k_a"], diag["cov_a_bucket"], diag["k_b"]
    ghost_a = np.empty(ma.size, dtype=np.float64)
    ghost_b = np.zeros(mb.size, dtype=np.float64)
    undefined = 0
    for r0 in range(0, m.shape[0], block_rows):
        r1 = min(r0 + block_rows, m.shape[0])
        blk = m[r0:r1].astype(np.float64)
        blk /= n
        if diag is not None:
            blk -= np.multiply.outer(k_a[r0:r1], u_b)
            blk -= np.multiply.outer(c_a[r0:r1], k_b)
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
    return Finalized(ghost_a, ghost_b, undefined, diag)
