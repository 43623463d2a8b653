"""Reading untrusted array containers (``.npy``, ``.npz``, HDF5) without leaving the file and
without allocating more than the file's headers declare and the caller allows.

Every dataset file may come from someone else (a service upload, a shared folder), so a reader:

- reads only what lies *inside* the file: in HDF5 only objects reached by hard links (no soft or
  external links), no external raw-data storage, no virtual datasets; in ``.npz`` only ``.npy``
  members of a plain (stored or deflated, unencrypted) zip;
- checks every declared size *before* reading: the array's uncompressed bytes (shape x
  itemsize, Python integers, no overflow) against ``max_bytes``; small members (pitches,
  offsets, version numbers) against an element count before ``[()]`` is read;
- checks that the declared sizes are backed by the file's bytes: a ``.npy`` (bare or in a zip)
  holds exactly shape x itemsize bytes after its header; a zip member's declared uncompressed
  size is at most :data:`DEFLATE_MAX_RATIO` times its compressed size (deflate cannot expand
  further); an HDF5 dataset is stored contiguously inside the file, compactly, or in chunks that
  are all present, lie inside the file and (deflated) inflate to no more than one chunk.

So an accepted array costs at most its declared size in memory, and the declared size is at most
about a thousand times the file's size (a deflate stream's limit), and at most ``max_bytes``.
Numbers are real integers or floats only: no compound, object, string, enum, reference or
variable-length types. Violations raise :class:`~cpi_cl.errors.DatasetError`.
"""

from __future__ import annotations

import math
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpi_cl.errors import DatasetError

#: zlib's largest possible expansion (a 258-byte match coded in one bit, plus stream overhead)
DEFLATE_MAX_RATIO = 1032
MAX_ZIP_MEMBERS = 4096
MAX_CHUNKS = 1 << 20  #: chunks of one HDF5 dataset (each one is looked at)
MAX_SMALL_CHUNK_BYTES = 64 << 10  #: chunk size of a small (pitch, offset) HDF5 member
READ_PIECE = 1 << 20  #: bytes per read while filling an array from a zip member


def nbytes(shape: tuple[int, ...], itemsize: int) -> int:
    """Uncompressed bytes of an array (exact: Python integers)."""
    return math.prod(int(s) for s in shape) * int(itemsize)


def check_real(name: str, dtype: np.dtype) -> None:
    """Real integers or floats only (no bool, complex, structured, object or string data)."""
    if dtype.fields is not None or dtype.hasobject or dtype.kind not in "iuf":
        raise DatasetError(f"{name} must hold real numbers, not {dtype}")


def check_limit(name: str, size: int, max_bytes: int | None) -> None:
    if max_bytes is not None and size > max_bytes:
        raise DatasetError(f"{name} is {size} bytes uncompressed, more than the {max_bytes} "
                           "bytes allowed")


def check_small(name: str, shape: tuple[int, ...], max_elements: int) -> None:
    if math.prod(int(s) for s in shape) > max_elements:
        raise DatasetError(f"{name} must be a scalar or a (y, x) pair, got shape {tuple(shape)}")


# --- .npy ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NpyHeader:
    """A ``.npy`` header: ``shape``, ``dtype``, ``fortran`` order and ``length`` (its bytes)."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran: bool
    length: int

    @property
    def nbytes(self) -> int:
        return nbytes(self.shape, self.dtype.itemsize)


def read_npy_header(fh) -> NpyHeader:
    """The header at ``fh``'s position (format 1.0 or 2.0); numeric dtypes only."""
    from numpy.lib import format as npf

    start = fh.tell()
    version = npf.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = npf.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, fortran, dtype = npf.read_array_header_2_0(fh)
    else:
        raise DatasetError(f".npy format version {version} is not supported (1.0 or 2.0)")
    if dtype.hasobject:
        raise DatasetError("object arrays are not accepted")
    shape = tuple(int(s) for s in shape)
    if any(s < 0 for s in shape):
        raise DatasetError(f".npy header declares a negative dimension: {shape}")
    return NpyHeader(shape, dtype, bool(fortran), fh.tell() - start)


