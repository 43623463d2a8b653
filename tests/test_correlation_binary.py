"""Exact popcount correlation of 1-bit frames (cpi_cl/correlation/binary.py, kernels/popcount.cl).

Counts are checked for exact integer equality against ``np.dot`` on int64 0/1 frames, on fresh
random shapes, frame counts (below 64, not a multiple of 64, across the CPU kernel's flush of
31 x 4 x 8 words) and densities (all-zero and all-one frames included), for the CPU kernel and
the GPU kernel (64- and 32-bit words; it runs on PoCL as well). Gamma is checked against the
float64 definition and against the float correlation path on the same frames as float32.
"""

from __future__ import annotations

import numpy as np
import pytest

from cpi_cl.correlation import binary
from cpi_cl.correlation.binary import (
    BinaryCorrelator,
    CooccurrenceCounter,
    correlate_binary,
    pack_frames,
    unpack_words,
    use_popcount,
)
from cpi_cl.correlation.correlator import correlate_arrays, correlate_sources, feed_frames
from cpi_cl.correlation.sources import ArraySource
from cpi_cl.errors import CPIError, FramesError
from cpi_cl.model.layout import Binning, Roi, resolve_layout
from tests.helpers import rel_err

KERNELS = (("vec", 64), ("tiled", 64), ("tiled", 32))


def reference_counts(a: np.ndarray, b: np.ndarray):
    n = a.shape[0]
    x, y = a.reshape(n, -1).astype(np.int64), b.reshape(n, -1).astype(np.int64)
    return np.dot(x.T, y), x.sum(axis=0), y.sum(axis=0)


def gamma64(a: np.ndarray, b: np.ndarray, kappa: int) -> np.ndarray:
    n = a.shape[0]
    x, y = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    g = x.T @ y / n - kappa * np.outer(x.mean(axis=0), y.mean(axis=0))
    return g.reshape((*a.shape[1:], *b.shape[1:]))


def speckle_frames(rng, n: int, shape: tuple[int, ...], rate_a: float, rate_b: float):
    """Binary frames of the same chaotic-light intensity (speckle 3 pixels wide) in both arms:
    photon detections with probability ``rate * I / <I>`` (clipped to 1)."""
    pad = [s + 2 for s in shape]
    field = rng.standard_normal((n, *pad)) + 1j * rng.standard_normal((n, *pad))
    smooth = np.zeros((n, *shape), dtype=complex)
    if len(shape) == 1:
        for d in range(3):
            smooth += field[:, d : d + shape[0]]
    else:
        for dy in range(3):
            for dx in range(3):
                smooth += field[:, dy : dy + shape[0], dx : dx + shape[1]]
    inten = np.abs(smooth) ** 2
    inten /= inten.mean()
    a = rng.random(inten.shape) < np.minimum(1.0, rate_a * inten)
    b = rng.random(inten.shape) < np.minimum(1.0, rate_b * inten)
    return a, b


