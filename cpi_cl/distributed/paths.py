"""Shared-storage paths: every file a task reads or writes must resolve inside a root.

Data travels between the client and the workers as paths on a filesystem that every machine
mounts (NFS, Lustre, GPFS, a local disk for a one-machine cluster); a path that resolves outside
the configured roots (through ``..`` or a symbolic link) is refused on both sides. Where the
workers mount it at another place than the client, :class:`WorkerPaths` turns the client's paths
(and roots) into the workers'.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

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


@dataclass(frozen=True)
class WorkerPaths:
    """Where the workers see the client's folders: ``(client folder, worker folder)`` pairs.

    A client path under a client folder is given to the workers under the matching worker
    folder (the longest client folder wins); any other path is given unchanged. No pairs: the
    workers see everything at the client's paths.
    """

    pairs: tuple[tuple[Path, PurePosixPath], ...] = ()

    @classmethod
    def parse(cls, table: object, base: str | os.PathLike, where: str = "worker_paths"
              ) -> WorkerPaths:
        """From a ``{client folder: worker folder}`` table; a relative client folder is
        relative to ``base``, a worker folder must be absolute (the client cannot resolve it)."""
        if table is None:
            return cls()
        if not isinstance(table, Mapping):
            raise CPIError(f"{where} must be a table of client folder = worker folder")
        pairs: dict[Path, PurePosixPath] = {}
        for client, worker in table.items():
            if not isinstance(client, str) or not isinstance(worker, str) or not client \
                    or not worker:
                raise CPIError(f"{where}: {client!r} = {worker!r}: both must be paths")
            w = PurePosixPath(worker)
            if not w.is_absolute() or ".." in w.parts:
                raise CPIError(f"{where}: the workers' folder {worker!r} must be an absolute "
                               "path without '..'")
            c = (Path(base) / client).resolve()
            if c in pairs:
                raise CPIError(f"{where}: {c} is mapped twice")
            pairs[c] = w
        # longest first: the most specific folder wins
        return cls(tuple(sorted(pairs.items(), key=lambda cw: len(cw[0].parts), reverse=True)))

    def __bool__(self) -> bool:
        return bool(self.pairs)

    def to_worker(self, path: str | os.PathLike) -> str:
        """The workers' name of the client's absolute, resolved ``path``."""
        p = Path(path)
        for client, worker in self.pairs:
            if p == client or p.is_relative_to(client):
                return str(worker / p.relative_to(client))
        return str(p)

    def roots(self, roots: Iterable[str | os.PathLike]) -> tuple[str, ...]:
        """The workers' roots for the client's (resolved) ``roots``: each root mapped, plus
        the worker folder of every client folder inside a root (what the workers reach of
        that root through the mapping)."""
        out: list[str] = []
        for r in (Path(x) for x in roots):
            out.append(self.to_worker(r))
            out += [str(w) for c, w in self.pairs if c != r and c.is_relative_to(r)]
        return tuple(dict.fromkeys(out))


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
