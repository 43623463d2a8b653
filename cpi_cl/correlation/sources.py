"""Frame stacks: file readers.

A frame stack is ``frames[frame, y, x]`` (image sensors) or ``frames[frame, x]`` (1D detectors),
counts in any unit. Storage dtypes: ``uint8``, ``uint16``, ``float32`` (either byte order),
``bool`` and bit-packed 1-bit frames: ``uint8`` rows of ``ceil(width / 8)`` bytes, 8 pixels per
byte, most significant bit first (``np.packbits`` order, TIFF ``FillOrder=1``), each row padded to
a whole byte.

Readers (all stream: memory is bounded by the chunk asked for, not by the file). Frame files
are untrusted like datasets: every container is opened and checked by :mod:`cpi_cl.files.safeio`,
the same code the dataset readers use, and a refusal is a :class:`FramesError`:

* ``.npy`` -- memory-mapped; the header must declare exactly the bytes that follow it; never
  ``allow_pickle``.
* ``.npz`` -- member ``KEY`` (``file.npz::KEY``, or the only member, or ``frames``): memory-mapped
  when stored uncompressed, read sequentially when deflated; the zip's directory and the
  member's header checked first (:class:`~cpi_cl.files.safeio.NpzReader`).
* HDF5 (``.h5``, ``.hdf5``, ``.nxs``) -- dataset ``file.h5::/path`` (or the only 2D/3D dataset,
  or ``frames``), reached by hard links only and stored in the file itself (no external links,
  external storage or virtual datasets); unallocated chunks (which HDF5 would read as fill
  values) are an error.
* multi-page TIFF (``.tif``, ``.tiff``) -- one page per frame (tifffile); every page's data
  inside the file.
* raw binary -- declared :class:`RawSpec` (dtype, shape, header offset); memory-mapped.

``open_frames(..., max_bytes=N)`` also refuses a stack of more than ``N`` uncompressed bytes
(what it declares), before anything is read or inflated.

Pixel geometry (ROI, binning) is in :mod:`cpi_cl.model.layout`.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpi_cl.errors import DatasetError, FramesError
from cpi_cl.files.safeio import (
    NpyHeader,
    NpzReader,
    check_limit,
    h5_check_storage,
    h5_dataset_at,
    nbytes,
    npy_file_header,
    tiff_pages,
)

#: storage dtypes the correlator accepts (after byte-order normalisation; bool is read as uint8)
SUPPORTED_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))
SUPPORTED_TEXT = "uint8, uint16, float32, bool or bit-packed 1-bit (uint8, --bit-packed WIDTH)"

NPY_SUFFIXES = (".npy",)
NPZ_SUFFIXES = (".npz",)
H5_SUFFIXES = (".h5", ".hdf5", ".hdf", ".nxs", ".he5")
TIFF_SUFFIXES = (".tif", ".tiff")
RAW_SUFFIXES = (".raw", ".bin", ".dat")

RAW_DTYPES = {
    "uint8": np.dtype("u1"),
    "uint16": np.dtype("<u2"),
    "uint16le": np.dtype("<u2"),
    "uint16be": np.dtype(">u2"),
    "float32": np.dtype("<f4"),
    "float32le": np.dtype("<f4"),
    "float32be": np.dtype(">f4"),
    "bit1": np.dtype("u1"),
}


def storage_dtype(dtype: np.dtype, where: str) -> np.dtype:
    """The native dtype frames of ``dtype`` are handled in, or :class:`FramesError`."""
    dt = np.dtype(dtype)
    if dt == np.bool_:
        return np.dtype(np.uint8)
    if dt.hasobject:
        raise FramesError(f"{where}: object arrays are never loaded (no pickles); "
                          f"supported dtypes: {SUPPORTED_TEXT}")
    native = dt.newbyteorder("=") if dt.byteorder not in ("=", "|") else dt
    if native.fields is None and native.subdtype is None:
        for ok in SUPPORTED_DTYPES:
            if native == ok:
                return ok
    raise FramesError(f"{where}: unsupported dtype {dt} (supported: {SUPPORTED_TEXT})")


def packed_row_bytes(width: int) -> int:
    """Bytes per row of a bit-packed frame ``width`` pixels wide."""
    return -(-int(width) // 8)


# ------------------------------------------------------------------------------------------------
# sources
# ------------------------------------------------------------------------------------------------
class FrameSource:
    """A stack of frames on disk or in memory, read in chunks of consecutive frames.

    ``storage_shape`` is ``(n, w)`` or ``(n, h, w)`` in storage elements (for bit-packed frames
    the last axis is bytes); :attr:`frame_shape` is in pixels. :meth:`read` returns frames
    ``[k0, k1)`` in native byte order, possibly as a view (valid until :meth:`release`).
    """

    name: str = "frames"
    file: Path | None = None
    file_dtype: np.dtype
    storage_shape: tuple[int, ...]
    packed_width: int | None = None
    sequential: bool = False

    def _init_layout(self, file_dtype, storage_shape, packed_width: int | None,
                     max_bytes: int | None = None) -> None:
        self.file_dtype = np.dtype(file_dtype)
        self.storage_shape = tuple(int(s) for s in storage_shape)
        self.packed_width = packed_width
        where = self.name
        self.dtype = storage_dtype(self.file_dtype, where)
        check_limit(where, nbytes(self.storage_shape, self.file_dtype.itemsize), max_bytes)
        if len(self.storage_shape) not in (2, 3):
            raise FramesError(
                f"{where}: a frame stack is [frame, x] or [frame, y, x], got shape "
                f"{self.storage_shape}"
            )
        if self.storage_shape[0] == 0:
            raise FramesError(f"{where}: the stack is empty (0 frames)")
        if 0 in self.storage_shape[1:]:
            raise FramesError(f"{where}: frames have an empty axis: shape {self.storage_shape}")
        if packed_width is not None:
            if self.dtype != np.uint8 or self.file_dtype == np.bool_:
                raise FramesError(f"{where}: bit-packed frames must be stored as uint8 bytes, "
                                  f"got {self.file_dtype}")
            if packed_width < 1:
                raise FramesError(f"{where}: bit-packed width must be positive")
            if self.storage_shape[-1] != packed_row_bytes(packed_width):
                need = packed_row_bytes(packed_width)
                raise FramesError(
                    f"{where}: {packed_width} bit-packed pixels need {need} bytes per row, the "
                    f"stack has {self.storage_shape[-1]}"
                )

    @property
    def n_frames(self) -> int:
        return self.storage_shape[0]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """Pixels per frame: ``(w,)`` or ``(h, w)``."""
        shape = self.storage_shape[1:]
        if self.packed_width is not None:
            shape = (*shape[:-1], self.packed_width)
        return shape

    @property
    def frame_bytes(self) -> int:
        return math.prod(self.storage_shape[1:]) * self.dtype.itemsize

    def describe(self) -> str:
        kind = f"bit-packed 1-bit ({self.packed_width} px rows)" if self.packed_width else str(
            self.file_dtype)
        return f"{self.name}: {self.n_frames} frames of {self.frame_shape} {kind}"

    def read(self, k0: int, k1: int) -> np.ndarray:
        raise NotImplementedError

    def release(self, k0: int, k1: int) -> None:
        """Frames ``[k0, k1)`` are done: drop what is cached of them (mapped pages)."""

    def close(self) -> None:
        """Release file handles."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _native(self, a: np.ndarray) -> np.ndarray:
        if a.dtype == np.bool_:
            return a.view(np.uint8)
        if a.dtype != self.dtype:
            return a.astype(self.dtype)
        return a

    def _check_range(self, k0: int, k1: int) -> None:
        if not (0 <= k0 < k1 <= self.n_frames):
            raise FramesError(f"{self.name}: frames [{k0}, {k1}) outside 0..{self.n_frames}")


