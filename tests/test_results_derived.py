"""A job's results: the stack written when the job finishes (EXR, npz), every other format and
the previews derived from ``stack.exr`` on first download (:func:`cpi_cl.volumes.results.derive`),
once, read back by independent readers (tifffile, zarr, h5py, Pillow) and served by a real
server with their size, digest and ETag; a full disk during a derivation is a 507 that leaves
nothing behind, and the next download derives the file."""

from __future__ import annotations

import hashlib
import io
import threading
import zipfile

import h5py
import numpy as np
import pytest
import requests
import tifffile
from PIL import Image

from cpi_cl.clients.client import Client
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import ArbitraryPlanes, plan_from_model
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.grid import volume_from_stack
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.results import DERIVED, FORMATS, derive, derived_meta, write_results
from tests.server_fixtures import Server, auth, dataset_file, inputs, make_token
from tests.test_attack_uploads import fill, small_disk  # noqa: F401 (the fixture)


def _stack(rng, planes: int = 4):
    """A refocused stack of a random Gamma (the float64 reference engine), z equally spaced."""
    shape = tuple(int(n) for n in rng.integers(6, 10, size=4))
    ds = Dataset.create(rng.random(shape, dtype=np.float32) + 0.1, 0.2, 0.2, unit="mm")
    z = np.linspace(193.0, 197.0, planes)
    return refocus_stack(ds, plan_from_model(ArbitraryPlanes(100.0, 210.0, 190.0), z),
                         "reference")


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_formats_and_previews_are_derived_once_and_read_back(rng, tmp_path):
    stack = _stack(rng)
    folder = tmp_path / "results"
    manifest = write_results(stack, folder)
    assert set(manifest["files"]) == {"stack.exr", "stack.npz"}
    for name, meta in manifest["files"].items():
        assert meta["sha256"] == _sha(folder / name)
        assert meta["bytes"] == (folder / name).stat().st_size
    tif, zarr_zip, h5 = (FORMATS[f][0] for f in ("ome-tiff", "ome-zarr", "hdf5"))
    previews = [p["name"] for p in manifest["previews"]]
    assert len(previews) == len(stack.planes)
    for name in (tif, zarr_zip, h5, *previews, "depth.png", "mip.png"):
        assert name in manifest["derived"] and not (folder / name).exists()
        assert derived_meta(folder, name) is None
    assert set(manifest["formats"]) == {"exr", "npz", "ome-tiff", "ome-zarr", "hdf5"}

    cube = volume_from_stack(stack).data
    scale = float(np.max(np.abs(cube)))
    meta = derive(folder, manifest, tif)
    assert meta == {"bytes": (folder / tif).stat().st_size, "sha256": _sha(folder / tif),
                    "type": "image/tiff"}
    np.testing.assert_allclose(tifffile.imread(folder / tif).squeeze(), cube, rtol=0,
                               atol=1e-5 * scale)
    assert derive(folder, manifest, zarr_zip)["sha256"] == _sha(folder / zarr_zip)
    import zarr

    group = zarr.open_group(zarr.storage.ZipStore(folder / zarr_zip, mode="r"), mode="r")
    np.testing.assert_allclose(np.asarray(group["0"]).squeeze(), cube, rtol=0,
                               atol=1e-5 * scale)
    derive(folder, manifest, h5)
    direct = write_stack(tmp_path / "direct.h5", stack)  # the writer on the stack in memory
    with h5py.File(folder / h5, "r") as f, h5py.File(direct, "r") as d:
        np.testing.assert_allclose(f["volume"][()], cube, rtol=0, atol=1e-5 * scale)
        assert sorted(f["planes"]) == sorted(d["planes"])
        assert len(f["planes"]) == len(stack.planes)
        for name in d["planes"]:
            a, b = f["planes"][name], d["planes"][name]
            np.testing.assert_array_equal(a["image"][()], b["image"][()])
            for axis in ("x", "y"):  # the EXR keeps x0 and dx: x0 + k dx, to rounding
                want = b[axis][()]
                np.testing.assert_allclose(a[axis][()], want, rtol=0,
                                           atol=1e-12 * float(np.max(np.abs(want))))
            assert float(a.attrs["z"]) == float(b.attrs["z"])
    # all previews at once: one request writes the group
    first = derive(folder, manifest, previews[0])
    for name in (*previews, "depth.png", "mip.png", "contact_sheet.png"):
        got = derived_meta(folder, name)
        assert got is not None and got["sha256"] == _sha(folder / name)
        with Image.open(folder / name) as im:
            assert im.format == "PNG" and min(im.size) > 0
    mtime = (folder / previews[0]).stat().st_mtime_ns
    assert derive(folder, manifest, previews[0]) == first
    assert (folder / previews[0]).stat().st_mtime_ns == mtime  # not written again
    with pytest.raises(KeyError):
        derive(folder, manifest, "stack.exr")  # written, not derived


