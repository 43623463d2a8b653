"""Write a stack to the format its file name asks for (the extension picks the writer)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from cpi_cl.errors import CPIError
from cpi_cl.stack import Stack, save_stack_npz

Writer = Callable[..., Path]

#: extension (lower case, with dot) -> writer(path, stack, overwrite=...) -> Path
WRITERS: dict[str, Writer] = {".npz": save_stack_npz}


def output_format(path: str | os.PathLike) -> str:
    """The key of :data:`WRITERS` that ``path`` ends with (longest match, case-insensitive)."""
    name = Path(path).name.lower()
    for ext in sorted(WRITERS, key=len, reverse=True):
        if name.endswith(ext):
            return ext
    raise CPIError(
        f"unknown output format for {Path(path).name!r}; use one of {', '.join(sorted(WRITERS))}"
    )


def write_stack(path: str | os.PathLike, stack: Stack, *, overwrite: bool = False) -> Path:
    """Write ``stack`` to ``path`` atomically; refuses to replace a file unless ``overwrite``."""
    fmt = output_format(path)
    p = Path(path)
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p} exists (use --overwrite to replace it)")
    if not p.parent.is_dir():
        raise CPIError(f"output folder does not exist: {p.parent}")
    return WRITERS[fmt](p, stack, overwrite=overwrite)
