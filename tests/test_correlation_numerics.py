"""Correlation numerics: float32 stability, chunk independence, incremental use, kernels vs a
float64 NumPy reference, the pseudo-ghost identity."""

from __future__ import annotations

import numpy as np
import pytest

from cpi_cl.correlation import Binning, Correlator, Roi, correlate_arrays, resolve_layout
from cpi_cl.correlation.moments import MomentState, merge_states
from cpi_cl.correlation.opencl_path import OpenCLAccumulator, _Detector, _round_up
from cpi_cl.correlation.sources import ArraySource
from tests.helpers import rel_err

BOUND = 1e-4


def cpi_frames(rng, n, shape_a, shape_b, *, mean=1000.0, fluct=0.01, modes=3,
               dtype=np.uint16):
    """Frames with mean ``mean`` and ``fluct`` relative fluctuations, correlated between the
    detectors through ``modes`` shared per-frame amplitudes."""
    z = rng.standard_normal((n, modes))
    u = rng.standard_normal((modes, int(np.prod(shape_a)))) / np.sqrt(modes)
    v = rng.standard_normal((modes, int(np.prod(shape_b)))) / np.sqrt(modes)
    a = mean * (1 + fluct * (0.8 * z @ u + 0.6 * rng.standard_normal((n, u.shape[1]))))
    b = mean * (1 + fluct * (0.8 * z @ v + 0.6 * rng.standard_normal((n, v.shape[1]))))
    if np.dtype(dtype).kind == "u":
        a, b = np.rint(a), np.rint(b)
    return (a.astype(dtype).reshape(n, *shape_a), b.astype(dtype).reshape(n, *shape_b))


def reference(a, b, kappa=1, quantity="gamma"):
    """Float64 two-pass reference, pixels flattened: gamma [P_A, P_B]."""
    n = a.shape[0]
    fa, fb = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    ma, mb = fa.mean(0), fb.mean(0)
    cov = (fa - ma).T @ (fb - mb) / n
    if quantity == "g2-1":
        return cov / np.outer(ma, mb)
    return cov + (1 - kappa) * np.outer(ma, mb)


def naive_float32(a, b, kappa=1):
    """The one-pass float32 formula <AB> - <A><B>."""
    n = a.shape[0]
    fa, fb = a.reshape(n, -1).astype(np.float32), b.reshape(n, -1).astype(np.float32)
    ab = (fa.T @ fb) / np.float32(n)
    return ab - np.float32(kappa) * np.outer(fa.mean(0, dtype=np.float32),
                                             fb.mean(0, dtype=np.float32))


def flat(res):
    g = res.gamma
    pa = int(np.prod(res.layout_a["shape"]))
    return g.reshape(pa, -1)


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", ["numpy", "opencl"])
def test_float32_one_pass_fails_and_ours_passes(rng, path):
    a, b = cpi_frames(rng, 10_000, (6, 5), (4, 3))
    ref = reference(a, b)
    naive_err = rel_err(naive_float32(a, b), ref)
    res = correlate_arrays(a, b, path=path, chunk_frames=1024)
    ours = rel_err(flat(res), ref)
    print(f"{path}: one-pass float32 {naive_err:.2e}, centred co-moments {ours:.2e}")
    assert naive_err > BOUND
    assert ours <= BOUND
    assert res.compute_path == ("numpy-blas" if path == "numpy" else "opencl")
    assert res.gamma.dtype == np.float32 and res.gamma.shape == (6, 5, 4, 3)


@pytest.mark.parametrize("path", ["numpy", "opencl"])
def test_chunk_size_does_not_matter(rng, path):
    a, b = cpi_frames(rng, 777, (3, 7), (5, 2))
    results = [flat(correlate_arrays(a, b, path=path, chunk_frames=c)) for c in (1, 50, 777)]
    ref = reference(a, b)
    for r in results:
        assert rel_err(r, ref) <= 1e-5
        assert rel_err(r, results[-1]) <= 1e-5


@pytest.mark.parametrize("kappa", [0, 1])
@pytest.mark.parametrize("path", ["numpy", "opencl"])
def test_kappa_and_g2(rng, kappa, path):
    a, b = cpi_frames(rng, 400, (4, 4), (3, 5), dtype=np.float32)
    res = correlate_arrays(a, b, kappa=kappa, path=path, chunk_frames=128)
    assert rel_err(flat(res), reference(a, b, kappa)) <= BOUND
    g2 = correlate_arrays(a, b, kappa=kappa, quantity="g2-1", path=path, chunk_frames=128)
    assert rel_err(flat(g2), reference(a, b, quantity="g2-1")) <= BOUND
    assert g2.quantity == "g2-1" and g2.g2_undefined == 0
    # pseudo-ghosts are of Gamma with kappa, also when g2 - 1 is stored
    np.testing.assert_allclose(g2.pseudo_ghost_a, res.pseudo_ghost_a, rtol=1e-9)


