"""A correlation dataset: Gamma plus the detector geometry it was measured on.

Axis order: a 2D Gamma is ``gamma[xa, xb]`` (1D detectors); a 4D Gamma is
``gamma[ya, xa, yb, xb]`` (two image sensors, row-major images). Pitches and offsets are in
detector length units (the unit of the optics model's lengths), given per detector either as a
scalar (same for y and x) or as a ``(y, x)`` pair. That unit is the dataset's ``unit``
(:mod:`cpi_cl.model.units`: ``mm``, ``um``...), or ``unknown`` when the file does not say: it is
carried into everything refocused from the dataset, never assumed.

Files: ``.npz`` with arrays ``gamma``, ``pitch_a``, ``pitch_b`` and optional ``offset_a``,
``offset_b`` and an optional 0-d string array ``unit`` (read with ``allow_pickle=False``); HDF5
(``.h5``/``.hdf5``) with a dataset ``gamma`` and the same names as datasets or as attributes of
the root group (``unit``: a string attribute of the root group or of ``gamma``). Files written by
``cpi-cl correlate`` (versioned layout, ``docs/dataset-format.md``) are read the same way; a
layout version newer than this code knows is refused. A Zarr v3 group (a directory ``x.zarr``
or a zip ``x.zarr.zip``) holds the same names: an array ``gamma``, pitches and offsets as small
arrays or as attributes of the root group or of ``gamma``, ``unit`` an attribute.

Every format may record the setup the dataset was taken with, ``setup``
(:class:`~cpi_cl.model.setups.RecordedSetup`; ``docs/dataset-format.md``): the JSON text of the
setup object as a 0-d string array (``.npz``) or a string attribute of the root group (HDF5),
the object itself or its JSON text as an attribute of the root group (Zarr). It is untrusted
like the rest of the file: validated as a request's setup
(:func:`cpi_cl.model.setups.read_setup_record`), a DatasetError otherwise.

``load_dataset(path, lazy=True)`` keeps Γ on disk (:class:`cpi_cl.files.chunked.ChunkedGamma`, read
in
slabs along axis 0) for HDF5 and Zarr; a Zarr group is always read that way (``lazy=False``
reads all of it into memory after the same checks).
"""

from __future__ import annotations

import hashlib
import mmap
import os
import zipfile
import zlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cpi_cl.errors import CPIError, DatasetError
from cpi_cl.model.geometry import DetectorAxis, yx_pair
from cpi_cl.model.setups import MAX_SETUP_CHARS, RecordedSetup, SetupError, read_setup_record
from cpi_cl.model.units import UNKNOWN, parse_unit
from cpi_cl.system.hashing import array_sha256
from cpi_cl.system.pages import _FileMap, release_pages

if TYPE_CHECKING:
    from cpi_cl.files.chunked import ChunkedGamma

MAX_NAN_SCAN_CHUNK = 1 << 24


def _pair(name: str, value: object, default: float | None = None) -> tuple[float, float]:
    return yx_pair(value, name, DatasetError, default)


