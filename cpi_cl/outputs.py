"""Write a stack to the format its file name asks for (the extension picks the writer).

The volume writers live in :mod:`cpi_cl.volumes` and are imported only when used, so that this
module (and the CLI) starts without OpenEXR, tifffile or zarr.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from pathlib import Path

from cpi_cl.errors import CPIError
from cpi_cl.stack import Stack, save_stack_npz

Writer = Callable[..., Path]


def _lazy(module: str, name: str) -> Writer:
    """A writer that imports ``module.name`` on first use."""

    def writer(path: str | os.PathLike, stack: Stack, **options) -> Path:
        return getattr(importlib.import_module(module), name)(path, stack, **options)

    writer.__name__ = writer.__qualname__ = name
    writer.__doc__ = f"Lazy alias of :func:`{module}.{name}`."
    return writer


#: extension (lower case, with dot) -> writer(path, stack, overwrite=..., **options) -> Path
WRITERS: dict[str, Writer] = {
    ".npz": save_stack_npz,
    ".exr": _lazy("cpi_cl.volumes.exr", "write_exr"),
    ".ome.tif": _lazy("cpi_cl.volumes.ometiff", "write_ome_tiff"),
    ".ome.tiff": _lazy("cpi_cl.volumes.ometiff", "write_ome_tiff"),
    ".tif": _lazy("cpi_cl.volumes.imagej", "write_imagej_tiff"),
    ".tiff": _lazy("cpi_cl.volumes.imagej", "write_imagej_tiff"),
    ".ome.zarr": _lazy("cpi_cl.volumes.omezarr", "write_ome_zarr"),
    ".h5": _lazy("cpi_cl.volumes.hdf5", "write_h5"),
    ".hdf5": _lazy("cpi_cl.volumes.hdf5", "write_h5"),
}


def output_format(path: str | os.PathLike) -> str:
    """The key of :data:`WRITERS` that ``path`` ends with (longest match, case-insensitive)."""
    name = Path(path).name.lower()
    for ext in sorted(WRITERS, key=len, reverse=True):
        if name.endswith(ext):
            return ext
    raise CPIError(
        f"unknown output format for {Path(path).name!r}; use one of {', '.join(sorted(WRITERS))}"
    )


def write_stack(path: str | os.PathLike, stack: Stack, *, overwrite: bool = False,
                **options) -> Path:
    """Write ``stack`` to ``path`` atomically; refuses to replace a file unless ``overwrite``.

    ``options`` go to the writer (e.g. ``compression="piz"`` for ``.exr``). A stack with NaN
    or Inf pixels is refused (:class:`cpi_cl.volumes.checks.StackError`).
    """
    from cpi_cl.volumes.checks import check_stack

    fmt = output_format(path)
    p = Path(path)
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p} exists (use --overwrite to replace it)")
    if not p.parent.is_dir():
        raise CPIError(f"output folder does not exist: {p.parent}")
    if not os.access(p.parent, os.W_OK):
        raise CPIError(f"output folder is not writable: {p.parent}")
    check_stack(stack)
    return WRITERS[fmt](p, stack, overwrite=overwrite, **options)