class ArraySource(FrameSource):
    """Frames already in memory (any array-like with the layout of the module docstring)."""

    def __init__(self, frames, *, name: str = "array", packed_width: int | None = None) -> None:
        a = np.asarray(frames)
        self.name = name
        self._init_layout(a.dtype, a.shape, packed_width)
        self._a = a

    def read(self, k0: int, k1: int) -> np.ndarray:
        self._check_range(k0, k1)
        return self._native(self._a[k0:k1])


class MmapSource(FrameSource):
    """A C-ordered block of frames at byte ``offset`` of a file (``.npy``, raw, stored ``.npz``),
    memory-mapped read-only; pages of finished frames are dropped (``madvise``), so the resident
    set stays bounded by the chunk, not by the file."""

    def __init__(self, path: Path, offset: int, dtype, storage_shape, *, name: str,
                 packed_width: int | None = None, available: int | None = None,
                 exact: bool = False, max_bytes: int | None = None) -> None:
        self.name = name
        self.file = Path(path)
        self._init_layout(dtype, storage_shape, packed_width, max_bytes)
        need = nbytes(self.storage_shape, self.file_dtype.itemsize)
        size = self.file.stat().st_size
        have = (size - offset) if available is None else min(available, size - offset)
        if have < need:
            raise FramesError(
                f"{name}: truncated: the header declares {self.storage_shape} {self.file_dtype} "
                f"({need} bytes from offset {offset}) but only {max(have, 0)} bytes are there"
            )
        if exact and have != need:
            raise FramesError(
                f"{name}: file has {have} data bytes after offset {offset}, the declared shape "
                f"{self.storage_shape} {self.file_dtype} needs {need}"
            )
        self._offset = int(offset)
        with open(self.file, "rb") as fh:
            self._mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        self._a = np.ndarray(self.storage_shape, dtype=self.file_dtype, buffer=self._mm,
                             offset=self._offset)

    def read(self, k0: int, k1: int) -> np.ndarray:
        self._check_range(k0, k1)
        return self._native(self._a[k0:k1])

    def release(self, k0: int, k1: int) -> None:
        if not hasattr(mmap, "MADV_DONTNEED"):  # pragma: no cover - non-Linux
            return
        page = mmap.PAGESIZE
        start = self._offset + k0 * self.frame_bytes
        stop = self._offset + k1 * self.frame_bytes
        start -= start % page
        stop = min(stop + (-stop % page), len(self._mm))
        if stop > start:
            with contextlib.suppress(OSError, ValueError):
                self._mm.madvise(mmap.MADV_DONTNEED, start, stop - start)

    def close(self) -> None:
        self._a = None
        with contextlib.suppress(BufferError, ValueError):
            self._mm.close()  # views still alive keep the map until they are collected


