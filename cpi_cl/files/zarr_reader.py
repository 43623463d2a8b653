"""Reading an untrusted Zarr v3 group (a directory ``x.zarr`` or a zip ``x.zarr.zip``/``x.zip``)
without leaving the store and without allocating more than the metadata declares.

Only what this module validates is read; zarr-python is used to *write* stores (``cpi-cl
rechunk``), never to read untrusted ones, so that every byte decoded goes through these checks:

- the store: a directory whose files are all regular files below its root (no symbolic link is
  followed, no key leaves the root: keys are built here from integer chunk indices, never taken
  from the metadata), or a zip checked by :func:`cpi_cl.files.safeio.open_zip` (the same zip checks
  as an ``.npz``), without duplicate names; metadata documents ``zarr.json`` of at most
  :data:`MAX_JSON_BYTES`;
- the array metadata: ``zarr_format`` 3, ``node_type`` ``array``, a real numeric
  ``data_type``, a ``regular`` chunk grid, the ``default`` or ``v2`` chunk key encoding with
  separator ``/`` or ``.``, no storage transformers, and codecs limited to
  :data:`SAFE_CODECS` (``bytes`` first, then at most one of ``gzip``/``zstd``, optionally
  ``crc32c`` last): no sharding, no blosc, no filters that a plugin would run;
- sizes, before anything is read: the declared shape's bytes against the caller's limit, a
  chunk at most :data:`MAX_CHUNK_BYTES` (and the caller's limit), at most
  ``cpi_cl.files.safeio.MAX_CHUNKS`` chunks;
- each chunk when read: present (a missing chunk, which Zarr would read as the fill value, is
  an error: incomplete store), stored bytes at most one chunk plus codec overhead for
  uncompressed chunks exactly one chunk, decompressed into a buffer of exactly one chunk (a
  stream that would inflate further is an error), crc32c checked when present.

Violations raise :class:`~cpi_cl.errors.DatasetError`.
"""

from __future__ import annotations

import json
import math
import os
import stat
import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpi_cl.errors import DatasetError
from cpi_cl.files.safeio import MAX_CHUNKS, check_limit, check_small, nbytes, open_zip

MAX_JSON_BYTES = 1 << 20
MAX_CHUNK_BYTES = 256 << 20  #: decoded bytes of one chunk (what one read holds besides the slab)
MAX_ZIP_ENTRIES = MAX_CHUNKS + 64
SAFE_CODECS = ("bytes", "gzip", "zstd", "crc32c")
ZARR_DTYPES = {
    "int8": "i1", "int16": "i2", "int32": "i4", "int64": "i8",
    "uint8": "u1", "uint16": "u2", "uint32": "u4", "uint64": "u8",
    "float16": "f2", "float32": "f4", "float64": "f8",
}
CODEC_OVERHEAD = 4096  #: bytes a compressed chunk may exceed the raw chunk by (headers, trailer)


def is_zarr_path(path: str | os.PathLike) -> bool:
    """A Zarr v3 store by its name or content: a directory holding ``zarr.json`` or named
    ``*.zarr``, or a file named ``*.zip`` (``x.zarr.zip``)."""
    p = Path(path)
    if p.is_dir():
        return p.suffix.lower() == ".zarr" or (p / "zarr.json").is_file()
    return p.suffix.lower() == ".zip"


# --- stores --------------------------------------------------------------------------------------
class _Store:
    name: str

    def get(self, key: str, limit: int) -> bytes | None:
        """The bytes under ``key`` (None if absent); DatasetError if more than ``limit``."""
        raise NotImplementedError

    def size(self, key: str) -> int | None:
        """The stored size of ``key`` (None if absent), without reading it."""
        raise NotImplementedError

    def close(self) -> None:
        pass


