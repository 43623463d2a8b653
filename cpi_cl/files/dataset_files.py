"""Dataset files: which formats are accepted, header validation, and loading in a worker.

A dataset is a correlation function Gamma (``kind = "gamma"``: ``.npz``, ``.h5``/``.hdf5``
(contiguous or chunked), a Zarr v3 group packed as a zip (``.zip``, e.g. ``gamma.zarr.zip``:
:mod:`cpi_cl.files.zarr_reader` has its rules; a ``.zarr`` directory for batch manifests, never an
upload), or a bare ``.npy`` array with the detector pitches
given in the upload metadata) or a stack of camera
frames (``kind = "frames"``: ``.tif``/``.tiff`` or ``.npy`` ``[t, y, x]``, with ROI and binning
metadata) for the ``reconstruct`` process.

Every file is untrusted (:mod:`cpi_cl.files.safeio` has the rules). Validation reads headers and
small
members only - never the whole array, except that the deflated chunks of an HDF5 Gamma are
inflated once, each with a bound of one chunk - and checks that the sizes they declare fit the
bytes actually in the file and the configured limit. Workers check again before they read.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError, DatasetError
from cpi_cl.files.dataset import MAX_SETUP_CHARS, Dataset, dataset_setup, load_dataset
from cpi_cl.files.safeio import (
    NpzReader,
    check_limit,
    check_real,
    h5_attribute,
    h5_check_storage,
    h5_dataset,
    h5_small,
    h5_text_attribute,
    nbytes,
    npy_file_header,
    strip_path,
    tiff_pages,
)
from cpi_cl.model.setups import RecordedSetup, SetupError, read_setup_record
from cpi_cl.model.units import UNKNOWN, parse_unit

GAMMA_FORMATS = (".npz", ".h5", ".hdf5", ".npy", ".zip", ".zarr")
FRAME_FORMATS = (".tif", ".tiff", ".npy")
FORMATS = tuple(sorted(set(GAMMA_FORMATS + FRAME_FORMATS)))


def display_name(filename: str) -> str:
    """The label kept for an uploaded file: its last path component under POSIX and Windows
    separators alike (old browsers send ``C:\\Users\\me\\gamma.npz``), without control
    characters, at most 255 characters. Only a label: the file is stored as
    ``datasets/<id>/data<ext>``."""
    name = filename.replace("\\", "/").rsplit("/", 1)[-1]
    name = "".join(c for c in name if c.isprintable())
    return name[-255:]


def extension(filename: str) -> str:
    """The format of ``filename`` (lower-case extension); DatasetError if unsupported."""
    ext = Path(filename).suffix.lower()
    if ext not in FORMATS:
        raise DatasetError(
            f"unsupported dataset format {ext or '(none)'!r} for {filename!r}; "
            f"use one of {', '.join(FORMATS)}"
        )
    return ext


def kind_of(ext: str, metadata: dict[str, str]) -> str:
    kind = metadata.get("kind") or ("frames" if ext in (".tif", ".tiff") else "gamma")
    if kind not in ("gamma", "frames"):
        raise DatasetError(f"metadata kind must be 'gamma' or 'frames', got {kind!r}")
    allowed = GAMMA_FORMATS if kind == "gamma" else FRAME_FORMATS
    if ext not in allowed:
        raise DatasetError(f"a {kind} dataset cannot be a {ext} file (use {', '.join(allowed)})")
    return kind


def numbers(name: str, text: str | None, count: tuple[int, ...] = (1, 2)) -> list[float] | None:
    """``"0.2"`` or ``"0.2,0.3"`` from metadata; None when absent."""
    if text is None or text == "":
        return None
    try:
        values = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise DatasetError(f"metadata {name} must be numbers separated by commas, got {text!r}"
                           ) from None
    if len(values) not in count or not all(math.isfinite(v) for v in values):
        raise DatasetError(f"metadata {name} must be {' or '.join(map(str, count))} finite "
                           f"numbers, got {text!r}")
    return values


def declared_setup(value: object, where: str) -> dict:
    """A declared setup (upload metadata: a preset name or the JSON text of the setup object;
    a file's own ``setup`` field) as the canonical JSON object the dataset's description keeps
    (:meth:`cpi_cl.model.setups.RecordedSetup.to_json`); DatasetError when the request model's
    rules refuse it (:func:`cpi_cl.model.setups.read_setup_record`)."""
    try:
        return read_setup_record(value, where).to_json()
    except SetupError as exc:
        raise DatasetError(str(exc)) from None


def info_setup(info: dict) -> RecordedSetup | None:
    """The setup a dataset's description (``info`` from :func:`inspect`) records, or None."""
    return dataset_setup(info.get("setup"))


def check_metadata(ext: str, kind: str, metadata: dict[str, str]) -> dict:
    """Metadata that the file itself does not carry, validated before any byte is accepted."""
    extra: dict = {}
    if kind == "gamma" and ext == ".npy":
        for key in ("pitch_a", "pitch_b"):
            if numbers(key, metadata.get(key)) is None:
                raise DatasetError(f"a bare .npy gamma needs metadata {key} (detector pitch)")
    for key in ("pitch_a", "pitch_b", "offset_a", "offset_b", "pitch"):
        v = numbers(key, metadata.get(key))
        if v is not None:
            if key.startswith("pitch") and not all(x > 0 for x in v):
                # refused here, not only when the dataset is built: an upload would otherwise
                # reserve quota for bytes that can never become a dataset
                raise DatasetError(f"metadata {key} must be positive, got {metadata[key]!r}")
            extra[key] = v
    if metadata.get("unit"):  # the length unit of the pitches, for files that do not say
        try:
            extra["unit"] = parse_unit(metadata["unit"], "metadata unit")
        except CPIError as exc:
            raise DatasetError(str(exc)) from exc
    if metadata.get("setup"):  # the setup it was taken with, for files that do not record it
        extra["setup"] = declared_setup(metadata["setup"], "metadata setup")
    if kind == "frames":
        for key in ("roi_a", "roi_b"):
            v = numbers(key, metadata.get(key), (4,))
            if v is not None:
                if any(x < 0 or x != int(x) for x in v) or v[2] < 1 or v[3] < 1:
                    raise DatasetError(f"metadata {key} must be 'x,y,width,height' in pixels")
                extra[key] = [int(x) for x in v]
        b = numbers("binning", metadata.get("binning"), (1,))
        if b is not None:
            if b[0] < 1 or b[0] != int(b[0]):
                raise DatasetError("metadata binning must be a positive integer")
            extra["binning"] = int(b[0])
    return extra


# --- header inspection -------------------------------------------------------------------------
def inspect(path: Path, ext: str, kind: str, extra: dict, *,
            max_data_bytes: int | None = None) -> dict:
    """Validate an untrusted dataset file by its headers; the dataset description (``info``).

    ``info`` has ``format`` (``ext``), ``kind``, ``shape``, ``dtype`` (of the file's primary
    array: Gamma or the frame stack), ``data_bytes`` (that array's uncompressed bytes, shape x
    itemsize: what a worker will hold in memory and what a quota should count), the pitches and
    offsets found in the file (lists of 1 or 2 floats), ``unit`` (the length unit the file or
    else the upload metadata gives, canonical; ``unknown`` when neither does), ``setup`` (the
    setup the file or else the upload metadata records, as the canonical object of
    :func:`declared_setup`; absent when neither does) and then ``extra`` (upload metadata) for
    keys the file does not set.

    Nothing outside the file is read and nothing is allocated beyond small headers (pitches,
    offsets: at most 2 numbers each); see :mod:`cpi_cl.files.safeio` for the rules. Data of
    more than ``max_data_bytes`` uncompressed bytes is refused (None: no limit beyond the file's
    own consistency, i.e. about a thousand times its size at most).

    Every failure, whatever the file holds, is a :class:`DatasetError` (never an IndexError,
    TypeError, MemoryError...) whose message does not name the server's folders, so that the
    caller can answer it as a 422 problem and reject the upload."""
    try:
        info = _inspect(Path(path), ext, max_data_bytes)
        info = {"format": ext, "kind": kind, **info,
                **{k: v for k, v in extra.items() if k not in info}}
        info["unit"] = info.get("unit") or UNKNOWN
        if kind == "gamma":
            _check_gamma(info)
        else:
            _check_frames(info)
        return info
    except DatasetError as exc:
        raise DatasetError(strip_path(str(exc), path)) from exc
    except Exception as exc:  # noqa: BLE001 - a hostile file may raise anything while parsed
        raise DatasetError(f"cannot read the {ext} file: {type(exc).__name__}: "
                           f"{strip_path(str(exc), path)}") from exc


def _inspect(path: Path, ext: str, max_bytes: int | None) -> dict:
    if ext == ".npy":
        h = npy_file_header(path, max_bytes)
        return {"shape": list(h.shape), "dtype": str(h.dtype), "data_bytes": h.nbytes}
    if ext == ".npz":
        return _inspect_npz(path, max_bytes)
    if ext in (".h5", ".hdf5"):
        return _inspect_h5(path, max_bytes)
    if ext in (".tif", ".tiff"):
        return _inspect_tif(path, max_bytes)
    if ext in (".zip", ".zarr"):
        return _inspect_zarr(path, max_bytes, zipped=ext == ".zip")
    raise DatasetError(f"unsupported dataset format {ext!r}")


SMALL_KEYS = ("pitch_a", "pitch_b", "offset_a", "offset_b")


def _inspect_npz(path: Path, max_bytes: int | None) -> dict:
    with NpzReader(path, max_bytes) as z:
        missing = [k for k in ("gamma", "pitch_a", "pitch_b") if k not in z]
        if missing:
            raise DatasetError(f"the .npz has no {', '.join(missing)} (has {z.names[:20]})")
        h = z.header("gamma")
        check_real("gamma", h.dtype)
        check_limit("gamma", h.nbytes, max_bytes)
        info: dict = {"shape": list(h.shape), "dtype": str(h.dtype), "data_bytes": h.nbytes}
        for key in SMALL_KEYS:
            if key in z:
                info[key] = [float(v) for v in z.read(key, max_elements=2).ravel()]
        if "unit" in z:
            _set_unit(info, z.read_text("unit"))
        if "setup" in z:
            info["setup"] = declared_setup(z.read_text("setup", MAX_SETUP_CHARS),
                                           "the file's setup")
    return info


def _set_unit(info: dict, text: str | None) -> None:
    """``info["unit"]`` from the file's unit, when it gives a known one."""
    try:
        unit = parse_unit(text, "dataset length unit")
    except CPIError as exc:
        raise DatasetError(str(exc)) from exc
    if unit != UNKNOWN:
        info["unit"] = unit


def _inspect_h5(path: Path, max_bytes: int | None) -> dict:
    import h5py

    from cpi_cl.files.dataset_version import check_version

    with h5py.File(path, "r") as f:
        version = h5_attribute(f, "cpi_cl_format_version", 1)
        if version is not None:
            check_version(version.reshape(-1)[0] if version.size else None, "the HDF5 file")
        g = h5_dataset(f, "gamma")
        if g is None:
            raise DatasetError("the HDF5 file has no 'gamma' dataset")
        size = h5_check_storage(g, "gamma", path.stat().st_size, max_bytes=max_bytes,
                                inflate_check=True)
        info: dict = {"shape": [int(s) for s in g.shape], "dtype": str(g.dtype),
                      "data_bytes": size}
        for key in SMALL_KEYS:
            v = h5_small(f, key, gamma=g)
            if v is not None:
                info[key] = [float(x) for x in v.ravel()]
        unit = h5_text_attribute(f, "unit")
        _set_unit(info, unit if unit is not None else h5_text_attribute(g, "unit"))
        setup = h5_text_attribute(f, "setup", MAX_SETUP_CHARS)
        if setup is not None:
            info["setup"] = declared_setup(setup, "the file's setup")
    for key in ("pitch_a", "pitch_b"):
        if key not in info:
            raise DatasetError(f"the HDF5 file has no {key} (dataset or attribute)")
    return info


def _inspect_zarr(path: Path, max_bytes: int | None, *, zipped: bool = True) -> dict:
    """A Zarr v3 group in a zip (an upload) or a directory (a batch manifest's dataset):
    metadata checked, every chunk present with a plausible size (nothing decoded: each chunk is
    decoded later into a buffer of exactly one chunk)."""
    from cpi_cl.files.chunked import ZarrBackend
    from cpi_cl.files.dataset import _zarr_small
    from cpi_cl.files.dataset_version import check_version
    from cpi_cl.files.zarr_reader import DirectoryStore, ZipStore, read_group, read_small

    if zipped:  # the file's format is ``ext`` (an upload is inspected under a temporary name)
        store = ZipStore(path)
    elif path.is_dir():
        store = DirectoryStore(path)
    else:
        raise DatasetError(f"{path.name}: not a Zarr store (a .zarr directory)")
    try:
        attrs = read_group(store)
        if attrs.get("cpi_cl_format_version") is not None:
            check_version(attrs["cpi_cl_format_version"], "the Zarr group")
        g = ZarrBackend(path, "gamma", max_bytes, store=store)
        info: dict = {"shape": list(g.shape), "dtype": str(g.dtype.newbyteorder("=")),
                      "data_bytes": nbytes(g.shape, g.dtype.itemsize),
                      "chunks": list(g.chunks)}
        for key in SMALL_KEYS:
            v = read_small(store, key)
            if v is None:
                v = _zarr_small(attrs, key)
            if v is None:
                v = _zarr_small(g.meta.attributes, key)
            if v is not None:
                info[key] = [float(x) for x in v.ravel()]
        unit = attrs.get("unit", g.meta.attributes.get("unit"))
        if unit is not None:
            if not isinstance(unit, str) or len(unit) > 64:
                raise DatasetError("the Zarr group's unit must be a short string")
            _set_unit(info, unit)
        if attrs.get("setup") is not None:
            info["setup"] = declared_setup(attrs["setup"], "the file's setup")
    finally:
        store.close()
    for key in ("pitch_a", "pitch_b"):
        if key not in info:
            raise DatasetError(f"the Zarr group has no {key} (array or attribute)")
    return info


def _inspect_tif(path: Path, max_bytes: int | None) -> dict:
    """Uncompressed TIFF pages only (:func:`~cpi_cl.files.safeio.tiff_pages`), holding at least the
    bytes the series declares."""
    try:
        import tifffile
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise DatasetError("TIFF frames need the tifffile package on the server") from exc
    with tifffile.TiffFile(path) as tf:
        stored = tiff_pages(tf, path.stat().st_size)
        series = tf.series[0]
        dtype = np.dtype(series.dtype)
        check_real("the frames", dtype)
        shape = [int(s) for s in series.shape]
        data = nbytes(tuple(shape), dtype.itemsize)
        if data > stored:
            raise DatasetError(f"the TIFF declares {shape} {dtype} = {data} bytes of frames, but "
                               f"its pages hold {stored} bytes")
        check_limit("the frames", data, max_bytes)
        return {"shape": shape, "dtype": str(dtype), "data_bytes": data}


def _check_gamma(info: dict) -> None:
    shape = info["shape"]
    if len(shape) not in (2, 4) or 0 in shape:
        raise DatasetError(f"gamma must be 2D [xa, xb] or 4D [ya, xa, yb, xb], got {shape}")
    for key in ("pitch_a", "pitch_b"):
        if key not in info:
            raise DatasetError(f"missing {key} (in the file or as upload metadata)")
    header_dataset(info)  # pitches and offsets as Dataset.create checks them


def _check_frames(info: dict) -> None:
    shape = info["shape"]
    if len(shape) != 3 or 0 in shape:
        raise DatasetError(f"frames must be a [t, y, x] stack, got shape {shape}")
    for key in ("roi_a", "roi_b"):
        roi = info.get(key)
        if roi is not None and (roi[0] + roi[2] > shape[2] or roi[1] + roi[3] > shape[1]):
            raise DatasetError(f"{key} {roi} lies outside the {shape[1]}x{shape[2]} frames")


def header_dataset(info: dict) -> Dataset:
    """A Dataset with the file's geometry and a zero-stride Gamma: enough to plan the planes
    (grids, validity) without reading the data."""
    shape = tuple(info["shape"])
    probe = Dataset.create(np.zeros((1,) * len(shape), np.float32), info.get("pitch_a"),
                           info.get("pitch_b"), info.get("offset_a"), info.get("offset_b"))
    gamma = np.broadcast_to(np.float32(0), shape)
    return Dataset(gamma, probe.pitch_a, probe.pitch_b, probe.offset_a, probe.offset_b)


def validated_bytes(info: dict) -> int:
    """The uncompressed bytes of a dataset's primary array as validated at registration
    (``data_bytes``; from shape and dtype for records registered before it was kept)."""
    if "data_bytes" in info:
        return int(info["data_bytes"])
    return nbytes(tuple(info["shape"]), np.dtype(info["dtype"]).itemsize)


def _registered_npy(path: Path, limit: int, info: dict) -> np.ndarray:
    """A read-only map of the ``.npy`` at ``path`` once its header is checked again: at most
    ``limit`` bytes, and the shape it was registered with."""
    header = npy_file_header(path, limit)
    if list(header.shape) != list(info["shape"]):
        raise DatasetError(f"the .npy array is {list(header.shape)}, registered as "
                           f"{info['shape']}")
    return np.load(path, mmap_mode="r", allow_pickle=False)


def load_gamma(path: str | os.PathLike, info: dict, *, lazy: bool = False,
               mmap: bool = False) -> Dataset:
    """The full dataset, in a worker (``lazy``: an HDF5 or Zarr Gamma stays on disk as a
    :class:`~cpi_cl.files.chunked.ChunkedGamma`, with the same checks; ``mmap``: an HDF5 Gamma
    stored
    contiguously is mapped read-only instead of copied, finiteness and the digest taken in one
    pass — the service never rewrites a registered file in place, so the map stays valid).

    The file is read again as untrusted (defence in depth: a record validated by older code, or
    a file changed since): no external storage or links, and no more than the validated
    uncompressed size (``info``) is allocated. Errors do not name the server's folders."""
    p = Path(path)
    limit = validated_bytes(info)
    try:
        if info["format"] == ".npy":
            arr = _registered_npy(p, limit, info)
            return Dataset.create(arr, info["pitch_a"], info["pitch_b"], info.get("offset_a"),
                                  info.get("offset_b"), unit=info.get("unit"))
        ds = load_dataset(p, max_bytes=limit, lazy=lazy,
                          mmap=mmap and info["format"] in (".h5", ".hdf5"))
        if list(ds.gamma.shape) != list(info["shape"]):
            raise DatasetError(f"gamma is {list(ds.gamma.shape)}, registered as "
                               f"{info['shape']}")
        if ds.unit == UNKNOWN and info.get("unit"):  # given at upload for a file that lacks it
            ds = ds.with_unit(info["unit"])
        return ds
    except (OSError, ValueError, KeyError, EOFError, RuntimeError) as exc:  # DatasetError too
        raise DatasetError(strip_path(str(exc), p)) from exc


def load_frames(path: str | os.PathLike, info: dict) -> np.ndarray:
    """The frame stack ``[t, y, x]``, in a worker; its headers checked again first (at most the
    validated uncompressed size, uncompressed TIFF pages inside the file)."""
    p = Path(path)
    limit = validated_bytes(info)
    try:
        if info["format"] == ".npy":
            return _registered_npy(p, limit, info)
        import tifffile

        if _inspect_tif(p, limit)["shape"] != list(info["shape"]):
            raise DatasetError(f"the TIFF stack is no longer {info['shape']}")
        return tifffile.imread(p)
    except (OSError, ValueError, KeyError, EOFError, RuntimeError) as exc:  # DatasetError too
        raise DatasetError(strip_path(str(exc), p)) from exc


def frame_parameters(info: dict, inputs: dict):
    """``(roi_a, roi_b, binning, pitch)`` of a ``reconstruct`` job on a frame stack: the job's
    inputs first, then the dataset's upload metadata. ROIs are ``(x, y, w, h)`` on the sensor;
    one binning for both detectors; pitch in the dataset's length unit."""
    from cpi_cl.model.layout import Binning, Roi

    roi_a = inputs.get("roi_a") or info.get("roi_a")
    roi_b = inputs.get("roi_b") or info.get("roi_b")
    if roi_a is None or roi_b is None:
        raise CPIError("reconstruct needs roi_a and roi_b (inputs or dataset metadata)")
    b = int(inputs.get("binning") or info.get("binning") or 1)
    pitch = float((info.get("pitch") or [1.0])[0])
    return Roi(*roi_a), Roi(*roi_b), Binning(b, b), pitch
