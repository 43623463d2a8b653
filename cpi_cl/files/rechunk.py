"""Convert a Gamma dataset (``.npz``, HDF5, Zarr v3) to chunked HDF5 or Zarr v3, streaming.

The input is read slab by slab along axis 0 (``ya`` of ``gamma[ya, xa, yb, xb]``, ``xa`` of
``gamma[xa, xb]``) - from an ``.npz`` member sequentially (stored or deflated), from HDF5 and
Zarr through :class:`~cpi_cl.files.chunked.ChunkedGamma` - with every check of an untrusted file,
and
each slab (whole output chunks along axis 0) is written before the next is read, so memory is
bounded by ``memory_budget`` (about three slabs), not by Gamma.

Outputs: ``.h5``/``.hdf5`` (Gamma chunked; the other objects of a ``cpi-cl correlate`` file -
detectors, diagnostics, provenance - copied as they are, otherwise the pitches, offsets, unit
and recorded setup of the refocusing layout) or a Zarr v3 group, a directory ``.zarr`` or a zip
``.zarr.zip`` (array ``gamma``; ``pitch_a``, ``pitch_b``, ``offset_a``, ``offset_b``, ``unit``
and ``setup`` as group attributes; every chunk written, also an all-zero one). Chunks default to
:func:`cpi_cl.files.chunked.gamma_chunks` (whole rows of axis 0, ~4 MiB).
"""

from __future__ import annotations

import hashlib
import math
import os
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError, DatasetError
from cpi_cl.files.chunked import check_finite

COMPRESSIONS = ("none", "gzip", "zstd")
DEFAULT_BUDGET = 256 << 20


@dataclass
class RechunkReport:
    """What :func:`rechunk` did: output ``path``, ``format`` (``hdf5``/``zarr``), ``shape``,
    ``chunks``, ``compression``, ``slab_rows`` (rows of axis 0 per slab), ``slabs`` and the
    ``sha256`` of Gamma's float32 bytes (equal to the input's)."""

    path: str
    format: str
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    compression: str
    slab_rows: int
    slabs: int
    sha256: str

    def as_dict(self) -> dict:
        return {"output": self.path, "format": self.format, "shape": list(self.shape),
                "chunks": list(self.chunks), "compression": self.compression,
                "slab_rows": self.slab_rows, "slabs": self.slabs, "gamma_sha256": self.sha256}


class _NpzGamma:
    """The ``gamma`` member of an ``.npz`` read row by row, in order (stored or deflated):
    headers checked by :class:`cpi_cl.files.safeio.NpzReader`, C order only."""

    def __init__(self, path: Path, max_bytes: int | None) -> None:
        from cpi_cl.files.safeio import NpzReader, check_real

        self._reader = NpzReader(path, max_bytes)
        try:
            if "gamma" not in self._reader:
                raise DatasetError(f"{path.name}: no gamma array")
            h = self._reader.header("gamma")
            check_real("gamma", h.dtype)
            if h.fortran and len(h.shape) > 1:
                raise DatasetError(f"{path.name}: a Fortran-ordered gamma cannot be streamed; "
                                   "save it C-ordered")
            if len(h.shape) not in (2, 4) or 0 in h.shape:
                raise DatasetError(f"gamma must be 2D or 4D without empty axes, got {h.shape}")
        except BaseException:
            self._reader.close()
            raise
        self.header = h
        self.shape = tuple(h.shape)
        self._fh = self._reader._zip.open(self._reader._members["gamma"])
        self._fh.read(h.length)
        self._row = 0

    def read(self, a0: int, a1: int) -> np.ndarray:
        if a0 != self._row:
            raise CPIError("an .npz gamma is streamed in order")
        dt = self.header.dtype
        row = math.prod(self.shape[1:]) * dt.itemsize
        want = (a1 - a0) * row
        try:
            buf = self._fh.read(want)
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as exc:
            raise DatasetError(f"gamma of the .npz is corrupt: {exc}") from exc
        if len(buf) != want:
            raise DatasetError("gamma of the .npz is truncated")
        self._row = a1
        out = np.frombuffer(buf, dtype=dt).reshape((a1 - a0, *self.shape[1:]))
        out = np.ascontiguousarray(out, dtype=np.float32)
        check_finite(out, a0)
        return out

    def close(self) -> None:
        self._fh.close()
        self._reader.close()


