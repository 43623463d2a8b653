"""Shared checks for reading TIFF files back: quiet tifffile, map its errors, detect truncation."""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from pathlib import Path

from cpi_cl.errors import CPIError


@contextlib.contextmanager
def quiet_tifffile() -> Iterator[None]:
    """Silence tifffile's log warnings (damaged files are reported as CPIError instead)."""
    log = logging.getLogger("tifffile")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        log.setLevel(level)


@contextlib.contextmanager
def open_tiff(path: str | os.PathLike) -> Iterator[object]:
    """``tifffile.TiffFile`` of ``path``; FileNotFoundError or CPIError for bad files."""
    import tifffile

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {p}")
    with quiet_tifffile():
        try:
            tif = tifffile.TiffFile(str(p))
        except (tifffile.TiffFileError, ValueError, OSError, EOFError) as exc:
            raise CPIError(f"{p} is not a readable TIFF file: {exc}") from exc
        try:
            yield tif
        finally:
            tif.close()


def check_complete(tif, path: str | os.PathLike, n_planes: int) -> None:
    """CPIError unless the file has ``n_planes`` pages whose data lie inside the file."""
    p = Path(path)
    size = p.stat().st_size
    pages = list(tif.pages)
    if len(pages) != n_planes:
        raise CPIError(f"{p} is truncated or corrupt: {len(pages)} of {n_planes} planes found")
    for k, page in enumerate(pages):
        offsets = getattr(page, "dataoffsets", ())
        counts = getattr(page, "databytecounts", ())
        if not offsets or any(o + c > size for o, c in zip(offsets, counts, strict=True)):
            raise CPIError(f"{p} is truncated or corrupt: data of plane {k} lies past the end")


def read_pages(tif, path: str | os.PathLike, shape: tuple[int, ...]):
    """The pixel data as float32 ``shape``; CPIError if the file does not match it."""
    import numpy as np

    with quiet_tifffile():
        try:
            data = tif.asarray()
        except (ValueError, OSError, EOFError) as exc:
            raise CPIError(f"{path} is truncated or corrupt: {exc}") from exc
    if data.dtype != np.float32 or data.size != int(np.prod(shape)):
        raise CPIError(f"{path}: expected float32 data of shape {shape}, got {data.dtype} "
                       f"{data.shape}")
    return np.ascontiguousarray(data.reshape(shape))
