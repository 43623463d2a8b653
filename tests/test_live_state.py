"""The live acquisition's moments without a server (server/live/moments.py): the even/odd
halves merge into correlate's Gamma, their difference is the halves' Gamma difference, and the
journal replays every whole record after the checkpoint and nothing torn or corrupt."""

from __future__ import annotations

import numpy as np
import pytest
from cpi_cl.server.live.moments import JOURNAL, Moments, finish_gamma, half_difference

from cpi_cl.correlation import ArraySource, Binning, correlate_arrays, resolve_layout
from cpi_cl.correlation.moments import MomentState
from tests.helpers import rel_err

SHAPE_A, SHAPE_B = (6, 5), (4, 7)


def layouts():
    return [resolve_layout(n, ArraySource(np.zeros((1, *s), np.uint16)), None, Binning())
            for n, s in (("a", SHAPE_A), ("b", SHAPE_B))]


def blocks(rng, n):
    common = rng.integers(0, 300, (n, 1, 1))
    a = (common + rng.integers(0, 500, (n, *SHAPE_A))).astype(np.uint16)
    b = (common + rng.integers(0, 500, (n, *SHAPE_B))).astype(np.uint16)
    return a, b


def decoder(body: bytes):
    pa, pb = int(np.prod(SHAPE_A)), int(np.prod(SHAPE_B))
    flat = np.frombuffer(body, dtype="<u2")
    n = flat.size // (pa + pb)
    return flat[: n * pa].reshape(n, *SHAPE_A), flat[n * pa:].reshape(n, *SHAPE_B)


def gamma_of(m: Moments, kappa: int = 1) -> np.ndarray:
    mm, s = m.snapshot().merged()
    return finish_gamma(mm, s, kappa)


@pytest.mark.parametrize("kappa", [0, 1])
def test_halves_merge_to_correlate_and_differ_as_their_gammas(rng, kappa):
    la, lb = layouts()
    a, b = blocks(rng, 45)
    m = Moments(la, lb, np.uint16, noise_block=4, path="numpy")
    for k0, k1 in ((0, 3), (3, 17), (17, 18), (18, 45)):
        m.add(a[k0:k1], b[k0:k1])
    snap = m.snapshot()
    (me, se), (mo, so) = snap.even, snap.odd
    k = np.arange(45)
    even = (k // 4) % 2 == 0
    assert (se.n, so.n) == (int(even.sum()), int((~even).sum()))
    ref = correlate_arrays(a, b, kappa=kappa, hash_inputs=False).gamma.reshape(me.shape)
    assert rel_err(gamma_of(m, kappa), ref) <= 1e-6
    ge = correlate_arrays(a[even], b[even], kappa=kappa, hash_inputs=False).gamma
    go = correlate_arrays(a[~even], b[~even], kappa=kappa, hash_inputs=False).gamma
    want = (ge.astype(np.float64) - go).reshape(me.shape)
    got = half_difference(me.copy(), se, mo.copy(), so, kappa)
    assert rel_err(got, want) <= 1e-5
    sa, _ = m.frame_sums()
    np.testing.assert_array_equal(sa, a.reshape(45, -1).sum(1))


def test_journal_replays_whole_records_only(tmp_path, rng):
    la, lb = layouts()
    a, b = blocks(rng, 30)
    m = Moments(la, lb, np.uint16, noise_block=4, path="numpy")

    def push(k0, k1):
        body = a[k0:k1].astype("<u2").tobytes() + b[k0:k1].astype("<u2").tobytes()
        m.journal(tmp_path, body, k1 - k0)
        m.add(a[k0:k1], b[k0:k1])

    push(0, 10)
    m.checkpoint(tmp_path)
    assert (tmp_path / JOURNAL).stat().st_size == 0
    push(10, 18)
    push(18, 25)
    size = (tmp_path / JOURNAL).stat().st_size
    back = Moments.restore(tmp_path, la, lb, np.uint16, 4, decoder, path="numpy")
    assert back.n == 25 and rel_err(gamma_of(back), gamma_of(m)) <= 1e-6
    # a torn append (the block was never acknowledged) is cut off; then a flipped byte in the
    # last record's body: its CRC fails and it is not replayed
    with open(tmp_path / JOURNAL, "ab") as fh:
        fh.write(b"CPILIVE1" + bytes(40))
    back = Moments.restore(tmp_path, la, lb, np.uint16, 4, decoder, path="numpy")
    assert back.n == 25 and (tmp_path / JOURNAL).stat().st_size == size
    raw = bytearray((tmp_path / JOURNAL).read_bytes())
    raw[-1] ^= 0xFF
    (tmp_path / JOURNAL).write_bytes(bytes(raw))
    back = Moments.restore(tmp_path, la, lb, np.uint16, 4, decoder, path="numpy")
    assert back.n == 18
    ref = correlate_arrays(a[:18], b[:18], hash_inputs=False).gamma.reshape(-1, 28)
    assert rel_err(gamma_of(back), ref) <= 1e-6
    # a checkpoint of another noise block size is refused, not misread
    with pytest.raises(Exception, match="checkpoint"):
        Moments.restore(tmp_path, la, lb, np.uint16, 8, decoder)
    assert isinstance(back.halves[0].snapshot()[1], MomentState)


def test_frames_collected_between_products_are_merged_whenever_read(rng, tmp_path):
    """A half merges its frames once MERGE_FRAMES are collected, and every read (a snapshot,
    a checkpoint) merges what is collected so far: Gamma after uneven blocks crossing that
    threshold, read in the middle and checkpointed, equals the float64 definition."""
    from cpi_cl.server.live.moments import MERGE_FRAMES

    la, lb = layouts()
    n = 2 * MERGE_FRAMES + 2 * 129 + 7  # each half crosses the threshold twice
    a, b = blocks(rng, n)
    m = Moments(la, lb, np.uint16, noise_block=8, path="numpy")
    cuts = [0, 5, 300, 301, 1500, 1501, 2600, n]
    for k0, k1 in zip(cuts, cuts[1:], strict=False):
        m.add(a[k0:k1], b[k0:k1])
        if k1 == 1501:  # read in the middle: what is collected is merged, nothing lost
            fa, fb = a[:k1].reshape(k1, -1).astype(np.float64), b[:k1].reshape(k1, -1)
            want = fa.T @ fb / k1 - np.outer(fa.mean(0), fb.mean(0))
            assert rel_err(gamma_of(m), want) <= 1e-5
            m.checkpoint(tmp_path)
    assert m.n == n and sum(h.n for h in m.halves) == n
    fa, fb = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    want = fa.T @ fb / n - np.outer(fa.mean(0), fb.mean(0))
    assert rel_err(gamma_of(m), want) <= 1e-5
    m.close()
