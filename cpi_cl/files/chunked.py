"""Lazy, chunked Gamma (contract C1): Γ read from disk in slabs along its first axis.

A :class:`ChunkedGamma` stands for ``gamma[ya, xa, yb, xb]`` (4D) or ``gamma[xa, xb]`` (2D)
stored in an HDF5 dataset (chunked or contiguous) or a Zarr v3 array. It never holds Γ: every
``g[a0:a1]`` / ``g[i]`` reads those rows of axis 0 (``ya`` in 4D, ``xa`` in 2D) into a new
C-contiguous float32 array, checks them finite (NaN/Inf raise
:class:`~cpi_cl.errors.DatasetError`) and returns it. Reading a slab costs the slab plus one
decoded chunk.

Files are untrusted: they are opened with the checks of :mod:`cpi_cl.files.safeio` (HDF5: hard links
only, no external storage or virtual datasets, real numbers, every chunk present and inside the
file, deflate/shuffle/fletcher32 only) or :mod:`cpi_cl.files.zarr_reader` (Zarr: no symbolic links
or
keys outside the store, safe codecs only, bounded decoding), plus a bound on one chunk's decoded
size (:data:`MAX_CHUNK_BYTES`) so that a slab read stays within its budget.

A :class:`MappedGamma` (``load_dataset(path, mmap=True, lazy=True)`` of a contiguous little-endian
float32 HDF5, what ``cpi-cl refocus`` opens) is the same interface over the file's pages: reads
are read-only views (no copy), checked finite, released by the consumer once used, and its
SHA-256 is remembered per unchanged file in :mod:`cpi_cl.system.diskcache`.

A ChunkedGamma pickles as its file name and key (for Dask: each worker opens its own slabs from
shared storage); unpickling opens and checks the file again.
"""

from __future__ import annotations

import hashlib
import math
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cpi_cl.errors import DatasetError

MAX_CHUNK_BYTES = 256 << 20  #: decoded bytes of one stored chunk a lazy read may need
HASH_SLAB_BYTES = 64 << 20  #: bytes per slab when hashing or scanning a whole Γ
FINITE_PIECE = 1 << 22  #: elements checked for NaN/Inf at a time (bounds the bool temporary)


#: target bytes of one stored chunk of Gamma (what one read of a slab decodes at a time)
GAMMA_CHUNK_BYTES = 4 << 20