@dataclass(frozen=True)
class Dataset:
    """Gamma with its detectors. ``pitch_*``/``offset_*`` are ``(y, x)`` pairs (y unused in 2D),
    in ``unit`` (a canonical id of :mod:`cpi_cl.model.units`, or ``unknown``). ``gamma`` is a
    float32
    ndarray or a lazy :class:`~cpi_cl.files.chunked.ChunkedGamma` (``gamma.is_lazy``; contract
    C1)."""

    gamma: np.ndarray | ChunkedGamma
    pitch_a: tuple[float, float]
    pitch_b: tuple[float, float]
    offset_a: tuple[float, float] = (0.0, 0.0)
    offset_b: tuple[float, float] = (0.0, 0.0)
    unit: str = UNKNOWN
    #: the setup the dataset was taken with (None: not recorded, orientation unknown)
    setup: RecordedSetup | None = None

    @classmethod
    def create(
        cls,
        gamma: np.ndarray,
        pitch_a: object,
        pitch_b: object,
        offset_a: object = None,
        offset_b: object = None,
        *,
        unit: object = None,
        check_finite: bool = True,
        setup: object = None,
    ) -> Dataset:
        """Validate and build a dataset; Gamma is kept as float32 (copied only if needed).
        ``unit``: any spelling :func:`cpi_cl.model.units.parse_unit` takes; None = unknown. A lazy
        Gamma (C1) is kept as it is: its slabs are checked finite as they are read. ``setup``: a
        :class:`~cpi_cl.model.setups.RecordedSetup`, or what :func:`dataset_setup` reads (its
        JSON text, the object, a preset name); None = not recorded."""
        lazy = bool(getattr(gamma, "is_lazy", False))
        g = gamma if lazy else np.asarray(gamma)
        if g.ndim not in (2, 4):
            raise DatasetError(
                f"gamma must be 2D [xa, xb] or 4D [ya, xa, yb, xb], got shape {g.shape}"
            )
        if 0 in g.shape:
            raise DatasetError(f"gamma has an empty axis: shape {g.shape}")
        if not (np.issubdtype(g.dtype, np.floating) or np.issubdtype(g.dtype, np.integer)):
            raise DatasetError(f"gamma must be real numbers, got dtype {g.dtype}")
        if not lazy:
            g = np.ascontiguousarray(g, dtype=np.float32)
        if check_finite and not lazy:
            _check_finite(g)
        pa, pb = _pair("pitch_a", pitch_a), _pair("pitch_b", pitch_b)
        for name, p in (("pitch_a", pa), ("pitch_b", pb)):
            if min(p) <= 0:
                raise DatasetError(f"{name} must be positive, got {p}")
        try:
            u = parse_unit(unit, "dataset length unit")
        except CPIError as exc:
            raise DatasetError(str(exc)) from exc
        return cls(g, pa, pb, _pair("offset_a", offset_a, 0.0), _pair("offset_b", offset_b, 0.0),
                   u, dataset_setup(setup))

    def with_setup(self, setup: object) -> Dataset:
        """This dataset recording ``setup`` (as :meth:`create` takes it; None: none). The same
        Gamma: a digest already taken is kept."""
        from dataclasses import replace

        out = replace(self, setup=dataset_setup(setup))
        if "sha256" in self.__dict__:
            out.__dict__["sha256"] = self.__dict__["sha256"]
        return out

    def with_unit(self, unit: object) -> Dataset:
        """This dataset with its length unit set to ``unit`` (an override: nothing rescaled). The
        same Gamma: a digest already taken (e.g. by a mapped load's single pass) is kept."""
        from dataclasses import replace

        out = replace(self, unit=parse_unit(unit, "length unit"))
        if "sha256" in self.__dict__:  # the cached_property's slot
            out.__dict__["sha256"] = self.__dict__["sha256"]
        return out

    @property
    def four_d(self) -> bool:
        return self.gamma.ndim == 4

    @cached_property
    def sha256(self) -> str:
        """SHA-256 of Gamma's float32 bytes (C order), for provenance; computed once (a lazy
        Gamma is hashed slab by slab: the same digest)."""
        if getattr(self.gamma, "is_lazy", False):
            return self.gamma.sha256()
        return gamma_sha256(self.gamma)

    @property
    def is_lazy(self) -> bool:
        """Whether Gamma stays on disk (:class:`~cpi_cl.files.chunked.ChunkedGamma`)."""
        return bool(getattr(self.gamma, "is_lazy", False))

    def axis_a(self, axis: str) -> DetectorAxis:
        """D_A along ``axis`` ('x' or 'y')."""
        return self._axis(axis, self.pitch_a, self.offset_a, 1 if self.four_d else 0, 0)

    def axis_b(self, axis: str) -> DetectorAxis:
        """D_B along ``axis`` ('x' or 'y')."""
        return self._axis(axis, self.pitch_b, self.offset_b, 3 if self.four_d else 1, 2)

    def _axis(self, axis: str, pitch, offset, x_dim: int, y_dim: int) -> DetectorAxis:
        if axis == "x":
            return DetectorAxis(self.gamma.shape[x_dim], pitch[1], offset[1])
        if axis == "y" and self.four_d:
            return DetectorAxis(self.gamma.shape[y_dim], pitch[0], offset[0])
        raise DatasetError(f"a {self.gamma.ndim}D dataset has no {axis!r} axis")