def check_npy_size(name: str, header: NpyHeader, available: int) -> None:
    """The header's shape x itemsize must be exactly the bytes that follow it."""
    if header.nbytes != available:
        raise DatasetError(
            f"the header of {name} declares {header.shape} {header.dtype} = {header.nbytes} "
            f"bytes of data, but the file holds {available} bytes"
        )


def npy_file_header(path: str | os.PathLike, max_bytes: int | None = None) -> NpyHeader:
    """The header of a bare ``.npy`` file, checked against the file's size and ``max_bytes``."""
    size = os.stat(path).st_size
    with open(path, "rb") as fh:
        header = read_npy_header(fh)
    check_npy_size("the .npy array", header, size - header.length)
    check_real("the array", header.dtype)
    check_limit("the .npy array", header.nbytes, max_bytes)
    return header


# --- .npz ----------------------------------------------------------------------------------------
class NpzReader:
    """The ``.npy`` members of a zip, by name without ``.npy``; headers checked, data read into
    an array of exactly the declared size (never more than ``max_bytes`` per array).

    Refused before any array is read: more than :data:`MAX_ZIP_MEMBERS` members, two members
    with the same name (``a`` and ``a.npy`` count as the same name, as in ``numpy.load``),
    encrypted members, compression other than stored or deflate (bzip2 and lzma decoders can be
    asked for huge dictionaries), compressed bytes said to lie past the end of the file, a
    declared uncompressed size that the compressed bytes cannot produce. A member's ``.npy``
    header must declare exactly the member's uncompressed size, so an array's memory is at most
    ~1000 times the file's size even without ``max_bytes``; and the array is filled piece by
    piece into a buffer of exactly that size (``numpy.load`` would do the same from the header,
    but it also reads members whose name lacks ``.npy`` and takes the last of two same names).
    """

    def __init__(self, path: str | os.PathLike, max_bytes: int | None = None) -> None:
        self.max_bytes = max_bytes
        self._size = os.stat(path).st_size
        self._zip = zipfile.ZipFile(path)
        try:
            self._members = self._directory()
        except BaseException:
            self._zip.close()
            raise
        self._headers: dict[str, NpyHeader] = {}

    def _directory(self) -> dict[str, zipfile.ZipInfo]:
        infos = self._zip.infolist()
        if len(infos) > MAX_ZIP_MEMBERS:
            raise DatasetError(f"the .npz has {len(infos)} members (at most {MAX_ZIP_MEMBERS})")
        out: dict[str, zipfile.ZipInfo] = {}
        for zi in infos:
            name = zi.filename[:-4] if zi.filename.endswith(".npy") else zi.filename
            if name in out:
                raise DatasetError(f"the .npz has two members named {name!r}")
            if zi.flag_bits & 0x1:
                raise DatasetError(f"member {name!r} of the .npz is encrypted")
            if zi.header_offset + zi.compress_size > self._size:
                raise DatasetError(f"member {name!r} declares {zi.compress_size} bytes past "
                                   f"the end of the {self._size}-byte .npz")
            if zi.compress_type == zipfile.ZIP_STORED:
                if zi.file_size != zi.compress_size:
                    raise DatasetError(f"member {name!r} is stored uncompressed but declares "
                                       f"{zi.file_size} bytes in {zi.compress_size}")
            elif zi.compress_type == zipfile.ZIP_DEFLATED:
                if zi.file_size > DEFLATE_MAX_RATIO * zi.compress_size + 64:
                    raise DatasetError(f"member {name!r} declares {zi.file_size} bytes from "
                                       f"{zi.compress_size} deflated bytes: impossible")
            else:
                raise DatasetError(f"member {name!r} of the .npz uses zip compression "
                                   f"{zi.compress_type} (only stored or deflate)")
            out[name] = zi
        return out

    @property
    def names(self) -> list[str]:
        return sorted(self._members)

    def __contains__(self, name: str) -> bool:
        return name in self._members

    def header(self, name: str) -> NpyHeader:
        """The checked header of member ``name`` (KeyError if absent)."""
        if name not in self._headers:
            zi = self._members[name]
            if not zi.filename.endswith(".npy"):
                raise DatasetError(f"member {name!r} of the .npz is not a .npy array")
            with self._zip.open(zi) as fh:
                h = read_npy_header(fh)
            check_npy_size(f"array {name!r}", h, zi.file_size - h.length)
            self._headers[name] = h
        return self._headers[name]

    def read(self, name: str, max_elements: int | None = None) -> np.ndarray:
        """Member ``name`` as an array; ``max_elements`` (small members) and ``max_bytes``
        checked on the header before anything is allocated."""
        h = self.header(name)
        check_real(name, h.dtype)
        if max_elements is not None:
            check_small(name, h.shape, max_elements)
        check_limit(name, h.nbytes, self.max_bytes)
        flat = np.empty(math.prod(h.shape), dtype=h.dtype)
        view = memoryview(flat.view(np.uint8).reshape(-1))
        with self._zip.open(self._members[name]) as fh:
            fh.read(h.length)
            filled = 0
            while filled < h.nbytes:
                piece = fh.read(min(READ_PIECE, h.nbytes - filled))
                if not piece:
                    raise DatasetError(f"array {name!r} of the .npz is truncated")
                view[filled:filled + len(piece)] = piece
                filled += len(piece)
            if fh.read(1):  # reading to the end also checks the member's CRC
                raise DatasetError(f"array {name!r} of the .npz is longer than its header says")
        if h.fortran:
            return flat.reshape(h.shape[::-1]).T
        return flat.reshape(h.shape)

    def read_text(self, name: str, max_chars: int = 64) -> str:
        """Member ``name`` as one short string (a 0-d or 1-element unicode or bytes array of at
        most ``max_chars`` characters, e.g. a unit): type and size checked on the header."""
        h = self.header(name)
        if h.dtype.kind not in "US" or math.prod(h.shape) != 1 or h.fortran:
            raise DatasetError(f"array {name!r} of the .npz must be one string")
        if h.dtype.itemsize > 4 * max_chars:
            raise DatasetError(f"array {name!r} of the .npz is longer than {max_chars} characters")
        with self._zip.open(self._members[name]) as fh:
            fh.read(h.length)
            raw = fh.read(h.nbytes + 1)
        if len(raw) != h.nbytes:
            raise DatasetError(f"array {name!r} of the .npz is truncated or too long")
        value = np.frombuffer(raw, dtype=h.dtype)[0]
        return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> NpzReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- HDF5 ----------------------------------------------------------------------------------------