def test_concurrent_downloads_of_a_derived_file_get_one_file(rng, tmp_path):
    """Requests that ask for the same derived files at once wait for one derivation (the
    folder's lock) and all get the digest of the file that stays."""
    folder = tmp_path / "results"
    manifest = write_results(_stack(rng, planes=3), folder)
    names = [FORMATS["ome-tiff"][0], manifest["previews"][0]["name"]] * 3
    start, got, errors = threading.Barrier(len(names)), [None] * len(names), []

    def one(k: int) -> None:
        try:
            start.wait(timeout=60)
            got[k] = derive(folder, manifest, names[k])
        except Exception as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(k,)) for k in range(len(names))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors
    for name, meta in zip(names, got, strict=True):
        assert meta["sha256"] == _sha(folder / name)
    assert not [p for p in folder.iterdir() if p.name.startswith(".") and p.name != DERIVED]


def _job(url: str, tok: str, tmp_path) -> str:
    path, _ = dataset_file(tmp_path, 16)
    client = Client(url, tok)
    ds = client.upload(path, resume=False)
    body = inputs(ds, [190.0, 192.0, 194.0])["inputs"]
    job = client.submit(body.pop("dataset"), **body)
    status = client.wait(job, progress=False, timeout=300)
    assert status["status"] == "successful", status
    return job


def test_the_server_derives_a_format_on_its_first_download(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "alice")
    with Server(data) as srv:
        job = _job(srv.url, tok, tmp_path)
        doc = requests.get(f"{srv.url}/jobs/{job}", headers=auth(tok)).json()
        links = doc["manifest"]["formats"]
        assert "length" in links["exr"] and "sha256" in links["exr"]
        assert "length" not in links["ome-tiff"] and "sha256" not in links["ome-tiff"]
        r = requests.get(f"{srv.url}/jobs/{job}/results", params={"f": "ome-tiff"},
                         headers=auth(tok))
        assert r.status_code == 200, r.text
        digest = hashlib.sha256(r.content).hexdigest()
        assert r.headers["etag"] == f'"{digest}"'
        assert tifffile.imread(io.BytesIO(r.content)).ndim >= 3
        after = requests.get(f"{srv.url}/jobs/{job}", headers=auth(tok)).json()
        assert after["manifest"]["formats"]["ome-tiff"]["sha256"] == digest
        assert after["manifest"]["formats"]["ome-tiff"]["length"] == len(r.content)
        again = requests.get(f"{srv.url}/jobs/{job}/results", params={"f": "ome-tiff"},
                             headers={**auth(tok), "If-None-Match": f'"{digest}"'})
        assert again.status_code == 304
        part = requests.get(f"{srv.url}/jobs/{job}/results/stack.h5",
                            headers={**auth(tok), "Range": "bytes=0-7"})
        assert part.status_code == 206 and part.content == b"\x89HDF\r\n\x1a\n"
        res = requests.get(f"{srv.url}/jobs/{job}/results", headers=auth(tok)).json()
        png = requests.get(res["previews"][1]["href"], headers=auth(tok))
        assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert requests.get(res["depth"]["href"], headers=auth(tok)).status_code == 200


def test_a_full_disk_during_a_derivation_is_507_and_the_next_download_derives(
        small_disk, tmp_path):  # noqa: F811 (the fixture)
    data = small_disk
    tok = make_token(data, "alice")
    with Server(data, "--min-free-gib", "0") as srv:
        job = _job(srv.url, tok, tmp_path)
        results = data / "jobs" / job / "results"
        before = sorted(p.name for p in results.iterdir())
        filler = fill(small_disk)
        r = requests.get(f"{srv.url}/jobs/{job}/results", params={"f": "ome-zarr"},
                         headers=auth(tok))
        assert r.status_code == 507, r.text
        assert r.json()["type"].endswith("insufficient-storage")
        left = sorted(p.name for p in results.iterdir() if p.name != DERIVED)
        assert left == sorted(n for n in before if n != DERIVED)  # no partial file
        filler.unlink()
        r = requests.get(f"{srv.url}/jobs/{job}/results", params={"f": "ome-zarr"},
                         headers=auth(tok))
        assert r.status_code == 200
        assert r.headers["etag"] == f'"{hashlib.sha256(r.content).hexdigest()}"'
        assert zipfile.ZipFile(io.BytesIO(r.content)).namelist()


def test_a_2d_stack_lists_only_what_its_writers_take(rng, tmp_path):
    """A 2D-gamma stack (planes ``[x]``): OME-TIFF needs image planes, so the manifest skips it
    and says why; every file it lists as derived is then written (none refused on download)."""
    n = int(rng.integers(20, 40))
    ds = Dataset.create(rng.random((n, n), dtype=np.float32) + 0.1, 0.2, 0.2, unit="mm")
    stack = refocus_stack(ds, plan_from_model(ArbitraryPlanes(100.0, 210.0, 190.0),
                                              np.linspace(193.0, 197.0, 4), four_d=False),
                          "reference")
    folder = tmp_path / "results"
    manifest = write_results(stack, folder)
    assert "image planes" in manifest["skipped_formats"]["ome-tiff"]
    assert FORMATS["ome-tiff"][0] not in manifest["derived"]
    assert {"stack.ome.zarr.zip", "stack.h5", "xz.png"} <= set(manifest["derived"])
    for name in manifest["derived"]:
        assert derive(folder, manifest, name)["sha256"] == _sha(folder / name)