class NpzStreamSource(FrameSource):
    """A deflated ``.npz`` member, decompressed sequentially (frames must be read in order);
    it owns ``reader``, whose header of ``member`` (checked) is ``header``."""

    sequential = True

    def __init__(self, reader: NpzReader, member: str, header: NpyHeader, *, name: str,
                 packed_width: int | None, max_bytes: int | None = None) -> None:
        self.name = name
        self.file = reader.path
        self._z = reader
        self._member = member
        self._init_layout(header.dtype, header.shape, packed_width, max_bytes)
        self._fh = reader.open_data(member)
        self._pos = 0

    def read(self, k0: int, k1: int) -> np.ndarray:
        self._check_range(k0, k1)
        fb = self.frame_bytes
        try:
            if k0 < self._pos:  # restart the stream (rare: only when a caller goes back)
                self._fh.close()
                self._fh = self._z.open_data(self._member)
                self._pos = 0
            if k0 > self._pos:
                _read_exact(self._fh, (k0 - self._pos) * fb, self.name)
            buf = _read_exact(self._fh, (k1 - k0) * fb, self.name)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, DatasetError) as exc:
            raise FramesError(f"{self.name}: corrupt or truncated compressed data: {exc}") from exc
        self._pos = k1
        a = np.frombuffer(buf, dtype=self.file_dtype).reshape((k1 - k0, *self.storage_shape[1:]))
        return self._native(a)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._fh.close()
        with contextlib.suppress(Exception):
            self._z.close()


