"""``stack.h5`` among a job's results (HDF5 downloads shown), through a real
``cpi-cl serve`` on 127.0.0.1: listed in the job's formats with ``application/x-hdf5``, served
with that type, its digest and the dataset's unit (µm), and equal to the library's stack."""

from __future__ import annotations

import base64
import hashlib
import typing

import h5py
import numpy as np
import pytest
import requests

from cpi_cl.clients.client import Client
from cpi_cl.files.dataset import save_dataset_npz
from cpi_cl.refocus import refocus_stack
from cpi_cl.scenes.demo import demo_dataset
from cpi_cl.volumes.read import read_stack
from tests.server_fixtures import Server, assert_same_stack, auth, expected_plan, inputs, make_token

Z = np.arange(189.0, 193.5, 1.0)


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """One job of a µm dataset on a real server (kept running for the tests of this file)."""
    base = tmp_path_factory.mktemp("h5")
    data = base / "data"
    tok = make_token(data, "hdf")
    ds = demo_dataset(16).with_unit("um")  # the authors' CLM data are in µm
    path = save_dataset_npz(base / "scene-um.npz", ds)
    with Server(data, workers=1) as srv:
        c = Client(srv.url, tok, url_store=base / "tus-urls.json")
        dataset = c.upload(path)
        assert c.dataset(dataset)["unit"] == "um"
        body = inputs(dataset, Z)["inputs"]
        job_id = c.submit(body.pop("dataset"), **body)
        st = c.wait(job_id, progress=False, timeout=180)
        yield {"client": c, "token": tok, "id": job_id, "status": st,
               "expected": refocus_stack(ds, expected_plan(Z), "opencl")}


def test_service_writes_and_serves_stack_h5_in_the_dataset_unit(job, tmp_path):
    tok, st = job["token"], job["status"]
    formats = st["manifest"]["formats"]
    assert "hdf5" in formats, sorted(formats)
    link = formats["hdf5"]
    assert link["href"].endswith(f"/jobs/{job['id']}/results/stack.h5")
    assert link["type"] == "application/x-hdf5"
    assert "sha256" not in link  # derived from stack.exr on its first download
    r = requests.get(link["href"], headers=auth(tok), timeout=60)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-hdf5"
    link = job["client"].status(job["id"])["manifest"]["formats"]["hdf5"]  # now written
    assert hashlib.sha256(r.content).hexdigest() == link["sha256"]
    assert len(r.content) == link["length"]
    assert r.headers["repr-digest"] == \
        "sha-256=:" + base64.b64encode(hashlib.sha256(r.content).digest()).decode() + ":"
    assert r.headers["etag"] == f'"{link["sha256"]}"'
    head = requests.head(link["href"], headers=auth(tok), timeout=60)
    assert head.status_code == 200 and head.headers["content-type"] == "application/x-hdf5"
    got = tmp_path / "served.h5"
    got.write_bytes(r.content)
    with h5py.File(got, "r") as f:  # h5py alone: the unit and NeXus axes say µm
        assert f.attrs["unit"] == "um"
        x = f["planes/z0000/x"]
        assert x.attrs["units"] == "um" and "µm" in x.attrs["long_name"]
    stack = read_stack(got)
    assert stack.unit == "um"
    assert_same_stack(stack, job["expected"])


def test_the_client_downloads_stack_h5_by_its_suffix(job, tmp_path):
    """``Client.download(job, "x.h5")`` (and so ``cpi-cl submit -o x.h5``) asks ``?f=hdf5``."""
    from cpi_cl.server.jobs import FormatName  # the ``?f=`` values the service takes

    assert "hdf5" in typing.get_args(FormatName)
    got = job["client"].download(job["id"], tmp_path / "client.h5")
    assert_same_stack(read_stack(got), job["expected"])
