"""Dataset files: which formats are accepted, header validation, and loading in a worker.

A dataset is a correlation function Gamma (``kind = "gamma"``: ``.npz``, ``.h5``/``.hdf5``, or a
bare ``.npy`` array with the detector pitches given in the upload metadata) or a stack of camera
frames (``kind = "frames"``: ``.tif``/``.tiff`` or ``.npy`` ``[t, y, x]``, with ROI and binning
metadata) for the ``reconstruct`` process. Validation reads headers only - never the whole
array - and checks that the sizes they declare fit the bytes that are actually in the file.
"""

from __future__ import annotations

import math
import os
import zipfile
from pathlib import Path

import numpy as np

from cpi_cl.dataset import Dataset, load_dataset
from cpi_cl.errors import CPIError, DatasetError

GAMMA_FORMATS = (".npz", ".h5", ".hdf5", ".npy")
FRAME_FORMATS = (".tif", ".tiff", ".npy")
FORMATS = tuple(sorted(set(GAMMA_FORMATS + FRAME_FORMATS)))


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
            extra[key] = v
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
def _npy_header(fh) -> tuple[tuple[int, ...], np.dtype, int]:
    from numpy.lib import format as npf

    start = fh.tell()
    version = npf.read_magic(fh)
    reader = npf.read_array_header_1_0 if version == (1, 0) else npf.read_array_header_2_0
    shape, _fortran, dtype = reader(fh)
    if dtype.hasobject:
        raise DatasetError("object arrays are not accepted")
    return tuple(int(s) for s in shape), dtype, fh.tell() - start


def _check_numeric(name: str, dtype: np.dtype) -> None:
    if not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)):
        raise DatasetError(f"{name} must hold real numbers, not {dtype}")


def _check_size(name: str, shape, dtype, available: int) -> None:
    need = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if need != available:
        raise DatasetError(
            f"the header of {name} declares {tuple(shape)} {dtype} = {need} bytes of data, "
            f"but the file holds {available} bytes"
        )


def inspect(path: Path, ext: str, kind: str, extra: dict) -> dict:
    """Validate the file's header against its size; the dataset description (``info``)."""
    size = path.stat().st_size
    try:
        if ext == ".npy":
            with open(path, "rb") as fh:
                shape, dtype, header = _npy_header(fh)
            _check_size("the .npy array", shape, dtype, size - header)
            _check_numeric("the array", dtype)
            info = {"shape": list(shape), "dtype": str(dtype)}
        elif ext == ".npz":
            info = _inspect_npz(path)
        elif ext in (".h5", ".hdf5"):
            info = _inspect_h5(path, size)
        else:
            info = _inspect_tif(path, size)
    except DatasetError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"cannot read the {ext} file: {exc}") from exc
    info = {"format": ext, "kind": kind, **info, **{k: v for k, v in extra.items()
                                                    if k not in info}}
    if kind == "gamma":
        _check_gamma(info)
    else:
        _check_frames(info)
    return info


def _inspect_npz(path: Path) -> dict:
    arrays: dict[str, tuple] = {}
    with zipfile.ZipFile(path) as zf:
        for zi in zf.infolist():
            if not zi.filename.endswith(".npy"):
                continue
            with zf.open(zi) as fh:
                shape, dtype, header = _npy_header(fh)
            _check_size(f"array {zi.filename[:-4]!r}", shape, dtype, zi.file_size - header)
            arrays[zi.filename[:-4]] = (shape, dtype)
    missing = [k for k in ("gamma", "pitch_a", "pitch_b") if k not in arrays]
    if missing:
        raise DatasetError(f"the .npz has no {', '.join(missing)} (has {sorted(arrays)})")
    shape, dtype = arrays["gamma"]
    _check_numeric("gamma", dtype)
    info: dict = {"shape": list(shape), "dtype": str(dtype)}
    with np.load(path, allow_pickle=False) as z:
        for key in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
            if key in arrays:
                if int(np.prod(arrays[key][0])) > 2:
                    raise DatasetError(f"{key} must be a scalar or a (y, x) pair")
                info[key] = [float(v) for v in np.asarray(z[key], dtype=np.float64).ravel()]
    return info


def _inspect_h5(path: Path, size: int) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        if "gamma" not in f or not isinstance(f["gamma"], h5py.Dataset):
            raise DatasetError("the HDF5 file has no 'gamma' dataset")
        g = f["gamma"]
        _check_numeric("gamma", g.dtype)
        offset = g.id.get_offset()
        if offset is not None:  # contiguous storage: the data must lie inside the file
            need = int(np.prod(g.shape, dtype=np.int64)) * g.dtype.itemsize
            if offset + need > size:
                raise DatasetError(
                    f"the HDF5 header places {need} bytes of gamma at offset {offset}, past the "
                    f"end of the {size}-byte file"
                )
        info: dict = {"shape": [int(s) for s in g.shape], "dtype": str(g.dtype)}
        for key in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
            v = f[key][()] if key in f else f.attrs.get(key, g.attrs.get(key))
            if v is not None:
                arr = np.asarray(v, dtype=np.float64).ravel()
                if arr.size > 2:
                    raise DatasetError(f"{key} must be a scalar or a (y, x) pair")
                info[key] = [float(x) for x in arr]
    for key in ("pitch_a", "pitch_b"):
        if key not in info:
            raise DatasetError(f"the HDF5 file has no {key} (dataset or attribute)")
    return info


def _inspect_tif(path: Path, size: int) -> dict:
    try:
        import tifffile
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise DatasetError("TIFF frames need the tifffile package on the server") from exc
    with tifffile.TiffFile(path) as tf:
        for page in tf.pages:
            for off, count in zip(page.dataoffsets, page.databytecounts, strict=False):
                if off + count > size:
                    raise DatasetError(
                        f"the TIFF header places {count} bytes at offset {off}, past the end of "
                        f"the {size}-byte file"
                    )
        series = tf.series[0]
        return {"shape": [int(s) for s in series.shape], "dtype": str(series.dtype)}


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


def load_gamma(path: str | os.PathLike, info: dict) -> Dataset:
    """The full dataset, in a worker."""
    p = Path(path)
    if info["format"] == ".npy":
        arr = np.load(p, mmap_mode="r", allow_pickle=False)
        return Dataset.create(arr, info["pitch_a"], info["pitch_b"], info.get("offset_a"),
                              info.get("offset_b"))
    return load_dataset(p)


def load_frames(path: str | os.PathLike, info: dict) -> np.ndarray:
    """The frame stack ``[t, y, x]``, in a worker."""
    p = Path(path)
    if info["format"] == ".npy":
        return np.load(p, mmap_mode="r", allow_pickle=False)
    import tifffile

    return tifffile.imread(p)


def frame_parameters(info: dict, inputs: dict):
    """``(roi_a, roi_b, binning, pitch)`` of a ``reconstruct`` job on a frame stack: the job's
    inputs first, then the dataset's upload metadata. ROIs are ``(x, y, w, h)`` on the sensor;
    one binning for both detectors; pitch in the dataset's length unit."""
    from cpi_cl.correlation.frames import Binning, Roi

    roi_a = inputs.get("roi_a") or info.get("roi_a")
    roi_b = inputs.get("roi_b") or info.get("roi_b")
    if roi_a is None or roi_b is None:
        raise CPIError("reconstruct needs roi_a and roi_b (inputs or dataset metadata)")
    b = int(inputs.get("binning") or info.get("binning") or 1)
    pitch = float((info.get("pitch") or [1.0])[0])
    return Roi(*roi_a), Roi(*roi_b), Binning(b, b), pitch