def dataset_setup(value: object) -> RecordedSetup | None:
    """A dataset's recorded setup from what its file holds (the JSON text, the object, a
    preset name; None: not recorded), validated as a request's setup is; DatasetError
    otherwise."""
    if value is None or isinstance(value, RecordedSetup):
        return value
    try:
        return read_setup_record(value, "the dataset's setup")
    except SetupError as exc:
        raise DatasetError(str(exc)) from None


def setup_text(setup: RecordedSetup) -> str:
    """The JSON text a file stores for ``setup`` (keys sorted: the same setup, the same
    bytes)."""
    import json

    return json.dumps(setup.to_json(), sort_keys=True)


def gamma_sha256(gamma: np.ndarray) -> str:
    """SHA-256 of an array's float32 bytes in C order
    (:func:`cpi_cl.system.hashing.array_sha256`)."""
    return array_sha256(gamma, release=release_pages)


def _scan_gamma(g: np.ndarray, piece: int, hasher=None) -> None:
    """One pass over ``g`` in ``piece``-element pieces: DatasetError at the first NaN/Inf,
    each piece fed to ``hasher`` (if any), its mapped pages released after it."""
    flat = g.reshape(-1)
    for start in range(0, flat.size, piece):
        chunk = flat[start : start + piece]
        if not np.isfinite(chunk).all():
            bad = int(np.count_nonzero(~np.isfinite(chunk)))
            raise DatasetError(f"gamma contains {bad}+ NaN or Inf values (first near {start})")
        if hasher is not None:
            hasher.update(chunk)
        release_pages(chunk)


def _check_finite(g: np.ndarray) -> None:
    _scan_gamma(g, MAX_NAN_SCAN_CHUNK)


DATASET_KEYS = ("gamma", "pitch_a", "pitch_b", "offset_a", "offset_b")


def load_dataset(path: str | os.PathLike, *, max_bytes: int | None = None,
                 mmap: bool = False, lazy: bool = False) -> Dataset:
    """Read a dataset from ``.npz``, HDF5 or a Zarr v3 group (see module docstring).

    ``lazy``: an HDF5 or Zarr Gamma stays on disk as a :class:`~cpi_cl.files.chunked.ChunkedGamma`
    (read slab by slab along axis 0, each slab checked finite; contract C1); an ``.npz`` is read
    into memory as without it. All checks below apply to the lazy paths too; a stored chunk may
    decode to at most :data:`cpi_cl.files.chunked.MAX_CHUNK_BYTES`.

    ``mmap``: an HDF5 Gamma stored contiguously as little-endian float32 is mapped read-only
    from the file instead of read into memory (no copy of Gamma in the process; the passes over
    it release their pages as they go, :func:`release_pages`). For a process that owns the file
    for its run (the CLI): a file truncated while mapped ends the process (SIGBUS). With
    ``lazy`` too, such a Gamma is a :class:`~cpi_cl.files.chunked.MappedGamma` (views of the map,
    checked finite as they are read, its digest remembered per unchanged file): the load
    makes no pass over it at all.

    The file is treated as untrusted (:mod:`cpi_cl.files.safeio`): only data stored in the file
    itself
    is read (no HDF5 external storage, virtual datasets, soft or external links), and every
    declared size is checked before anything is allocated, so reading Gamma costs at most its
    declared uncompressed size, which must be at most ``max_bytes`` (None: no limit beyond the
    file's own consistency). Pitches and offsets are at most 2 numbers each."""
    from cpi_cl.files.zarr_reader import is_zarr_path

    p = Path(path)
    zarr = is_zarr_path(p)
    if not p.is_file() and not (zarr and p.is_dir()):
        raise DatasetError(f"dataset file not found: {p}")
    suffix = p.suffix.lower()
    try:
        if zarr:
            return _load_zarr(p, max_bytes, lazy)
        if suffix == ".npz":
            return _load_npz(p, max_bytes)
        if suffix in (".h5", ".hdf5", ".cpi"):
            return _load_h5(p, max_bytes, mmap, lazy)
    except DatasetError:
        raise
    except (OSError, ValueError, KeyError, EOFError, RuntimeError, zipfile.BadZipFile,
            zlib.error) as exc:
        raise DatasetError(f"cannot read dataset {p}: {exc}") from exc
    raise DatasetError(f"unknown dataset format {suffix!r} (expected .npz, .h5, .hdf5, a .zarr "
                       "directory or a .zarr.zip)")


