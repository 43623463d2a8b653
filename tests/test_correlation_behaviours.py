"""Behaviours no other test pinned (issue "Reliability round 3", item 1), each checked against
an independent float64 (or exact integer) reference on fresh random inputs:

1. the GPU variant of the popcount kernel (forced with ``CPI_CL_FORCE_GPU_PATH``) counts every
   row band of the co-occurrence matrix, a partial last band included, exactly;
2. a deflated ``.npz`` of frames read from a later frame ``f0 > 0`` onwards gives exactly
   ``frames[f0:f1]`` (and a partial correlation over ``[f0, f1)`` uses exactly those frames);
3. partial moments whose frame ranges overlap (frames counted twice) are refused;
4. a live journal record that straddles the checkpoint adds only its frames after it.
"""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
from cpi_cl.server.live.moments import JOURNAL, Moments, finish_gamma

from cpi_cl.correlation import ArraySource, Binning, open_frames, resolve_layout
from cpi_cl.correlation.binary import BinaryCorrelator, CooccurrenceCounter, pack_frames
from cpi_cl.correlation.correlator import feed_frames
from cpi_cl.correlation.partial import (
    correlate_range,
    merge_partial_files,
    merge_partials,
    save_partial,
)
from cpi_cl.correlation.sources import NpzStreamSource
from cpi_cl.errors import CPIError
from cpi_cl.opencl.runtime import FORCE_GPU_PATH_ENV, create_runtime
from tests.helpers import rel_err


# ------------------------------------------------------------------------------------------------
# float64 / integer references (never the code under test)
# ------------------------------------------------------------------------------------------------
def counts64(a: np.ndarray, b: np.ndarray):
    """Exact ``C = sum_t a_t b_t^T``, ``S_A``, ``S_B`` of 0/1 frames (int64)."""
    n = a.shape[0]
    x, y = a.reshape(n, -1).astype(np.int64), b.reshape(n, -1).astype(np.int64)
    return x.T @ y, x.sum(axis=0), y.sum(axis=0)


