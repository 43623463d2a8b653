"""Atomic writes: build a file or folder under a temporary name next to it, fsync, rename."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _read_umask() -> int:
    # os.umask can only be read by setting it; done once, at import, before any threads write
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: The process umask, applied to files and folders created under temporary names.
UMASK = _read_umask()


def _writable_parent(final: Path, overwrite: bool) -> Path:
    """The folder ``final`` goes in; refuses an existing ``final`` unless ``overwrite``."""
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} exists (use --overwrite to replace it)")
    parent = final.parent if str(final.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {parent}")
    return parent


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; on success rename it onto ``final``.

    On any exception the temporary file is removed and ``final`` is untouched, so a crash never
    leaves a truncated file under the final name.
    """
    final = Path(final)
    parent = _writable_parent(final, overwrite)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".part", dir=parent)
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600; results are shared in labs, so give them the usual umask mode
    os.chmod(tmp_path, 0o666 & ~UMASK)
    try:
        yield tmp_path
        with open(tmp_path, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


@contextlib.contextmanager
def atomic_directory(final: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield an empty temporary folder next to ``final``; on success it becomes ``final``.

    On any exception the temporary folder is removed and ``final`` is untouched. With
    ``overwrite`` an existing ``final`` is first renamed aside and removed only after the new
    folder is in place, so a crash never leaves a half-written folder under the final name.
    """
    final = Path(final)
    parent = _writable_parent(final, overwrite)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".part", dir=parent))
    os.chmod(tmp, 0o777 & ~UMASK)  # mkdtemp makes 0700; outputs get the usual umask mode
    try:
        yield tmp
        _fsync_tree(tmp)
        old = None
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".old", dir=parent))
            os.replace(final, old / final.name)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _fsync_tree(folder: Path) -> None:
    """Flush every file under ``folder`` to disk before the rename publishes it."""
    for f in folder.rglob("*"):
        if f.is_file():
            fd = os.open(f, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