def _load_npz(p: Path, max_bytes: int | None) -> Dataset:
    from cpi_cl.files.safeio import NpzReader

    with NpzReader(p, max_bytes) as z:
        missing = [k for k in ("gamma", "pitch_a", "pitch_b") if k not in z]
        if missing:
            raise DatasetError(f"{p}: missing arrays {missing} (has {z.names})")
        items = {k: z.read(k, max_elements=None if k == "gamma" else 2)
                 for k in DATASET_KEYS if k in z}
        unit = z.read_text("unit") if "unit" in z else None
        setup = z.read_text("setup", MAX_SETUP_CHARS) if "setup" in z else None
    return Dataset.create(**items, unit=unit, setup=setup)


def _load_h5(p: Path, max_bytes: int | None, mapped: bool = False, lazy: bool = False
             ) -> Dataset:
    import h5py

    from cpi_cl.files.safeio import (
        h5_attribute,
        h5_check_storage,
        h5_dataset,
        h5_read,
        h5_small,
        h5_text_attribute,
    )

    with h5py.File(p, "r") as f:
        version = h5_attribute(f, "cpi_cl_format_version", 1)
        if version is not None:  # the versioned layout of `cpi-cl correlate`
            from cpi_cl.files.dataset_version import check_version

            check_version(version.reshape(-1)[0] if version.size else None, p)
        g = h5_dataset(f, "gamma")
        if g is None:
            raise DatasetError(f"{p}: no 'gamma' dataset in the HDF5 file")
        items = {k: h5_small(f, k, gamma=g) for k in DATASET_KEYS[1:]}
        if items["pitch_a"] is None or items["pitch_b"] is None:
            raise DatasetError(f"{p}: pitch_a and pitch_b are required (dataset or attribute)")
        unit = h5_text_attribute(f, "unit")
        if unit is None:
            unit = h5_text_attribute(g, "unit")
        setup = h5_text_attribute(f, "setup", MAX_SETUP_CHARS)
        gamma = None
        if mapped:
            size = h5_check_storage(g, "gamma", os.stat(p).st_size, max_bytes=max_bytes)
            gamma = _map_contiguous(p, g, size)
            offset = g.id.get_offset()
        if gamma is None and not lazy:
            gamma = h5_read(g, "gamma", max_bytes=max_bytes)
            return Dataset.create(gamma, **items, unit=unit, setup=setup)
    if lazy:
        from cpi_cl.files.chunked import open_gamma, open_mapped

        # mapped and lazy: no pass over Gamma here; the refocus's single pass checks it
        # finite and hashes it
        lazy_gamma = (open_gamma(p, max_bytes=max_bytes, kind="hdf5") if gamma is None else
                      open_mapped(p, gamma, offset, max_bytes=max_bytes))
        return Dataset.create(lazy_gamma, **items, unit=unit, setup=setup)
    # one pass over the file's pages checks finiteness and hashes (each piece cache-hot),
    # instead of a second pass for the provenance hash while the device works
    digest = _check_finite_and_hash(gamma)
    ds = Dataset.create(gamma, **items, unit=unit, check_finite=False, setup=setup)
    ds.__dict__["sha256"] = digest  # the cached_property's slot
    return ds