class H5Source(FrameSource):
    """A dataset of an HDF5 file (read with h5py, hyperslab by hyperslab), checked by
    :func:`cpi_cl.files.safeio.h5_dataset_at` and :func:`~cpi_cl.files.safeio.h5_check_storage` (a
    dataset
    whose data are not all in the file would read as fill values or as another file's bytes)."""

    def __init__(self, path: Path, dataset: str | None, *, name: str,
                 packed_width: int | None, max_bytes: int | None = None) -> None:
        import h5py

        self.file = Path(path)
        self.name = name
        try:
            self._f = h5py.File(self.file, "r")
        except OSError as exc:
            raise FramesError(f"{path}: not a readable HDF5 file ({exc})") from exc
        try:
            ds = (h5_dataset_at(self._f, dataset, real=False) if dataset
                  else _pick_h5_dataset(self._f, path))
            if ds is None:
                raise FramesError(f"{path}: no dataset {dataset!r} in the HDF5 file")
            self.name = f"{name}::{ds.name}"
            self._init_layout(ds.dtype, ds.shape, packed_width, max_bytes)
            h5_check_storage(ds, self.name, self.file.stat().st_size)
        except BaseException:
            self._f.close()
            raise
        self._ds = ds

    def read(self, k0: int, k1: int) -> np.ndarray:
        self._check_range(k0, k1)
        try:
            a = self._ds[k0:k1]
        except (OSError, ValueError, RuntimeError) as exc:
            raise FramesError(f"{self.name}: cannot read frames {k0}..{k1}: {exc}") from exc
        return self._native(a)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._f.close()


def _pick_h5_dataset(f, path):
    import h5py

    found = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and obj.ndim in (2, 3):
            found.append(obj)

    f.visititems(visit)  # hard links only: soft and external links are not followed
    named = [d for d in found if d.name.rsplit("/", 1)[-1] == "frames"]
    if len(named) == 1:
        return h5_dataset_at(f, named[0].name, real=False)
    if len(found) == 1:
        return h5_dataset_at(f, found[0].name, real=False)
    names = [d.name for d in found] or "none"
    raise FramesError(f"{path}: name the frame dataset as FILE::/path (2D/3D datasets: {names})")


class _LogCapture:
    """Collects the warnings tifffile logs (it logs, rather than raises, on broken IFD chains)."""

    def __init__(self) -> None:
        import logging

        self.messages: list[str] = []
        outer = self

        class _Handler(logging.Handler):
            def emit(self, record) -> None:
                outer.messages.append(record.getMessage())

        self._handler = _Handler(level=logging.WARNING)
        self._logger = logging.getLogger("tifffile")

    def __enter__(self) -> _LogCapture:
        self._logger.addHandler(self._handler)
        return self

    def __exit__(self, *exc) -> None:
        self._logger.removeHandler(self._handler)


class TiffSource(FrameSource):
    """A multi-page TIFF, one page per frame (tifffile). A 3D series stored uncompressed and
    contiguously (as tifffile writes stacks) is memory-mapped; another 3D series is read page by
    page; otherwise every page of the file is a frame and all pages must have the shape and dtype
    of the first. 1-bit pages are read as uint8 0/1."""

    def __init__(self, path: Path, *, name: str, max_bytes: int | None = None) -> None:
        import tifffile

        self.name = name
        self.file = Path(path)
        size = self.file.stat().st_size
        try:
            with _LogCapture() as log:
                self._t = tifffile.TiffFile(self.file)
                n_pages = len(self._t.pages)
                series = self._t.series[0]
                shape, dtype = tuple(series.shape), series.dtype
        except Exception as exc:  # noqa: BLE001 - tifffile raises many types on corrupt files
            raise FramesError(f"{path}: not a readable TIFF file ({type(exc).__name__}: {exc})"
                              ) from exc
        try:
            broken = [m for m in log.messages if "offset" in m or "corrupt" in m.lower()]
            if broken:
                raise FramesError(f"{path}: truncated or corrupt TIFF ({broken[0]})")
            # a page at a time is decoded, so compressed pages are bounded by one page
            tiff_pages(self._t, size, compressed=True)
            self._mm = None
            if len(shape) == 3 and series.dataoffset is not None and dtype != np.bool_:
                # uncompressed and contiguous (as tifffile writes stacks): memory-map it
                self._mode = "contiguous"
                self._mm = MmapSource(self.file, series.dataoffset,
                                      np.dtype(dtype).newbyteorder(self._t.byteorder), shape,
                                      name=name, max_bytes=max_bytes)
            elif len(shape) == 3:
                self._mode = "series"
                if shape[0] > n_pages or len(series.pages) != shape[0]:
                    raise FramesError(f"{path}: truncated or unsupported: the TIFF series "
                                      f"describes {shape[0]} frames, {len(series.pages)} pages "
                                      f"are in the series and {n_pages} readable in the file")
            elif len(shape) == 2:
                self._mode = "pages"
                shape = (n_pages, *shape)
            else:
                raise FramesError(f"{path}: TIFF pages must be single-channel 2D images; the "
                                  f"series has shape {shape}")
            self._init_layout(dtype, shape, None, max_bytes)
        except BaseException:
            self._t.close()
            raise
        self._series = series

    def read(self, k0: int, k1: int) -> np.ndarray:
        self._check_range(k0, k1)
        if self._mm is not None:
            return self._mm.read(k0, k1)
        try:
            if self._mode == "series":
                a = self._t.asarray(key=slice(k0, k1), series=0)
            else:
                a = self._t.asarray(key=slice(k0, k1))
        except FramesError:
            raise
        except Exception as exc:  # noqa: BLE001 - tifffile raises struct.error, ValueError, ...
            raise FramesError(f"{self.name}: cannot read frames {k0}..{k1} "
                              f"({type(exc).__name__}: {exc})") from exc
        a = np.asarray(a)
        want = (k1 - k0, *self.storage_shape[1:])
        if a.size != math.prod(want) or a.dtype != self.file_dtype:
            raise FramesError(f"{self.name}: pages {k0}..{k1} are {a.dtype} {a.shape}, expected "
                              f"{self.file_dtype} frames of {self.storage_shape[1:]} (all pages "
                              "must have the same shape and dtype)")
        return self._native(a.reshape(want))

    def release(self, k0: int, k1: int) -> None:
        if self._mm is not None:
            self._mm.release(k0, k1)

    def close(self) -> None:
        if self._mm is not None:
            self._mm.close()
        with contextlib.suppress(Exception):
            self._t.close()