def binned64(frames: np.ndarray, by: int, bx: int, mode: str) -> np.ndarray:
    n, h, w = frames.shape
    x = frames.astype(np.float64).reshape(n, h // by, by, w // bx, bx).sum(axis=(2, 4))
    return (x / (by * bx) if mode == "mean" else x).reshape(n, -1)


def quantity64(x: np.ndarray, y: np.ndarray, kappa: int = 1, quantity: str = "gamma",
               differential: bool = False) -> np.ndarray:
    """The float64 definitions of :mod:`cpi_cl.correlation.correlator` for binned frames
    ``x [N, P_A]``, ``y [N, P_B]``."""
    n = x.shape[0]
    ma, mb = x.mean(axis=0), y.mean(axis=0)
    g = x.T @ y / n - kappa * np.outer(ma, mb)
    if differential:
        s_a, s_b = x.sum(axis=1), y.sum(axis=1)
        k_a, k_b = ma / s_b.mean(), mb / s_a.mean()
        g = (x.T @ y / n - np.outer(k_a, y.T @ s_b / n) - np.outer(x.T @ s_a / n, k_b)
             + np.outer(k_a, k_b) * (s_a @ s_b / n))
    if quantity == "g2-1":
        g = (g if kappa == 1 else g - np.outer(ma, mb)) / np.outer(ma, mb)
    return g


def random_shape(rng, ndim: int) -> tuple[int, ...]:
    return tuple(int(v) for v in rng.integers(1, 10, size=ndim))


# ------------------------------------------------------------------------------------------------
def test_packing_puts_frame_64w_plus_j_in_bit_j_of_word_w(rng):
    n = int(rng.integers(1, 300))
    frames = rng.random((n, 3, 4)) < 0.5
    words = pack_frames(frames)
    assert words.dtype == np.uint64 and words.shape == (12, -(-n // 64))
    t = int(rng.integers(0, n))
    p = int(rng.integers(0, 12))
    bit = (int(words[p, t // 64]) >> (t % 64)) & 1
    assert bit == int(frames[t].reshape(-1)[p])
    # zero padding past the last frame, and the round trip
    if n % 64:
        assert int(words[:, -1].max()) >> (n % 64) == 0
    np.testing.assert_array_equal(unpack_words(words, n), frames.reshape(n, -1))


@pytest.mark.parametrize("variant,word_bits", KERNELS)
def test_counts_equal_numpy_exactly(rng, runtime, variant, word_bits):
    for case in range(6):
        ndim = int(rng.integers(1, 3))
        sa, sb = random_shape(rng, ndim), random_shape(rng, ndim)
        n = int(rng.choice([int(rng.integers(1, 64)), 64, int(rng.integers(65, 700))]))
        density = [0.0, 1.0, float(rng.random()), float(rng.random())][case % 4]
        a = rng.random((n, *sa)) < density
        b = rng.random((n, *sb)) < float(rng.random())
        block = int(rng.integers(1, n + 1))
        print(f"case {case}: A {sa} B {sb} N {n} density {density:.2f} block {block}")
        res = correlate_binary(a, b, runtime=runtime, variant=variant, word_bits=word_bits,
                               block_frames=block)
        c, s_a, s_b = reference_counts(a, b)
        assert res.counts.dtype == np.uint32  # exact below 2^32 frames
        np.testing.assert_array_equal(res.counts, c)
        np.testing.assert_array_equal(res.sum_a, s_a)
        np.testing.assert_array_equal(res.sum_b, s_b)
        assert res.n_frames == n and res.gamma.shape == (*sa, *sb)


@pytest.mark.parametrize("variant,word_bits", KERNELS)
def test_counts_past_the_flush_of_the_byte_sums(runtime, variant, word_bits):
    """All-one frames: every byte partial sum reaches its bound (31 steps x 8); 70001 frames
    cross the CPU kernel's flush of 31 x 4 x 8 words (63488 frames) once."""
    n = 70001
    a = np.ones((n, 2, 3), dtype=bool)
    b = np.ones((n, 3), dtype=np.uint8)
    b[::3, 1] = 0
    res = correlate_binary(a, b[:, None, :], runtime=runtime, variant=variant,
                           word_bits=word_bits, block_frames=n)
    c, _, s_b = reference_counts(a, b)
    np.testing.assert_array_equal(res.counts, c)
    np.testing.assert_array_equal(res.sum_b, s_b)
    assert int(res.counts.max()) == n


def test_cpu_kernel_column_bands_and_row_bands(rng, runtime):
    """The CPU kernel over columns of C in bands of TB (the smallest band) and over rows of C in
    several device buffers gives the same exact counts."""
    n = int(rng.integers(65, 400))
    pa, pb = int(rng.integers(9, 40)), int(rng.integers(9, 40))
    a = rng.random((n, pa)) < 0.5
    b = rng.random((n, pb)) < 0.5
    counter = CooccurrenceCounter(runtime, pa, pb, variant="vec", col_band_bytes=1,
                                  band_bytes=4 * 8 * pb)
    try:
        assert len(counter.bands) > 1
        half = n // 2
        counter.add(pack_frames(a[:half]), pack_frames(b[:half]), half)
        counter.add(pack_frames(a[half:]), pack_frames(b[half:]), n - half)
        np.testing.assert_array_equal(counter.counts(), reference_counts(a, b)[0])
    finally:
        counter.release()


def test_all_zero_frames_give_zero_counts_and_gamma(runtime):
    a = np.zeros((130, 4, 5), dtype=bool)
    res = correlate_binary(a, a[:, :2], runtime=runtime, block_frames=64)
    assert not res.counts.any() and not res.sum_a.any()
    assert not res.gamma.any() and res.gamma.shape == (4, 5, 2, 5)


def test_device_counts_merge_into_int64_before_their_bound(rng, runtime, monkeypatch):
    """The host merge that keeps uint32 device counts exact past 2^32 frames, exercised by
    lowering the bound to 100 frames (blocks of 64: a merge before every second block)."""
    monkeypatch.setattr(binary, "DEVICE_COUNT_LIMIT", 100)
    n = 64 * 5 + 17
    a = rng.random((n, 6)) < 0.4
    b = rng.random((n, 5)) < 0.7
    res = correlate_binary(a, b, runtime=runtime, block_frames=64)
    c, s_a, _ = reference_counts(a, b)
    assert res.counts.dtype == np.int64  # merged on the host
    np.testing.assert_array_equal(res.counts, c)
    np.testing.assert_array_equal(res.sum_a, s_a)
    with pytest.raises(CPIError, match="exact range"):
        counter = CooccurrenceCounter(runtime, 6, 5)
        try:
            words = pack_frames(np.ones((128, 6), dtype=bool))
            counter.add(words, pack_frames(np.ones((128, 5), dtype=bool)), 128)
        finally:
            counter.release()


@pytest.mark.parametrize("kappa", [0, 1])
def test_gamma_matches_float64_and_the_float_path(rng, runtime, kappa):
    ndim = int(rng.integers(1, 3))
    shape = random_shape(rng, ndim) if ndim == 1 else (int(rng.integers(3, 8)),
                                                        int(rng.integers(3, 8)))
    n = int(rng.integers(2000, 6000))
    a, b = speckle_frames(rng, n, shape, float(rng.uniform(0.05, 0.5)),
                          float(rng.uniform(0.05, 0.5)))
    print(f"shape {shape} N {n}")
    res = correlate_binary(a, b, kappa=kappa, runtime=runtime, block_frames=1000)
    truth = gamma64(a, b, kappa)
    err64 = rel_err(res.gamma, truth)
    fl = correlate_arrays(a.astype(np.float32), b.astype(np.float32), kappa=kappa,
                          path="numpy", hash_inputs=False)
    err_float = rel_err(res.gamma, fl.gamma)
    print(f"popcount vs float64 {err64:.2e}, vs float path {err_float:.2e}, float path vs "
          f"float64 {rel_err(fl.gamma, truth):.2e}")
    assert res.gamma.shape == fl.gamma.shape == truth.shape
    assert res.gamma.dtype == np.float32
    assert err64 <= 2e-7  # one float32 rounding of the exactly computed value
    # the float path is itself ~1e-6 from the definition on binary frames (float32 products):
    # the two paths agree to 1e-6 beyond that error of the float path's own
    assert err_float <= 1e-6 + rel_err(fl.gamma, truth)
    g64 = correlate_binary(a, b, kappa=kappa, runtime=runtime, dtype=np.float64).gamma
    assert rel_err(g64, truth) <= 1e-12


def test_two_rois_of_one_stack_and_packed_rows(rng, runtime):
    n = int(rng.integers(100, 400))
    frames = rng.random((n, 6, 13)) < 0.3
    roi_a, roi_b = Roi(1, 0, 5, 4), Roi(6, 2, 7, 4)
    res = correlate_binary(frames, roi_a=roi_a, roi_b=roi_b, runtime=runtime)
    a, b = frames[:, 0:4, 1:6], frames[:, 2:6, 6:13]
    np.testing.assert_array_equal(res.counts, reference_counts(a, b)[0])
    packed = np.packbits(frames, axis=-1)  # the bit-packed file format: MSB first along x
    res_p = correlate_binary(packed, packed, roi_a=roi_a, roi_b=roi_b, runtime=runtime,
                             packed_width_a=13, packed_width_b=13)
    np.testing.assert_array_equal(res_p.counts, res.counts)
    np.testing.assert_array_equal(res_p.gamma, res.gamma)


# ------------------------------------------------------------------------------------------------
# the Correlator-compatible driver (what correlate_sources runs for 1-bit inputs)
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("options", [{}, {"kappa": 0}, {"quantity": "g2-1"},
                                     {"differential": True}])
def test_binary_correlator_equals_the_float_correlator(rng, runtime, options):
    n = int(rng.integers(1500, 3000))
    a, b = speckle_frames(rng, n, (8, 12), 0.3, 0.2)
    b = b[:, :6, :]
    roi = Roi(0, 2, 12, 6)
    bin_a = Binning(2, 2, mode=str(rng.choice(["sum", "mean"])))
    bin_b = Binning(1, 2)
    src_a = ArraySource(np.packbits(a, axis=-1), packed_width=12)  # bit-packed file layout
    src_b = ArraySource(b)
    la = resolve_layout("a", src_a, roi, bin_a)
    lb = resolve_layout("b", src_b, None, bin_b)
    chunk = int(rng.integers(100, 900))
    corr = BinaryCorrelator(la, lb, src_a.dtype, src_b.dtype, runtime=runtime,
                            chunk_frames=chunk, **options)
    feed_frames(corr, src_a, src_b, 0, n)
    got = corr.result(copy=False)
    fa = ArraySource(a.astype(np.float32))
    ref = correlate_sources(fa, ArraySource(b.astype(np.float32)),
                            resolve_layout("a", fa, roi, bin_a), lb, path="numpy",
                            hash_inputs=False, **options)
    truth = quantity64(binned64(a[:, 2:8, :], 2, 2, bin_a.mode), binned64(b, 1, 2, "sum"),
                       **options).reshape(got.gamma.shape)
    err, err_ref = rel_err(got.gamma, truth), rel_err(ref.gamma, truth)
    print(f"N {n} chunk {chunk} {bin_a.mode} {options}: popcount vs float64 {err:.2e}, float "
          f"path vs float64 {err_ref:.2e}")
    assert got.gamma.shape == ref.gamma.shape == (3, 6, 6, 6)
    assert got.gamma.dtype == np.float32 and got.n_frames == n
    assert err <= 2e-7 if not options.get("differential") else err <= 1e-6
    assert rel_err(got.gamma, ref.gamma) <= 1e-6 + err_ref
    np.testing.assert_allclose(got.mean_a, ref.mean_a, rtol=1e-12)
    np.testing.assert_allclose(got.mean_b, ref.mean_b, rtol=1e-12)
    np.testing.assert_array_equal(got.frame_sums_a, ref.frame_sums_a)
    np.testing.assert_array_equal(got.frame_sums_b, ref.frame_sums_b)
    assert rel_err(got.pseudo_ghost_a, ref.pseudo_ghost_a) <= 1e-5
    assert got.layout_a == {**ref.layout_a, "bit_packed": True}
    assert got.layout_b == ref.layout_b and got.pitch_a == ref.pitch_a
    assert got.compute_path == "opencl-popcount" and got.g2_undefined == ref.g2_undefined
    assert set(got.buckets) == set(ref.buckets)
    assert got.stats["word_ops"] > 0
    assert {"seconds", "frames_per_s", "gflops"} <= set(got.stats)  # what the CLI prints
    ds = got.to_dataset()
    assert ds.gamma.shape == got.gamma.shape


def test_binary_correlator_streams_exactly_whatever_the_split(rng, runtime):
    n = int(rng.integers(200, 500))
    frames = (rng.random((n, 5, 7)) < 0.4).astype(np.uint8)
    src = ArraySource(frames)
    la = resolve_layout("a", src, Roi(0, 0, 3, 5), Binning())
    lb = resolve_layout("b", src, Roi(3, 0, 4, 5), Binning())
    one = BinaryCorrelator(la, lb, runtime=runtime, chunk_frames=n)
    one.update(frames)
    many = BinaryCorrelator(la, lb, runtime=runtime, chunk_frames=int(rng.integers(1, 80)))
    cut = int(rng.integers(1, n))
    many.update(frames[:cut])
    many.update(frames[cut:])
    c1, c2 = one.counts(), many.counts()
    for x, y in zip(c1, c2, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(one.result().gamma, many.result().gamma)
    # the float accumulator's interface (the live service merges co-moments with the state)
    m = many.acc.comoment(copy=True)
    truth = gamma64(frames[:, :, 0:3], frames[:, :, 3:7], 1).reshape(m.shape) * n
    assert m.dtype == np.float32 and rel_err(m, truth) <= 2e-7
    np.testing.assert_allclose(many.state.mean_a, frames[:, :, 0:3].reshape(n, -1).mean(axis=0),
                               rtol=1e-12)
    one.close()
    many.close()


def test_results_of_disjoint_frames_add_exactly(rng, runtime):
    n = int(rng.integers(100, 300))
    a, b = speckle_frames(rng, n, (4, 5), 0.3, 0.3)
    cut = int(rng.integers(1, n))
    whole = correlate_binary(a, b, runtime=runtime, dtype=np.float64)
    parts = (correlate_binary(a[:cut], b[:cut], runtime=runtime, dtype=np.float64)
             + correlate_binary(a[cut:], b[cut:], runtime=runtime, dtype=np.float64))
    np.testing.assert_array_equal(parts.counts, whole.counts)
    np.testing.assert_array_equal(parts.sum_b, whole.sum_b)
    assert parts.n_frames == n
    np.testing.assert_array_equal(parts.gamma, whole.gamma)
    with pytest.raises(FramesError, match="different detectors"):
        _ = whole + correlate_binary(a[:, :2], b, runtime=runtime, dtype=np.float64)


def test_use_popcount_rule():
    packed = ArraySource(np.zeros((3, 4, 2), np.uint8), packed_width=10)
    flags = ArraySource(np.zeros((3, 4, 10), bool))
    counts8 = ArraySource(np.zeros((3, 4, 10), np.uint8))
    counts16 = ArraySource(np.zeros((3, 4, 10), np.uint16))
    assert use_popcount("auto", packed, flags)
    assert use_popcount("auto", packed)
    assert not use_popcount("auto", packed, counts8)  # uint8 counts are not declared 1-bit
    assert not use_popcount("numpy", packed, flags)
    assert use_popcount("popcount", counts8)
    with pytest.raises(FramesError, match="popcount"):
        use_popcount("popcount", counts16)


# ------------------------------------------------------------------------------------------------
# hostile inputs
# ------------------------------------------------------------------------------------------------
def test_hostile_inputs_raise_typed_errors(rng, runtime):
    a = rng.random((70, 3, 3)) < 0.5
    with pytest.raises(FramesError, match="same number of frames"):
        correlate_binary(a, a[:69], runtime=runtime)
    with pytest.raises(FramesError, match="dtype float32"):
        correlate_binary(a.astype(np.float32), a, runtime=runtime)
    bad = a.astype(np.uint8)
    bad[5, 1, 1] = 2
    with pytest.raises(FramesError, match="only 0 and 1"):
        correlate_binary(a, bad, runtime=runtime)
    with pytest.raises(FramesError, match="only 0 and 1"):
        correlate_binary(-a.astype(np.int16), a, runtime=runtime)
    with pytest.raises(FramesError, match="1D or both image"):
        correlate_binary(a, a[:, 0, :], runtime=runtime)
    with pytest.raises(FramesError, match="empty"):
        correlate_binary(a[:0], a[:0], runtime=runtime)
    with pytest.raises(FramesError, match="outside"):
        correlate_binary(a, roi_a=Roi(0, 0, 4, 3), roi_b=Roi(0, 0, 1, 1), runtime=runtime)
    with pytest.raises(FramesError, match="bytes per row"):
        correlate_binary(np.packbits(a, axis=-1), a, packed_width_a=9, runtime=runtime)
    with pytest.raises(CPIError, match="kappa"):
        correlate_binary(a, a, kappa=2, runtime=runtime)
    with pytest.raises(CPIError, match="variant"):
        correlate_binary(a, a, variant="fast", runtime=runtime)
    with pytest.raises(FramesError, match="object"):
        pack_frames(np.array([[None]] * 3, dtype=object).reshape(3, 1))
    counter = CooccurrenceCounter(runtime, 9, 9)
    try:
        with pytest.raises(CPIError, match="uint64"):
            counter.add(pack_frames(a).astype(np.int64), pack_frames(a), 70)
        with pytest.raises(FramesError, match="cannot hold"):
            counter.add(pack_frames(a), pack_frames(a), 129)
    finally:
        counter.release()
    # the driver: declared dtype, values read from the frames, the float correlator's checks
    src16 = ArraySource(np.zeros((4, 3, 3), np.uint16))
    lay16 = resolve_layout("a", src16, None, Binning())
    with pytest.raises(FramesError, match="uint16"):
        BinaryCorrelator(lay16, lay16, np.uint16, np.uint16, runtime=runtime)
    src = ArraySource(bad)
    lay = resolve_layout("a", src, None, Binning())
    corr = BinaryCorrelator(lay, lay, runtime=runtime, chunk_frames=64)
    try:
        with pytest.raises(FramesError, match="frame 5 has values other than 0 and 1"):
            corr.update(bad)
        with pytest.raises(FramesError, match="same number of frames"):
            corr.update(a.astype(np.uint8), a[:3].astype(np.uint8))
        with pytest.raises(FramesError, match="no frames have been correlated"):
            corr.result()
        with pytest.raises(CPIError, match="differential"):
            BinaryCorrelator(lay, lay, runtime=runtime, kappa=0, differential=True)
    finally:
        corr.close()


def test_cpi_cl_correlate_takes_the_popcount_path_for_one_bit_frames(tmp_path, rng):
    """``cpi-cl correlate`` on bit-packed frames runs the exact popcount path by itself (``auto``),
    ``--path popcount`` forces it for uint8 0/1 frames; both equal the float64 definition."""
    from cpi_cl.cli.main import main
    from cpi_cl.correlation import read_result

    n, (h, w) = int(rng.integers(70, 200)), (4, 9)
    a = (rng.random((n, h, w)) < 0.3).astype(np.uint8)
    b = (rng.random((n, h, w)) < 0.4).astype(np.uint8)
    fa, fb = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    want = (fa.T @ fb / n - np.outer(fa.mean(0), fb.mean(0))).reshape(h, w, h, w)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    np.save(tmp_path / "pa.npy", np.packbits(a, axis=-1))
    np.save(tmp_path / "pb.npy", np.packbits(b, axis=-1))
    runs = {"packed": [str(tmp_path / "pa.npy"), str(tmp_path / "pb.npy"), "--bit-packed", str(w)],
            "forced": [str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--path", "popcount"]}
    for name, args in runs.items():
        out = tmp_path / f"{name}.h5"
        assert main(["correlate", *args, "-o", str(out), "--pitch-a", "1", "--pitch-b", "1",
                     "--quiet"]) == 0
        res = read_result(out)
        assert res.compute_path == "opencl-popcount", (name, res.compute_path)
        assert np.linalg.norm(res.gamma - want) <= 2e-7 * np.linalg.norm(want), name
