"""Common-grid cubes: OME-TIFF, ImageJ TIFF, OME-Zarr 0.4 and HDF5, read back with tifffile,
zarr and h5py, against the analytic field the planes sample."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest
import tifffile
import zarr

from cpi_cl.errors import CPIError
from cpi_cl.volumes.checks import StackError
from cpi_cl.volumes.grid import volume_from_stack
from cpi_cl.volumes.hdf5 import read_h5, read_h5_volume
from cpi_cl.volumes.imagej import read_imagej_tiff
from cpi_cl.volumes.ometiff import read_ome_tiff
from cpi_cl.volumes.omezarr import read_ome_zarr
from cpi_cl.volumes.outputs import WRITERS, write_stack
from cpi_cl.volumes.read import read_stack
from cpi_cl.volumes.stack import Plane, Stack
from tests.volumes_helpers import analytic_stack, assert_same_planes, field, random_stack

NGFF_SPACE_UNITS = {"angstrom", "centimeter", "foot", "inch", "kilometer", "meter",
                    "micrometer", "millimeter", "nanometer", "picometer"}


def assert_same_cube(vol, ref) -> None:
    """Bit-identical float32 cube, exact grid (origin, spacing, z), unit and provenance."""
    assert vol.data.dtype == np.float32 and np.array_equal(vol.data, ref.data)
    assert (vol.origin, vol.spacing, vol.unit) == (ref.origin, ref.spacing, ref.unit)
    assert np.array_equal(vol.z, ref.z)
    assert vol.meta == json.loads(json.dumps(ref.meta))


def check_field(volume: np.ndarray, z, y, x, stack: Stack) -> None:
    """``volume[k, j, i]`` equals the analytic field at (z_k, y_j, x_i) inside plane k's field
    of view (bilinear resampling of a bilinear field is exact) and 0 outside it."""
    planes = sorted(stack.planes, key=lambda p: p.z)
    for k, p in enumerate(planes):
        assert z[k] == p.z
        eps = 1e-9
        inx = (x > p.x.min() + eps) & (x < p.x.max() - eps)
        iny = (y > p.y.min() + eps) & (y < p.y.max() - eps)
        outx = (x < p.x.min() - eps) | (x > p.x.max() + eps)
        outy = (y < p.y.min() - eps) | (y > p.y.max() + eps)
        want = field(x[None, :], y[:, None], p.z)
        inside = iny[:, None] & inx[None, :]
        assert inside.sum() > 20
        np.testing.assert_allclose(volume[k][inside], want[inside], rtol=2e-6, atol=2e-6)
        outside = outy[:, None] | outx[None, :]
        assert np.all(volume[k][outside] == 0)


def test_ome_tiff_with_tifffile(rng, tmp_path):
    stack = analytic_stack(rng)
    path = write_stack(tmp_path / "s.ome.tif", stack)
    with tifffile.TiffFile(path) as tif:
        assert tif.is_bigtiff and tif.is_ome
        series = tif.series[0]
        assert series.axes == "ZYX" and series.dtype == np.float32
        data = series.asarray()
        root = ET.fromstring(tif.ome_metadata)
    ns = {"ome": root.tag[1:].split("}")[0]}
    px = root.find("ome:Image/ome:Pixels", ns)
    assert px.get("DimensionOrder") == "XYCZT" and px.get("Type") == "float"
    for a in "XYZ":
        assert px.get(f"PhysicalSize{a}Unit") == "mm"
    dx, dy, dz = (float(px.get(f"PhysicalSize{a}")) for a in "XYZ")
    assert dz == 0.5
    finest = min(abs(p.x[1] - p.x[0]) for p in stack.planes)
    assert dx == pytest.approx(finest, rel=1e-12)
    planes = px.findall("ome:Plane", ns)
    z = np.array([float(p.get("PositionZ")) for p in planes])
    x0, y0 = float(planes[0].get("PositionX")), float(planes[0].get("PositionY"))
    x = x0 + np.arange(data.shape[2]) * dx
    y = y0 + np.arange(data.shape[1]) * dy
    check_field(data, z, y, x, stack)
    # our own reader: bit-identical cube and exact grid/provenance
    assert_same_cube(read_ome_tiff(path), volume_from_stack(stack))


def test_imagej_hyperstack_with_tifffile(rng, tmp_path):
    stack = analytic_stack(rng)
    path = write_stack(tmp_path / "s.tif", stack)
    with tifffile.TiffFile(path) as tif:
        ij = tif.imagej_metadata
        data = tif.asarray()
        xres = tif.pages[0].tags["XResolution"].value
    assert ij["slices"] == len(stack.planes) and ij["unit"] == "mm" and ij["spacing"] == 0.5
    assert ij["Labels"][0] == "z=190 mm"
    ref = volume_from_stack(stack)
    assert xres[0] / xres[1] == pytest.approx(1 / ref.spacing[2], rel=1e-6)
    # ImageJ's calibration: physical x of pixel index i is (i - xorigin) * pixel width
    x = (np.arange(data.shape[2]) - ij["xorigin"]) * ref.spacing[2]
    y = (np.arange(data.shape[1]) - ij["yorigin"]) * ref.spacing[1]
    check_field(data, ref.z, y, x, stack)
    assert_same_cube(read_imagej_tiff(path), ref)


def validate_ngff_04(attrs: dict, arrays: dict) -> None:
    """The NGFF 0.4 'multiscales' rules (spec sections axes, coordinateTransformations,
    multiscales), checked field by field."""
    ms = attrs["multiscales"]
    assert isinstance(ms, list) and len(ms) >= 1
    m = ms[0]
    assert m["version"] == "0.4"
    axes = m["axes"]
    assert 2 <= len(axes) <= 5
    names = [a["name"] for a in axes]
    assert len(set(names)) == len(names)
    space = [a for a in axes if a.get("type") == "space"]
    assert 2 <= len(space) <= 3
    for a in space:
        assert a["unit"] in NGFF_SPACE_UNITS
    datasets = m["datasets"]
    assert len(datasets) >= 1
    sizes = []
    for d in datasets:
        arr = arrays[d["path"]]
        assert arr.ndim == len(axes)
        t = d["coordinateTransformations"]
        assert [x["type"] for x in t][:1] == ["scale"]
        assert [x["type"] for x in t].count("scale") == 1
        assert all(x["type"] in ("scale", "translation") for x in t)
        assert all(len(x.get("scale", x.get("translation"))) == len(axes) for x in t)
        assert all(s > 0 for s in t[0]["scale"])
        sizes.append(np.prod(arr.shape))
    assert sizes == sorted(sizes, reverse=True)  # highest resolution first
    for ch in attrs.get("omero", {}).get("channels", []):
        assert {"start", "min", "end", "max"} <= set(ch["window"]) and "color" in ch


def test_ome_zarr_with_zarr(rng, tmp_path):
    stack = analytic_stack(rng, n=4)
    path = write_stack(tmp_path / "s.ome.zarr", stack)
    root = zarr.open_group(str(path), mode="r")
    attrs = root.attrs.asdict()
    arrays = {k: root[k] for k in ("0", "1")}
    validate_ngff_04(attrs, arrays)
    zarray = json.loads((path / "0" / ".zarray").read_text())
    assert zarray["zarr_format"] == 2 and zarray["dimension_separator"] == "/"
    assert [a["unit"] for a in attrs["multiscales"][0]["axes"]] == ["millimeter"] * 3
    ds = attrs["multiscales"][0]["datasets"]
    base = np.asarray(arrays["0"][...], dtype=np.float64)
    (sz, sy, sx), (tz, ty, tx) = (ds[0]["coordinateTransformations"][i][k]
                                  for i, k in ((0, "scale"), (1, "translation")))
    z = tz + np.arange(base.shape[0]) * sz
    check_field(base.astype(np.float32), z, ty + np.arange(base.shape[1]) * sy,
                tx + np.arange(base.shape[2]) * sx, stack)
    # level 1: the mean of 2x2 blocks, its pixel [0, 0] at the centre of those four pixels
    lvl = np.asarray(arrays["1"][...], dtype=np.float64)
    ny, nx = lvl.shape[1:]
    ref = (base[:, 0:2 * ny:2, 0:2 * nx:2] + base[:, 1:2 * ny:2, 0:2 * nx:2]
           + base[:, 0:2 * ny:2, 1:2 * nx:2] + base[:, 1:2 * ny:2, 1:2 * nx:2]) / 4
    np.testing.assert_allclose(lvl, ref, rtol=1e-6, atol=1e-6)
    s1, t1 = (ds[1]["coordinateTransformations"][i][k] for i, k in ((0, "scale"),
                                                                    (1, "translation")))
    assert s1 == pytest.approx([sz, 2 * sy, 2 * sx], rel=1e-12)
    assert t1 == pytest.approx([tz, ty + sy / 2, tx + sx / 2], rel=1e-12)
    assert_same_cube(read_ome_zarr(path), volume_from_stack(stack))


def test_ome_zarr_passes_the_official_pydantic_models(rng, tmp_path):
    models = pytest.importorskip("ome_zarr_models.v04")
    path = write_stack(tmp_path / "m.ome.zarr", analytic_stack(rng, n=3))
    group = zarr.open_group(str(path), mode="r")
    models.Image.from_zarr(group)


def test_ome_zarr_of_a_2d_stack_has_axes_z_x(rng, tmp_path):
    stack = random_stack(rng, n=3, four_d=False)
    path = write_stack(tmp_path / "s2d.ome.zarr", stack)
    root = zarr.open_group(str(path), mode="r")
    attrs = root.attrs.asdict()
    assert [a["name"] for a in attrs["multiscales"][0]["axes"]] == ["z", "x"]
    validate_ngff_04(attrs, {d["path"]: root[d["path"]]
                             for d in attrs["multiscales"][0]["datasets"]})
    assert read_ome_zarr(path).data.ndim == 2


def test_hdf5_with_h5py(rng, tmp_path):
    stack = analytic_stack(rng)
    path = write_stack(tmp_path / "s.h5", stack)
    with h5py.File(path, "r") as f:
        assert f.attrs["software"] == stack.meta["software"]
        assert f.attrs["dataset_sha256"] == stack.meta["dataset_sha256"]
        ordered = sorted(stack.planes, key=lambda p: p.z)
        for k, p in enumerate(ordered):
            g = f[f"planes/z{k:04d}"]
            assert np.array_equal(g["image"][()], p.image) and np.array_equal(g["x"][()], p.x)
            assert g.attrs["z"] == p.z and g.attrs["dx"] == p.x[1] - p.x[0]
        v = f["volume"]
        assert v.dtype == np.float32 and v.attrs["axes"] == "zyx"
        x, y, z = (v.dims[i][0][()] for i in (2, 1, 0))
        check_field(v[()], z, y, x, stack)
    assert_same_planes(stack, read_h5(path), exact_coords=True)
    assert_same_cube(read_h5_volume(path), volume_from_stack(stack))


def test_hdf5_keeps_irregular_planes_without_a_volume(rng, tmp_path):
    stack = analytic_stack(rng, n=3)
    p = stack.planes[0]
    stack.planes[0] = Plane(z=p.z + 0.1234, alpha=p.alpha, beta=p.beta, image=p.image, x=p.x,
                            y=p.y, coefficients=p.coefficients)
    path = write_stack(tmp_path / "irr.h5", stack)
    assert_same_planes(stack, read_h5(path), exact_coords=True)
    with pytest.raises(CPIError, match="z steps are not equal"):
        read_h5_volume(path)


@pytest.mark.parametrize("ext", [".ome.tif", ".tif", ".ome.zarr"])
def test_cube_formats_refuse_what_has_no_cube(rng, tmp_path, ext):
    irregular = analytic_stack(rng, n=3, order="sorted")
    irregular.planes[2] = Plane(z=200.0, alpha=0, beta=1, image=irregular.planes[2].image,
                                x=irregular.planes[2].x, y=irregular.planes[2].y)
    with pytest.raises(StackError, match="z steps are not equal"):
        write_stack(tmp_path / f"irr{ext}", irregular)
    no_z = Stack([Plane(z=None, alpha=p.alpha, beta=p.beta, image=p.image, x=p.x, y=p.y)
                  for p in irregular.planes], {})
    with pytest.raises(StackError, match="z of every plane"):
        write_stack(tmp_path / f"noz{ext}", no_z)
    if ext != ".ome.zarr":
        with pytest.raises(StackError, match="no y axis"):
            write_stack(tmp_path / f"2d{ext}", random_stack(rng, n=3, four_d=False))
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("ext", [".ome.tif", ".tif"])
def test_tiff_readers_refuse_foreign_and_truncated_files(rng, tmp_path, ext):
    reader = read_ome_tiff if ext == ".ome.tif" else read_imagej_tiff
    foreign = tmp_path / f"foreign{ext}"
    tifffile.imwrite(foreign, np.zeros((3, 8, 8), np.float32), photometric="minisblack")
    with pytest.raises(CPIError, match="not"):
        reader(foreign)
    path = write_stack(tmp_path / f"s{ext}", analytic_stack(rng))
    data = path.read_bytes()
    for keep in (0.9, 0.5, 0.02):
        cut = tmp_path / f"cut{ext}"
        cut.write_bytes(data[: int(len(data) * keep)])
        with pytest.raises(CPIError, match="truncated|corrupt|not"):
            reader(cut)


def test_truncated_hdf5_and_damaged_zarr_are_refused(rng, tmp_path):
    stack = analytic_stack(rng)
    path = write_stack(tmp_path / "s.h5", stack)
    cut = tmp_path / "cut.h5"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CPIError):
        read_h5(cut)
    z = write_stack(tmp_path / "s.ome.zarr", stack)
    (z / ".zattrs").write_text("{}")
    with pytest.raises(CPIError, match="not a cpi-cl OME-Zarr"):
        read_ome_zarr(z)


def test_every_writer_by_name_and_read_back(rng, tmp_path):
    stack = analytic_stack(rng)
    ref = volume_from_stack(stack)
    for ext in sorted(WRITERS):
        path = write_stack(tmp_path / f"stack{ext}", stack)
        back = read_stack(path)
        if ext in (".ome.tif", ".ome.tiff", ".tif", ".tiff", ".ome.zarr"):
            assert np.array_equal(np.stack([p.image for p in back.planes]), ref.data), ext
        else:  # .npz keeps the given plane order, the others store ascending z
            ref_planes = stack.planes if ext == ".npz" else sorted(stack.planes,
                                                                   key=lambda p: p.z)
            for p, q in zip(ref_planes, back.planes, strict=True):
                assert np.array_equal(p.image, q.image), ext
    with pytest.raises(CPIError, match="unknown output format"):
        write_stack(tmp_path / "stack.png", stack)
    with pytest.raises(FileExistsError):
        write_stack(tmp_path / "stack.ome.zarr", stack)


def test_crash_while_writing_leaves_no_file(rng, tmp_path, monkeypatch):
    stack = analytic_stack(rng)
    old = write_stack(tmp_path / "s.ome.zarr", stack)
    before = sorted(p.relative_to(old) for p in old.rglob("*"))

    def crash(*args, **kwargs):
        raise OSError("disk full (injected)")

    monkeypatch.setattr(zarr.Array, "__setitem__", crash)
    with pytest.raises(OSError, match="injected"):
        write_stack(old, stack, overwrite=True)
    assert sorted(p.relative_to(old) for p in old.rglob("*")) == before
    real_imwrite = tifffile.imwrite

    def half_write(path, data, **kwargs):
        real_imwrite(path, data[:1], **kwargs)
        raise OSError("killed (injected)")

    monkeypatch.setattr(tifffile, "imwrite", half_write)
    with pytest.raises(OSError, match="injected"):
        write_stack(tmp_path / "t.ome.tif", stack)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.ome.zarr"]


def test_bad_output_paths(rng, tmp_path):
    stack = analytic_stack(rng, n=2)
    with pytest.raises(CPIError, match="does not exist"):
        write_stack(tmp_path / "missing" / "s.ome.tif", stack)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(CPIError):
        write_stack(blocker / "s.exr", stack)


def test_outputs_import_no_volume_libraries():
    code = ("import sys, cpi_cl.volumes.outputs; "
            "print(sorted(m for m in ('OpenEXR', 'tifffile', 'zarr', 'PIL') if m in sys.modules))")
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stderr
