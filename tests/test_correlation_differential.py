"""Differential correlation (``correlate --differential``): the streamed Gamma_diff against a
float64 formula computed from its definition, exact cancellation of common-mode fluctuations,
partials merged equal one pass, the dataset file and the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from cpi_cl.cli.main import EXIT_BAD_INPUT, main
from cpi_cl.correlation import ArraySource, Binning, Roi, correlate_arrays, resolve_layout
from cpi_cl.correlation.partial import (
    correlate_range,
    finalize_partial,
    load_partial,
    merge_partial_files,
    merge_partials,
    save_partial,
)
from cpi_cl.errors import CPIError, FramesError
from cpi_cl.system.memory import parse_size
from tests.helpers import rel_err, write_camera_stack

#: Gamma_diff vs the float64 definition, relative (Frobenius); float32 rounding of M is ~1e-7
BOUND = 1e-6


def differential_reference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Gamma_diff [P_A, P_B] in float64, straight from the definition (raw moments):
    ``<IA IB> - [kA (x) <IB SB> + <IA SA> (x) kB - kA (x) kB <SA SB>]``."""
    n = a.shape[0]
    ia, ib = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    sa, sb = ia.sum(axis=1), ib.sum(axis=1)
    k_a, k_b = ia.mean(0) / sb.mean(), ib.mean(0) / sa.mean()
    return (ia.T @ ib / n
            - (np.outer(k_a, (ib * sb[:, None]).mean(0))
               + np.outer((ia * sa[:, None]).mean(0), k_b)
               - np.outer(k_a, k_b) * (sa * sb).mean()))


