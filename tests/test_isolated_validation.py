"""Uploaded HDF5, TIFF and Zarr files are first parsed in a child process under limits
(:mod:`cpi_cl.files.isolated`): the child's answer equals the in-process inspection for good
files and refusals, and a parser that crashes, exhausts its memory, or runs past its CPU or
wall-clock time is a refused file, never a dead caller. Against a real ``cpi-cl serve``: each
failure is a 422 problem for the upload and the server answers the next request.

The failures are caused on request (``$CPI_CL_VALIDATOR_FAULT`` in the child) as stand-ins for
crafted files: what is under test is that the limits and the containment hold.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import requests
import tifffile

from cpi_cl.clients.client import Client, ServiceError
from cpi_cl.errors import DatasetError
from cpi_cl.files.dataset_files import inspect
from cpi_cl.files.isolated import (
    FAULT_ENV,
    UnsafeFileError,
    ValidatorLimits,
    inspect_isolated,
)
from tests.server_fixtures import Server, make_token

SMALL = ValidatorLimits(memory_bytes=1 << 30, cpu_seconds=2, wall_seconds=4.0)


def gamma_h5(path, rng) -> None:
    with h5py.File(path, "w") as f:
        f["gamma"] = rng.random((6, 5, 4, 3), dtype=np.float32)
        f.attrs["pitch_a"], f.attrs["pitch_b"], f.attrs["unit"] = 0.1, 0.2, "mm"


def test_the_child_answers_as_the_process_itself(tmp_path, rng):
    h5 = tmp_path / "g.h5"
    gamma_h5(h5, rng)
    tif = tmp_path / "frames.tif"
    tifffile.imwrite(tif, rng.integers(0, 4000, (5, 8, 9), dtype=np.uint16))
    for path, ext, kind in ((h5, ".h5", "gamma"), (tif, ".tif", "frames")):
        extra = {"pitch_a": "0.1", "pitch_b": "0.1"} if kind == "frames" else {}
        assert inspect_isolated(path, ext, kind, extra) == inspect(path, ext, kind, extra)
    truncated = tmp_path / "t.h5"
    truncated.write_bytes(h5.read_bytes()[:300])
    with pytest.raises(DatasetError) as inside:
        inspect(truncated, ".h5", "gamma", {})
    with pytest.raises(DatasetError) as child:
        inspect_isolated(truncated, ".h5", "gamma", {})
    assert not isinstance(child.value, UnsafeFileError)  # a refusal, not a crash
    assert str(child.value) == str(inside.value)


@pytest.mark.parametrize("fault,why", [
    ("abort", "crashed (SIGABRT)"),
    ("allocate", "more than 1073741824 bytes of memory"),
    ("spin", "past 2 s of CPU time"),
    ("hang", "past 4 s"),
])
def test_a_parser_that_fails_is_contained(tmp_path, rng, monkeypatch, fault, why):
    h5 = tmp_path / "g.h5"
    gamma_h5(h5, rng)
    monkeypatch.setenv(FAULT_ENV, fault)
    with pytest.raises(UnsafeFileError, match="could not be parsed safely") as exc:
        inspect_isolated(h5, ".h5", "gamma", {}, limits=SMALL)
    assert why in str(exc.value)


@pytest.mark.parametrize("fault", ["abort", "allocate", "hang"])
def test_the_server_refuses_the_upload_and_keeps_serving(tmp_path, rng, monkeypatch, fault):
    data = tmp_path / "data"
    token = make_token(data, "lab")
    h5 = tmp_path / "g.h5"
    gamma_h5(h5, rng)
    monkeypatch.setenv(FAULT_ENV, fault)  # the server's children inherit it
    with Server(data, "--validator-memory", "1G", "--validator-seconds", "2",
                workers=0) as srv:
        with pytest.raises(ServiceError) as exc:
            Client(srv.url, token).upload(h5)
        assert exc.value.status == 422, exc.value.problem
        assert "could not be parsed safely" in exc.value.problem["detail"]
        assert requests.get(srv.url + "/readyz", timeout=30).status_code == 200
        npz = tmp_path / "g.npz"  # parsed by the package's own code, in the server
        np.savez(npz, gamma=rng.random((4, 4, 3, 3), dtype=np.float32), pitch_a=0.1,
                 pitch_b=0.1)
        assert Client(srv.url, token).upload(npz)
        assert "could not be parsed safely" in srv.log.read_text()