def test_g2_zero_mean_pixel_is_zero_and_counted(rng):
    a, b = cpi_frames(rng, 200, (3, 3), (2, 2), dtype=np.float32)
    a[:, 1, 1] = 0.0
    g2 = correlate_arrays(a, b, quantity="g2-1", path="numpy")
    assert g2.g2_undefined == 4
    assert np.all(g2.gamma[1, 1] == 0)
    assert np.isfinite(g2.gamma).all()


def test_1d_detectors_give_2d_gamma(rng):
    a, b = cpi_frames(rng, 500, (17,), (9,))
    for path in ("numpy", "opencl"):
        res = correlate_arrays(a, b, path=path, chunk_frames=100)
        assert res.gamma.shape == (17, 9)
        assert rel_err(res.gamma, reference(a, b)) <= BOUND
        assert res.pitch_a == (1.0, 1.0)


def test_incremental_updates_and_snapshots(rng):
    a, b = cpi_frames(rng, 900, (4, 3), (2, 5))
    sa, sb = ArraySource(a), ArraySource(b)
    la = resolve_layout("a", sa, None, Binning())
    lb = resolve_layout("b", sb, None, Binning())
    corr = Correlator(la, lb, np.uint16, np.uint16, path="numpy", chunk_frames=64)
    corr.update(a[:300], b[:300])
    first = corr.result()  # snapshot; the correlator goes on
    assert first.n_frames == 300
    assert rel_err(flat(first), reference(a[:300], b[:300])) <= 1e-5
    for k in range(300, 900, 137):  # frames arriving in odd-sized pieces
        corr.update(a[k : k + 137], b[k : k + 137])
    final = corr.result(copy=False)
    assert final.n_frames == 900
    assert rel_err(flat(final), reference(a, b)) <= 1e-5
    assert final.frame_sums_a.shape == (900,)
    with pytest.raises(Exception, match="finished"):
        corr.update(a[:1], b[:1])


def test_merge_of_two_disjoint_sets(rng):
    a, b = cpi_frames(rng, 600, (5,), (7,))
    a[400:] += np.uint16(30)  # a drift between the two sets
    parts = []
    for sl in (slice(0, 400), slice(400, 600)):
        sa = ArraySource(a[sl])
        la = resolve_layout("a", sa, None, Binning())
        lb = resolve_layout("b", ArraySource(b[sl]), None, Binning())
        c = Correlator(la, lb, np.uint16, np.uint16, path="numpy", chunk_frames=128)
        c.update(a[sl], b[sl])
        parts.append(c)
    m1, m2 = parts[0].acc.m, parts[1].acc.m
    merge_states(m1, parts[0].state, m2, parts[1].state)
    st: MomentState = parts[0].state
    assert st.n == 600
    gamma = m1.astype(np.float64) / st.n
    assert rel_err(gamma, reference(a, b)) <= 1e-5


def test_pseudo_ghost_identity_on_computed_gamma(rng):
    a, b = cpi_frames(rng, 3000, (6, 4), (5, 3))
    res = correlate_arrays(a, b, path="opencl", chunk_frames=512)
    g = res.gamma.astype(np.float64)
    ia = a.reshape(a.shape[0], -1).astype(np.float64)
    bb = b.reshape(b.shape[0], -1).astype(np.float64).sum(axis=1)  # B_B: per-frame sum of D_B
    expect = (ia * bb[:, None]).mean(0) - ia.mean(0) * bb.mean()  # <I_A B_B> - <I_A><B_B>
    assert rel_err(g.sum(axis=(2, 3)).reshape(-1), expect) <= BOUND
    assert rel_err(res.pseudo_ghost_a.reshape(-1), expect) <= BOUND
    ib = b.reshape(b.shape[0], -1).astype(np.float64)
    ba = ia.sum(axis=1)
    expect_b = (ib * ba[:, None]).mean(0) - ib.mean(0) * ba.mean()
    assert rel_err(g.sum(axis=(0, 1)).reshape(-1), expect_b) <= BOUND
    assert rel_err(res.pseudo_ghost_b.reshape(-1), expect_b) <= BOUND
    np.testing.assert_allclose(res.frame_sums_b, bb)
    np.testing.assert_allclose(res.mean_a, a.mean(0))


