"""``cpi-cl submit`` against a real server: a file already uploaded is found by
its sha256 (``GET /datasets?sha256=``) and not sent again; only the caller's own datasets count;
``.h5`` and Zarr v3 datasets (folder or zip) go through; another folder is refused before any
request; the zipped OME-Zarr download opens with ``cpi-cl info``."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import requests

from cpi_cl.clients.client import Client, file_sha256
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.server_fixtures import (
    Server,
    assert_same_stack,
    auth,
    cli,
    dataset_file,
    expected_plan,
    make_token,
)

Z = [190.0, 194.0, 198.0]
FLAGS = ["--f", "100", "--za", "210", "--zb", "190", "--z", "190,194,198", "--aperture", "50",
         "--flip-b", "y"]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    base = tmp_path_factory.mktemp("reuse")
    data = base / "data"
    tokens = {u: make_token(data, u) for u in ("alice", "bob")}
    path, ds = dataset_file(base, 16)
    with Server(data, workers=1) as srv:
        yield {"srv": srv, "tokens": tokens, "base": base, "path": path, "ds": ds}


def submit(env, dataset: Path, out: Path, user: str = "alice", *extra: str):
    r = cli("submit", str(dataset), *FLAGS, "-o", str(out), "--server", env["srv"].url,
            "--token", env["tokens"][user], "--json", *extra, timeout=240)
    return r


def datasets(env, user: str, **params) -> list[dict]:
    r = requests.get(f"{env['srv'].url}/datasets", params=params,
                     headers=auth(env["tokens"][user]), timeout=30)
    assert r.status_code == 200, r.text
    return r.json()["datasets"]


def test_a_second_submit_of_the_same_file_reuses_its_dataset(env, tmp_path):
    digest = file_sha256(env["path"])
    first = submit(env, env["path"], tmp_path / "a.ome.zarr.zip")
    assert first.returncode == 0, first.stderr
    a = json.loads(first.stdout)
    assert a["reused"] is False and a["status"] == "successful"
    second = submit(env, env["path"], tmp_path / "b.npz")
    assert second.returncode == 0, second.stderr
    b = json.loads(second.stdout)
    assert b["reused"] is True and b["dataset"] == a["dataset"]
    mine = [d for d in datasets(env, "alice") if d["sha256"] == digest]
    assert [d["id"] for d in mine] == [a["dataset"]]  # one upload for two submits
    expected = refocus_stack(env["ds"], expected_plan(Z), "opencl")
    assert_same_stack(load_stack_npz(tmp_path / "b.npz"), expected)
    # the zipped OME-Zarr download is readable as it is
    info = json.loads(cli("info", str(tmp_path / "a.ome.zarr.zip"), "--json").stdout)
    assert info["format"] == "ome-zarr" and info["planes"] == len(Z)


def test_lookup_by_sha256_sees_only_the_callers_datasets(env):
    url = env["srv"].url
    digest = file_sha256(env["path"])
    alice = Client(url, env["tokens"]["alice"])
    own, reused = alice.dataset_for(env["path"])
    assert reused and datasets(env, "alice", sha256=digest.upper())[0]["id"] == own
    assert datasets(env, "bob", sha256=digest) == []
    bob = Client(url, env["tokens"]["bob"])
    theirs, reused = bob.dataset_for(env["path"])
    assert not reused and theirs != own  # bob's own upload, never alice's dataset
    assert [d["id"] for d in datasets(env, "bob", sha256=digest)] == [theirs]
    assert datasets(env, "alice", sha256="0" * 64) == []


def test_reupload_sends_the_file_again(env):
    alice = Client(env["srv"].url, env["tokens"]["alice"])
    before = {d["id"] for d in datasets(env, "alice", sha256=file_sha256(env["path"]))}
    new, reused = alice.dataset_for(env["path"], reuse=False)
    assert not reused and new not in before
    assert len(datasets(env, "alice", sha256=file_sha256(env["path"]))) == len(before) + 1


def test_a_malformed_sha256_is_refused(env):
    r = requests.get(f"{env['srv'].url}/datasets", params={"sha256": "abc"},
                     headers=auth(env["tokens"]["alice"]), timeout=30)
    assert 400 <= r.status_code < 500 and r.status_code != 404, r.text


def test_submit_takes_an_h5_dataset(env, tmp_path):
    ds = env["ds"]
    h5 = tmp_path / "gamma.h5"
    with h5py.File(h5, "w") as f:
        f["gamma"] = np.asarray(ds.gamma, dtype=np.float32)
        for k in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
            f.attrs[k] = np.asarray(getattr(ds, k), dtype=np.float64)
    r = submit(env, h5, tmp_path / "h5.npz")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["reused"] is False
    expected = refocus_stack(ds, expected_plan(Z), "opencl")
    assert_same_stack(load_stack_npz(tmp_path / "h5.npz"), expected)


@pytest.mark.parametrize("name", ["gamma.zarr", "gamma.ome.zarr", "scans"])
def test_submit_refuses_a_folder_that_is_no_zarr_v3_group_before_any_request(env, tmp_path,
                                                                             name):
    store = tmp_path / name
    store.mkdir()
    (store / ".zgroup").write_text('{"zarr_format": 2}')  # Zarr v2 (or any other folder)
    count = len(datasets(env, "alice"))
    r = cli("submit", str(store), *FLAGS, "-o", str(tmp_path / "z.npz"), "--server",
            "http://127.0.0.1:9", "--token", env["tokens"]["alice"], timeout=60)
    assert r.returncode == 2 and "is a folder" in r.stderr and "zarr.json" in r.stderr, r.stderr
    assert len(datasets(env, "alice")) == count


def test_submit_takes_a_zarr_v3_group_folder_or_zip(env, tmp_path):
    """A ``NAME.zarr`` folder is zipped on the way (the same bytes every time, so a second
    submit reuses the dataset); a ``NAME.zarr.zip`` goes as is; both refocus as the npz does."""
    folder, zipped = tmp_path / "gamma.zarr", tmp_path / "gamma.zarr.zip"
    for out in (folder, zipped):
        r = cli("rechunk", str(env["path"]), str(out), timeout=120)
        assert r.returncode == 0, r.stderr
    expected = refocus_stack(env["ds"], expected_plan(Z), "opencl")
    first = submit(env, folder, tmp_path / "folder.npz")
    assert first.returncode == 0, first.stderr
    assert json.loads(first.stdout)["reused"] is False
    assert_same_stack(load_stack_npz(tmp_path / "folder.npz"), expected)
    again = submit(env, folder, tmp_path / "again.npz")
    assert again.returncode == 0 and json.loads(again.stdout)["reused"] is True, again.stderr
    r = submit(env, zipped, tmp_path / "zip.npz")
    assert r.returncode == 0, r.stderr
    assert_same_stack(load_stack_npz(tmp_path / "zip.npz"), expected)
