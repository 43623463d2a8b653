"""Read any stack or volume file the project writes; the file name picks the reader.

An OME-Zarr is read from its folder or from a zip holding the store at its root (the service's
``stack.ome.zarr.zip``). A ``.tif`` is an ImageJ cube or, when its ImageJ ``Info`` says so, a
depth map (``depth.tif`` of the previews: :mod:`cpi_cl.volumes.depthfile`), which is no stack.
"""

from __future__ import annotations

import os
from pathlib import Path

from cpi_cl.errors import CPIError
from cpi_cl.volumes.formats import FORMATS, READ_SUFFIXES, format_of
from cpi_cl.volumes.grid import Volume, stack_from_volume, volume_from_stack
from cpi_cl.volumes.stack import Stack

#: suffix -> format name (longest suffix wins); derived from :data:`cpi_cl.volumes.formats.FORMATS`
SUFFIXES = dict(READ_SUFFIXES)
#: formats that store a cube (the rest store native planes)
CUBE_FORMATS = tuple(n for n, f in FORMATS.items() if f.kind == "cube")


def file_format(path: str | os.PathLike) -> str:
    """The format name of ``path`` from its suffix; CPIError for an unknown one."""
    fmt = format_of(path)
    if fmt is None:
        raise CPIError(f"unknown file type {Path(path).name!r}; expected one of "
                       f"{', '.join(sorted(SUFFIXES))}")
    return fmt.name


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
    fmt = FORMATS[file_format(path)]
    if fmt.kind == "cube":
        if fmt.name == "imagej-tiff" and content_format(path) == "depth-tiff":
            raise CPIError(f"{path} is a depth map (z of best focus per pixel), not a stack: "
                           "cpi-cl info and cpi-cl preview read it")
        return fmt.read(path)
    return volume_from_stack(read_stack(path), f"a cube of {Path(path).name}")


def read_stack(path: str | os.PathLike) -> Stack:
    """The planes of ``path`` (for cube formats: the cube's slices on the common grid)."""
    fmt = FORMATS[file_format(path)]
    if not Path(path).exists():
        raise FileNotFoundError(f"no such file: {path}")
    if fmt.kind == "planes":
        return fmt.read(path)
    return stack_from_volume(read_volume(path))