def test_rois_of_one_stack_equal_separate_stacks(rng):
    a, b = cpi_frames(rng, 300, (8, 6), (4, 4))
    sensor = np.zeros((300, 12, 20), dtype=np.uint16)
    sensor[:, 1:9, 2:8] = a
    sensor[:, 5:9, 13:17] = b
    one = correlate_arrays(sensor, roi_a=Roi(2, 1, 6, 8), roi_b=Roi(13, 5, 4, 4), path="numpy",
                           chunk_frames=64)
    two = correlate_arrays(a, b, path="numpy", chunk_frames=64)
    np.testing.assert_array_equal(one.gamma, two.gamma)
    assert one.layout_a["roi"] == [2, 1, 6, 8]


@pytest.mark.parametrize("mode", ["sum", "mean"])
def test_binning_matches_binned_reference(rng, mode):
    a, b = cpi_frames(rng, 500, (8, 12), (6, 6))
    binned = correlate_arrays(a, b, bin_a=Binning(2, 4, mode), bin_b=Binning(3, 3, mode),
                              pitch_a=(0.5, 0.25), pitch_b=6.5, path="opencl", chunk_frames=100)
    ra = a.astype(np.float64).reshape(500, 4, 2, 3, 4).sum(axis=(2, 4))
    rb = b.astype(np.float64).reshape(500, 2, 3, 2, 3).sum(axis=(2, 4))
    if mode == "mean":
        ra, rb = ra / 8, rb / 9
    assert binned.gamma.shape == (4, 3, 2, 2)
    assert rel_err(flat(binned), reference(ra, rb)) <= BOUND
    assert binned.pitch_a == (1.0, 1.0) and binned.pitch_b == (19.5, 19.5)
    np.testing.assert_allclose(binned.mean_a, ra.mean(0))


# ------------------------------------------------------------------------------------------------
# kernels, directly, against float64 NumPy on fresh random inputs
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "dtype,packed,roi,by,bx,mode",
    [
        (np.uint16, False, Roi(3, 2, 10, 6), 2, 5, "sum"),
        (np.uint8, False, Roi(0, 0, 13, 7), 1, 1, "sum"),
        (np.float32, False, Roi(1, 1, 12, 6), 3, 2, "mean"),
        (np.uint8, True, Roi(5, 1, 18, 4), 2, 3, "sum"),
    ],
)
def test_prepare_frames_kernel(rng, runtime, dtype, packed, roi, by, bx, mode):
    import pyopencl as cl

    n, h, w = 37, 9, 29
    if packed:
        bits = rng.integers(0, 2, size=(n, h, w), dtype=np.uint8)
        frames = np.packbits(bits, axis=-1)
        pixels = bits
    elif dtype == np.float32:
        frames = pixels = rng.standard_normal((n, h, w)).astype(np.float32) * 50 + 300
    else:
        frames = pixels = rng.integers(0, np.iinfo(dtype).max, size=(n, h, w), dtype=dtype)
    src = ArraySource(frames, packed_width=w if packed else None)
    lay = resolve_layout("a", src, roi, Binning(by, bx, mode))
    k_max = _round_up(n + 2, 16)
    det = _Detector(runtime, lay, src.dtype, n, k_max)
    shift = rng.standard_normal(lay.n_pix).astype(np.float32) * 10
    extra = rng.standard_normal((2, lay.n_pix)).astype(np.float32)
    det.upload(runtime.queue, frames, shift, extra, n, k_max)
    out = np.empty((k_max, det.ld), dtype=np.float32)
    cl.enqueue_copy(runtime.queue, out, det.x)
    crop = pixels[:, roi.y : roi.y + roi.h, roi.x : roi.x + roi.w].astype(np.float64)
    hb, wb = lay.shape
    ref = crop.reshape(n, hb, by, wb, bx).sum(axis=(2, 4)).reshape(n, -1)
    if mode == "mean":
        ref /= by * bx
    ref -= shift
    assert rel_err(out[:n, : lay.n_pix], ref) <= 1e-6
    np.testing.assert_array_equal(out[n : n + 2, : lay.n_pix], extra)
    assert not out[n + 2 :].any() and not out[:, lay.n_pix :].any()