def _parse_chunks(chunks, shape: tuple[int, ...]) -> tuple[int, ...]:
    from cpi_cl.files.chunked import gamma_chunks

    if chunks is None:
        return gamma_chunks(shape)
    c = tuple(int(v) for v in chunks)
    if len(c) != len(shape) or min(c) < 1:
        raise CPIError(f"--chunks needs {len(shape)} positive integers for Gamma {shape}, got "
                       f"{list(c)}")
    return tuple(min(v, s) for v, s in zip(c, shape, strict=True))


def output_format(path: str | os.PathLike) -> str:
    """``"hdf5"`` (``.h5``, ``.hdf5``, ``.cpi``) or ``"zarr"`` (``.zarr``, ``.zarr.zip``)."""
    name = Path(path).name.lower()
    if name.endswith((".h5", ".hdf5", ".cpi")):
        return "hdf5"
    if name.endswith((".zarr", ".zarr.zip")):
        return "zarr"
    raise CPIError(f"unknown output format for {Path(path).name}: use .h5 (chunked HDF5), "
                   ".zarr (a Zarr v3 directory) or .zarr.zip")


def rechunk(src: str | os.PathLike, dst: str | os.PathLike, *, chunks=None,
            compression: str = "none", level: int | None = None,
            memory_budget: int = DEFAULT_BUDGET, overwrite: bool = False,
            max_bytes: int | None = None) -> RechunkReport:
    """Copy the Gamma dataset ``src`` to ``dst`` with ``chunks`` (default
    :func:`~cpi_cl.files.chunked.gamma_chunks`) and ``compression`` (``none``, ``gzip``
    (HDF5 deflate + shuffle / Zarr gzip) or ``zstd`` (Zarr only)), slab by slab within
    ``memory_budget`` bytes; see the module docstring."""
    from cpi_cl.files.dataset import load_dataset

    src, dst = Path(src), Path(dst)
    fmt = output_format(dst)
    if compression not in COMPRESSIONS:
        raise CPIError(f"compression must be one of {', '.join(COMPRESSIONS)}")
    if compression == "zstd" and fmt == "hdf5":
        raise CPIError("zstd is for Zarr outputs (HDF5 here has deflate only: --compression "
                       "gzip)")
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} exists (use --overwrite to replace it)")
    if src.resolve() == dst.resolve():
        raise CPIError("the output must be another file than the input")
    ds = load_dataset(src, lazy=True, max_bytes=max_bytes) if src.suffix.lower() != ".npz" \
        else None
    if ds is None:  # npz: stream the member; geometry from the small members
        from cpi_cl.files.dataset import DATASET_KEYS, MAX_SETUP_CHARS, Dataset
        from cpi_cl.files.safeio import NpzReader

        with NpzReader(src, max_bytes) as z:
            small = {k: z.read(k, max_elements=2) for k in DATASET_KEYS[1:] if k in z}
            unit = z.read_text("unit") if "unit" in z else None
            setup = z.read_text("setup", MAX_SETUP_CHARS) if "setup" in z else None
        if "pitch_a" not in small or "pitch_b" not in small:
            raise DatasetError(f"{src}: missing pitch_a or pitch_b")
        probe = Dataset.create(np.zeros((1, 1), np.float32), **small, unit=unit, setup=setup)
        geometry = probe
        reader = _NpzGamma(src, max_bytes)
        shape = reader.shape
    else:
        geometry = ds
        reader = ds.gamma if getattr(ds.gamma, "is_lazy", False) else None
        shape = tuple(ds.gamma.shape)
    out_chunks = _parse_chunks(chunks, shape)
    row_bytes = math.prod(shape[1:]) * 4
    rows = max(1, int(memory_budget) // (3 * row_bytes))
    rows = max(out_chunks[0], rows - rows % out_chunks[0])
    rows = min(rows, shape[0])

    def slabs() -> Iterator[tuple[int, np.ndarray]]:
        for a0 in range(0, shape[0], rows):
            a1 = min(a0 + rows, shape[0])
            if reader is None:
                yield a0, np.ascontiguousarray(ds.gamma[a0:a1], dtype=np.float32)
            else:
                yield a0, reader.read(a0, a1)

    h = hashlib.sha256()
    n_slabs = 0
    try:
        if fmt == "hdf5":
            n_slabs = _write_h5(src, dst, shape, out_chunks, compression, level, geometry,
                                slabs(), h, overwrite)
        else:
            n_slabs = _write_zarr(dst, shape, out_chunks, compression, level, geometry,
                                  slabs(), h, overwrite)
    finally:
        if reader is not None:
            reader.close()
    return RechunkReport(str(dst), fmt, shape, out_chunks, compression, rows, n_slabs,
                         h.hexdigest())


def _geometry_items(ds) -> dict:
    from cpi_cl.model.units import is_known

    out = {k: [float(v) for v in getattr(ds, k)] for k in
           ("pitch_a", "pitch_b", "offset_a", "offset_b")}
    if is_known(ds.unit):
        out["unit"] = ds.unit
    if ds.setup is not None:
        out["setup"] = ds.setup.to_json()
    return out


def _write_h5(src: Path, dst: Path, shape, chunks, compression, level, geometry, slabs, h,
              overwrite) -> int:
    import h5py

    from cpi_cl.system.atomic import atomic_path

    opts = {}
    if compression == "gzip":
        opts = {"compression": "gzip", "compression_opts": 4 if level is None else int(level),
                "shuffle": True}
    n = 0
    with atomic_path(dst, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as f:
        g = f.create_dataset("gamma", shape=shape, dtype=np.float32, chunks=chunks, **opts)
        for a0, slab in slabs:
            g[a0:a0 + slab.shape[0]] = slab
            h.update(slab)
            n += 1
        copied = _copy_h5_metadata(src, f, g) if src.suffix.lower() in (".h5", ".hdf5",
                                                                        ".cpi") else False
        if not copied:
            for k, v in _geometry_items(geometry).items():
                if k == "unit":
                    f.attrs["unit"] = v
                elif k == "setup":
                    from cpi_cl.files.dataset import setup_text

                    f.attrs["setup"] = setup_text(geometry.setup)
                else:
                    f.create_dataset(k, data=np.asarray(v, dtype=np.float64))
    return n


def _copy_h5_metadata(src: Path, f, g) -> bool:
    """The objects and attributes of a ``cpi-cl correlate`` file besides Gamma's values (its
    attributes, detectors, diagnostics, provenance, pitches); False for another HDF5 file."""
    import h5py

    with h5py.File(src, "r") as s:
        if "cpi_cl_format_version" not in s.attrs:
            return False
        for k, v in s.attrs.items():
            f.attrs[k] = v
        for k, v in s["gamma"].attrs.items():
            g.attrs[k] = v
        for name in s:
            if name == "gamma":
                continue
            if s.get(name, getlink=True).__class__ is not h5py.HardLink:
                continue  # links are not followed (a correlate file has none)
            s.copy(s[name], f, name=name)
    return True


def _write_zarr(dst: Path, shape, chunks, compression, level, geometry, slabs, h,
                overwrite) -> int:
    import zarr
    import zarr.storage

    from cpi_cl.system.atomic import atomic_directory, atomic_path

    if compression == "gzip":
        comp = [zarr.codecs.GzipCodec(level=5 if level is None else int(level))]
    elif compression == "zstd":
        comp = [zarr.codecs.ZstdCodec(level=3 if level is None else int(level))]
    else:
        comp = None
    attrs = _geometry_items(geometry)
    zipped = dst.name.lower().endswith(".zip")
    n = 0
    ctx = atomic_path(dst, overwrite=overwrite) if zipped else atomic_directory(
        dst, overwrite=overwrite)
    with ctx as tmp:
        if zipped:
            tmp.unlink()
            store = zarr.storage.ZipStore(tmp, mode="w")
        else:
            store = zarr.storage.LocalStore(tmp)
        try:
            grp = zarr.open_group(store, mode="w", zarr_format=3, attributes=attrs)
            a = grp.create_array("gamma", shape=shape, chunks=chunks, dtype="float32",
                                 compressors=comp, fill_value=0.0,
                                 config={"write_empty_chunks": True})
            for a0, slab in slabs:  # slabs are whole chunks along axis 0: each written once
                a[a0:a0 + slab.shape[0]] = slab
                h.update(slab)
                n += 1
        finally:
            store.close()
    return n