def gamma_chunks(shape: tuple[int, ...], target: int = GAMMA_CHUNK_BYTES,
                 itemsize: int = 4) -> tuple[int, ...]:
    """The chunk shape of a stored Gamma, for the refocus access pattern: slabs of whole rows
    along axis 0 (``ya`` of ``[ya, xa, yb, xb]``, ``xa`` of ``[xa, xb]``).

    A chunk is ``(k, *shape[1:])`` - ``k`` whole rows of axis 0, as many as fit ``target``
    bytes (at least 1) - so a slab ``gamma[a0:a1]`` decodes only chunks it needs, each once.
    When one row is larger than ``target``, the chunk is one row split along the next axis,
    ``(1, c, ...)``, and so on: a slab still reads whole chunks, ``ceil(xa / c)`` per row."""
    shape = tuple(int(s) for s in shape)
    chunks = list(shape)
    for axis in range(len(shape)):
        inner = math.prod(shape[axis + 1:]) * itemsize  # bytes of one step along this axis
        if inner <= target:
            chunks[axis] = max(1, min(shape[axis], target // inner))
            break
        chunks[axis] = 1
    return tuple(chunks)


def check_finite(a: np.ndarray, start: int = 0) -> None:
    """DatasetError at the first NaN/Inf of ``a`` (flat pieces; ``start`` names axis-0 row 0)."""
    flat = a.reshape(-1)
    for i in range(0, flat.size, FINITE_PIECE):
        piece = flat[i : i + FINITE_PIECE]
        if not np.isfinite(piece).all():
            bad = int(np.count_nonzero(~np.isfinite(piece)))
            row = start + (i // max(1, int(np.prod(a.shape[1:]))))
            raise DatasetError(f"gamma contains {bad}+ NaN or Inf values (near row {row} of "
                               "axis 0)")


class ChunkedGamma:
    """Γ on disk, read in slabs along axis 0 (see the module docstring).

    Attributes: ``shape``, ``ndim``, ``dtype`` (always float32: what reads return),
    ``file_dtype`` (as stored), ``nbytes``/``size`` (of the float32 array), ``chunks`` (the
    stored chunk shape; for a contiguous HDF5 dataset ``(1, *shape[1:])``, the natural read
    unit), ``storage`` (``"hdf5-chunked"``, ``"hdf5-contiguous"``, ``"zarr"``), ``compression``
    (codec/filter names), ``path``, ``is_lazy = True``."""

    is_lazy = True

    def __init__(self, backend: _Backend) -> None:
        self._b = backend
        self.shape: tuple[int, ...] = backend.shape
        self.chunks: tuple[int, ...] = backend.chunks
        self.file_dtype: np.dtype = backend.dtype
        self.dtype = np.dtype(np.float32)
        self.storage: str = backend.storage
        self.compression: list[str] = backend.compression
        self.path: Path = backend.path

    # --- array-like ------------------------------------------------------------------------------
    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        return self.size * 4

    @property
    def row_bytes(self) -> int:
        """float32 bytes of one row of axis 0."""
        return math.prod(self.shape[1:]) * 4

    @property
    def chunk_bytes(self) -> int:
        """Decoded bytes of one stored chunk."""
        return math.prod(self.chunks) * self.file_dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return (f"ChunkedGamma({self.path.name}, shape={self.shape}, chunks={self.chunks}, "
                f"{self.storage})")

    def __getitem__(self, key) -> np.ndarray:
        rest: tuple = ()
        if isinstance(key, tuple):
            key, rest = (key[0], key[1:]) if key else (slice(None), ())
        n = self.shape[0]
        if isinstance(key, (int, np.integer)):
            i = int(key) + (n if key < 0 else 0)
            if not 0 <= i < n:
                raise IndexError(f"index {key} out of range for axis 0 of size {n}")
            out = self.read(i, i + 1)[0]
        elif isinstance(key, slice):
            a0, a1, step = key.indices(n)
            if step != 1:
                raise IndexError("a lazy Gamma reads contiguous slabs only (step 1)")
            out = self.read(a0, max(a0, a1))
        else:
            raise IndexError(f"a lazy Gamma is indexed along axis 0 by an int or a slice, "
                             f"not {type(key).__name__}")
        if rest:
            out = np.ascontiguousarray(out[(slice(None), *rest) if out.ndim == self.ndim
                                           else rest])
        return out

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        """All of Γ in memory (reads the whole file: only when it fits the budget)."""
        a = self.read(0, self.shape[0])
        return a if dtype is None else a.astype(dtype, copy=False)

    # --- reading ---------------------------------------------------------------------------------
    def read(self, a0: int, a1: int) -> np.ndarray:
        """Rows ``[a0, a1)`` of axis 0 as a new C-contiguous float32 array, checked finite."""
        if not 0 <= a0 <= a1 <= self.shape[0]:
            raise IndexError(f"rows [{a0}, {a1}) outside axis 0 of size {self.shape[0]}")
        out = np.empty((a1 - a0, *self.shape[1:]), np.float32)
        if a1 > a0:
            self._b.read_into(a0, a1, out)
            check_finite(out, a0)
        return out

    def slab_rows(self, budget_bytes: int) -> int:
        """Rows of axis 0 per slab so that a slab (float32) fits ``budget_bytes``: at least 1,
        rounded down to whole stored chunks when a chunk's rows fit (each chunk decoded once)."""
        rows = max(1, int(budget_bytes) // max(1, self.row_bytes))
        c0 = self.chunks[0]
        if rows >= c0:
            rows -= rows % c0
        return min(rows, self.shape[0])

    def iter_slabs(self, rows: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """``(start, slab)`` over all of axis 0, ``rows`` per slab (default: ~64 MiB)."""
        rows = rows or self.slab_rows(HASH_SLAB_BYTES)
        for a0 in range(0, self.shape[0], rows):
            yield a0, self.read(a0, min(a0 + rows, self.shape[0]))

    def sha256(self) -> str:
        """SHA-256 of Γ's float32 C-order bytes, hashed slab by slab (equal to
        :func:`cpi_cl.system.hashing.array_sha256` of the whole array); also checks it finite."""
        h = hashlib.sha256()
        for _, slab in self.iter_slabs():
            h.update(slab)
        return h.hexdigest()

    def close(self) -> None:
        self._b.close()

    def __enter__(self) -> ChunkedGamma:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- pickling (Dask): the file's name, opened and checked again where unpickled ------------
    def __getstate__(self) -> dict:
        return {"spec": self._b.spec(), "shape": self.shape, "chunks": self.chunks}

    def __setstate__(self, state: dict) -> None:
        kind, path, name, max_bytes = state["spec"]
        g = open_gamma(path, name=name, max_bytes=max_bytes, kind=kind)
        if g.shape != tuple(state["shape"]) or g.chunks != tuple(state["chunks"]):
            raise DatasetError(f"{Path(path).name}: Gamma changed since it was opened "
                               f"({g.shape} {g.chunks}, was {state['shape']} {state['chunks']})")
        self.__dict__.update(g.__dict__)


# --- backends ------------------------------------------------------------------------------------
class _Backend:
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: np.dtype
    storage: str
    compression: list[str]
    path: Path

    def read_into(self, a0: int, a1: int, out: np.ndarray) -> None:
        raise NotImplementedError

    def spec(self) -> tuple:
        raise NotImplementedError

    def close(self) -> None:
        pass


_H5_FILTERS = {1: "deflate", 2: "shuffle", 3: "fletcher32"}


class H5Backend(_Backend):
    """An HDF5 dataset (``name`` below the root, a hard link), checked by :mod:`cpi_cl.files.safeio`
    when opened; the file stays open read-only until :meth:`close`."""

    def __init__(self, path: Path, name: str = "gamma", max_bytes: int | None = None,
                 *, inflate_check: bool = False) -> None:
        import h5py
        from h5py import h5d

        from cpi_cl.files.safeio import h5_check_storage, h5_dataset

        self.path, self.name, self.max_bytes = Path(path), name, max_bytes
        self._f = h5py.File(self.path, "r")
        try:
            ds = h5_dataset(self._f, name)
            if ds is None:
                raise DatasetError(f"{self.path.name}: no {name!r} dataset in the HDF5 file")
            dcpl = ds.id.get_create_plist()
            if dcpl.get_layout() == h5d.CHUNKED:  # before anything else looks at the chunks
                cb = math.prod(int(c) for c in dcpl.get_chunk()) * ds.dtype.itemsize
                if cb > MAX_CHUNK_BYTES:
                    raise DatasetError(f"{name} has {cb}-byte chunks {dcpl.get_chunk()}: a "
                                       "lazy read decodes whole chunks (at most "
                                       f"{MAX_CHUNK_BYTES} bytes)")
            h5_check_storage(ds, name, os.stat(self.path).st_size, max_bytes=max_bytes,
                             inflate_check=inflate_check)
            self.shape = tuple(int(s) for s in ds.shape)
            self.dtype = np.dtype(ds.dtype)
            if dcpl.get_layout() == h5d.CHUNKED:
                self.chunks = tuple(int(c) for c in ds.chunks)
                self.storage = "hdf5-chunked"
                self.compression = [_H5_FILTERS.get(dcpl.get_filter(i)[0], "?")
                                    for i in range(dcpl.get_nfilters())]
            else:
                self.chunks = (1, *self.shape[1:]) if self.shape else ()
                self.storage = "hdf5-contiguous"
                self.compression = []
            self._ds = ds
        except BaseException:
            self._f.close()
            raise
        self._lock = threading.Lock()

    def read_into(self, a0: int, a1: int, out: np.ndarray) -> None:
        try:
            with self._lock:
                self._ds.read_direct(out, source_sel=np.s_[a0:a1])
        except (OSError, ValueError, RuntimeError, TypeError) as exc:
            raise DatasetError(f"{self.path.name}: cannot read rows {a0}..{a1} of "
                               f"{self.name}: {exc}") from exc

    def spec(self) -> tuple:
        return ("hdf5", str(self.path), self.name, self.max_bytes)

    def close(self) -> None:
        self._f.close()


class ZarrBackend(_Backend):
    """A Zarr v3 array read by :mod:`cpi_cl.files.zarr_reader` (never by zarr-python)."""

    def __init__(self, path: Path, name: str = "gamma", max_bytes: int | None = None,
                 *, store=None) -> None:
        from cpi_cl.files import zarr_reader as zr

        self.path, self.name, self.max_bytes = Path(path), name, max_bytes
        self._own = store is None
        self._store = zr.open_store(self.path) if store is None else store
        try:
            meta = zr.read_array_meta(self._store, name, max_bytes=max_bytes,
                                      max_chunk_bytes=MAX_CHUNK_BYTES)
            if meta is None:
                raise DatasetError(f"{self.path.name}: no {name!r} array in the Zarr group")
            self.stored_bytes = zr.check_chunks(self._store, meta)
        except BaseException:
            if self._own:
                self._store.close()
            raise
        self.meta = meta
        self.shape, self.chunks, self.dtype = meta.shape, meta.chunks, meta.dtype
        self.storage = "zarr"
        self.compression = [c for c in (meta.compressor, "crc32c" if meta.crc32c else None) if c]

    def read_into(self, a0: int, a1: int, out: np.ndarray) -> None:
        from cpi_cl.files.zarr_reader import read_chunk

        m = self.meta
        grid = m.grid
        c0 = m.chunks[0]
        for i0 in range(a0 // c0, (a1 - 1) // c0 + 1):
            r0, r1 = max(a0, i0 * c0), min(a1, (i0 + 1) * c0)
            for rest in np.ndindex(*grid[1:]):
                chunk = read_chunk(self._store, m, (i0, *rest))
                dst = [slice(r0 - a0, r1 - a0)]
                src = [slice(r0 - i0 * c0, r1 - i0 * c0)]
                for j, n, s in zip(rest, m.chunks[1:], m.shape[1:], strict=True):
                    lo, hi = j * n, min((j + 1) * n, s)
                    dst.append(slice(lo, hi))
                    src.append(slice(0, hi - lo))
                out[tuple(dst)] = chunk[tuple(src)]

    def spec(self) -> tuple:
        return ("zarr", str(self.path), self.name, self.max_bytes)

    def close(self) -> None:
        if self._own:
            self._store.close()


def open_gamma(path: str | os.PathLike, *, name: str = "gamma", max_bytes: int | None = None,
               kind: str | None = None) -> ChunkedGamma:
    """A :class:`ChunkedGamma` over ``name`` in an HDF5 file or a Zarr v3 store (``kind``
    ``"hdf5"``/``"zarr"``, default from the path: see
    :func:`cpi_cl.files.zarr_reader.is_zarr_path`),
    checked as untrusted; ``max_bytes`` bounds its declared (stored, uncompressed) size."""
    from cpi_cl.files.zarr_reader import is_zarr_path

    p = Path(path)
    kind = kind or ("zarr" if is_zarr_path(p) else "hdf5")
    if kind == "zarr":
        return ChunkedGamma(ZarrBackend(p, name, max_bytes))
    try:
        return ChunkedGamma(H5Backend(p, name, max_bytes))
    except OSError as exc:
        raise DatasetError(f"{p.name}: not a readable HDF5 file ({exc})") from exc


def is_lazy(gamma) -> bool:
    """Whether ``gamma`` is a lazy Γ (C1) rather than an ndarray."""
    return bool(getattr(gamma, "is_lazy", False))


# --- a contiguous HDF5 Γ mapped from the file ---------------------------------------------------
DIGEST_NAMESPACE = "gamma-sha256"
#: A file changed less than this many seconds before it was opened may still be changing within
#: its timestamps' granularity: its digest is not remembered ("racy" entries, as git does).
DIGEST_SETTLE_S = 2.0


class MappedGamma(ChunkedGamma):
    """A contiguous little-endian float32 HDF5 Γ mapped read-only from its file (what
    ``load_dataset(path, mmap=True, lazy=True)`` opens for such a file): ``g[a0:a1]`` is a
    read-only view of the file's pages (no copy), checked finite; :meth:`release` lets go of
    a view's pages once used, so one pass keeps a piece resident at a time. Everything else
    (checks, pickling as the file's name, ``chunks == (1, *shape[1:])``) is
    :class:`ChunkedGamma`'s.

    Its SHA-256 (:meth:`sha256`, or the digest a pass that read every row in order hands to
    :meth:`record_sha256`) is remembered in :mod:`cpi_cl.system.diskcache` keyed by the file's
    identity
    (path, device, inode, size, mtime and ctime in ns, Γ's offset and shape), so the next
    process on the same unchanged file needs no hash pass (:meth:`known_sha256`). Only a file
    whose timestamps are older than :data:`DIGEST_SETTLE_S` at opening and whose stat is the
    same after the pass is remembered."""

    def __init__(self, backend: H5Backend, mapped: np.ndarray, offset: int) -> None:
        super().__init__(backend)
        self._map = mapped
        self._offset = int(offset)
        self._opened = _now()
        self._stat = _stat_key(self.path)

    def read(self, a0: int, a1: int) -> np.ndarray:
        """Rows ``[a0, a1)`` of axis 0: a read-only C-contiguous view of the map, checked
        finite."""
        if not 0 <= a0 <= a1 <= self.shape[0]:
            raise IndexError(f"rows [{a0}, {a1}) outside axis 0 of size {self.shape[0]}")
        view = self._map[a0:a1]
        check_finite(view, a0)
        return view

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        a = np.array(self._map, dtype=dtype or np.float32, copy=True)
        check_finite(a)
        return a

    def release(self, view: np.ndarray) -> None:
        """Drop the resident pages under ``view`` (a read of this Γ), keeping them in the page
        cache (:func:`cpi_cl.system.pages.release_pages`)."""
        from cpi_cl.system.pages import release_pages

        release_pages(view)

    # --- the digest, remembered per file -------------------------------------------------------
    def _digest_key(self) -> str:
        return f"{self._stat}\0{self._offset}\0{self.shape}"

    def known_sha256(self) -> str | None:
        """The remembered SHA-256 of this unchanged file's Γ, or None."""
        from cpi_cl.system import diskcache

        if self._stat is None or _stat_key(self.path) != self._stat:
            return None
        z = diskcache.load(DIGEST_NAMESPACE, self._digest_key())
        d = None if z is None else z.get("sha256")
        if d is None or d.dtype != np.uint8 or d.shape != (32,):
            return None
        return bytes(d).hex()

    def record_sha256(self, digest: str) -> None:
        """Remember ``digest`` (of all of Γ, read since this object was opened) for this file,
        if it had settled before it was opened and has not changed since."""
        from cpi_cl.system import diskcache

        st = self._stat
        if st is None or _stat_key(self.path) != st or len(digest) != 64:
            return
        if max(st[-2:]) * 1e-9 > self._opened - DIGEST_SETTLE_S:
            return
        diskcache.store(DIGEST_NAMESPACE, self._digest_key(),
                        {"sha256": np.frombuffer(bytes.fromhex(digest), np.uint8)})

    def sha256(self) -> str:
        """SHA-256 of Γ's float32 C-order bytes: remembered, or one pass (pages released as
        it goes; checks Γ finite), then remembered."""
        known = self.known_sha256()
        if known is not None:
            return known
        h = hashlib.sha256()
        for _, slab in self.iter_slabs():
            h.update(slab)
            self.release(slab)
        digest = h.hexdigest()
        self.record_sha256(digest)
        return digest

    def __setstate__(self, state: dict) -> None:  # unpickled: a plain (read, not mapped) one
        self.__class__ = ChunkedGamma
        ChunkedGamma.__setstate__(self, state)


def _now() -> float:
    import time

    return time.time()


def _stat_key(path: Path) -> tuple | None:
    """The file's identity for the digest cache: real path, device, inode, size, mtime and
    ctime (ns); None if it cannot be read."""
    try:
        st = os.stat(path)
        return (os.path.realpath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns,
                st.st_ctime_ns)
    except OSError:
        return None


def open_mapped(path: str | os.PathLike, mapped: np.ndarray, offset: int, *,
                name: str = "gamma", max_bytes: int | None = None) -> MappedGamma:
    """A :class:`MappedGamma` over ``mapped`` (the file's Γ, from
    ``cpi_cl.files.dataset._map_contiguous``, ``offset`` its byte offset in the file)."""
    p = Path(path)
    try:
        return MappedGamma(H5Backend(p, name, max_bytes), mapped, offset)
    except OSError as exc:
        raise DatasetError(f"{p.name}: not a readable HDF5 file ({exc})") from exc