@pytest.mark.parametrize("pa,pb,k", [(70, 130, 50), (64, 64, 16), (200, 33, 300)])
def test_accumulate_products_kernel(rng, runtime, pa, pb, k):
    """The tiled product, with several row bands, against float64 NumPy (accumulates)."""
    a = rng.standard_normal((k, pa)).astype(np.float32)
    b = rng.standard_normal((k, pb)).astype(np.float32)
    sa, sb = ArraySource(a), ArraySource(b)
    la = resolve_layout("a", sa, None, Binning())
    lb = resolve_layout("b", sb, None, Binning())
    acc = OpenCLAccumulator(runtime, la, lb, np.float32, np.float32, k,
                            band_bytes=4 * 64 * _round_up(pb, 64))
    assert len(acc.bands) == _round_up(pa, 64) // 64
    state = MomentState(pa, pb)
    terms = state.chunk_terms(np.zeros(pa), np.zeros(pb), k)
    acc.add(a, b, terms)
    acc.add(a, b, terms)
    got = acc.comoment(copy=False)
    ref = 2 * a.astype(np.float64).T @ b.astype(np.float64)
    assert rel_err(got, ref) <= 1e-5


@pytest.mark.parametrize("variant", ["tiled", "vec"])
def test_product_kernel_variants(rng, runtime, variant):
    """Both product kernels (GPU tiled, CPU vector), on a band inside a larger XA."""
    import pyopencl as cl

    from cpi_cl.correlation.opencl_path import ProductKernel

    k, lda, ldb, r0, rows = 48, 192, 128, 64, 128
    xa = rng.standard_normal((k, lda)).astype(np.float32)
    xb = rng.standard_normal((k, ldb)).astype(np.float32)
    m0 = rng.standard_normal((rows, ldb)).astype(np.float32)
    mf = cl.mem_flags
    bufs = [cl.Buffer(runtime.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=x)
            for x in (xa, xb, m0)]
    ProductKernel(runtime, variant)(k, bufs[0], lda, r0, rows, bufs[1], ldb, bufs[2])
    got = np.empty_like(m0)
    cl.enqueue_copy(runtime.queue, got, bufs[2])
    ref = m0 + xa[:, r0 : r0 + rows].astype(np.float64).T @ xb.astype(np.float64)
    assert rel_err(got, ref) <= 1e-5


@pytest.mark.parametrize("method", ["workitemloops", "loopvec"])
def test_opencl_under_each_pocl_work_group_method(rng, tmp_path, method):
    """PoCL's work-group methods must give the same result (fresh process). PoCL 3.0 knows
    'loopvec' and 'workitemloops' ('cbs' came later and falls back to 'auto' here)."""
    import os
    import subprocess
    import sys

    seed = int(rng.integers(2**62))
    code = (
        "import numpy as np\n"
        f"g = np.random.default_rng({seed})\n"
        "from cpi_cl.correlation import correlate_arrays\n"
        "from tests.test_correlation_numerics import cpi_frames, reference, flat\n"
        "from tests.helpers import rel_err\n"
        "a, b = cpi_frames(g, 300, (5, 7), (6, 3))\n"
        "r = correlate_arrays(a, b, path='opencl', chunk_frames=100)\n"
        "e = rel_err(flat(r), reference(a, b))\n"
        "print(e)\n"
        "assert e <= 1e-4\n"
        "import pyopencl as cl\n"
        "from cpi_cl.opencl.runtime import default_runtime\n"
        "from cpi_cl.correlation.opencl_path import ProductKernel\n"
        "rt = default_runtime()\n"
        "xa = g.standard_normal((32, 128)).astype(np.float32)\n"
        "xb = g.standard_normal((32, 192)).astype(np.float32)\n"
        "for variant in ('tiled', 'vec'):\n"
        "    mf = cl.mem_flags\n"
        "    a = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=xa)\n"
        "    b = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=xb)\n"
        "    m = cl.Buffer(rt.context, mf.READ_WRITE | mf.COPY_HOST_PTR,\n"
        "                  hostbuf=np.zeros((128, 192), np.float32))\n"
        "    ProductKernel(rt, variant)(32, a, 128, 0, 128, b, 192, m)\n"
        "    out = np.empty((128, 192), np.float32)\n"
        "    cl.enqueue_copy(rt.queue, out, m)\n"
        "    ref = xa.astype(np.float64).T @ xb.astype(np.float64)\n"
        "    assert rel_err(out, ref) <= 1e-5, variant\n"
    )
    env = dict(os.environ, POCL_WORK_GROUP_METHOD=method, POCL_KERNEL_CACHE="0")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-c", code], env=env, cwd=root, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Unknown work group generation method" not in proc.stderr
