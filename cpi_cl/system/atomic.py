"""Atomic, durable writes: the one place that knows how a file or folder reaches its final name.

Every result writer builds its output under a temporary name next to the final one and hands
it to this module, which guarantees, on a local POSIX file system that honours ``fsync`` (a
network file system gives what its ``fsync`` and ``rename`` give):

* **all or nothing**: the final name holds the old content or the complete new content, never
  a truncated file or a mix of two writers, whatever happens (an exception, a killed process,
  a power cut);
* **durable on return**: when :func:`atomic_path` or :func:`atomic_directory` returns, the new
  bytes are on disk (the file, or every file and folder of a tree, fsynced before the rename)
  and so is the new name (the parent folder fsynced after the rename), so that a power cut
  after a job is reported finished cannot lose its result;
* **clean failure**: on any exception the temporary file or folder is removed and the final
  name is untouched;
* **one temporary per attempt**: temporary names carry the process id and a random token
  (``.NAME.<pid>-<token>.part``), so that concurrent writers of one final name (Dask retries,
  speculative or lost workers, two service workers) never write into the same temporary; each
  rename installs one writer's complete file and the last rename wins.

:func:`replace` and :func:`replace_many` publish what is already complete and durable (an
attempt's results folder, files built in a scratch folder) under its final name, durably.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path


def _read_umask() -> int:
    # os.umask can only be read by setting it; done once, at import, before any threads write
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: The process umask (temporary files and folders are created with the usual umask modes).
UMASK = _read_umask()


def _writable_parent(final: Path, overwrite: bool) -> Path:
    """The folder ``final`` goes in; refuses an existing ``final`` unless ``overwrite``."""
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} exists (use --overwrite to replace it)")
    parent = final.parent if str(final.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {parent}")
    return parent


def temporary_name(final: str | os.PathLike, suffix: str = ".part") -> Path:
    """A name next to ``final`` that no other process or attempt uses: ``.NAME.<pid>-<token>``
    plus ``suffix`` (hidden, so that listings and globs of results skip it)."""
    final = Path(final)
    return final.with_name(f".{final.name}.{os.getpid()}-{secrets.token_hex(6)}{suffix}")


def fsync_path(path: str | os.PathLike) -> None:
    """Flush the file or folder ``path`` (its bytes, or its entries) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: str | os.PathLike) -> None:
    """Make the entries of ``folder`` (names created, renamed or removed in it) durable."""
    fsync_path(Path(folder) if str(folder) else Path("."))


def _fsync_tree(folder: Path) -> None:
    """Flush every file under ``folder``, then every folder (deepest first, ``folder`` last),
    so that the whole tree is on disk before a rename publishes it."""
    dirs = [folder]
    for f in folder.rglob("*"):
        if f.is_symlink():
            continue
        if f.is_dir():
            dirs.append(f)
        elif f.is_file():
            fsync_path(f)
    for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
        fsync_path(d)


def remove_tree(folder: Path, patience: float = 5.0) -> None:
    """Remove ``folder`` and everything in it, trying again for up to ``patience`` seconds: a
    writer with I/O threads of its own (zarr writes chunks from its event-loop thread) may
    still create files in it after the error that stopped it reached us, and one pass of
    ``rmtree`` then leaves a folder behind."""
    import time

    deadline = time.monotonic() + patience
    while True:
        shutil.rmtree(folder, ignore_errors=True)
        if not os.path.lexists(folder) or time.monotonic() > deadline:
            return
        time.sleep(0.05)


def _parents(*paths: Path) -> list[Path]:
    """The distinct parent folders of ``paths``, in order."""
    seen: dict[Path, None] = {}
    for p in paths:
        seen.setdefault(p.parent if str(p.parent) else Path("."), None)
    return list(seen)


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a new, empty temporary file next to ``final`` (unique to this attempt); when the
    block succeeds, fsync it, rename it onto ``final`` and fsync the folder.

    Guarantees of the module docstring: ``final`` is the old or the whole new file, durable on
    return; on any exception the temporary file is removed and ``final`` is untouched. The
    writer may replace the temporary file (truncate, rewrite) but must close it before the
    block ends. FileExistsError for an existing ``final`` unless ``overwrite``.
    """
    final = Path(final)
    parent = _writable_parent(final, overwrite)
    tmp = temporary_name(final)
    # O_EXCL: the name is ours alone; 0o666 under the umask: results are shared in labs
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        yield tmp
        fsync_path(tmp)
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_dir(parent)


@contextlib.contextmanager
def atomic_directory(final: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a new, empty temporary folder next to ``final`` (unique to this attempt); when the
    block succeeds, fsync every file and folder in it and rename it onto ``final``, then fsync
    the parent folder.

    Guarantees of the module docstring. On any exception the temporary folder is removed and
    ``final`` is untouched. With ``overwrite`` an existing ``final`` is first renamed aside and
    removed only after the new folder is in place, so a crash never leaves a half-written
    folder under the final name (at worst a hidden ``.NAME.<pid>-<token>.old`` is left).
    """
    final = Path(final)
    parent = _writable_parent(final, overwrite)
    tmp = temporary_name(final)
    os.mkdir(tmp, 0o777)  # the umask applies: outputs get the usual folder mode
    old = None
    try:
        yield tmp
        _fsync_tree(tmp)
        if final.exists():
            old = temporary_name(final, ".old")
            os.replace(final, old)
        os.replace(tmp, final)
    except BaseException:
        remove_tree(tmp)
        if old is not None and not final.exists():
            with contextlib.suppress(OSError):
                os.replace(old, final)  # the new folder did not make it: put the old one back
        raise
    fsync_dir(parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def atomic_write_bytes(final: str | os.PathLike, data: bytes, *, overwrite: bool = True) -> Path:
    """Write ``data`` to ``final`` through :func:`atomic_path` (its guarantees); returns
    ``final``."""
    final = Path(final)
    with atomic_path(final, overwrite=overwrite) as tmp:
        tmp.write_bytes(data)
    return final


def atomic_write_text(final: str | os.PathLike, text: str, *, overwrite: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``final`` through :func:`atomic_path` (its guarantees);
    returns ``final``."""
    return atomic_write_bytes(final, text.encode("utf-8"), overwrite=overwrite)


def replace(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Rename the complete, already durable file or folder ``src`` onto ``dst`` (atomic, as
    ``os.replace``: an existing ``dst`` file, or empty folder, is replaced) and fsync the
    folders of both names, so that the move survives a power cut once this returns."""
    replace_many([(src, dst)])


def replace_many(moves: Iterable[tuple[str | os.PathLike, str | os.PathLike]]) -> None:
    """:func:`replace` for several moves, each rename atomic on its own, the folders fsynced
    once at the end (each distinct one once: cheaper than one :func:`replace` per file). A
    failed rename raises at once; the moves before it stay done, and durable."""
    done: list[Path] = []
    try:
        for src, dst in moves:
            src, dst = Path(src), Path(dst)
            os.replace(src, dst)
            done += [dst, src]
    finally:
        for folder in _parents(*done):
            with contextlib.suppress(FileNotFoundError):
                fsync_dir(folder)


@contextlib.contextmanager
def scratch_directory(near: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a new temporary folder next to ``near`` (unique to this attempt, hidden), removed
    with everything in it when the block ends: a place to build files that :func:`replace` or
    :func:`replace_many` then publish. Nothing in it is fsynced (publish only files that were
    written through :func:`atomic_path` or were fsynced otherwise)."""
    tmp = temporary_name(near, suffix)
    os.mkdir(tmp, 0o777)
    try:
        yield tmp
    finally:
        remove_tree(tmp)