class DirectoryStore(_Store):
    """A directory; keys are ``/``-separated relative paths of regular files below the root.

    Every component is opened relative to its parent directory's descriptor with
    ``O_NOFOLLOW`` (a symbolic link anywhere, file or directory, is refused), so no key reaches
    outside the root whatever the tree holds."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.name = self.root.name
        st = os.lstat(self.root)
        if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
            raise DatasetError(f"{self.name}: a Zarr store must be a directory (not a link)")

    def size(self, key: str) -> int | None:
        return self._walk(key, None)

    def get(self, key: str, limit: int) -> bytes | None:
        return self._walk(key, limit)

    def _walk(self, key: str, limit: int | None):
        parts = key.split("/")
        if any(p in ("", ".", "..") or "\\" in p or "\0" in p for p in parts):
            raise DatasetError(f"Zarr key {key!r} leaves the store")
        flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        dflags = flags | getattr(os, "O_DIRECTORY", 0)
        fds: list[int] = []
        try:
            fd = os.open(self.root, dflags)
            fds.append(fd)
            for i, part in enumerate(parts):
                last = i == len(parts) - 1
                try:
                    st = os.stat(part, dir_fd=fd, follow_symlinks=False)
                except FileNotFoundError:
                    return None
                if stat.S_ISLNK(st.st_mode):
                    raise DatasetError(f"{key!r} in the Zarr store is a symbolic link (only "
                                       "files inside the store are read)")
                if last:
                    if not stat.S_ISREG(st.st_mode):
                        raise DatasetError(f"{key!r} in the Zarr store is not a regular file")
                    if limit is None:
                        return int(st.st_size)
                    if st.st_size > limit:
                        raise DatasetError(f"{key!r} in the Zarr store has {st.st_size} bytes "
                                           f"(at most {limit})")
                    # O_NONBLOCK: a FIFO swapped in after the stat must not block the open
                    fd = os.open(part, flags | getattr(os, "O_NONBLOCK", 0), dir_fd=fd)
                    fds.append(fd)
                    if not stat.S_ISREG(os.fstat(fd).st_mode):
                        raise DatasetError(f"{key!r} in the Zarr store is not a regular file")
                    with os.fdopen(os.dup(fd), "rb") as fh:
                        data = fh.read(limit + 1)
                    if len(data) > limit:
                        raise DatasetError(f"{key!r} in the Zarr store grew past {limit} bytes")
                    return data
                if not stat.S_ISDIR(st.st_mode):
                    return None
                fd = os.open(part, dflags, dir_fd=fd)
                fds.append(fd)
        finally:
            for fd in fds:
                os.close(fd)
        return None


class ZipStore(_Store):
    """A zip file (``zarr.storage.ZipStore``'s layout); members looked up by exact name (nothing
    is extracted, so member names cannot reach the file system)."""

    def __init__(self, path: Path) -> None:
        self.name = Path(path).name
        self._zip, infos = open_zip(path, f"the Zarr zip {self.name}", MAX_ZIP_ENTRIES)
        self._members: dict[str, zipfile.ZipInfo] = {}
        for zi in infos:
            if zi.filename in self._members:
                self._zip.close()
                raise DatasetError(f"{self.name}: two zip members named {zi.filename!r}")
            self._members[zi.filename] = zi

    def size(self, key: str) -> int | None:
        zi = self._members.get(key)
        return None if zi is None else int(zi.file_size)

    def get(self, key: str, limit: int) -> bytes | None:
        zi = self._members.get(key)
        if zi is None:
            return None
        if zi.file_size > limit:
            raise DatasetError(f"{key!r} in the Zarr zip has {zi.file_size} bytes (at most "
                               f"{limit})")
        try:
            with self._zip.open(zi) as fh:
                data = fh.read(limit + 1)
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as exc:
            raise DatasetError(f"{key!r} in the Zarr zip is corrupt: {exc}") from exc
        if len(data) > limit:
            raise DatasetError(f"{key!r} in the Zarr zip inflates past {limit} bytes")
        return data

    def close(self) -> None:
        self._zip.close()


def open_store(path: str | os.PathLike) -> _Store:
    p = Path(path)
    if p.is_dir():
        return DirectoryStore(p)
    if p.is_file() and p.suffix.lower() == ".zip":
        return ZipStore(p)
    raise DatasetError(f"{p.name}: not a Zarr store (a directory x.zarr or a zip x.zarr.zip)")


# --- metadata ------------------------------------------------------------------------------------
def read_json(store: _Store, key: str) -> dict | None:
    raw = store.get(key, MAX_JSON_BYTES)
    if raw is None:
        return None
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DatasetError(f"{key!r} of the Zarr store is not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise DatasetError(f"{key!r} of the Zarr store is not a JSON object")
    return doc


def read_group(store: _Store) -> dict:
    """The root group's attributes; DatasetError unless the root is a Zarr v3 group."""
    doc = read_json(store, "zarr.json")
    if doc is None:
        raise DatasetError(f"{store.name}: no zarr.json at the root (not a Zarr v3 group; "
                           "Zarr v2 stores are not read)")
    if doc.get("zarr_format") != 3 or doc.get("node_type") != "group":
        raise DatasetError(f"{store.name}: the root zarr.json is not a Zarr v3 group")
    attrs = doc.get("attributes", {})
    if not isinstance(attrs, dict):
        raise DatasetError(f"{store.name}: the group's attributes are not an object")
    return attrs


