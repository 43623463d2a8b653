"""Reading untrusted array containers (``.npy``, ``.npz`` and other zips, HDF5, TIFF) without
leaving the file and without allocating more than the file's headers declare and the caller
allows. This module is the one place where each container is opened and checked: the dataset
readers (:mod:`cpi_cl.files.dataset`, :mod:`cpi_cl.files.dataset_files`,
:mod:`cpi_cl.files.chunked`,
:mod:`cpi_cl.files.zarr_reader`) and the frame sources (:mod:`cpi_cl.correlation.sources`) all use
it.

Every file may come from someone else (a service upload, a shared folder), so a reader:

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
  are all present, lie inside the file and (deflated) inflate to no more than one chunk; a TIFF
  page's strips or tiles lie inside the file.

So an accepted array costs at most its declared size in memory, and the declared size is at most
about a thousand times the file's size (a deflate stream's limit), and at most ``max_bytes``.
Numbers are real integers or floats only: no compound, object, string, enum, reference or
variable-length types (frame stacks check their own dtypes: see ``real`` below). Violations
raise :class:`~cpi_cl.errors.DatasetError`.
"""

from __future__ import annotations

import math
import os
import struct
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
    """``size`` (uncompressed bytes of ``name``) must be at most ``max_bytes`` (None: no limit)."""
    if max_bytes is not None and size > max_bytes:
        raise DatasetError(f"{name} is {size} bytes uncompressed, more than the {max_bytes} "
                           "bytes allowed")


def check_small(name: str, shape: tuple[int, ...], max_elements: int) -> None:
    """At most ``max_elements`` numbers (pitches, offsets)."""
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
    """The header at ``fh``'s position (format 1.0 or 2.0, at most numpy's 10000-byte header);
    no object dtypes, no negative dimensions. Whatever the bytes, a failure is a DatasetError."""
    from numpy.lib import format as npf

    start = fh.tell()
    try:
        version = npf.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = npf.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = npf.read_array_header_2_0(fh)
        else:
            raise DatasetError(f".npy format version {version} is not supported (1.0 or 2.0)")
    except DatasetError:
        raise
    except (ValueError, EOFError, SyntaxError, TypeError, OverflowError) as exc:
        raise DatasetError(f"not a valid .npy header ({exc})") from exc
    if dtype.hasobject:
        raise DatasetError("object arrays are not accepted")
    shape = tuple(int(s) for s in shape)
    if any(s < 0 for s in shape):
        raise DatasetError(f".npy header declares a negative dimension: {shape}")
    return NpyHeader(shape, dtype, bool(fortran), fh.tell() - start)


def check_npy_size(name: str, header: NpyHeader, available: int) -> None:
    """The header's shape x itemsize must be exactly the bytes that follow it."""
    if header.nbytes != available:
        what = "is truncated: its header" if header.nbytes > available else "has a header that"
        raise DatasetError(
            f"{name} {what} declares {header.shape} {header.dtype} = {header.nbytes} bytes of "
            f"data, but the file holds {max(available, 0)} bytes"
        )


def npy_file_header(path: str | os.PathLike, max_bytes: int | None = None, *,
                    real: bool = True) -> NpyHeader:
    """The header of a bare ``.npy`` file, checked against the file's size and ``max_bytes``
    (and, with ``real``, its dtype: without it the caller checks the dtype)."""
    size = os.stat(path).st_size
    with open(path, "rb") as fh:
        header = read_npy_header(fh)
    check_npy_size("the .npy array", header, size - header.length)
    if real:
        check_real("the array", header.dtype)
    check_limit("the .npy array", header.nbytes, max_bytes)
    return header


# --- zip -----------------------------------------------------------------------------------------
ZIP_LOCAL_HEADER = 30  #: fixed bytes of a zip member's local header, before its name and extra


