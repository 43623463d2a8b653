"""The one output-format registry (cpi_cl/volumes/formats.py): every registered
format
round-trips through its own writer and reader and reads the same through a library nobody here
wrote (OpenEXR, tifffile, zarr, h5py, numpy); suffix -> format -> media type is one answer for
the writers, the readers, the service's result files, the client and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
import typing
from pathlib import Path

import numpy as np
import pytest

from cpi_cl.errors import CPIError
from cpi_cl.volumes import formats
from cpi_cl.volumes.grid import volume_from_stack
from tests.volumes_helpers import analytic_stack

ROOT = Path(__file__).resolve().parent.parent


def independent_read(fmt: str, path: Path) -> list[np.ndarray]:
    """The pixels of ``path`` read with a third-party library only: one array per plane (planes
    formats: ascending z, npz: as stored) or the cube's z slices."""
    if fmt == "exr":
        import OpenEXR

        f = OpenEXR.File(str(path), separate_channels=True)
        return [np.asarray(p.channels["Y"].pixels) for p in f.parts]
    if fmt in ("ome-tiff", "imagej-tiff"):
        import tifffile

        data = np.asarray(tifffile.imread(path))
        return list(data.reshape(-1, *data.shape[-2:]))
    if fmt == "ome-zarr":
        zarr = pytest.importorskip("zarr", reason="OME-Zarr needs zarr >= 3 (Python >= 3.11)")
        root = zarr.open_group(str(path), mode="r")
        level0 = root.attrs["multiscales"][0]["datasets"][0]["path"]
        return list(np.asarray(root[level0][...]))
    if fmt == "hdf5":
        import h5py

        with h5py.File(path, "r") as f:
            return [f[f"planes/{k}/image"][()] for k in sorted(f["planes"])]
    if fmt == "npz":
        with np.load(path, allow_pickle=False) as z:
            return [z[f"image_{k:04d}"] for k in range(len(z["z"]))]
    raise AssertionError(f"no independent reader for {fmt}: add one with the new format")


def test_every_registered_format_round_trips(rng, tmp_path):
    from cpi_cl.volumes.outputs import WRITERS, output_format, write_stack
    from cpi_cl.volumes.read import file_format, read_stack, read_volume

    stack = analytic_stack(rng)
    cube = volume_from_stack(stack)
    by_z = sorted(stack.planes, key=lambda p: p.z)
    for name, fmt in formats.FORMATS.items():
        if not fmt.available():
            pytest.skip(f"{name}: {fmt.requires} not installed")
        assert fmt.suffixes == tuple(sorted(fmt.suffixes, key=len, reverse=True)), name
        for suffix in fmt.suffixes:
            path = tmp_path / f"stack-{name}{suffix}"
            assert output_format(path) == suffix and suffix in WRITERS
            assert formats.format_of(path) is fmt and file_format(path) == name
            assert formats.format_of(path.with_name(path.name.upper())) is fmt  # any case
            written = write_stack(path, stack)
            own = fmt.read(written)  # the registry's reader: a Volume (cube) or a Stack
            theirs = independent_read(name, written)
            if fmt.kind == "cube":
                assert np.array_equal(own.data, cube.data), name
                assert np.array_equal(np.stack(theirs), cube.data), name
                assert np.array_equal(read_volume(written).data, cube.data), name
                assert own.unit == "mm", name
            else:
                ref = stack.planes if name == "npz" else by_z  # npz keeps the given order
                got = [p.image for p in own.planes]
                for a, b, c in zip(ref, got, theirs, strict=True):
                    assert np.array_equal(a.image, b) and np.array_equal(a.image, c), name
                assert own.unit == "mm", name
            assert len(read_stack(written).planes) == len(stack.planes), name
        for extra in fmt.read_suffixes:  # read-only suffixes (zipped store, bare .zarr)
            assert formats.format_of(f"x{extra}") is fmt and formats.write_suffix(f"x{extra}") \
                in (None, *fmt.suffixes)