def _load_zarr(p: Path, max_bytes: int | None, lazy: bool) -> Dataset:
    from cpi_cl.files import zarr_reader as zr
    from cpi_cl.files.chunked import ChunkedGamma, ZarrBackend

    store = zr.open_store(p)
    try:
        attrs = zr.read_group(store)
        version = attrs.get("cpi_cl_format_version")
        if version is not None:
            from cpi_cl.files.dataset_version import check_version

            check_version(version, p)
        g = ChunkedGamma(ZarrBackend(p, "gamma", max_bytes, store=store))
        garr = g._b.meta.attributes
        items = {}
        for k in DATASET_KEYS[1:]:
            v = zr.read_small(store, k)
            if v is None:
                v = _zarr_small(attrs, k)
            if v is None:
                v = _zarr_small(garr, k)
            items[k] = v
        if items["pitch_a"] is None or items["pitch_b"] is None:
            raise DatasetError(f"{p}: pitch_a and pitch_b are required (array or attribute)")
        unit = attrs.get("unit", garr.get("unit"))
        if unit is not None and (not isinstance(unit, str) or len(unit) > 64):
            raise DatasetError(f"{p}: the unit attribute must be a short string")
        setup = dataset_setup(attrs.get("setup"))
        if lazy:
            g._b._own = True  # the ChunkedGamma now owns the store
            store = None
            return Dataset.create(g, **items, unit=unit, setup=setup)
        gamma = np.asarray(g)
    finally:
        if store is not None:
            store.close()
    return Dataset.create(gamma, **items, unit=unit, check_finite=False, setup=setup)


def _zarr_small(attrs: dict, name: str) -> np.ndarray | None:
    """A pitch or offset attribute (a number or a list of at most 2 numbers) as float64."""
    if name not in attrs:
        return None
    v = attrs[name]
    vals = v if isinstance(v, list) else [v]
    if not 1 <= len(vals) <= 2 or not all(type(x) in (int, float) for x in vals):
        raise DatasetError(f"attribute {name!r} must be a number or a (y, x) pair of numbers")
    return np.asarray(vals, dtype=np.float64)


def _check_finite_and_hash(g: np.ndarray, piece: int = 1 << 20) -> str:
    """:func:`_check_finite` and :func:`gamma_sha256` of a C-contiguous float32 ``g`` in one
    pass of ``piece``-element pieces, releasing each piece's pages after it."""
    h = hashlib.sha256()
    _scan_gamma(g, piece, h)
    return h.hexdigest()


def _map_contiguous(p: Path, g, size: int) -> np.ndarray | None:
    """``g`` (checked by ``h5_check_storage``) as a read-only array over the file's bytes, or
    None when it is not stored as one contiguous little-endian float32 block."""
    from h5py import h5d

    if (g.dtype != np.dtype("<f4") or size == 0
            or g.id.get_create_plist().get_layout() != h5d.CONTIGUOUS):
        return None
    offset = g.id.get_offset()
    if offset is None or offset + size > os.stat(p).st_size:
        return None
    aligned = offset - offset % mmap.ALLOCATIONGRANULARITY
    with open(p, "rb") as fh:
        m = _FileMap(fh.fileno(), offset + size - aligned, access=mmap.ACCESS_READ,
                     offset=aligned)
    return np.ndarray(tuple(int(n) for n in g.shape), np.float32, buffer=m,
                      offset=offset - aligned)


def save_dataset_npz(path: str | os.PathLike, ds: Dataset) -> Path:
    """Write a dataset as ``.npz`` atomically (temporary name, then rename); ``unit`` and
    ``setup`` (:func:`setup_text`) are written only when known (a file without them reads
    back as unknown)."""
    from cpi_cl.system.atomic import atomic_path

    p = Path(path)
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                gamma=ds.gamma,
                pitch_a=np.asarray(ds.pitch_a),
                pitch_b=np.asarray(ds.pitch_b),
                offset_a=np.asarray(ds.offset_a),
                offset_b=np.asarray(ds.offset_b),
                **({"unit": np.asarray(ds.unit)} if ds.unit != UNKNOWN else {}),
                **({"setup": np.asarray(setup_text(ds.setup))} if ds.setup is not None else {}),
            )
    return p