_ALLOWED_FILTERS = {1: "deflate", 2: "shuffle", 3: "fletcher32"}


def h5_dataset(group, name: str):
    """``group[name]`` as an ``h5py.Dataset`` if it is a hard link to a dataset stored in this
    file; None if there is no such name. DatasetError for a soft or external link, a group or
    other object, a virtual dataset, external raw-data storage, or a non-numeric type.

    Nothing is traversed before the link's type is known (``h5py``'s ``name in group`` would
    follow an external link and open the other file)."""
    import h5py
    from h5py import h5d, h5i, h5t

    oid = _hard_link(group, name)
    if oid is None:
        return None
    if h5i.get_type(oid) != h5i.DATASET:
        raise DatasetError(f"{name!r} in the HDF5 file is not a dataset")
    ds = h5py.Dataset(oid)
    dcpl = ds.id.get_create_plist()
    if dcpl.get_layout() not in (h5d.COMPACT, h5d.CONTIGUOUS, h5d.CHUNKED) or ds.is_virtual:
        raise DatasetError(f"{name!r} in the HDF5 file is a virtual dataset")
    if dcpl.get_external_count() > 0:
        raise DatasetError(f"{name!r} in the HDF5 file keeps its data in external files")
    type_class = ds.id.get_type().get_class()
    if type_class not in (h5t.INTEGER, h5t.FLOAT):
        raise DatasetError(f"{name!r} in the HDF5 file must hold real numbers (it has HDF5 "
                           f"type class {type_class})")
    check_real(repr(name), ds.dtype)
    if ds.shape is None:
        raise DatasetError(f"{name!r} in the HDF5 file has no dataspace")
    return ds


