"""Out-of-core correlation (tiles of D_A rows x D_B rows straight into a chunked HDF5 file) gives
the in-core Gamma and diagnostics on random frames, 1D and 2D, plain, g2 and differential, with
tiles that split D_A only and D_A and D_B; the frames are read once per tile; `cpi-cl correlate`
writes Gamma chunked for slabs along axis 0 and goes out of core with --tile-size or a budget
Gamma does not fit; `cpi-cl rechunk` round-trips npz / HDF5 / Zarr with the same sha256."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from cpi_cl.cli.main import main
from cpi_cl.correlation import (
    ArraySource,
    Binning,
    Roi,
    correlate_arrays,
    read_result,
    resolve_layout,
)
from cpi_cl.correlation.tiled import correlate_tiled, plan_tiles, sub_layout
from cpi_cl.errors import ResourceLimitError
from cpi_cl.files.chunked import gamma_chunks
from cpi_cl.files.dataset import load_dataset, save_dataset_npz
from cpi_cl.system.hashing import array_sha256
from tests.helpers import rel_err

BOUND = 1e-6


class CountingSource(ArraySource):
    """An in-memory stack that counts how often each frame is read (passes over the file)."""

    def __init__(self, frames, **kw) -> None:
        super().__init__(frames, **kw)
        self.reads = np.zeros(self.n_frames, dtype=int)

    def read(self, k0, k1):
        self.reads[k0:k1] += 1
        return super().read(k0, k1)


def frames(rng, n, shape, scale=60.0):
    """Poisson frames with a common-mode source fluctuation (so Gamma is not ~0)."""
    s = 1.0 + 0.05 * rng.standard_normal((n,) + (1,) * len(shape))
    return rng.poisson(scale * s * (1 + 0.2 * rng.random(shape))).astype(np.uint16)


@pytest.mark.parametrize("case", [
    # (frames A shape, frames B shape, bin A, max tile bytes: splits)
    ((7, 8), (5, 4), (1, 2), 4 * 8 * 20 * 3),     # 2D: D_A blocks of rows, all of D_B
    ((7, 8), (5, 4), (1, 2), 4 * 4 * 8),          # 2D: one D_A row x two D_B rows
    ((12,), (9,), (1, 1), 4 * 5 * 9),             # 1D: blocks of xa
    ((12,), (9,), (1, 3), 4 * 1 * 4),             # 1D: D_A and D_B split
])
@pytest.mark.parametrize("mode", ["gamma", "g2", "differential"])
def test_out_of_core_equals_in_core(tmp_path, rng, case, mode):
    sa_shape, sb_shape, bin_a, tile = case
    n = 160
    a, b = frames(rng, n, sa_shape), frames(rng, n, sb_shape)
    opts = {"quantity": "g2-1" if mode == "g2" else "gamma",
            "differential": mode == "differential", "path": "numpy"}
    by, bx = bin_a if len(sa_shape) == 2 else (1, bin_a[1])
    ref = correlate_arrays(a, b, bin_a=Binning(by, bx), chunk_frames=48, **opts)
    sa, sb = CountingSource(a, name="a"), CountingSource(b, name="b")
    la = resolve_layout("a", sa, None, Binning(by, bx))
    lb = resolve_layout("b", sb, None, Binning())
    out = tmp_path / "ooc.h5"
    res = correlate_tiled(sa, sb, la, lb, out, max_tile_bytes=tile, chunk_frames=48,
                          hash_inputs=False, **opts)
    ooc = res.stats["out_of_core"]
    assert ooc["frame_passes"] > 1 and ooc["tile_bytes"] <= tile
    assert ooc["frame_passes"] == ooc["tiles"][0] * ooc["tiles"][1]
    # every frame of both files read exactly once per tile
    assert (sa.reads == ooc["frame_passes"]).all() and (sb.reads == ooc["frame_passes"]).all()
    g = np.asarray(res.gamma)
    res.gamma.close()
    err = rel_err(g, ref.gamma)
    print(f"{case} {mode}: tiles {ooc['tiles']} rel err {err:.2e}")
    assert err <= BOUND
    back = read_result(out)
    np.testing.assert_array_equal(back.gamma, g)
    lazy = read_result(out, lazy=True)
    assert lazy.gamma.is_lazy and lazy.gamma.shape == g.shape
    np.testing.assert_array_equal(lazy.gamma[0:1], g[0:1])
    lazy.gamma.close()
    for name in ("mean_a", "mean_b", "frame_sums_a", "frame_sums_b"):
        np.testing.assert_allclose(getattr(back, name), getattr(ref, name), rtol=1e-12)
    for name in ("pseudo_ghost_a", "pseudo_ghost_b"):
        assert rel_err(getattr(back, name), getattr(ref, name)) <= BOUND
    assert back.g2_undefined == ref.g2_undefined and back.n_frames == n
    with h5py.File(out) as f:
        assert bool(f.attrs["differential"]) == ref.differential
    if mode == "differential":
        for name, value in ref.buckets.items():
            np.testing.assert_allclose(res.buckets[name], value, rtol=1e-9)
    with h5py.File(out) as f:
        assert f["gamma"].chunks == gamma_chunks(g.shape)


def test_tile_plan_fills_the_budget_and_counts_passes(rng):
    a = ArraySource(np.zeros((4, 64, 32), np.uint16))
    b = ArraySource(np.zeros((4, 16, 16), np.uint16))
    la, lb = (resolve_layout(n, s, None, Binning()) for n, s in (("a", a), ("b", b)))
    gamma = 4 * la.n_pix * lb.n_pix
    big = plan_tiles(la, lb, np.uint16, np.uint16, path="numpy", runtime=None,
                     memory_budget=1 << 40, n_frames=4)
    assert big.passes == 1 and big.rows_a == 64 and big.rows_b == 16
    for tile in (gamma // 3, gamma // 8, gamma // 64, 4 * 32 * 256 // 2):
        p = plan_tiles(la, lb, np.uint16, np.uint16, path="numpy", runtime=None,
                       memory_budget=1 << 40, n_frames=4, max_tile_bytes=tile)
        assert p.tile_bytes <= tile
        covered = sorted((a0, a1, b0, b1) for a0, a1, b0, b1 in p.tiles())
        assert sum((a1 - a0) * (b1 - b0) for a0, a1, b0, b1 in covered) == 64 * 16
        assert p.passes == -(-64 // p.rows_a) * -(-16 // p.rows_b)
        # the fewest passes tiles of at most `tile` bytes allow, up to whole rows
        if p.rows_b == 16:
            assert p.passes == -(-64 // (tile // (4 * 32 * lb.n_pix)))
    with pytest.raises(ResourceLimitError, match="one row"):
        plan_tiles(la, lb, np.uint16, np.uint16, path="numpy", runtime=None,
                   memory_budget=1 << 20, n_frames=4)


def test_sub_layout_is_the_block_of_binned_rows(rng):
    src = ArraySource(frames(rng, 5, (12, 10)))
    lay = resolve_layout("a", src, None, Binning(2, 5))
    sub = sub_layout(lay, 2, 5)
    assert sub.shape == (3, 2) and sub.pitch == lay.pitch
    x = src.read(0, 5)
    np.testing.assert_array_equal(sub.pixels(x), lay.pixels(x)[:, 4:10])


def test_cli_correlate_writes_chunked_gamma_and_goes_out_of_core(tmp_path, rng, capsys):
    a, b = frames(rng, 120, (6, 8)), frames(rng, 120, (4, 4))
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    base = ["correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--path", "numpy",
            "--quiet", "--json"]
    assert main([*base, "-o", str(tmp_path / "in.h5")]) == 0
    inc = json.loads(capsys.readouterr().out)
    assert "out_of_core" not in inc
    assert main([*base, "-o", str(tmp_path / "ooc.h5"), "--tile-size", "600"]) == 0
    ooc = json.loads(capsys.readouterr().out)["out_of_core"]
    assert ooc["frame_passes"] == ooc["tiles"][0] * ooc["tiles"][1] > 1
    with h5py.File(tmp_path / "in.h5") as f, h5py.File(tmp_path / "ooc.h5") as g:
        assert f["gamma"].chunks == gamma_chunks((6, 8, 4, 4))
        assert rel_err(g["gamma"][()], f["gamma"][()]) <= BOUND
    assert main([*base, "-o", str(tmp_path / "x.npz"), "--tile-size", "600"]) != 0
    assert ".h5" in capsys.readouterr().err
    assert main([*base, "-o", str(tmp_path / "flat.h5"), "--contiguous"]) == 0
    capsys.readouterr()
    with h5py.File(tmp_path / "flat.h5") as f:
        assert f["gamma"].chunks is None
    mapped = load_dataset(tmp_path / "flat.h5", mmap=True)
    assert not mapped.gamma.flags.owndata  # a map of the file, as before chunking


def test_gamma_chunks_are_slabs_of_whole_rows():
    assert gamma_chunks((160, 160, 160, 160)) == (1, 40, 160, 160)
    assert gamma_chunks((8, 8, 8, 8)) == (8, 8, 8, 8)
    assert gamma_chunks((64, 32, 32, 32)) == (32, 32, 32, 32)
    assert gamma_chunks((100000, 100000)) == (10, 100000)
    for shape in [(3, 5, 7, 9), (1000, 1000), (2, 2048, 2048, 2048)]:
        c = gamma_chunks(shape)
        assert np.prod(c) * 4 <= 4 << 20 or c[:-1] == (1,) * (len(c) - 1)
        split = [i for i, (x, n) in enumerate(zip(c, shape, strict=True)) if x < n]
        if split:  # ones before the last split axis, whole extents after it
            last = split[-1]
            assert c[last + 1:] == shape[last + 1:] and set(c[:last]) <= {1}


# --- rechunk -------------------------------------------------------------------------------------
def test_rechunk_round_trip_keeps_gamma_sha256_and_metadata(tmp_path, rng):
    from cpi_cl.files.dataset import Dataset

    g = rng.standard_normal((9, 4, 3, 5)).astype(np.float32)
    digest = array_sha256(g)
    src = save_dataset_npz(tmp_path / "g.npz",
                           Dataset.create(g, 0.5, [0.25, 0.75], [1, 2], 3.0, unit="um"))
    chain = [("g.npz", "a.h5", ["--chunks", "2,4,3,5"]),
             ("a.h5", "b.zarr", ["--compression", "zstd", "--memory-budget", "200"]),
             ("b.zarr", "c.zarr.zip", ["--compression", "gzip", "--chunks", "4,2,3,5"]),
             ("c.zarr.zip", "d.h5", ["--compression", "gzip"])]
    for a, b, extra in chain:
        assert main(["rechunk", str(tmp_path / a), str(tmp_path / b), "--json", *extra]) == 0
        ds = load_dataset(tmp_path / b, lazy=True)
        assert ds.sha256 == digest, b
        np.testing.assert_array_equal(np.asarray(ds.gamma), g)
        assert (ds.pitch_a, ds.pitch_b, ds.offset_a, ds.offset_b, ds.unit) == (
            (0.5, 0.5), (0.25, 0.75), (1.0, 2.0), (3.0, 3.0), "um")
        ds.gamma.close()
    assert load_dataset(tmp_path / "a.h5", lazy=True).gamma.chunks == (2, 4, 3, 5)
    assert load_dataset(tmp_path / "c.zarr.zip", lazy=True).gamma.chunks == (4, 2, 3, 5)
    assert src.exists()
    assert main(["rechunk", str(src), str(tmp_path / "a.h5")]) != 0  # exists: no overwrite


def test_rechunk_of_a_correlate_file_copies_its_metadata(tmp_path, rng):
    a, b = frames(rng, 60, (4, 6)), frames(rng, 60, (3, 3))
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    assert main(["correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--path",
                 "numpy", "--quiet", "--differential", "-o", str(tmp_path / "c.h5")]) == 0
    assert main(["rechunk", str(tmp_path / "c.h5"), str(tmp_path / "r.h5"), "--chunks",
                 "1,6,3,3", "--compression", "gzip"]) == 0
    x, y = read_result(tmp_path / "c.h5"), read_result(tmp_path / "r.h5")
    np.testing.assert_array_equal(x.gamma, y.gamma)
    assert x.summary() == y.summary()
    np.testing.assert_array_equal(x.pseudo_ghost_a, y.pseudo_ghost_a)
    with h5py.File(tmp_path / "r.h5") as f:
        assert f["gamma"].chunks == (1, 6, 3, 3) and f["gamma"].compression == "gzip"


def test_out_of_core_on_the_opencl_path(tmp_path, rng, runtime):
    a, b = frames(rng, 96, (6, 8)), frames(rng, 96, (4, 4))
    ref = correlate_arrays(a, b, path="opencl", runtime=runtime, chunk_frames=32)
    sa, sb = ArraySource(a), ArraySource(b)
    la, lb = resolve_layout("a", sa, None, Binning()), resolve_layout("b", sb, None, Binning())
    res = correlate_tiled(sa, sb, la, lb, tmp_path / "o.h5", path="opencl", runtime=runtime,
                          chunk_frames=32, max_tile_bytes=4 * 16 * 16, hash_inputs=False)
    assert res.compute_path == "opencl" and res.stats["out_of_core"]["frame_passes"] == 3
    err = rel_err(np.asarray(res.gamma), ref.gamma)
    res.gamma.close()
    print(f"opencl out of core vs in core: {err:.2e}")
    assert err <= BOUND


def test_cli_goes_out_of_core_when_gamma_exceeds_the_budget(tmp_path, rng):
    """No --tile-size: the in-core correlation does not fit --memory-budget (Gamma 67 MB, a
    budget 64 MB above what a fresh ``cpi-cl`` process uses with its modules loaded), so tiles
    are used. Run as a subprocess: the budget counts the whole process, and a long pytest
    process's own memory drifts between any measurement and the correlation's plan."""
    import subprocess
    import sys

    from cpi_cl.correlation.correlator import MARGIN_BYTES

    a, b = frames(rng, 64, (64, 64)), frames(rng, 64, (64, 64))
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    ref = correlate_arrays(a, b, path="numpy")
    probe = subprocess.run(
        [sys.executable, "-c", "import h5py, numpy, cpi_cl.cli.main, "
         "cpi_cl.cli.correlate_cmd, cpi_cl.correlation.tiled\n"
         "from cpi_cl.system.memory import current_rss; print(current_rss())"],
        capture_output=True, text=True, timeout=120, check=True)
    # in core needs the 67 MB accumulator + 8 MB of final pass: refused; the tiles get what is
    # left after the process grows by ~32 MB (SciPy's BLAS, the output file) before them
    headroom = 64 << 20
    budget = int(probe.stdout.split()[-1]) + MARGIN_BYTES + headroom

    def correlate(out: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "cpi_cl.cli.main", "correlate", str(tmp_path / "a.npy"),
             str(tmp_path / "b.npy"), "--path", "numpy", "--quiet", "--json",
             "--memory-budget", str(budget), "-o", str(tmp_path / out)],
            capture_output=True, text=True, timeout=300)

    r = correlate("g.h5")
    assert r.returncode == 0, r.stderr
    ooc = json.loads(r.stdout)["out_of_core"]
    assert ooc["gamma_bytes"] == 4 * 64 ** 4 and ooc["tile_bytes"] < headroom
    assert ooc["frame_passes"] >= 2
    ds = load_dataset(tmp_path / "g.h5", lazy=True)
    assert rel_err(np.asarray(ds.gamma), ref.gamma) <= BOUND
    ds.gamma.close()
    # an .npz output cannot be written out of core: the budget error stands
    r = correlate("g.npz")
    assert r.returncode != 0 and "memory budget" in r.stderr, r.stderr


def test_tile_partials_with_whole_roi_buckets_merge_exactly(tmp_path, rng):
    """``correlate_range(..., bucket_layouts=)``: a tile's partials of uneven frame ranges,
    saved, loaded and merged, finish into the tile's block of the whole differential Gamma
    and its bucket images; partials of other bucket ROIs do not merge; no popcount tiles."""
    from cpi_cl.correlation.partial import (
        correlate_range,
        finalize_partial,
        load_partial,
        merge_partials,
        save_partial,
    )
    from cpi_cl.distributed.tiles import TileJob, frame_sums_range
    from cpi_cl.errors import CPIError
    from tests.test_correlation_differential import frames

    n = int(rng.integers(90, 160))
    a, b = frames(rng, n, (6, 7), (6, 7))
    stack = np.concatenate([a, b], axis=2)
    src = ArraySource(stack)
    la = resolve_layout("a", src, Roi(0, 0, 7, 6), Binning(1, 1))
    lb = resolve_layout("b", src, Roi(7, 0, 7, 6), Binning(1, 1))
    whole = correlate_arrays(stack, roi_a=Roi(0, 0, 7, 6), roi_b=Roi(7, 0, 7, 6),
                             differential=True, path="numpy")
    a0, a1, b0, b1 = 1, 4, 2, 5
    ta, tb = sub_layout(la, a0, a1), sub_layout(lb, b0, b1)
    cuts = sorted(rng.choice(np.arange(1, n), size=2, replace=False).tolist())
    parts = []
    for k, (f0, f1) in enumerate(zip([0, *cuts], [*cuts, n], strict=True)):
        p = correlate_range(src, None, ta, tb, f0, f1, path="numpy", differential=True,
                            bucket_layouts=(la, lb))
        parts.append(load_partial(save_partial(tmp_path / f"p{k}.npz", p)))
    res = finalize_partial(merge_partials(parts), ta, tb, differential=True)
    err = rel_err(res.gamma, whole.gamma[a0:a1, :, b0:b1, :])
    print(f"tile {ta.shape} x {tb.shape}, ranges {cuts}: rel err {err:.2e}")
    assert err <= BOUND
    np.testing.assert_allclose(res.frame_sums_a, whole.frame_sums_a, rtol=1e-12)
    np.testing.assert_allclose(res.buckets["k_a"], whole.buckets["k_a"][a0:a1], rtol=1e-9)
    np.testing.assert_allclose(res.buckets["cov_b_bucket"], whole.buckets["cov_b_bucket"][b0:b1],
                               rtol=1e-9)
    assert res.buckets["cov_buckets"] == pytest.approx(whole.buckets["cov_buckets"], rel=1e-9)
    # the distributed correlation's frame-sum task: the same sums; a tile given them reads
    # only its pixels and gives the same partial
    job = TileJob(str(tmp_path / "frames.npy"), None, la, lb, str(tmp_path), "", n)
    np.save(tmp_path / "frames.npy", stack)
    got = frame_sums_range(job, cuts[0], n)
    known = np.load(got["sums"])
    np.testing.assert_allclose(known[0], whole.frame_sums_a[cuts[0]:], rtol=1e-12)
    np.testing.assert_allclose(known[1], whole.frame_sums_b[cuts[0]:], rtol=1e-12)
    assert frame_sums_range(job, cuts[0], n)["reused"]
    with_sums = correlate_range(src, None, ta, tb, cuts[0], n, path="numpy", differential=True,
                                bucket_layouts=(la, lb), bucket_sums=(known[0], known[1]))
    without = correlate_range(src, None, ta, tb, cuts[0], n, path="numpy", differential=True,
                              bucket_layouts=(la, lb))
    np.testing.assert_array_equal(with_sums.m, without.m)
    np.testing.assert_allclose(with_sums.state.buckets.c_a, without.state.buckets.c_a,
                               rtol=1e-12)
    with pytest.raises(CPIError, match="bucket sums"):
        correlate_range(src, None, ta, tb, 0, n, path="numpy", differential=True,
                        bucket_layouts=(la, lb), bucket_sums=(known[0], known[1]))
    with pytest.raises(CPIError, match="bucket_layouts"):
        correlate_range(src, None, ta, tb, cuts[0], n, path="numpy", differential=True,
                        bucket_sums=(known[0], known[1]))
    plain = correlate_range(src, None, ta, tb, cuts[-1], n, path="numpy", differential=True)
    with pytest.raises(CPIError, match="bucket layouts"):
        merge_partials([correlate_range(src, None, ta, tb, 0, cuts[-1], path="numpy",
                                        differential=True, bucket_layouts=(la, lb)), plain])
    bits = ArraySource((stack > 1000).astype(np.uint8))
    with pytest.raises(CPIError, match="popcount"):
        correlate_range(bits, None, ta, tb, 0, n, path="popcount", differential=True,
                        bucket_layouts=(la, lb))
