"""Files the project hands out, read back by the project and by other tools:
the service's ``stack.ome.zarr.zip`` (Zarr group at the zip root, opened by zarr's own
``ZipStore``), the previews' ``depth.tif`` (``cpi-cl info`` / ``cpi-cl preview``), and the HDF5
stack's typed provenance and NeXus NXdata attributes."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cpi_cl.errors import CPIError
from cpi_cl.volumes.stack import Plane, Stack
from tests.volumes_helpers import META, analytic_stack

ROOT = Path(__file__).resolve().parent.parent
Z = [190.0, 191.0, 192.0, 193.0, 194.0]
NY, NX, DX, DY, X0, Y0 = 24, 32, 0.05, 0.04, -0.775, -0.46


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def focus_stack() -> Stack:
    """Five planes on one grid: a random texture whose contrast peaks at z = 192 in the left
    half and at z = 193 in the right half (symmetric weights, so the parabola vertex of the
    depth estimate lands on those planes)."""
    rng = np.random.default_rng(7)
    tex = rng.normal(size=(NY, NX))
    x, y = X0 + DX * np.arange(NX), Y0 + DY * np.arange(NY)
    peak = np.where(np.arange(NX) < NX // 2, 2, 3)[None, :]
    planes = []
    for k, z in enumerate(Z):
        w = np.exp(-((k - peak) ** 2) / 0.5)
        img = (5.0 + w * tex).astype(np.float32)
        planes.append(Plane(z=z, alpha=1.0 + 0.01 * k, beta=0.9, image=img, x=x, y=y))
    return Stack(planes, dict(META))


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    """A job's result folder written by the service's own code: ``write_results`` when the job
    ends, then every derived file as its first download writes it (``derive``)."""
    from cpi_cl.volumes.results import derive, write_results

    folder = tmp_path_factory.mktemp("results")
    manifest = write_results(focus_stack(), folder)
    assert "stack.ome.zarr.zip" in manifest["derived"] and "depth.tif" in manifest["derived"]
    for name in manifest["derived"]:
        derive(folder, manifest, name)
    return folder


def test_service_zip_has_the_zarr_group_at_its_root(results):
    zarr = pytest.importorskip("zarr", reason="OME-Zarr needs zarr >= 3 (Python >= 3.11)")
    path = results / "stack.ome.zarr.zip"
    names = zipfile.ZipFile(path).namelist()
    assert ".zgroup" in names and ".zattrs" in names and "0/.zarray" in names, names[:5]
    store = zarr.storage.ZipStore(str(path), mode="r")
    try:
        root = zarr.open_group(store, mode="r")
        ms = root.attrs["multiscales"][0]
        assert [a["name"] for a in ms["axes"]] == ["z", "y", "x"]
        assert root[ms["datasets"][0]["path"]].shape == (len(Z), NY, NX)
        models = pytest.importorskip("ome_zarr_models.v04",
                                     reason="ome-zarr-models not installed")
        image = models.Image.from_zarr(root)
        assert len(image.attributes.multiscales[0].datasets) == len(ms["datasets"])
    finally:
        store.close()


def test_zipped_store_reads_like_the_folder(results, tmp_path):
    pytest.importorskip("zarr", reason="OME-Zarr needs zarr >= 3 (Python >= 3.11)")
    from cpi_cl.volumes.outputs import write_stack
    from cpi_cl.volumes.read import read_stack, read_volume

    folder = write_stack(tmp_path / "s.ome.zarr", focus_stack())
    a, b = read_volume(folder), read_volume(results / "stack.ome.zarr.zip")
    # the service's zip is derived from stack.exr, whose grids are x0 + k dx: equal to rounding
    np.testing.assert_allclose(b.data, a.data, rtol=0, atol=1e-6 * float(np.max(np.abs(a.data))))
    assert b.origin == pytest.approx(a.origin, rel=1e-12, abs=1e-12)
    assert b.spacing == pytest.approx(a.spacing, rel=1e-12)
    assert len(read_stack(results / "stack.ome.zarr.zip").planes) == len(Z)


def test_a_zip_of_the_older_layout_still_reads(results, tmp_path):
    """Zips written before the group moved to the root hold it in one top folder."""
    pytest.importorskip("zarr", reason="OME-Zarr needs zarr >= 3 (Python >= 3.11)")
    from cpi_cl.volumes.omezarr import read_ome_zarr

    nested, empty = tmp_path / "nested.ome.zarr.zip", tmp_path / "empty.ome.zarr.zip"
    with zipfile.ZipFile(results / "stack.ome.zarr.zip") as src, \
            zipfile.ZipFile(nested, "w") as dst:
        for n in src.namelist():
            dst.writestr(f"stack.ome.zarr/{n}", src.read(n))
    new = read_ome_zarr(results / "stack.ome.zarr.zip")
    assert np.array_equal(read_ome_zarr(nested).data, new.data)
    with zipfile.ZipFile(empty, "w") as z:
        z.writestr("readme.txt", "no store here")
    with pytest.raises(CPIError, match="no Zarr group"):
        read_ome_zarr(empty)


def test_cli_info_and_preview_read_the_service_zip(results, tmp_path):
    pytest.importorskip("zarr", reason="OME-Zarr needs zarr >= 3 (Python >= 3.11)")
    res = cli("info", str(results / "stack.ome.zarr.zip"), "--json")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["format"] == "ome-zarr" and info["kind"] == "volume"
    assert info["planes"] == len(Z) and info["z_min"] == Z[0] and info["z_step"] == 1.0
    assert info["levels"][0] == [len(Z), NY, NX]
    res = cli("preview", str(results / "stack.ome.zarr.zip"), "-o", str(tmp_path / "pv"),
              "--json", "--quiet")
    assert res.returncode == 0, res.stderr
    names = {Path(f).name for f in json.loads(res.stdout)["files"]}
    assert {"contact_sheet.png", "depth.png", "depth.tif"} <= names


def test_cli_info_reads_the_depth_map(results):
    res = cli("info", str(results / "depth.tif"), "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["format"] == "depth-tiff" and d["kind"] == "depth"
    assert d["shape"] == [NY, NX]
    np.testing.assert_allclose(d["spacing"], [DY, DX], rtol=1e-6)
    np.testing.assert_allclose(d["origin"], [Y0, X0], rtol=1e-6, atol=1e-9)
    # the texture is in focus at z = 192 (left) and 193 (right)
    assert 191.5 < d["z_min"] <= 192.5 and 192.5 <= d["z_max"] < 193.5
    assert d["measured_fraction"] > 0.5
    zinfo = json.loads(cli("info", str(results / "stack.npz"), "--json").stdout)
    assert d["unit"] == zinfo["unit"]
    text = cli("info", str(results / "depth.tif")).stdout
    assert "depth map [y, x] (24, 32)" in text and "z of best focus" in text


def test_depth_values_read_back_per_half(results):
    from cpi_cl.volumes.depthfile import read_depth_tiff

    d = read_depth_tiff(results / "depth.tif")
    left, right = d.depth[:, 3:NX // 2 - 3], d.depth[:, NX // 2 + 3:-3]
    assert np.nanmedian(left) == pytest.approx(192.0, abs=0.25)
    assert np.nanmedian(right) == pytest.approx(193.0, abs=0.25)


def test_cli_preview_renders_the_depth_map(results, tmp_path):
    from PIL import Image

    res = cli("preview", str(results / "depth.tif"), "-o", str(tmp_path / "d"), "--json")
    assert res.returncode == 0, res.stderr
    files = json.loads(res.stdout)["files"]
    assert [Path(f).name for f in files] == ["depth.png"]
    img = np.asarray(Image.open(files[0]).convert("L"), dtype=np.float64)
    assert img.std() > 10
    again = cli("preview", str(results / "depth.tif"), "-o", str(tmp_path / "d"))
    assert again.returncode == 4, again.stderr


def test_a_depth_map_is_no_stack(results):
    from cpi_cl.volumes.read import read_stack

    with pytest.raises(CPIError, match="depth map"):
        read_stack(results / "depth.tif")


# --- HDF5: typed provenance, NeXus NXdata ------------------------------------------------------
PROVENANCE = {"optics_f": 100.0, "optics_za": 210, "correction": True, "aperture_radius": None,
              "z_range": [189.0, 203.0, 1.0], "flip": ["y"], "optics": {"model": "x"},
              "software": "cpi-cl test"}


@pytest.fixture()
def h5_file(tmp_path) -> Path:
    from cpi_cl.volumes.hdf5 import write_h5

    st = analytic_stack(np.random.default_rng(3), n=4)
    st.meta.update(PROVENANCE)
    return write_h5(tmp_path / "s.h5", st)


def test_hdf5_provenance_keeps_its_types(h5_file):
    import h5py

    with h5py.File(h5_file, "r") as f:
        a = f.attrs
        assert isinstance(a["optics_f"], np.floating) and a["optics_f"] == 100.0
        assert isinstance(a["optics_za"], np.integer) and a["optics_za"] == 210
        assert isinstance(a["correction"], np.bool_) and bool(a["correction"])
        assert a["z_range"].dtype == np.float64 and list(a["z_range"]) == [189.0, 203.0, 1.0]
        assert [s.decode() if isinstance(s, bytes) else s for s in a["flip"]] == ["y"]
        assert json.loads(a["optics"]) == {"model": "x"}
        assert a["software"] == "cpi-cl test"
        assert "aperture_radius" not in a  # None has no HDF5 value; the JSON meta keeps it
        assert json.loads(a["meta"])["aperture_radius"] is None


def _text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _check_nxdata(g) -> None:
    """The NeXus NXdata rules (NeXus v2024.02, base class NXdata): ``signal`` names a field of
    the group; ``axes`` names one field (or ``.``) per dimension of the signal;
    ``AXISNAME_indices`` is the signal dimension of each axis, whose length matches; axis
    fields carry ``units``."""
    import h5py

    assert _text(g.attrs["NX_class"]) == "NXdata"
    sig = g[_text(g.attrs["signal"])]
    assert isinstance(sig, h5py.Dataset)
    axes = [_text(a) for a in np.atleast_1d(g.attrs["axes"])]
    assert len(axes) == sig.ndim
    for name in axes:
        if name == ".":
            continue
        i = int(g.attrs[f"{name}_indices"])
        assert g[name].ndim == 1 and g[name].shape[0] == sig.shape[i], name
        assert _text(g[name].attrs["units"])


def test_hdf5_nexus_nxdata_of_the_volume_and_planes(h5_file):
    import h5py

    with h5py.File(h5_file, "r") as f:
        assert _text(f.attrs["NX_class"]) == "NXroot"
        entry = f[_text(f.attrs["default"])]
        assert _text(entry.attrs["NX_class"]) == "NXentry"
        data = entry[_text(entry.attrs["default"])]
        _check_nxdata(data)
        assert [_text(a) for a in data.attrs["axes"]] == ["z", "y", "x"]
        assert data["volume"] == f["volume"]  # a hard link: the same dataset, no copy
        assert _text(data["z"].attrs["units"]) == _text(f.attrs["unit"])
        np.testing.assert_array_equal(data["z"][()], f["grid"]["z"][()])
        for name in f["planes"]:
            _check_nxdata(f["planes"][name])


def test_hdf5_reads_back_unchanged(h5_file):
    from cpi_cl.volumes.hdf5 import read_h5, read_h5_volume

    st = read_h5(h5_file)
    assert st.meta["z_range"] == [189.0, 203.0, 1.0] and st.meta["correction"] is True
    assert read_h5_volume(h5_file).data.shape[0] == 4


def test_hdf5_nxdata_as_silx_sees_it(h5_file):
    nxdata = pytest.importorskip("silx.io.nxdata", reason="silx not installed (optional)")
    import h5py

    with h5py.File(h5_file, "r") as f:
        nx = nxdata.get_default(f)
        assert nx is not None and nx.is_valid, getattr(nx, "issues", None)
        assert list(nx.axes_names) == ["z", "y", "x"]
        assert nxdata.is_valid_nxdata(f["planes"]["z0000"])
