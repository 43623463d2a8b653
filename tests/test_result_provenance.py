"""A differential correlation dataset keeps what it is when read back: ``read_result``
restores ``differential`` and the bucket diagnostics from ``.h5`` and ``.npz``, and ``cpi-cl
info`` says whether a dataset's Gamma is differential, with its buckets."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cpi_cl.correlation import correlate_arrays, read_result, write_result
from cpi_cl.volumes.meta import BUCKET_SCALARS, correlation_provenance

BUCKET_ARRAYS = ("k_a", "k_b", "cov_a_bucket", "cov_b_bucket")


def frames(rng: np.random.Generator, n: int = 120):
    s = 1.0 + 0.02 * rng.standard_normal((n, 1))
    a = np.rint(1000 * s * (1 + 0.02 * rng.standard_normal((n, 12)))).astype(np.uint16)
    b = np.rint(1000 * s * (1 + 0.02 * rng.standard_normal((n, 6)))).astype(np.uint16)
    return a.reshape(n, 3, 4), b.reshape(n, 2, 3)


@pytest.fixture
def results(rng):
    a, b = frames(rng)
    return (correlate_arrays(a, b, differential=True, path="numpy", chunk_frames=50),
            correlate_arrays(a, b, path="numpy", chunk_frames=50))


@pytest.mark.parametrize("suffix", [".h5", ".npz"])
def test_read_result_restores_differential_and_buckets(results, tmp_path, suffix):
    diff, plain = results
    back = read_result(write_result(tmp_path / f"d{suffix}", diff))
    assert back.differential is True
    assert set(back.buckets) == set(BUCKET_ARRAYS) | set(BUCKET_SCALARS)
    for name in BUCKET_ARRAYS:
        np.testing.assert_array_equal(np.asarray(back.buckets[name]),
                                      np.asarray(diff.buckets[name], dtype=np.float64))
    for name in BUCKET_SCALARS:
        assert back.buckets[name] == diff.buckets[name]
    assert back.summary()["differential"] is True
    again = read_result(write_result(tmp_path / f"again{suffix}", back))
    assert again.differential and again.buckets.keys() == back.buckets.keys()
    p = read_result(write_result(tmp_path / f"p{suffix}", plain))
    assert p.differential is False and p.buckets == {}


@pytest.mark.parametrize("suffix", [".h5", ".npz"])
def test_correlation_provenance_of_a_dataset_file(results, tmp_path, suffix):
    diff, plain = results
    prov = correlation_provenance(write_result(tmp_path / f"d{suffix}", diff))
    assert prov["differential"] is True and prov["kappa"] == 1 and prov["n_frames"] == 120
    assert prov["quantity"] == "gamma" and "kA = <IA>/<SB>" in prov["definition"]
    assert prov["buckets"] == {k: diff.buckets[k] for k in BUCKET_SCALARS}
    prov = correlation_provenance(write_result(tmp_path / f"p{suffix}", plain))
    assert prov["differential"] is False and "buckets" not in prov


def test_provenance_of_a_simulated_dataset_is_empty(tmp_path):
    from cpi_cl.files.dataset import save_dataset_npz
    from cpi_cl.scenes.demo import demo_dataset

    assert correlation_provenance(save_dataset_npz(tmp_path / "s.npz", demo_dataset(8))) == {}


def test_cli_info_says_differential(results, tmp_path):
    diff, plain = results
    for name, res in (("d.h5", diff), ("d.npz", diff), ("p.h5", plain)):
        path = write_result(tmp_path / name, res)
        out = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "info", str(path),
                              "--json"], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        info = json.loads(out.stdout)
        assert info["kind"] == "dataset"
        assert info["correlation"]["differential"] is res.differential
        text = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "info", str(path)],
                              capture_output=True, text=True, timeout=300).stdout
        line = next(ln for ln in text.splitlines() if ln.strip().startswith("correlation:"))
        if res.differential:
            assert "differential (buckets <S_A> = " in line
        else:
            assert "not differential" in line