def test_suffix_format_and_media_type_agree_for_every_service_format(tmp_path):
    from cpi_cl.clients.client import SUFFIX_FORMATS, format_for
    from cpi_cl.volumes.read import SUFFIXES
    from cpi_cl.volumes.results import FORMATS, available_formats, media_type

    assert list(FORMATS) == list(formats.SERVICE_FORMATS)
    assert "hdf5" in FORMATS and FORMATS["hdf5"] == ("stack.h5", ".h5", "application/x-hdf5")
    for name in formats.SERVICE_FORMATS:
        fmt = formats.FORMATS[name]
        download, writer_suffix, mtype = FORMATS[name]
        assert download == fmt.download and mtype == fmt.media_type
        assert media_type(download) == formats.media_type(download) == fmt.media_type
        assert format_for(download) == name  # the client downloads it by that name
        assert formats.download_format(tmp_path / download) is fmt
        assert SUFFIXES[next(s for s in SUFFIXES if download.endswith(s))] == name  # readable
        assert writer_suffix in fmt.suffixes and download.startswith("stack" + writer_suffix)
        for s in fmt.download_suffixes:
            assert (s, name) in SUFFIX_FORMATS
    assert set(available_formats()) <= set(FORMATS)
    # names that are no stack file keep their media types
    assert media_type("preview-0001.png") == "image/png" and media_type("depth.tif") == \
        "image/tiff" and media_type("manifest.json") == "application/octet-stream"
    with pytest.raises(CPIError, match=r"\.h5"):
        format_for("stack.png")


def test_tables_that_derive_from_the_registry():
    """What used to be separate tables now equals the registry's views."""
    from cpi_cl.volumes.outputs import WRITERS
    from cpi_cl.volumes.read import CUBE_FORMATS, SUFFIXES

    assert set(WRITERS) == {s for f in formats.FORMATS.values() for s in f.suffixes} == {
        ".exr", ".ome.tif", ".ome.tiff", ".tif", ".tiff", ".ome.zarr", ".h5", ".hdf5", ".npz"}
    assert set(CUBE_FORMATS) == {"ome-tiff", "imagej-tiff", "ome-zarr"}
    assert set(formats.CUBE_SUFFIXES) == {".ome.tif", ".ome.tiff", ".tif", ".tiff", ".ome.zarr"}
    assert SUFFIXES[".ome.zarr.zip"] == SUFFIXES[".zarr"] == "ome-zarr"
    assert formats.format_of("a.ome.tif").name == "ome-tiff"  # longest suffix wins
    assert formats.format_of("a.tif").name == "imagej-tiff"
    assert formats.format_of("a.png") is None and formats.download_format("a.ome.zarr") is None


def test_the_batch_manifest_checks_the_registry_cube_suffixes():
    from cpi_cl.distributed import manifest

    if set(manifest.CUBE_FORMATS) != set(formats.CUBE_SUFFIXES):
        pytest.fail("cpi_cl/distributed/manifest.py CUBE_FORMATS differs from the registry")
    assert manifest.CUBE_FORMATS is formats.CUBE_SUFFIXES


def test_the_service_takes_every_service_format_as_f():
    pytest.importorskip("fastapi", reason="the service extra is not installed")
    from cpi_cl.server.jobs import FormatName

    offered = set(typing.get_args(FormatName))
    missing = set(formats.SERVICE_FORMATS) - offered
    assert offered <= set(formats.SERVICE_FORMATS)
    assert not missing


def test_the_cli_names_each_file_as_the_registry_does(rng, tmp_path):
    """``cpi-cl info`` (the CLI's reader) answers each written file's registered format."""
    from cpi_cl.volumes.outputs import write_stack

    stack = analytic_stack(rng, n=3)
    for name, fmt in formats.FORMATS.items():
        if not fmt.available():
            continue
        path = write_stack(tmp_path / f"s{fmt.suffixes[-1]}", stack)
        res = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "info", str(path),
                              "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout)["format"] == name, res.stdout[:300]
