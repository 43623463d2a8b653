"""Write a stack to the format its file name asks for (the extension picks the writer).

The formats, their suffixes and writers are registered once, in :mod:`cpi_cl.volumes.formats`; the
volume writers live in :mod:`cpi_cl.volumes` and are imported only when used, so that this
module (and the CLI) starts without OpenEXR, tifffile or zarr.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from cpi_cl.errors import CPIError
from cpi_cl.volumes.formats import FORMATS, WRITE_SUFFIXES, lazy_writer, write_suffix
from cpi_cl.volumes.stack import Stack

Writer = Callable[..., Path]

#: extension (lower case, with dot) -> writer(path, stack, overwrite=..., **options) -> Path;
#: derived from :data:`cpi_cl.volumes.formats.FORMATS`
WRITERS: dict[str, Writer] = {ext: lazy_writer(FORMATS[fmt])
                              for ext, fmt in sorted(WRITE_SUFFIXES.items())}


def output_format(path: str | os.PathLike) -> str:
    """The key of :data:`WRITERS` that ``path`` ends with (longest match, case-insensitive)."""
    ext = write_suffix(path)
    if ext is None:
        raise CPIError(f"unknown output format for {Path(path).name!r}; use one of "
                       f"{', '.join(sorted(WRITERS))}")
    return ext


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
