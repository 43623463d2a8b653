"""The one registry of output formats: where a new output format goes.

Each :class:`OutputFormat` names a format once: its id (the service's ``?f=`` value and the
name :func:`cpi_cl.volumes.read.file_format` answers), the file suffixes that pick it, its
writer and reader (``"module:function"``, imported only when used, so that importing this
module, :mod:`cpi_cl.volumes.outputs` or the CLI loads no OpenEXR, tifffile, zarr or h5py), the
media
type its file is served with, whether it stores one common-grid cube (``kind="cube"``: the
stack is resampled, and needs equally spaced z) or the native planes (``kind="planes"``),
whether the service writes it for every job, and the file name a job's result has.

Everything else derives from :data:`FORMATS`: the writers by extension
(:data:`cpi_cl.volumes.outputs.WRITERS`), the readers and suffix table of
:mod:`cpi_cl.volumes.read`,
the result files of :mod:`cpi_cl.volumes.results`, the client's download formats
(:func:`cpi_cl.clients.client.format_for`) and the cube suffixes the batch manifests check
(:data:`CUBE_SUFFIXES`). Adding a format is one entry here (and its writer/reader module).

Suffixes are lower case with their dot; a file name picks the format whose suffix it ends with,
longest suffix first (``x.ome.tif`` is OME-TIFF, ``x.tif`` ImageJ), case-insensitively.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

Kind = Literal["cube", "planes"]


@dataclass(frozen=True)
class OutputFormat:
    """One output format (see the module docstring)."""

    name: str  #: id: ``?f=`` of the service, :func:`cpi_cl.volumes.read.file_format`'s answer
    title: str  #: for people
    suffixes: tuple[str, ...]  #: written and read, longest first; ``suffixes[0]`` is canonical
    writer: str  #: ``"module:function"``, ``function(path, stack, overwrite=..., **options)``
    reader: str  #: ``"module:function"``: a Stack reader (planes) or a Volume reader (cube)
    media_type: str  #: of the file the service serves (the zip for a zipped store)
    kind: Kind  #: ``cube``: one resampled ZYX cube; ``planes``: each plane on its own grid
    requires: tuple[str, ...] = ()  #: modules the writer needs (absent: format unavailable)
    read_suffixes: tuple[str, ...] = ()  #: read only (a zipped store, a bare ``.zarr``)
    service: bool = False  #: the service writes it for every job
    download: str | None = None  #: the name of the job's result file (service formats)
    zipped: bool = False  #: the store is a folder; the service serves it zipped
    image_planes: bool = False  #: a cube of image planes [y, x] only (no 2D-gamma stacks)

    @property
    def all_suffixes(self) -> tuple[str, ...]:
        """Every suffix that reads as this format, longest first."""
        return tuple(sorted({*self.suffixes, *self.read_suffixes}, key=len, reverse=True))

    @property
    def download_suffixes(self) -> tuple[str, ...]:
        """Suffixes of a downloaded result file (``.ome.zarr.zip`` for a zipped store)."""
        return tuple(s + ".zip" for s in self.suffixes) if self.zipped else self.suffixes

    def available(self) -> bool:
        """Whether this interpreter can write it (every module in ``requires`` is installed)."""
        return all(_installed(m) for m in self.requires)

    def write(self, path: str | os.PathLike, stack, **options) -> Path:
        """Call the writer (no checks: :func:`cpi_cl.volumes.outputs.write_stack` makes them)."""
        return _resolve(self.writer)(path, stack, **options)

    def read(self, path: str | os.PathLike):
        """Call the reader: a Stack (``kind="planes"``) or a Volume (``kind="cube"``)."""
        return _resolve(self.reader)(path)


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def _resolve(target: str) -> Callable:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


#: every output format, in the order the service lists its results
FORMATS: dict[str, OutputFormat] = {f.name: f for f in (
    OutputFormat("exr", "OpenEXR multi-part, one part per plane", (".exr",),
                 "cpi_cl.volumes.exr:write_exr", "cpi_cl.volumes.exr:read_exr",
                 "image/x-exr", "planes", requires=("OpenEXR",), service=True,
                 download="stack.exr"),
    OutputFormat("ome-tiff", "OME-TIFF (BigTIFF) of the common-grid cube",
                 (".ome.tiff", ".ome.tif"),
                 "cpi_cl.volumes.ometiff:write_ome_tiff", "cpi_cl.volumes.ometiff:read_ome_tiff",
                 "image/tiff", "cube", requires=("tifffile",), service=True,
                 download="stack.ome.tif", image_planes=True),
    OutputFormat("ome-zarr", "OME-Zarr 0.4 with a 2x pyramid", (".ome.zarr",),
                 "cpi_cl.volumes.omezarr:write_ome_zarr", "cpi_cl.volumes.omezarr:read_ome_zarr",
                 "application/zip", "cube", requires=("zarr",),
                 read_suffixes=(".ome.zarr.zip", ".zarr.zip", ".zarr"), service=True,
                 download="stack.ome.zarr.zip", zipped=True),
    OutputFormat("npz", "the project's stack .npz", (".npz",),
                 "cpi_cl.volumes.stack:save_stack_npz", "cpi_cl.volumes.stack:load_stack_npz",
                 "application/octet-stream", "planes", service=True, download="stack.npz"),
    OutputFormat("hdf5", "HDF5 with the native planes, the cube and NeXus NXdata",
                 (".hdf5", ".h5"),
                 "cpi_cl.volumes.hdf5:write_h5", "cpi_cl.volumes.hdf5:read_h5",
                 "application/x-hdf5", "planes", requires=("h5py",), service=True,
                 download="stack.h5"),
    OutputFormat("imagej-tiff", "ImageJ hyperstack of the common-grid cube", (".tiff", ".tif"),
                 "cpi_cl.volumes.imagej:write_imagej_tiff",
                 "cpi_cl.volumes.imagej:read_imagej_tiff",
                 "image/tiff", "cube", requires=("tifffile",), image_planes=True),
)}

#: the formats a job's results hold (when :meth:`OutputFormat.available`), in listing order
SERVICE_FORMATS: tuple[str, ...] = tuple(n for n, f in FORMATS.items() if f.service)
#: suffixes a file is written with, whose format stores one resampled cube (equal z steps)
CUBE_SUFFIXES: tuple[str, ...] = tuple(s for f in FORMATS.values() if f.kind == "cube"
                                       for s in f.suffixes)


def _by_suffix(pairs) -> dict[str, str]:
    return dict(sorted(pairs, key=lambda p: len(p[0]), reverse=True))


#: written suffix -> format id, longest first (what ``-o NAME`` may end with)
WRITE_SUFFIXES: dict[str, str] = _by_suffix((s, f.name) for f in FORMATS.values()
                                            for s in f.suffixes)
#: read suffix -> format id, longest first (adds zipped stores and bare ``.zarr``)
READ_SUFFIXES: dict[str, str] = _by_suffix((s, f.name) for f in FORMATS.values()
                                           for s in f.all_suffixes)
#: downloaded result suffix -> service format id, longest first (``cpi-cl submit -o NAME``)
DOWNLOAD_SUFFIXES: dict[str, str] = _by_suffix((s, f.name) for f in FORMATS.values()
                                               if f.service for s in f.download_suffixes)


def _match(path: str | os.PathLike, table: dict[str, str]) -> tuple[str, str] | None:
    name = Path(path).name.lower().rstrip("/")
    for suffix, fmt in table.items():  # longest first
        if name.endswith(suffix):
            return suffix, fmt
    return None


def write_suffix(path: str | os.PathLike) -> str | None:
    """The written suffix that ``path`` ends with (``.ome.tif``), or None."""
    m = _match(path, WRITE_SUFFIXES)
    return m[0] if m else None


def format_of(path: str | os.PathLike,
              table: dict[str, str] = READ_SUFFIXES) -> OutputFormat | None:
    """The format of the file ``path`` by its suffix (``table``: which suffixes count), or
    None when none matches."""
    m = _match(path, table)
    return FORMATS[m[1]] if m else None


def download_format(path: str | os.PathLike) -> OutputFormat | None:
    """The service format a downloaded result named ``path`` is (``x.ome.zarr.zip`` is
    ``ome-zarr``), or None."""
    return format_of(path, DOWNLOAD_SUFFIXES)


def media_type(name: str) -> str:
    """The media type the service serves the result file ``name`` with: a format's own for a
    stack file, ``image/png`` for previews, ``image/tiff`` for ``depth.tif``, else
    ``application/octet-stream``."""
    for f in FORMATS.values():
        if f.download == name:
            return f.media_type
    low = name.lower()
    if low.endswith(".png"):
        return "image/png"
    if low.endswith((".tif", ".tiff")):
        return "image/tiff"
    return "application/octet-stream"


def download_names() -> dict[str, str]:
    """``{format id: result file name}`` of the service formats."""
    return {n: FORMATS[n].download for n in SERVICE_FORMATS}  # type: ignore[misc]


def lazy_writer(fmt: OutputFormat) -> Callable[..., Path]:
    """A function that imports ``fmt``'s writer on first call."""
    module, _, name = fmt.writer.partition(":")

    def writer(path: str | os.PathLike, stack, **options) -> Path:
        return _resolve(fmt.writer)(path, stack, **options)

    writer.__name__ = writer.__qualname__ = name
    writer.__doc__ = f"Lazy alias of :func:`{module}.{name}`."
    return writer
