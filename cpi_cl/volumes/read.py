"""Read any stack or volume file the project writes; the file name picks the reader.

An OME-Zarr is read from its folder or from a zip holding the store at its root (the service's
``stack.ome.zarr.zip``). A ``.tif`` is an ImageJ cube or, when its ImageJ ``Info`` says so, a
depth map (``depth.tif`` of the previews: :mod:`cpi_cl.volumes.depthfile`), which is no stack.
"""

from __future__ import annotations

import os
from pathlib import Path

from cpi_cl.errors import CPIError
from cpi_cl.stack import Stack, load_stack_npz
from cpi_cl.volumes.grid import Volume, stack_from_volume, volume_from_stack

#: suffix -> format name (longest suffix wins)
SUFFIXES = {
    ".exr": "exr", ".ome.tif": "ome-tiff", ".ome.tiff": "ome-tiff", ".tif": "imagej-tiff",
    ".tiff": "imagej-tiff", ".ome.zarr": "ome-zarr", ".zarr": "ome-zarr", ".h5": "hdf5",
    ".hdf5": "hdf5", ".npz": "npz", ".ome.zarr.zip": "ome-zarr", ".zarr.zip": "ome-zarr",
}
#: formats that store a cube (the rest store native planes)
CUBE_FORMATS = ("ome-tiff", "imagej-tiff", "ome-zarr")


def file_format(path: str | os.PathLike) -> str:
    """The format name of ``path`` from its suffix; CPIError for an unknown one."""
    name = Path(path).name.lower().rstrip("/")
    for suffix in sorted(SUFFIXES, key=len, reverse=True):
        if name.endswith(suffix):
            return SUFFIXES[suffix]
    raise CPIError(f"unknown file type {Path(path).name!r}; expected one of "
                   f"{', '.join(sorted(SUFFIXES))}")


def content_format(path: str | os.PathLike) -> str:
    """:func:`file_format`, except ``depth-tiff`` for a depth map TIFF (looked at inside)."""
    fmt = file_format(path)
    if fmt == "imagej-tiff":
        from cpi_cl.volumes.depthfile import is_depth_tiff

        if is_depth_tiff(path):
            return "depth-tiff"
    return fmt


def read_volume(path: str | os.PathLike) -> Volume:
    """The common-grid cube of ``path`` (resampled from the planes for per-plane formats)."""
    fmt = file_format(path)
    if fmt == "ome-tiff":
        from cpi_cl.volumes.ometiff import read_ome_tiff

        return read_ome_tiff(path)
    if fmt == "imagej-tiff":
        from cpi_cl.volumes.imagej import read_imagej_tiff

        if content_format(path) == "depth-tiff":
            raise CPIError(f"{path} is a depth map (z of best focus per pixel), not a stack: "
                           "cpi-cl info and cpi-cl preview read it")
        return read_imagej_tiff(path)
    if fmt == "ome-zarr":
        from cpi_cl.volumes.omezarr import read_ome_zarr

        return read_ome_zarr(path)
    return volume_from_stack(read_stack(path), f"a cube of {Path(path).name}")


def read_stack(path: str | os.PathLike) -> Stack:
    """The planes of ``path`` (for cube formats: the cube's slices on the common grid)."""
    fmt = file_format(path)
    if not Path(path).exists():
        raise FileNotFoundError(f"no such file: {path}")
    if fmt == "exr":
        from cpi_cl.volumes.exr import read_exr

        return read_exr(path)
    if fmt == "hdf5":
        from cpi_cl.volumes.hdf5 import read_h5

        return read_h5(path)
    if fmt == "npz":
        return load_stack_npz(path)
    return stack_from_volume(read_volume(path))