# ------------------------------------------------------------------------------------------------
# opening files
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RawSpec:
    """A headerless binary file: ``dtype`` (a key of :data:`RAW_DTYPES`), ``shape`` ``(n, h, w)``
    or ``(n, w)`` in pixels (``n = -1``: as many whole frames as the file holds), and the number
    of header bytes to skip."""

    dtype: str
    shape: tuple[int, ...]
    offset: int = 0

    def __post_init__(self) -> None:
        if self.dtype not in RAW_DTYPES:
            raise FramesError(f"unsupported raw dtype {self.dtype!r}: use one of "
                              f"{', '.join(RAW_DTYPES)}")
        if len(self.shape) not in (2, 3) or any(s < 1 for s in self.shape[1:]):
            raise FramesError(f"raw shape must be N,W or N,H,W with positive sizes, got "
                              f"{self.shape}")
        if self.shape[0] < 1 and self.shape[0] != -1:
            raise FramesError(f"raw frame count must be positive or -1 (auto), got "
                              f"{self.shape[0]}")
        if self.offset < 0:
            raise FramesError(f"raw header offset must be >= 0, got {self.offset}")


def split_spec(spec: str | os.PathLike) -> tuple[Path, str | None]:
    """``"file.h5::/entry/frames"`` -> ``(Path("file.h5"), "/entry/frames")``."""
    text = os.fspath(spec)
    if "::" in text:
        path, key = text.split("::", 1)
        return Path(path), key or None
    return Path(text), None