def differential_error(got: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """``|got - Gamma_diff|`` relative to the larger of ``|Gamma_diff|`` and ``|C_AB|`` (the
    centred co-moment / N, the float32 quantity whose rounding bounds the error): where the
    bucket terms cancel much of C_AB, e.g. sparse binary frames, Gamma_diff alone is no scale."""
    n = a.shape[0]
    ia, ib = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    c_ab = (ia - ia.mean(0)).T @ (ib - ib.mean(0)) / n
    ref = differential_reference(a, b)
    scale = max(np.linalg.norm(ref), np.linalg.norm(c_ab))
    return float(np.linalg.norm(got - ref) / scale)


def frames(rng: np.random.Generator, n: int, shape_a, shape_b, *, common: float = 0.02,
           dtype=np.uint16):
    """Counts ~1000 with a common-mode source amplitude (``common`` relative), a few shared
    spatial modes and independent noise: Gamma_diff is of the same order as Gamma."""
    pa, pb = int(np.prod(shape_a)), int(np.prod(shape_b))
    s = 1.0 + common * rng.standard_normal((n, 1))
    z = rng.standard_normal((n, 3))
    a = 1000.0 * s * (1 + 0.02 * (z @ rng.standard_normal((3, pa)) + rng.standard_normal((n, pa))))
    b = 1000.0 * s * (1 + 0.02 * (z @ rng.standard_normal((3, pb)) + rng.standard_normal((n, pb))))
    if np.dtype(dtype).kind == "u":
        a, b = np.rint(a), np.rint(b)
    return a.astype(dtype).reshape(n, *shape_a), b.astype(dtype).reshape(n, *shape_b)


def flat(res) -> np.ndarray:
    return res.gamma.reshape(int(np.prod(res.layout_a["shape"])), -1)


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path, chunks", [("numpy", (1, 37, 300)), ("opencl", (16, 300))])
def test_matches_the_float64_definition_for_any_chunking(rng, path, chunks):
    a, b = frames(rng, 300, (4, 5), (3, 4))
    ref = differential_reference(a, b)
    plain = correlate_arrays(a, b, path=path, chunk_frames=chunks[-1])
    # the test data must not make Gamma_diff a tiny remainder of Gamma (that is the next test)
    assert 0.3 < np.linalg.norm(ref) / np.linalg.norm(flat(plain)) < 3
    for c in chunks:
        res = correlate_arrays(a, b, differential=True, path=path, chunk_frames=c)
        err = rel_err(flat(res), ref)
        print(f"{path} chunk {c}: {err:.2e}")
        assert err <= BOUND, (c, err)
        assert res.differential and res.quantity == "gamma" and res.kappa == 1
        assert res.compute_path == ("numpy-blas" if path == "numpy" else "opencl")
        # its diagnostics are the definition's
        ia = a.reshape(300, -1).astype(np.float64)
        ib = b.reshape(300, -1).astype(np.float64)
        sa, sb = ia.sum(1), ib.sum(1)
        np.testing.assert_allclose(res.buckets["k_a"].ravel(), ia.mean(0) / sb.mean(),
                                   rtol=1e-12)
        np.testing.assert_allclose(res.buckets["cov_b_bucket"].ravel(),
                                   ((ib - ib.mean(0)) * (sb - sb.mean())[:, None]).mean(0),
                                   rtol=1e-9)
        assert res.buckets["cov_buckets"] == pytest.approx(np.cov(sa, sb, bias=True)[0, 1],
                                                           rel=1e-9)
        np.testing.assert_array_equal(res.frame_sums_a, sa)  # the buckets are the frame sums
        np.testing.assert_allclose(res.pseudo_ghost_a.ravel(), ref.sum(axis=1),
                                   rtol=1e-5, atol=1e-6 * np.abs(ref).sum(axis=1).max())


@pytest.mark.parametrize("path", ["numpy", "opencl"])
@pytest.mark.parametrize("mode, packed", [("sum", False), ("mean", False), ("sum", True)])
def test_buckets_are_sums_of_the_binned_rois_that_are_correlated(rng, path, mode, packed):
    """One sensor, two ROIs, 2x2 binning: S_A, S_B sum the binned ROI pixels only."""
    n = 200
    if packed:
        sensor = (rng.random((n, 6, 20)) < 0.4).astype(np.uint8)
        stack = np.packbits(sensor, axis=-1)  # rows of 20 pixels in 3 bytes
    else:
        sensor = frames(rng, n, (6, 20), (1,), dtype=np.float32)[0]
        stack = sensor
    roi_a, roi_b = Roi(1, 0, 8, 6), Roi(11, 2, 6, 4)
    res = correlate_arrays(stack, roi_a=roi_a, roi_b=roi_b, bin_a=Binning(2, 2, mode),
                           bin_b=Binning(2, 2, mode), differential=True, path=path,
                           chunk_frames=64, packed_width_a=20 if packed else None,
                           packed_width_b=20 if packed else None)

    def binned(r: Roi) -> np.ndarray:
        block = sensor[:, r.y : r.y + r.h, r.x : r.x + r.w].astype(np.float64)
        out = block.reshape(n, r.h // 2, 2, r.w // 2, 2).sum(axis=(2, 4))
        return out / 4 if mode == "mean" else out

    assert differential_error(flat(res), binned(roi_a), binned(roi_b)) <= BOUND


@pytest.mark.parametrize("path", ["numpy", "opencl"])
def test_common_mode_source_fluctuations_cancel_exactly(rng, path):
    """I_A = s u, I_B = s v: Gamma_diff = 0, while Gamma = Var(s) u v^T is large."""
    n = 500
    s = 1.0 + 0.2 * rng.standard_normal(n)
    u, v = rng.uniform(100, 1000, (5, 4)), rng.uniform(100, 1000, (3, 6))
    a = (s[:, None, None] * u).astype(np.float32)
    b = (s[:, None, None] * v).astype(np.float32)
    gamma = correlate_arrays(a, b, path=path, chunk_frames=128)
    diff = correlate_arrays(a, b, differential=True, path=path, chunk_frames=128)
    scale = np.linalg.norm(flat(gamma))
    ratio = np.linalg.norm(flat(diff)) / scale
    print(f"{path}: |Gamma_diff| / |Gamma| = {ratio:.2e}")
    assert scale > 1e3
    assert ratio <= 1e-5
    g2 = correlate_arrays(a, b, differential=True, quantity="g2-1", path=path)
    assert np.abs(g2.gamma).max() <= 1e-5 * np.abs(
        correlate_arrays(a, b, quantity="g2-1", path=path).gamma).max()


def test_g2_is_gamma_diff_over_the_mean_product_and_kappa_0_is_refused(rng):
    a, b = frames(rng, 250, (3, 3), (2, 5), dtype=np.float32)
    g2 = correlate_arrays(a, b, differential=True, quantity="g2-1", path="numpy")
    ma = a.reshape(250, -1).astype(np.float64).mean(0)
    mb = b.reshape(250, -1).astype(np.float64).mean(0)
    assert rel_err(flat(g2), differential_reference(a, b) / np.outer(ma, mb)) <= BOUND
    assert g2.quantity == "g2-1" and g2.differential
    with pytest.raises(CPIError, match="kappa"):
        correlate_arrays(a, b, differential=True, kappa=0, path="numpy")


def test_zero_mean_bucket_is_refused(rng):
    a, b = frames(rng, 50, (3, 3), (2, 2), dtype=np.float32)
    b[:] = 0.0
    with pytest.raises(FramesError, match="mean bucket.*D_B"):
        correlate_arrays(a, b, differential=True, path="numpy")
    assert correlate_arrays(a, b, path="numpy").n_frames == 50  # plain Gamma is still defined


# ------------------------------------------------------------------------------------------------
def _layouts(src):
    roi_a, roi_b = Roi(0, 0, 6, 4), Roi(6, 0, 6, 4)
    return (resolve_layout("a", src, roi_a, Binning(), (1.0, 1.0)),
            resolve_layout("b", src, roi_b, Binning(), (1.0, 1.0)), roi_a, roi_b)


@pytest.mark.parametrize("path", ["numpy", "opencl"])
def test_partials_merged_equal_the_single_pass(tmp_path, rng, path):
    stack = frames(rng, 400, (4, 12), (1,))[0]
    stack[250:] += np.uint16(40)  # a drift: the chunk means differ
    src = ArraySource(stack)
    la, lb, roi_a, roi_b = _layouts(src)
    single = correlate_arrays(stack, roi_a=roi_a, roi_b=roi_b, differential=True, path=path,
                              chunk_frames=64)
    files = []
    for k, (s, e) in enumerate(((0, 130), (130, 131), (131, 400))):
        part = correlate_range(src, None, la, lb, s, e, path=path, chunk_frames=50,
                               differential=True)
        files.append(save_partial(tmp_path / f"p{k}.npz", part))
    merged = merge_partial_files(files[::-1])
    res = finalize_partial(merged, la, lb, differential=True)
    a = stack[:, 0:4, 0:6]
    b = stack[:, 0:4, 6:12]
    assert differential_error(flat(res), a, b) <= BOUND
    assert rel_err(flat(res), flat(single)) <= BOUND
    assert res.differential
    for key in ("k_a", "k_b", "cov_a_bucket", "cov_b_bucket"):
        np.testing.assert_allclose(res.buckets[key], single.buckets[key], rtol=1e-9)
    assert res.buckets["cov_buckets"] == pytest.approx(single.buckets["cov_buckets"], rel=1e-9)


def test_partials_without_bucket_moments_still_work_for_plain_gamma(tmp_path, rng):
    stack = frames(rng, 200, (4, 12), (1,))[0]
    src = ArraySource(stack)
    la, lb, roi_a, roi_b = _layouts(src)
    plain = correlate_range(src, None, la, lb, 0, 100, path="numpy")
    # a file as written before bucket moments existed: no "buckets" in the header
    old = tmp_path / "old.npz"
    with open(old, "wb") as fh:
        header = {"format": "cpi-cl-partial/1", "start": 0, "stop": 100, "n": 100,
                  "meta": plain.meta}
        np.savez(fh, header=np.array(json.dumps(header)), m=plain.m,
                 mean_a=plain.state.mean_a, mean_b=plain.state.mean_b,
                 frame_sums_a=plain.frame_sums_a, frame_sums_b=plain.frame_sums_b)
    diff = save_partial(tmp_path / "new.npz",
                        correlate_range(src, None, la, lb, 100, 200, path="numpy",
                                        differential=True))
    assert load_partial(old).state.buckets is None
    assert load_partial(diff).state.buckets is not None
    ref = correlate_arrays(stack, roi_a=roi_a, roi_b=roi_b, path="numpy")
    res = finalize_partial(merge_partial_files([old, diff]), la, lb)
    assert rel_err(flat(res), flat(ref)) <= 1e-5 and not res.differential
    with pytest.raises(CPIError, match="bucket moments"):  # a mixed merge has none
        finalize_partial(merge_partials([load_partial(old), load_partial(diff)]), la, lb,
                         differential=True)


# ------------------------------------------------------------------------------------------------
def test_cli_end_to_end(rng, tmp_path, capsys):
    a, b = frames(rng, 240, (4, 6), (3, 3))
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    ref = differential_reference(a, b)
    out = tmp_path / "g.h5"
    rc = main(["correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "-o", str(out),
               "--differential", "--chunk-frames", "50", "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert json.loads(cap.out)["differential"] is True
    with h5py.File(out, "r") as f:
        assert bool(f.attrs["differential"]) and bool(f["gamma"].attrs["differential"])
        assert "kA = <IA>/<SB>" in str(f.attrs["definition"])
        assert rel_err(f["gamma"][()].reshape(24, 9), ref) <= BOUND
        d = f["diagnostics"]
        assert d["k_a"].shape == (4, 6) and d["cov_b_bucket"].shape == (3, 3)
        sa = a.reshape(240, -1).astype(np.float64).sum(1)
        assert float(d.attrs["mean_bucket_a"]) == pytest.approx(sa.mean(), rel=1e-12)
    npz = tmp_path / "g.npz"
    assert main(["correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "-o", str(npz),
                 "--differential", "--quiet"]) == 0
    capsys.readouterr()
    with np.load(npz, allow_pickle=False) as z:
        meta = json.loads(str(z["metadata"]))
        assert meta["differential"] is True and set(meta["buckets"]) == {
            "mean_bucket_a", "mean_bucket_b", "cov_buckets"}
        assert z["k_b"].shape == (3, 3)
        assert rel_err(z["gamma"].reshape(24, 9), ref) <= BOUND
    plain = tmp_path / "plain.h5"
    assert main(["correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "-o",
                 str(plain), "--quiet"]) == 0
    with h5py.File(plain, "r") as f:
        assert not bool(f.attrs["differential"]) and "k_a" not in f["diagnostics"]
    rc = main(["correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "-o",
               str(tmp_path / "k0.h5"), "--differential", "--kappa", "0"])
    assert rc == EXIT_BAD_INPUT
    assert "kappa" in capsys.readouterr().err
    assert not (tmp_path / "k0.h5").exists()


def test_streams_a_stack_larger_than_the_budget(rng, tmp_path):
    """The bucket moments keep the memory bound: 400 frames of 512 x 512 uint16 (200 MiB) under
    a 250 MiB budget for the whole process, as the plain correlation."""
    path = tmp_path / "cam.npy"
    write_camera_stack(path, rng)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run(
        [sys.executable, "-m", "cpi_cl.cli.main", "correlate", str(path), "--roi-a",
         "0,0,512,256", "--roi-b", "0,256,512,256", "--bin-a", "8", "--bin-b", "16",
         "--path", "numpy", "--memory-budget", "250M", "--differential", "--json", "-o",
         str(tmp_path / "g.h5")],
        cwd=root, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads(proc.stdout)
    print(f"peak RSS {s['peak_rss'] / 2**20:.0f} MiB, chunk {s['chunk_frames']} frames")
    assert s["differential"] is True and s["peak_rss"] <= parse_size("250M")