def zip_members(zf: zipfile.ZipFile, file_size: int, what: str,
                max_members: int = MAX_ZIP_MEMBERS) -> list[zipfile.ZipInfo]:
    """The central directory of an open zip (``what`` names it in errors, e.g. ``"the .npz"``),
    each member checked before any is read: at most ``max_members``, none encrypted, only stored
    or deflate (bzip2 and lzma decoders can be asked for huge dictionaries), compressed bytes
    inside the file, a stored member's two sizes equal, and a deflated member's declared size at
    most what its compressed bytes can produce (:data:`DEFLATE_MAX_RATIO`). Names are the
    caller's business (duplicates, suffixes): nothing is extracted to the file system."""
    infos = zf.infolist()
    if len(infos) > max_members:
        raise DatasetError(f"{what} has {len(infos)} members (at most {max_members})")
    for zi in infos:
        name = zi.filename
        if zi.flag_bits & 0x1:
            raise DatasetError(f"member {name!r} of {what} is encrypted")
        if zi.header_offset + zi.compress_size > file_size:
            raise DatasetError(f"member {name!r} of {what} declares {zi.compress_size} bytes "
                               f"past the end of the {file_size}-byte file")
        if zi.compress_type == zipfile.ZIP_STORED:
            if zi.file_size != zi.compress_size:
                raise DatasetError(f"member {name!r} of {what} is stored uncompressed but "
                                   f"declares {zi.file_size} bytes in {zi.compress_size}")
        elif zi.compress_type == zipfile.ZIP_DEFLATED:
            if zi.file_size > DEFLATE_MAX_RATIO * zi.compress_size + 64:
                raise DatasetError(f"member {name!r} of {what} declares {zi.file_size} bytes "
                                   f"from {zi.compress_size} deflated bytes: impossible")
        else:
            raise DatasetError(f"member {name!r} of {what} uses zip compression "
                               f"{zi.compress_type} (only stored or deflate)")
    return infos


def open_zip(path: str | os.PathLike, what: str, max_members: int = MAX_ZIP_MEMBERS
             ) -> tuple[zipfile.ZipFile, list[zipfile.ZipInfo]]:
    """An open zip and its members checked by :func:`zip_members`; DatasetError (the zip
    closed) for a file that is not a zip or fails a check."""
    size = os.stat(path).st_size
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, ValueError, EOFError, struct.error) as exc:
        raise DatasetError(f"{what} is not a valid zip file ({exc})") from exc
    try:
        infos = zip_members(zf, size, what, max_members)
        with open(path, "rb") as fh:
            for zi in infos:
                _check_local_sizes(fh, zi, what)
        return zf, infos
    except BaseException:
        zf.close()
        raise


#: zip flag bit 3: the sizes follow the data (a data descriptor), the local header holds zeros
_DATA_DESCRIPTOR = 0x08
_ZIP64_SIZE = 0xFFFFFFFF


def _check_local_sizes(fh, zi: zipfile.ZipInfo, what: str) -> None:
    """A member's local header declares the central directory's sizes: a reader that walks
    local headers (a streaming unzip, another zip library) would otherwise read other bytes
    than the ones checked here."""
    fh.seek(zi.header_offset)
    local = fh.read(ZIP_LOCAL_HEADER)
    if len(local) != ZIP_LOCAL_HEADER or local[:4] != b"PK\x03\x04":
        raise DatasetError(f"member {zi.filename!r} of {what} has a corrupt local header")
    flags, = struct.unpack("<H", local[6:8])
    compressed, size = struct.unpack("<II", local[18:26])
    if flags & _DATA_DESCRIPTOR or _ZIP64_SIZE in (compressed, size):
        return  # sizes after the data, or in the zip64 extra field: the directory's stand
    if (compressed, size) != (zi.compress_size, zi.file_size):
        raise DatasetError(f"member {zi.filename!r} of {what}: its local header declares "
                           f"{size} bytes ({compressed} stored), the directory {zi.file_size} "
                           f"({zi.compress_size} stored)")