def _hard_link(group, name: str):
    """The object that ``group``'s hard link ``name`` names (an ObjectID), None if absent."""
    from h5py import h5l, h5o

    if not name or "/" in name or name in (".", ".."):
        raise ValueError(f"member names are single components, got {name!r}")
    key = name.encode()
    if not group.id.links.exists(key):
        return None
    if group.id.links.get_info(key).type != h5l.TYPE_HARD:
        raise DatasetError(f"{name!r} in the HDF5 file is a soft or external link (only data "
                           "stored in the file itself is read)")
    return h5o.open(group.id, key)


def h5_check_storage(ds, name: str, file_size: int, *, max_bytes: int | None = None,
                     max_elements: int | None = None, inflate_check: bool = False) -> int:
    """Check ``ds`` (from :func:`h5_dataset`) before reading it; its uncompressed bytes.

    ``max_elements`` is for small members (checked first, so nothing large is looked at);
    ``max_bytes`` bounds the uncompressed size. The data must be backed by the file: compact,
    contiguous inside the file, or chunked with every chunk present and inside the file, only
    deflate/shuffle/fletcher32 filters (no plugin is loaded for a file), and no stored chunk
    larger than an uncompressed one. ``inflate_check`` also inflates each deflated chunk with a
    bound of one chunk (reads all the compressed bytes once): HDF5's own deflate filter grows its
    buffer without limit, so a crafted chunk could otherwise expand ~1000-fold in the reader.
    """
    from h5py import h5d

    shape = tuple(int(s) for s in ds.shape)
    if max_elements is not None:
        check_small(name, shape, max_elements)
    size = nbytes(shape, ds.dtype.itemsize)
    check_limit(name, size, max_bytes)
    dcpl = ds.id.get_create_plist()
    layout = dcpl.get_layout()
    if layout == h5d.CONTIGUOUS and size > 0:
        offset = ds.id.get_offset()
        if offset is None:
            raise DatasetError(f"{name} has no data stored in the HDF5 file")
        if offset + size > file_size:
            raise DatasetError(f"the HDF5 header places {size} bytes of {name} at offset "
                               f"{offset}, past the end of the {file_size}-byte file")
    elif layout == h5d.CHUNKED and size > 0:
        _check_chunks(ds, name, dcpl, shape, size, file_size,
                      small=max_elements is not None, inflate_check=inflate_check)
    return size


