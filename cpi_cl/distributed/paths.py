"""Shared-storage paths: every file a task reads or writes must resolve inside a root.

Data travels between the client and the workers as paths on a filesystem that every machine
mounts at the same place (NFS, Lustre, GPFS, a local disk for a one-machine cluster); a path that
resolves outside the configured roots (through ``..`` or a symbolic link) is refused on both
sides.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

from cpi_cl.errors import CPIError
from cpi_cl.system.hashing import sha256_file

CHUNK = 1 << 22


class PathOutsideRoot(CPIError):
    """A path that resolves outside every shared-storage root."""


def as_roots(roots: str | os.PathLike | Iterable[str | os.PathLike]) -> tuple[Path, ...]:
    """Resolved roots (one path or several)."""
    if isinstance(roots, (str, os.PathLike)):
        roots = [roots]
    out = tuple(Path(r).resolve() for r in roots)
    if not out:
        raise CPIError("no shared-storage root configured")
    return out


def inside(path: str | os.PathLike, roots: Iterable[str | os.PathLike],
           base: str | os.PathLike | None = None) -> Path:
    """``path`` resolved (relative to ``base``, else the first root); PathOutsideRoot unless it
    lies inside one of ``roots``."""
    rs = as_roots(roots)
    p = Path(path)
    if not p.is_absolute():
        p = Path(base if base is not None else rs[0]) / p
    try:
        p = p.resolve()
    except (OSError, RuntimeError, ValueError) as exc:
        raise CPIError(f"unusable path {str(path)!r}: {exc}") from exc
    if not any(p == r or p.is_relative_to(r) for r in rs):
        raise PathOutsideRoot(
            f"{str(path)!r} resolves to {p}, outside the shared-storage root "
            f"{' or '.join(str(r) for r in rs)}"
        )
    return p


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (:func:`cpi_cl.system.hashing.sha256_file`)."""
    return sha256_file(path)


def tree_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file, or of a folder (``.ome.zarr``): every file's relative path and bytes,
    in sorted order."""
    p = Path(path)
    if p.is_file():
        return file_sha256(p)
    if not p.is_dir():
        raise FileNotFoundError(f"{p} does not exist")
    h = hashlib.sha256()
    for f in sorted(x for x in p.rglob("*") if x.is_file()):
        rel = f.relative_to(p).as_posix().encode()
        h.update(len(rel).to_bytes(8, "little") + rel)
        h.update(file_sha256(f).encode())
    return h.hexdigest()