def zip_stored_offset(fh, zi: zipfile.ZipInfo, file_size: int, what: str) -> int:
    """The file offset of a stored member's bytes (for a memory map), from its local header,
    which must be a local header for the same name, with all the member's bytes inside the file
    (``zipfile`` makes the same checks when it opens a member)."""
    fh.seek(zi.header_offset)
    local = fh.read(ZIP_LOCAL_HEADER)
    if len(local) != ZIP_LOCAL_HEADER or local[:4] != b"PK\x03\x04":
        raise DatasetError(f"member {zi.filename!r} of {what} has a corrupt local header")
    n_name, n_extra = struct.unpack("<HH", local[26:30])
    name = fh.read(n_name)
    if name.decode("utf-8" if zi.flag_bits & 0x800 else "cp437", "replace") != zi.filename:
        raise DatasetError(f"member {zi.filename!r} of {what}: its local header names another "
                           "file")
    start = zi.header_offset + ZIP_LOCAL_HEADER + n_name + n_extra
    if start + zi.file_size > file_size:
        raise DatasetError(f"member {zi.filename!r} of {what} declares {zi.file_size} bytes "
                           f"past the end of the {file_size}-byte file")
    return start


# --- .npz ----------------------------------------------------------------------------------------
class NpzReader:
    """The ``.npy`` members of a zip, by name without ``.npy``; headers checked, data read into
    an array of exactly the declared size (never more than ``max_bytes`` per array).

    Refused before any array is read: what :func:`zip_members` refuses, and two members with
    the same name (``a`` and ``a.npy`` count as the same name, as in ``numpy.load``). A
    member's ``.npy`` header must declare exactly the member's uncompressed size, so an array's
    memory is at most ~1000 times the file's size even without ``max_bytes``; and the array is
    filled piece by piece into a buffer of exactly that size (``numpy.load`` would do the same
    from the header, but it also reads members whose name lacks ``.npy`` and takes the last of
    two same names). Frame stacks read a member's data through :meth:`open_data` (a stream)
    or :meth:`stored_offset` (a memory map) instead.
    """

    def __init__(self, path: str | os.PathLike, max_bytes: int | None = None) -> None:
        self.max_bytes = max_bytes
        self._path = Path(path)
        self._size = os.stat(path).st_size
        self._zip, infos = open_zip(path, "the .npz")
        try:
            self._members = self._directory(infos)
        except BaseException:
            self._zip.close()
            raise
        self._headers: dict[str, NpyHeader] = {}

    @staticmethod
    def _directory(infos: list[zipfile.ZipInfo]) -> dict[str, zipfile.ZipInfo]:
        out: dict[str, zipfile.ZipInfo] = {}
        for zi in infos:
            name = zi.filename[:-4] if zi.filename.endswith(".npy") else zi.filename
            if name in out:
                raise DatasetError(f"the .npz has two members named {name!r}")
            out[name] = zi
        return out

    @property
    def path(self) -> Path:
        return self._path

    @property
    def names(self) -> list[str]:
        return sorted(self._members)

    @property
    def arrays(self) -> list[str]:
        """The names of the ``.npy`` members (the others cannot be read as arrays)."""
        return sorted(n for n, zi in self._members.items() if zi.filename.endswith(".npy"))

    def __contains__(self, name: str) -> bool:
        return name in self._members

    def header(self, name: str) -> NpyHeader:
        """The checked header of member ``name`` (KeyError if absent)."""
        if name not in self._headers:
            zi = self._members[name]
            if not zi.filename.endswith(".npy"):
                raise DatasetError(f"member {name!r} of the .npz is not a .npy array")
            try:
                with self._zip.open(zi) as fh:
                    h = read_npy_header(fh)
            except (zipfile.BadZipFile, zlib.error, OSError) as exc:
                raise DatasetError(f"member {name!r} of the .npz is corrupt: {exc}") from exc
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
        with self.open_data(name) as fh:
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
        with self.open_data(name) as fh:
            raw = fh.read(h.nbytes + 1)
        if len(raw) != h.nbytes:
            raise DatasetError(f"array {name!r} of the .npz is truncated or too long")
        value = np.frombuffer(raw, dtype=h.dtype)[0]
        return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)

    def open_data(self, name: str):
        """Member ``name`` opened for reading (``zipfile``: bounded by the declared size, the
        CRC checked at its end), positioned at its array data, after the checked header."""
        h = self.header(name)
        fh = self._zip.open(self._members[name])
        try:
            if len(fh.read(h.length)) != h.length:
                raise DatasetError(f"array {name!r} of the .npz is truncated")
        except BaseException:
            fh.close()
            raise
        return fh

    def stored_offset(self, name: str) -> int | None:
        """The file offset of member ``name``'s array data (after its checked header) when it is
        stored uncompressed, so that it can be memory-mapped; None when it is deflated."""
        h = self.header(name)
        zi = self._members[name]
        if zi.compress_type != zipfile.ZIP_STORED:
            return None
        with open(self._path, "rb") as fh:
            return zip_stored_offset(fh, zi, self._size, "the .npz") + h.length

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> NpzReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- HDF5 ----------------------------------------------------------------------------------------
_ALLOWED_FILTERS = {1: "deflate", 2: "shuffle", 3: "fletcher32"}