def _check_chunks(ds, name, dcpl, shape, size, file_size, *, small, inflate_check) -> None:
    chunk = tuple(int(c) for c in dcpl.get_chunk())
    chunk_bytes = nbytes(chunk, ds.dtype.itemsize)
    limit = MAX_SMALL_CHUNK_BYTES if small else max(size, 1 << 20)
    if chunk_bytes > limit:
        raise DatasetError(f"{name} has {chunk_bytes}-byte chunks (at most {limit})")
    filters = [dcpl.get_filter(i)[0] for i in range(dcpl.get_nfilters())]
    for f in filters:
        if f not in _ALLOWED_FILTERS:
            raise DatasetError(f"{name} uses HDF5 filter {f} (only "
                               f"{', '.join(_ALLOWED_FILTERS.values())})")
    expected = math.prod(-(-s // c) for s, c in zip(shape, chunk, strict=True))
    if expected > MAX_CHUNKS:
        raise DatasetError(f"{name} is split into {expected} chunks (at most {MAX_CHUNKS})")
    if ds.id.get_num_chunks() != expected:
        raise DatasetError(f"{name} stores {ds.id.get_num_chunks()} of its {expected} chunks")
    deflate = filters.index(1) if 1 in filters else None
    # a chunk's stored bytes: filters run in pipeline order on write, in reverse on read
    trailer = 4 * sum(1 for i, f in enumerate(filters) if f == 3 and (deflate is None
                                                                       or i > deflate))
    bad: list[str] = []
    fh = open(ds.file.filename, "rb") if inflate_check and deflate is not None else None

    def visit(info) -> None:
        if not bad:
            try:
                check(int(info.byte_offset), int(info.size), int(info.filter_mask))
            except (OSError, ValueError, zlib.error) as exc:
                bad.append(f"a chunk of {name} is unreadable: {exc}")

    def check(off: int, n: int, mask: int) -> None:
        if off + n > file_size:
            bad.append(f"a chunk of {name} lies past the end of the {file_size}-byte file")
        elif n > chunk_bytes + 64:
            bad.append(f"a chunk of {name} stores {n} bytes for {chunk_bytes} of data")
        elif fh is not None and not (mask >> deflate) & 1:
            fh.seek(off)
            raw = fh.read(n)[: n - trailer if trailer else n]
            d = zlib.decompressobj()
            out = d.decompress(raw, chunk_bytes + 64)
            if len(out) > chunk_bytes + 8 or d.unconsumed_tail:
                bad.append(f"a deflated chunk of {name} inflates past its {chunk_bytes} bytes")

    try:
        if hasattr(ds.id, "chunk_iter"):  # HDF5 >= 1.14: one pass over the chunk index
            ds.id.chunk_iter(visit)
        else:
            for i in range(expected):
                visit(ds.id.get_chunk_info(i))
    finally:
        if fh is not None:
            fh.close()
    if bad:
        raise DatasetError(bad[0])


def h5_attribute(obj, name: str, max_elements: int):
    """Attribute ``name`` of ``obj`` as a float64 array of at most ``max_elements`` numbers;
    None if absent. Its type and size are checked before its value is read."""
    from h5py import h5a, h5t

    key = name.encode()
    if not h5a.exists(obj.id, key):
        return None
    aid = h5a.open(obj.id, key)
    if aid.get_type().get_class() not in (h5t.INTEGER, h5t.FLOAT):
        raise DatasetError(f"attribute {name!r} must hold real numbers")
    shape = aid.shape
    if shape is None:
        raise DatasetError(f"attribute {name!r} has no value")
    check_small(f"attribute {name!r}", shape, max_elements)
    return np.asarray(obj.attrs[name], dtype=np.float64)


def h5_text_attribute(obj, name: str, max_chars: int = 64) -> str | None:
    """Attribute ``name`` of ``obj`` as one short string (e.g. a unit); None if absent. Its type
    (a string, scalar or one element) and, for fixed-length strings, its size are checked
    before its value is read; the value must be at most ``max_chars`` characters."""
    from h5py import h5a, h5t

    key = name.encode()
    if not h5a.exists(obj.id, key):
        return None
    aid = h5a.open(obj.id, key)
    tid = aid.get_type()
    if tid.get_class() != h5t.STRING:
        raise DatasetError(f"attribute {name!r} must be a string")
    if aid.shape is None:
        raise DatasetError(f"attribute {name!r} has no value")
    check_small(f"attribute {name!r}", aid.shape, 1)
    if not tid.is_variable_str() and tid.get_size() > 4 * max_chars:
        raise DatasetError(f"attribute {name!r} is longer than {max_chars} characters")
    value = np.asarray(obj.attrs[name]).reshape(-1)[0]
    text = value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)
    if len(text) > max_chars:
        raise DatasetError(f"attribute {name!r} is longer than {max_chars} characters")
    return text


def h5_small(f, name: str, max_elements: int = 2, gamma=None):
    """A small number (pitch, offset) stored as dataset ``name``, root attribute ``name`` or
    attribute of ``gamma``, in that order; float64 array or None."""
    ds = h5_dataset(f, name)
    if ds is not None:
        h5_check_storage(ds, name, os.stat(f.file.filename).st_size,
                         max_elements=max_elements)
        return np.asarray(ds[()], dtype=np.float64)
    v = h5_attribute(f, name, max_elements)
    if v is None and gamma is not None:
        v = h5_attribute(gamma, name, max_elements)
    return v


def h5_read(ds, name: str, *, max_bytes: int | None = None, inflate_check: bool = False
            ) -> np.ndarray:
    """All of ``ds`` (from :func:`h5_dataset`) after :func:`h5_check_storage`."""
    h5_check_storage(ds, name, os.stat(ds.file.filename).st_size, max_bytes=max_bytes,
                     inflate_check=inflate_check)
    return ds[()]


def strip_path(message: str, path: str | os.PathLike) -> str:
    """``message`` with ``path`` (and its folder) replaced by the file's bare name, for errors
    shown to someone who should not learn where the server keeps its files."""
    p = Path(path)
    for text in (str(p), str(p.resolve()) if p.is_absolute() else None):
        if text:
            message = message.replace(text, p.name)
    return message.replace(str(p.parent) + os.sep, "")