def comoment64(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The centred co-moment ``M = sum_t (a_t - <a>)(b_t - <b>)^T`` in float64."""
    n = a.shape[0]
    x, y = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    x -= x.mean(axis=0)
    y -= y.mean(axis=0)
    return x.T @ y


def gamma64(a: np.ndarray, b: np.ndarray, kappa: int = 1) -> np.ndarray:
    """``Gamma = <I_A I_B> - kappa <I_A><I_B>`` [P_A, P_B] in float64."""
    n = a.shape[0]
    x, y = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    return x.T @ y / n - kappa * np.outer(x.mean(axis=0), y.mean(axis=0))


def layout(name: str, frames: np.ndarray):
    return resolve_layout(name, ArraySource(frames[:1]), None, Binning())


# ------------------------------------------------------------------------------------------------
# 1. the GPU popcount kernel over several row bands
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def gpu_runtime():
    """A fresh runtime created with ``CPI_CL_FORCE_GPU_PATH=1`` (read at creation), so that
    the popcount counter picks its GPU variant (``tiled``) on this CPU device."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(FORCE_GPU_PATH_ENV, "1")
        rt = create_runtime()
    assert not rt.is_cpu and "forced" in rt.host_path()
    return rt


def band_plan(rt, word_bits: int, rng) -> tuple[int, int, int]:
    """``(p_a, p_b, band_bytes)``: bands of two row tiles of the GPU kernel, and ``p_a`` rows
    padded to five row tiles, so the counts take 3 device bands, the last a partial one (one
    tile of buffer) with fewer real rows than its tile."""
    probe = CooccurrenceCounter(rt, 1, 1, word_bits=word_bits)
    try:
        assert probe.variant == "tiled"
        lx, ly = probe.local
    finally:
        probe.release()
    row_tile, col_tile = 4 * ly, 4 * lx
    p_a = 4 * row_tile + int(rng.integers(1, row_tile))  # inside the fifth tile, not its end
    p_b = int(rng.integers(5, 3 * col_tile))
    ldb = -(-p_b // col_tile) * col_tile
    return p_a, p_b, 4 * (2 * row_tile) * ldb


@pytest.mark.parametrize("word_bits", [64, 32])
def test_gpu_popcount_counts_every_row_band_exactly(rng, gpu_runtime, word_bits):
    """With the GPU kernel variants forced, the co-occurrence counts computed over >= 3 row
    bands of ``C`` (the last one partial) equal the integer products of the 1-bit frames in
    every row, for two blocks of frames (the second not a whole number of words)."""
    p_a, p_b, band_bytes = band_plan(gpu_runtime, word_bits, rng)
    n1, n2 = 64 * int(rng.integers(1, 4)), int(rng.integers(1, 200))
    n = n1 + n2
    a = rng.random((n, p_a)) < float(rng.uniform(0.2, 0.8))
    b = rng.random((n, p_b)) < float(rng.uniform(0.2, 0.8))
    print(f"P_A {p_a} P_B {p_b} N {n1}+{n2} band_bytes {band_bytes}")
    counter = CooccurrenceCounter(gpu_runtime, p_a, p_b, word_bits=word_bits,
                                  band_bytes=band_bytes)
    try:
        assert counter.variant == "tiled"
        starts = [r0 for r0, _, _ in counter.bands]
        sizes = [rows for _, rows, _ in counter.bands]
        assert len(counter.bands) >= 3, counter.bands
        assert sizes[-1] < sizes[0] and p_a - starts[-1] < sizes[-1]  # partial last band
        counter.add(pack_frames(a[:n1]), pack_frames(b[:n1]), n1)
        counter.add(pack_frames(a[n1:]), pack_frames(b[n1:]), n2)
        c, s_a, s_b = counts64(a, b)
        got = counter.counts()
        assert got.shape == c.shape
        for r0, r1 in zip(starts, [*starts[1:], p_a], strict=True):  # band by band
            np.testing.assert_array_equal(got[r0:r1], c[r0:r1], err_msg=f"band at row {r0}")
        np.testing.assert_array_equal(counter.sum_a, s_a)
        np.testing.assert_array_equal(counter.sum_b, s_b)
    finally:
        counter.release()


def test_gpu_popcount_correlator_gamma_over_row_bands(rng, gpu_runtime):
    """The popcount correlator on the forced GPU variant, its counts in >= 3 row bands: exact
    counts of 2D frames and Gamma equal to the float64 definition (rounded once to float32)."""
    p_a, p_b, band_bytes = band_plan(gpu_runtime, 64, rng)
    # D_A as an image sensor of p_a' >= p_a pixels (h x w), D_B of p_b
    w_a = int(rng.integers(5, 12))
    h_a = -(-p_a // w_a)
    n = int(rng.integers(100, 400))
    a = (rng.random((n, h_a, w_a)) < 0.3).astype(np.uint8)
    b = (rng.random((n, 1, p_b)) < 0.6).astype(np.uint8)
    corr = BinaryCorrelator(layout("a", a), layout("b", b), runtime=gpu_runtime,
                            band_bytes=band_bytes, chunk_frames=int(rng.integers(40, 100)))
    try:
        assert corr.counter.variant == "tiled" and len(corr.counter.bands) >= 3
        feed_frames(corr, ArraySource(a), ArraySource(b), 0, n)
        c, _, _ = corr.counts()
        np.testing.assert_array_equal(c, counts64(a, b)[0])
        res = corr.result()
    finally:
        corr.close()
    assert rel_err(res.gamma.reshape(h_a * w_a, p_b), gamma64(a, b)) <= 1e-6


# ------------------------------------------------------------------------------------------------
# 2. a deflated .npz read from a later frame onwards
# ------------------------------------------------------------------------------------------------
def deflated_frames(tmp_path, rng):
    """Two detectors' frames in one ``np.savez_compressed`` file (members ``a``, ``b``), and
    the raw byte offset (in the ``.npy`` member, header included) of frame ``k`` of ``a``."""
    n = int(rng.integers(60, 90))
    a = rng.integers(0, 4096, (n, 16, 24)).astype(np.uint16)  # 768 B a frame, hardly compressible
    b = rng.integers(0, 4096, (n, 4, 5)).astype(np.uint16)
    path = tmp_path / "frames.npz"
    np.savez_compressed(path, a=a, b=b)
    with zipfile.ZipFile(path) as z:
        zi = z.getinfo("a.npy")
        assert zi.compress_type == zipfile.ZIP_DEFLATED
        with z.open(zi) as fh:
            raw = fh.read()
    hlen = len(raw) - a.nbytes
    return path, a, b, hlen


def second_block_frame(a: np.ndarray, hlen: int, rng) -> int:
    """A frame that starts inside the member's second deflate block: zlib (memLevel 8) ends a
    block after 16383 symbols, and these frames are almost all literals (one symbol a byte),
    so the second block holds raw bytes ~16.9-33.8 KiB (measured by walking the blocks of
    such files); a frame starting at 20-28 KiB is well inside it (and past the first pieces
    of 4096 compressed bytes that ``zipfile`` inflates at a time)."""
    fb = a[0].nbytes
    lo, hi = -(-(20 << 10) - hlen) // fb, ((28 << 10) - hlen) // fb
    assert 0 < lo <= hi < a.shape[0]
    return int(rng.integers(lo, hi + 1))


def test_deflated_npz_reads_from_a_later_frame_exactly(tmp_path, rng):
    """A deflated ``.npz`` opened with ``open_frames`` and read first at frames ``[f0, f1)``
    with ``f0 > 0`` gives exactly ``frames[f0:f1]``: for f0 = 1, f0 inside the second deflate
    block, a later random f0 and the last frame; each on a fresh source, then all on one source
    in a shuffled order (going back restarts the stream)."""
    path, a, _, hlen = deflated_frames(tmp_path, rng)
    n = a.shape[0]
    f0s = [1, second_block_frame(a, hlen, rng), int(rng.integers(2, n - 1)), n - 1]
    ranges = [(f0, int(rng.integers(f0 + 1, n + 1))) for f0 in f0s]
    print(f"N {n} header {hlen} B ranges {ranges}")
    for f0, f1 in ranges:
        with open_frames(f"{path}::a") as src:
            assert isinstance(src, NpzStreamSource)  # the deflated (sequential) reader
            got = src.read(f0, f1)
            np.testing.assert_array_equal(got, a[f0:f1], err_msg=f"frames {f0}:{f1}")
            if f1 < n:  # and it goes on from where it stopped
                np.testing.assert_array_equal(src.read(f1, n), a[f1:n])
    order = list(rng.permutation(len(ranges)))
    with open_frames(f"{path}::a") as src:
        for i in order:
            f0, f1 = ranges[i]
            np.testing.assert_array_equal(src.read(f0, f1), a[f0:f1], err_msg=f"{f0}:{f1}")


def test_deflated_npz_partial_correlation_uses_frames_f0_to_f1(tmp_path, rng):
    """A partial correlation over frames ``[f0, f1)`` of a deflated ``.npz`` (two members, one
    per detector; f0 inside the second deflate block; small chunks): its frame sums are
    exactly those of ``frames[f0:f1]`` and its co-moment the float64 one of those frames."""
    path, a, b, hlen = deflated_frames(tmp_path, rng)
    n = a.shape[0]
    f0 = second_block_frame(a, hlen, rng)
    f1 = int(rng.integers(f0 + 5, n + 1))
    sa, sb = open_frames(f"{path}::a"), open_frames(f"{path}::b")
    try:
        assert isinstance(sa, NpzStreamSource) and isinstance(sb, NpzStreamSource)
        p = correlate_range(sa, sb, layout("a", a), layout("b", b), f0, f1, path="numpy",
                            chunk_frames=int(rng.integers(3, 9)))
    finally:
        sa.close()
        sb.close()
    assert (p.start, p.stop, p.n) == (f0, f1, f1 - f0)
    np.testing.assert_array_equal(p.frame_sums_a, a[f0:f1].reshape(f1 - f0, -1).sum(axis=1))
    np.testing.assert_array_equal(p.frame_sums_b, b[f0:f1].reshape(f1 - f0, -1).sum(axis=1))
    np.testing.assert_allclose(p.state.mean_a, a[f0:f1].reshape(f1 - f0, -1).mean(axis=0),
                               rtol=1e-12)
    assert rel_err(p.m, comoment64(a[f0:f1], b[f0:f1])) <= 1e-5


# ------------------------------------------------------------------------------------------------
# 3. partial moments of overlapping frame ranges
# ------------------------------------------------------------------------------------------------
def partial_frames(rng, n: int):
    common = rng.normal(0.0, 3.0, (n, 1))
    a = (50 + common + rng.normal(0.0, 1.0, (n, 7))).astype(np.float32)
    b = (40 + common + rng.normal(0.0, 1.0, (n, 5))).astype(np.float32)
    return a, b


def test_overlapping_partials_are_refused_and_tiling_ones_merge(tmp_path, rng):
    """Partials of ``[0, s)`` and ``[s, n)`` merge to the float64 co-moment of all frames;
    partials whose ranges overlap (``[0, s)`` with ``[s - d, n)``, a range inside another, the
    same range twice) are refused with a CPIError, given in any order or as files."""
    n = int(rng.integers(40, 80))
    s = int(rng.integers(10, n - 10))
    d = int(rng.integers(1, s))
    a, b = partial_frames(rng, n)
    src_a, src_b = ArraySource(a), ArraySource(b)
    la, lb = layout("a", a), layout("b", b)

    def part(k0, k1):
        return correlate_range(src_a, src_b, la, lb, k0, k1, path="numpy")

    print(f"N {n} split {s} overlap {d}")
    merged = merge_partials([part(0, s), part(s, n)])
    assert (merged.start, merged.stop, merged.n) == (0, n, n)
    assert rel_err(merged.m, comoment64(a, b)) <= 1e-5
    inner = int(rng.integers(1, s))
    overlapping = [((0, s), (s - d, n)), ((0, n), (inner, s)), ((0, s), (0, s)),
                   ((0, s), (s, n), (s - d, s))]
    for ranges in overlapping:
        with pytest.raises(CPIError, match="tile|overlap"):
            merge_partials([part(*r) for r in ranges])
        with pytest.raises(CPIError, match="tile|overlap"):
            merge_partials([part(*r) for r in sorted(ranges)])
        files = []
        for i, r in enumerate(ranges):
            files.append(save_partial(tmp_path / f"p{len(ranges)}-{i}-{r[0]}-{r[1]}.npz",
                                      part(*r)))
        with pytest.raises(CPIError, match="tile|overlap"):
            merge_partial_files(files)
    # a gap is refused too (the other half of "the partials tile the frames")
    with pytest.raises(CPIError, match="tile|gap"):
        merge_partials([part(0, s - d), part(s, n)])


# ------------------------------------------------------------------------------------------------
# 4. a journal record straddling the checkpoint
# ------------------------------------------------------------------------------------------------
LIVE_A, LIVE_B = (5, 4), (2, 3)


def live_frames(rng, n: int):
    common = rng.integers(0, 300, (n, 1))
    a = (common + rng.integers(0, 500, (n, 20))).astype(np.uint16).reshape(n, *LIVE_A)
    b = (common + rng.integers(0, 500, (n, 6))).astype(np.uint16).reshape(n, *LIVE_B)
    return a, b


def live_decoder(body: bytes):
    pa, pb = int(np.prod(LIVE_A)), int(np.prod(LIVE_B))
    flat = np.frombuffer(body, dtype="<u2")
    k = flat.size // (pa + pb)
    return flat[: k * pa].reshape(k, *LIVE_A), flat[k * pa:].reshape(k, *LIVE_B)


def test_journal_record_straddling_the_checkpoint_adds_only_its_later_frames(tmp_path, rng):
    """A checkpoint at ``c`` frames and a journal whose records are ``[0, r1)`` (all before
    it), ``[r1, r2)`` with ``r1 < c < r2`` (straddling it) and ``[r2, n)``: recovery adds
    frames ``[c, n)`` once, so every frame counts once: Gamma is the float64 one of all frames,
    the frame sums are exactly those of all frames, and each half holds its frames."""
    n = int(rng.integers(40, 70))
    r1 = int(rng.integers(3, n // 2 - 2))
    c = int(rng.integers(r1 + 1, n // 2))
    r2 = int(rng.integers(c + 1, n - 2))
    block = int(rng.integers(2, 6))
    a, b = live_frames(rng, n)
    la, lb = layout("a", a), layout("b", b)
    print(f"N {n} records [0,{r1}) [{r1},{r2}) [{r2},{n}) checkpoint at {c} block {block}")
    # the checkpoint of the first c frames (written first: a checkpoint empties the journal)
    ck = Moments(la, lb, np.uint16, noise_block=block, path="numpy")
    ck.add(a[:c], b[:c])
    ck.checkpoint(tmp_path)
    ck.close()
    # the journal: records of frames [0, r1), [r1, r2), [r2, n) as the live service appends them
    writer = Moments(la, lb, np.uint16, noise_block=block, path="numpy")
    for k0, k1 in ((0, r1), (r1, r2), (r2, n)):
        body = a[k0:k1].astype("<u2").tobytes() + b[k0:k1].astype("<u2").tobytes()
        writer.journal(tmp_path, body, k1 - k0)
        writer.add(a[k0:k1], b[k0:k1])
    writer.close()
    assert (tmp_path / JOURNAL).stat().st_size > 0
    back = Moments.restore(tmp_path, la, lb, np.uint16, block, live_decoder, path="numpy")
    try:
        assert back.n == n
        even = (np.arange(n) // block) % 2 == 0
        assert (back.halves[0].n, back.halves[1].n) == (int(even.sum()), int((~even).sum()))
        sums_a, sums_b = back.frame_sums()
        np.testing.assert_array_equal(sums_a, a.reshape(n, -1).sum(axis=1))
        np.testing.assert_array_equal(sums_b, b.reshape(n, -1).sum(axis=1))
        mm, state = back.snapshot().merged()
        assert state.n == n
        assert rel_err(finish_gamma(mm, state, 1), gamma64(a, b)) <= 1e-5
    finally:
        back.close()