def h5_dataset(group, name: str, *, real: bool = True):
    """``group[name]`` as an ``h5py.Dataset`` if it is a hard link to a dataset stored in this
    file; None if there is no such name. DatasetError for a soft or external link, a group or
    other object, a virtual dataset, external raw-data storage, or (``real``) a non-numeric
    type; without ``real`` the caller checks the dtype (frame stacks also take HDF5's bool).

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
    if ds.shape is None:
        raise DatasetError(f"{name!r} in the HDF5 file has no dataspace")
    if real:
        type_class = ds.id.get_type().get_class()
        if type_class not in (h5t.INTEGER, h5t.FLOAT):
            raise DatasetError(f"{name!r} in the HDF5 file must hold real numbers (it has "
                               f"HDF5 type class {type_class})")
        check_real(repr(name), ds.dtype)
    return ds


def h5_dataset_at(f, path: str, *, real: bool = True):
    """The dataset at ``path`` (``"/entry/data/frames"``, from the root group ``f``) as
    :func:`h5_dataset` checks it, every group on the way a hard link too; None if a component
    is absent."""
    import h5py
    from h5py import h5i

    parts = [p for p in path.split("/") if p]
    if not parts:
        raise DatasetError(f"{path!r} names no dataset in the HDF5 file")
    group = f
    for depth, part in enumerate(parts[:-1]):
        oid = _hard_link(group, part)
        if oid is None:
            return None
        if h5i.get_type(oid) != h5i.GROUP:
            where = "/" + "/".join(parts[:depth + 1])
            raise DatasetError(f"{where!r} in the HDF5 file is not a group")
        group = h5py.Group(oid)
    return h5_dataset(group, parts[-1], real=real)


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
            raise DatasetError(f"{name}: its data were never written (nothing is stored in "
                               "the HDF5 file)")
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
        raise DatasetError(f"{name} stores only {ds.id.get_num_chunks()} of {expected} chunks "
                           "(the others would read as fill values: an incomplete file)")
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


# --- TIFF ----------------------------------------------------------------------------------------
def tiff_pages(tf, file_size: int, *, compressed: bool = False) -> int:
    """Check every page of an open ``tifffile.TiffFile`` before any is decoded; the bytes its
    pages store. Every strip or tile must lie inside the file; pages must be uncompressed unless
    ``compressed`` (tifffile inflates a compressed strip without a bound, so its memory would not
    follow from the declared sizes: allowed only where a page at a time is decoded)."""
    stored = 0
    for page in tf.pages:
        if not compressed and (page.keyframe.compression != 1 or page.compression != 1):
            raise DatasetError("TIFF frames must be stored uncompressed (or send a .npy "
                               "[t, y, x] stack)")
        for off, count in zip(page.dataoffsets, page.databytecounts, strict=True):
            if off + count > file_size:
                raise DatasetError(f"the TIFF header places {count} bytes at offset {off}, past "
                                   f"the end of the {file_size}-byte file (truncated?)")
            stored += count
    return stored


def strip_path(message: str, path: str | os.PathLike) -> str:
    """``message`` with ``path`` (and its folder) replaced by the file's bare name, for errors
    shown to someone who should not learn where the server keeps its files."""
    p = Path(path)
    for text in (str(p), str(p.resolve()) if p.is_absolute() else None):
        if text:
            message = message.replace(text, p.name)
    return message.replace(str(p.parent) + os.sep, "")
