"""A per-user on-disk cache of derived NumPy arrays (geometry-only host work: sparse weights,
stage-1 visiting orders), so that a second process, a service worker or a batch task refocusing
the same geometry loads them instead of rebuilding them.

Entries live in ``$CPI_CL_CACHE_DIR``, else ``$XDG_CACHE_HOME/cpi-cl``, else ``~/.cache/cpi-cl``;
``CPI_CL_DISK_CACHE=0`` turns the cache off. An entry is one file named by the SHA-256 of its
key; it is written under a temporary name and renamed (readers never see half a file), and it
carries the key and the SHA-256 of its arrays, checked on every load. A file that is unreadable,
truncated, for another key or whose digest differs is ignored (and replaced by the next store):
a cache entry is never trusted, so callers also check the bounds of whatever indexes memory.
Each namespace keeps at most ``MAX_NAMESPACE_BYTES`` (oldest entries removed first).
Every failure to read or write is silent: the cache only ever saves time.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

#: Bump when the layout of entries changes.
FORMAT = 1
#: Bytes kept per namespace; past this the least recently stored entries are removed.
MAX_NAMESPACE_BYTES = 512 << 20


def cache_dir() -> Path | None:
    """The cache folder, or None when the cache is turned off."""
    if os.environ.get("CPI_CL_DISK_CACHE", "1") == "0":
        return None
    explicit = os.environ.get("CPI_CL_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cpi-cl"


def source_fingerprint(*modules) -> str:
    """SHA-256 of the source files of ``modules``: part of a key, so that an entry built by
    other code (another version, a local edit) is never used; "" (callers then keep nothing
    on disk) when a source cannot be read."""
    h = hashlib.sha256()
    for m in modules:
        try:
            h.update(Path(m.__file__).read_bytes())
        except (OSError, TypeError):  # no source to read (frozen, zipped): no cache
            return ""
    return h.hexdigest()


def key_digest(key: str) -> str:
    return hashlib.sha256(f"{FORMAT}\0{key}".encode()).hexdigest()


MAGIC = b"CPICLC1\n"


def _path(namespace: str, key: str) -> Path | None:
    folder = cache_dir()
    return None if folder is None else folder / namespace / f"{key_digest(key)}.bin"


def load(namespace: str, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored for ``key`` (writable, C-contiguous), or None: missing, turned off, or
    not exactly what was stored under this key."""
    path = _path(namespace, key)
    if path is None:
        return None
    try:
        with open(path, "rb") as fh:
            data = bytearray(os.fstat(fh.fileno()).st_size)
            if fh.readinto(data) != len(data):
                return None
        view = memoryview(data)
        if bytes(view[: len(MAGIC)]) != MAGIC:
            return None
        n_head = int.from_bytes(view[len(MAGIC) : len(MAGIC) + 4], "little")
        body = len(MAGIC) + 4 + n_head
        head = json.loads(bytes(view[len(MAGIC) + 4 : body]).decode())
        if head["key"] != key or head["sha256"] != hashlib.sha256(view[body:]).hexdigest():
            return None
        arrays = {}
        for name, dtype, shape, offset in head["arrays"]:
            dt = np.dtype(dtype)
            if dt.hasobject:
                return None
            count = int(np.prod(shape, dtype=np.int64))
            arrays[str(name)] = np.frombuffer(data, dt, count, body + int(offset)).reshape(shape)
        return arrays
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError):
        return None


def store(namespace: str, key: str, arrays: dict[str, np.ndarray]) -> None:
    """Keep ``arrays`` for ``key`` (replacing any entry); silently does nothing on failure."""
    path = _path(namespace, key)
    if path is None:
        return
    parts, table, offset = [], [], 0
    for name, a in arrays.items():
        a = np.asarray(a)
        a = a if a.flags.c_contiguous else a.copy(order="C")  # (ascontiguousarray makes 0-d 1-d)
        table.append([name, a.dtype.str, list(a.shape), offset])
        parts.append(a.tobytes())
        offset += a.nbytes
        pad = -offset % 8  # keep every array aligned
        parts.append(b"\0" * pad)
        offset += pad
    payload = b"".join(parts)
    head = json.dumps({"key": key, "sha256": hashlib.sha256(payload).hexdigest(),
                       "arrays": table}).encode()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".bin")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(MAGIC + len(head).to_bytes(4, "little") + head + payload)
            os.replace(tmp, path)
            _trim(path.parent)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    except OSError:
        return


def _trim(folder: Path) -> None:
    """Remove the oldest entries of ``folder`` until it holds at most MAX_NAMESPACE_BYTES."""
    found = []
    for e in os.scandir(folder):
        with contextlib.suppress(OSError):
            st = e.stat()
            found.append((st.st_mtime_ns, st.st_size, e.path))
    total = sum(size for _, size, _ in found)
    for _, size, p in sorted(found):
        if total <= MAX_NAMESPACE_BYTES:
            break
        with contextlib.suppress(OSError):
            os.unlink(p)
        total -= size