def open_frames(spec: str | os.PathLike, *, raw: RawSpec | None = None,
                packed_width: int | None = None, max_bytes: int | None = None) -> FrameSource:
    """Open a frame stack (see the module docstring for formats and ``FILE::KEY``); at most
    ``max_bytes`` uncompressed bytes (None: no limit beyond the file's own consistency).
    Whatever the file holds, a refusal is a :class:`FramesError`."""
    path, key = split_spec(spec)
    if not path.exists():
        raise FramesError(f"frame file not found: {path}")
    if not path.is_file():
        raise FramesError(f"not a file: {path}")
    suffix = path.suffix.lower()
    name = str(path)
    try:
        if raw is not None or suffix in RAW_SUFFIXES:
            if raw is None:
                raise FramesError(f"{path}: a raw binary file needs --raw-dtype and --raw-shape")
            return _open_raw(path, raw, max_bytes)
        if suffix in NPY_SUFFIXES:
            return _open_npy(path, name, packed_width, max_bytes)
        if suffix in NPZ_SUFFIXES:
            return _open_npz(path, key, packed_width, max_bytes)
        if suffix in H5_SUFFIXES:
            return H5Source(path, key, name=name, packed_width=packed_width, max_bytes=max_bytes)
        if suffix in TIFF_SUFFIXES:
            if packed_width is not None:
                raise FramesError(f"{path}: TIFF files carry their own bit depth; drop "
                                  "--bit-packed")
            return TiffSource(path, name=name, max_bytes=max_bytes)
    except FramesError:
        raise
    except DatasetError as exc:  # a refusal of cpi_cl.files.safeio, about this frame file
        raise FramesError(f"{path}: {exc}") from exc
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, struct.error, zlib.error,
            TypeError, RuntimeError) as exc:
        raise FramesError(f"cannot read frames from {path}: {exc}") from exc
    raise FramesError(
        f"unknown frame file type {suffix!r} for {path} (expected .npy, .npz, .h5/.hdf5, "
        ".tif/.tiff, or a raw file with --raw-dtype/--raw-shape)"
    )


def _read_exact(fh, n: int, name: str) -> bytes:
    buf = fh.read(n)
    if len(buf) != n:
        raise FramesError(f"{name}: truncated: expected {n} more bytes, got {len(buf)}")
    return buf


def _c_ordered(header: NpyHeader, name: str) -> None:
    if header.fortran and len(header.shape) > 1:
        raise FramesError(f"{name}: Fortran-ordered arrays are not supported; save the frames "
                          "C-ordered [frame, y, x] (np.ascontiguousarray)")


def _open_npy(path: Path, name: str, packed_width: int | None,
              max_bytes: int | None) -> FrameSource:
    header = npy_file_header(path, real=False)
    storage_dtype(header.dtype, name)  # unsupported dtypes fail here, before the map
    _c_ordered(header, name)
    return MmapSource(path, header.length, header.dtype, header.shape, name=name,
                      packed_width=packed_width, exact=True, max_bytes=max_bytes)


def _open_npz(path: Path, key: str | None, packed_width: int | None,
              max_bytes: int | None) -> FrameSource:
    z = NpzReader(path)
    try:
        names = z.arrays
        if key is not None:
            member = key[:-4] if key.endswith(".npy") else key
            if member not in names:
                raise FramesError(f"{path}: no array {key!r} (has {names})")
        elif len(names) == 1:
            member = names[0]
        elif "frames" in names:
            member = "frames"
        else:
            raise FramesError(f"{path}: name the frame array as FILE.npz::KEY (arrays: "
                              f"{names})")
        name = f"{path}::{member}"
        header = z.header(member)
        storage_dtype(header.dtype, name)
        _c_ordered(header, name)
        offset = z.stored_offset(member)
        if offset is None:
            source: FrameSource = NpzStreamSource(z, member, header, name=name,
                                                  packed_width=packed_width, max_bytes=max_bytes)
            z = None  # the stream source owns the reader now
            return source
        return MmapSource(path, offset, header.dtype, header.shape, name=name,
                          packed_width=packed_width, available=header.nbytes, exact=True,
                          max_bytes=max_bytes)
    finally:
        if z is not None:
            z.close()


def _open_raw(path: Path, raw: RawSpec, max_bytes: int | None = None) -> FrameSource:
    dt = RAW_DTYPES[raw.dtype]
    packed = raw.dtype == "bit1"
    storage = list(raw.shape)
    if packed:
        storage[-1] = packed_row_bytes(raw.shape[-1])
    frame_bytes = math.prod(storage[1:]) * dt.itemsize
    if storage[0] == -1:
        data = path.stat().st_size - raw.offset
        if data <= 0 or data % frame_bytes:
            raise FramesError(
                f"{path}: {max(data, 0)} data bytes are not a whole number of "
                f"{frame_bytes}-byte frames of shape {tuple(raw.shape[1:])} {raw.dtype}"
            )
        storage[0] = data // frame_bytes
    return MmapSource(path, raw.offset, dt, storage, name=str(path),
                      packed_width=raw.shape[-1] if packed else None, exact=True,
                      max_bytes=max_bytes)
