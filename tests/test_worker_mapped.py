"""The service worker maps an HDF5 Gamma (as ``cpi-cl refocus`` does) instead of reading a copy,
keeping the untrusted-file checks of :func:`cpi_cl.files.dataset_files.load_gamma`; a job on an HDF5
dataset through a real server gives the library's stack."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from cpi_cl.server.worker import load_mapped_gamma

from cpi_cl.clients.client import Client
from cpi_cl.errors import DatasetError
from cpi_cl.files.dataset import Dataset
from cpi_cl.files.dataset_files import extension, inspect, kind_of, load_gamma
from cpi_cl.refocus import refocus_stack
from cpi_cl.system.hashing import array_sha256
from cpi_cl.volumes.stack import load_stack_npz
from tests.server_fixtures import (
    MODEL,
    Server,
    assert_same_stack,
    expected_plan,
    make_token,
)


def _h5(path, gamma: np.ndarray, pitch=0.2, chunks=None, unit: str | None = None):
    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=gamma, chunks=chunks)
        f.attrs["pitch_a"] = pitch
        f.attrs["pitch_b"] = pitch
        if unit is not None:
            f.attrs["unit"] = unit
    return path


def _info(path, extra: dict | None = None) -> dict:
    ext = extension(path.name)
    return inspect(path, ext, kind_of(ext, {}), extra or {})


def test_a_contiguous_hdf5_gamma_is_mapped_with_the_same_checks(tmp_path, rng):
    g = (rng.random((6, 7, 5, 4), dtype=np.float32) + 0.1)
    path = _h5(tmp_path / "g.h5", g)
    info = _info(path, {"unit": "um"})
    ds = load_mapped_gamma(path, info)
    assert not ds.gamma.flags.owndata and not ds.gamma.flags.writeable  # the file's pages
    np.testing.assert_array_equal(ds.gamma, g)
    assert ds.unit == "um"  # the upload's unit, for a file that gives none
    # finiteness checked and the provenance hash taken in the same pass
    assert ds.__dict__.get("sha256") == array_sha256(g)
    plain = load_gamma(path, info)
    assert plain.gamma.flags.owndata and plain.unit == ds.unit
    np.testing.assert_array_equal(plain.gamma, ds.gamma)
    # a chunked file is read as before (nothing to map)
    chunked = _h5(tmp_path / "c.h5", g, chunks=(1, 7, 5, 4))
    c = load_mapped_gamma(chunked, _info(chunked))
    np.testing.assert_array_equal(np.asarray(c.gamma[0:6]), g)


def test_the_mapped_load_refuses_what_load_gamma_refuses(tmp_path, rng):
    g = rng.random((4, 4, 4, 4), dtype=np.float32)
    path = _h5(tmp_path / "g.h5", g)
    info = _info(path)
    # a file grown since it was registered: more than the validated bytes is never mapped
    _h5(path, np.ones((8, 8, 8, 8), np.float32))
    for load in (load_gamma, load_mapped_gamma):
        with pytest.raises(DatasetError) as exc:
            load(path, info)
        assert str(tmp_path) not in str(exc.value)  # no server folder in the message
    bad = g.copy()
    bad[1, 2, 3, 0] = np.nan
    _h5(path, bad)
    with pytest.raises(DatasetError, match="finite|NaN|nan"):
        load_mapped_gamma(path, info)


def test_a_job_on_an_hdf5_dataset_equals_the_library(tmp_path, rng):
    data = tmp_path / "data"
    tok = make_token(data, "alice")
    g = (rng.random((10, 10, 10, 10), dtype=np.float32) + 0.5)
    path = _h5(tmp_path / "scan.h5", g, pitch=3.0, unit="mm")
    z = [193.0, 197.0]
    with Server(data, workers=1) as srv:
        c = Client(srv.url, tok)
        dataset = c.upload(path)
        job = c.submit(dataset, optics=MODEL, z=z, aperture=50.0, flip_b="y")
        assert c.wait(job, progress=False, poll=0.05, timeout=180)["status"] == "successful"
        got = load_stack_npz(c.download(job, tmp_path / "s.npz"))
    want = refocus_stack(Dataset.create(g, 3.0, 3.0, unit="mm"), expected_plan(z))
    assert_same_stack(got, want)
    assert got.meta["unit"] == "mm" and got.meta["dataset_sha256"] == array_sha256(g)