@dataclass(frozen=True)
class ZarrArrayMeta:
    """The checked metadata of one array: ``name`` (its key below the root), ``shape``,
    ``chunks``, ``dtype`` (file byte order), codec pipeline after ``bytes``: ``compressor``
    (None, ``"gzip"`` or ``"zstd"``) and ``crc32c``; chunk keys ``prefix + sep.join(indices)``."""

    name: str
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: np.dtype
    compressor: str | None
    crc32c: bool
    prefix: str
    separator: str
    attributes: dict

    @property
    def chunk_bytes(self) -> int:
        return nbytes(self.chunks, self.dtype.itemsize)

    @property
    def grid(self) -> tuple[int, ...]:
        return tuple(-(-s // c) for s, c in zip(self.shape, self.chunks, strict=True))

    @property
    def n_chunks(self) -> int:
        return math.prod(self.grid)

    def key(self, index: tuple[int, ...]) -> str:
        return f"{self.name}/{self.prefix}{self.separator.join(str(i) for i in index)}"


def _int_list(value, what: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(type(v) is int for v in value):
        raise DatasetError(f"{what} must be a list of integers")
    return tuple(value)


def read_array_meta(store: _Store, name: str, *, max_bytes: int | None = None,
                    max_elements: int | None = None,
                    max_chunk_bytes: int = MAX_CHUNK_BYTES) -> ZarrArrayMeta | None:
    """The metadata of array ``name`` (a single key component), checked; None if absent."""
    if not name or "/" in name or name in (".", ".."):
        raise ValueError(f"array names are single components, got {name!r}")
    doc = read_json(store, f"{name}/zarr.json")
    if doc is None:
        return None
    what = f"{name!r} in the Zarr store"
    if doc.get("zarr_format") != 3 or doc.get("node_type") != "array":
        raise DatasetError(f"{what} is not a Zarr v3 array")
    if doc.get("storage_transformers"):
        raise DatasetError(f"{what} uses storage transformers (not read)")
    dt = doc.get("data_type")
    if not isinstance(dt, str) or dt not in ZARR_DTYPES:
        raise DatasetError(f"{what} must hold real numbers, not data_type {dt!r}")
    shape = _int_list(doc.get("shape"), f"the shape of {what}")
    if any(s < 0 for s in shape):
        raise DatasetError(f"{what} declares a negative dimension")
    grid = doc.get("chunk_grid") or {}
    if not isinstance(grid, dict) or grid.get("name") != "regular":
        raise DatasetError(f"{what} must use the regular chunk grid")
    chunks = _int_list((grid.get("configuration") or {}).get("chunk_shape"),
                       f"the chunk shape of {what}")
    if len(chunks) != len(shape) or any(c < 1 for c in chunks):
        raise DatasetError(f"{what} has chunk shape {chunks} for shape {shape}")
    enc = doc.get("chunk_key_encoding") or {}
    enc_name = enc.get("name") if isinstance(enc, dict) else None
    if enc_name not in ("default", "v2"):
        raise DatasetError(f"{what} uses chunk key encoding {enc_name!r} (default or v2)")
    sep = (enc.get("configuration") or {}).get("separator", "/" if enc_name == "default" else ".")
    if sep not in ("/", "."):
        raise DatasetError(f"{what}: chunk key separator {sep!r} (only '/' or '.')")
    codecs = doc.get("codecs")
    if not isinstance(codecs, list) or not codecs:
        raise DatasetError(f"{what} has no codecs")
    names = [c.get("name") if isinstance(c, dict) else None for c in codecs]
    bad = [n for n in names if n not in SAFE_CODECS]
    if bad:
        raise DatasetError(f"{what} uses codec {bad[0]!r} (only {', '.join(SAFE_CODECS)}; "
                           "no sharding or plugins)")
    if names[0] != "bytes" or names.count("bytes") != 1:
        raise DatasetError(f"{what}: the codec pipeline must start with 'bytes'")
    rest = names[1:]
    crc = bool(rest) and rest[-1] == "crc32c"
    if crc:
        rest = rest[:-1]
    if len(rest) > 1 or "crc32c" in rest:
        raise DatasetError(f"{what}: codecs {names} (bytes, at most one of gzip/zstd, crc32c)")
    endian = (codecs[0].get("configuration") or {}).get("endian", "little")
    base = np.dtype(ZARR_DTYPES[dt])
    if base.itemsize > 1:
        if endian not in ("little", "big"):
            raise DatasetError(f"{what}: bytes codec endian {endian!r}")
        base = base.newbyteorder("<" if endian == "little" else ">")
    if max_elements is not None:
        check_small(name, shape, max_elements)
    check_limit(name, nbytes(shape, base.itemsize), max_bytes)
    attrs = doc.get("attributes", {})
    meta = ZarrArrayMeta(name, shape, chunks, base, rest[0] if rest else None, crc,
                         "c/" if enc_name == "default" else "", sep,
                         attrs if isinstance(attrs, dict) else {})
    if enc_name == "default" and sep == ".":
        meta = ZarrArrayMeta(name, shape, chunks, base, meta.compressor, crc, "c.", sep,
                             meta.attributes)
    limit = max_chunk_bytes if max_bytes is None else min(max_chunk_bytes,
                                                          max(max_bytes, 1 << 20))
    if meta.chunk_bytes > limit:
        raise DatasetError(f"{what} declares {meta.chunk_bytes}-byte chunks {chunks} (at most "
                           f"{limit} bytes per chunk)")
    if meta.n_chunks > MAX_CHUNKS:
        raise DatasetError(f"{what} is split into {meta.n_chunks} chunks (at most "
                           f"{MAX_CHUNKS})")
    if not shape:
        raise DatasetError(f"{what} is a 0-d array (a scalar is stored as an attribute)")
    return meta


def stored_limit(meta: ZarrArrayMeta) -> int:
    """The most bytes a stored chunk of ``meta`` may have (codec overhead included)."""
    limit = meta.chunk_bytes + (4 if meta.crc32c else 0)
    if meta.compressor is not None:
        limit += CODEC_OVERHEAD + meta.chunk_bytes // 100
    return limit


def check_chunks(store: _Store, meta: ZarrArrayMeta) -> int:
    """Every chunk of ``meta`` is present with a plausible stored size (nothing is read);
    returns the stored bytes in all. DatasetError for a missing chunk (Zarr would read the fill
    value: an incomplete store), one larger than :func:`stored_limit`, or an uncompressed one
    whose size is not exactly its chunk's (and checksum's) bytes."""
    limit = stored_limit(meta)
    exact = limit if meta.compressor is None else None  # uncompressed: no codec overhead
    total = 0
    for index in np.ndindex(*meta.grid):
        key = meta.key(index)
        n = store.size(key)
        if n is None:
            raise DatasetError(f"chunk {key!r} of the Zarr store is missing (it would read as "
                               "the fill value): incomplete store (write it with "
                               "write_empty_chunks)")
        if n > limit or (exact is not None and n != exact):
            raise DatasetError(f"chunk {key!r} stores {n} bytes for {meta.chunk_bytes} of data")
        total += n
    return total


def read_chunk(store: _Store, meta: ZarrArrayMeta, index: tuple[int, ...]) -> np.ndarray:
    """Chunk ``index`` (grid coordinates) decoded into an array of exactly ``meta.chunks``
    (edge chunks are stored whole in Zarr v3), native byte order; read-only when stored
    uncompressed (a view of the bytes read)."""
    raw_bytes = meta.chunk_bytes
    key = meta.key(index)
    data = store.get(key, stored_limit(meta))
    if data is None:
        raise DatasetError(f"chunk {key!r} of the Zarr store is missing (it would read as the "
                           "fill value): incomplete store (write it with write_empty_chunks)")
    if meta.crc32c:
        data, tail = data[:-4], data[-4:]
        if len(tail) != 4 or struct.unpack("<I", tail)[0] != _crc32c(data):
            raise DatasetError(f"chunk {key!r} of the Zarr store fails its crc32c check")
    if meta.compressor is None:
        if len(data) != raw_bytes:
            raise DatasetError(f"chunk {key!r} holds {len(data)} bytes, {raw_bytes} expected")
        out = np.frombuffer(data, dtype=meta.dtype).reshape(meta.chunks)  # read-only, no copy
        return out if out.dtype.isnative else out.astype(out.dtype.newbyteorder("="))
    out = np.empty(meta.chunks, dtype=meta.dtype)
    view = memoryview(out.reshape(-1).view(np.uint8))
    if meta.compressor == "gzip":
        d = zlib.decompressobj(wbits=47)  # gzip or zlib header
        try:
            raw = d.decompress(data, raw_bytes)
            extra = d.decompress(d.unconsumed_tail, 1) if d.unconsumed_tail else b""
        except zlib.error as exc:
            raise DatasetError(f"chunk {key!r} is not valid gzip data ({exc})") from exc
        if extra or len(raw) != raw_bytes or not d.eof:
            raise DatasetError(f"chunk {key!r} does not inflate to exactly {raw_bytes} bytes")
        view[:] = raw
    else:  # zstd: decompressed into the chunk's buffer, which bounds it
        from numcodecs.zstd import Zstd

        try:
            Zstd().decode(data, out=out.reshape(-1).view(np.uint8))
        except (RuntimeError, ValueError) as exc:
            raise DatasetError(f"chunk {key!r} is not valid zstd data for one chunk ({exc})"
                               ) from exc
    if not out.dtype.isnative:
        out = out.astype(out.dtype.newbyteorder("="))
    return out


def read_small(store: _Store, name: str, max_elements: int = 2) -> np.ndarray | None:
    """A small array (pitch, offset) as float64, or None if absent."""
    meta = read_array_meta(store, name, max_elements=max_elements, max_chunk_bytes=1 << 16)
    if meta is None:
        return None
    out = np.empty(meta.shape, np.float64)
    for index in np.ndindex(*meta.grid):
        c = read_chunk(store, meta, index)
        sl = tuple(slice(i * n, min((i + 1) * n, s))
                   for i, n, s in zip(index, meta.chunks, meta.shape, strict=True))
        out[sl] = c[tuple(slice(0, s.stop - s.start) for s in sl)]
    return out


def _crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data``, as Zarr's crc32c codec computes it (numcodecs)."""
    from numcodecs.checksum32 import CRC32C

    return int(struct.unpack("<I", bytes(CRC32C().encode(data))[-4:])[0])
