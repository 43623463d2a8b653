"""OME-Zarr 0.4 of the common-grid cube, with a 2x mean pyramid.

Layout (Zarr format 2, nested ``/`` chunk keys, Blosc-zstd level 3 with shuffle, chunks of
whole slices of about 2 MiB): the root group's ``.zattrs`` has
``multiscales`` (version ``0.4``; axes ``z``, ``y``, ``x`` of type ``space`` with the NGFF
(UDUNITS-2) name of the stack's unit, e.g. ``micrometer``, ``millimeter``; for a stack of unknown
unit the axes have no ``unit`` key, which NGFF makes optional, so napari shows no unit while the
scales keep the voxel proportions; one dataset per level ``0``, ``1``, ... with a ``scale`` then a
``translation`` transformation), ``omero`` (one channel with a display window) and ``cpi`` (the
exact grid and provenance). Level ``k`` averages 2^k x 2^k blocks in y and x (z is kept); the
trailing odd row or column of a level is dropped; its scale is ``2^k`` times the base pitch and
its translation the centre of its pixel [0, 0]: ``origin + (2^k - 1) / 2 * pitch``. A 2D-gamma
stack is written with the two space axes ``z``, ``x``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cpi_cl import __version__
from cpi_cl.errors import CPIError
from cpi_cl.system.atomic import atomic_directory
from cpi_cl.volumes.grid import Volume, volume_from_stack
from cpi_cl.volumes.meta import FORMAT_MARKER, FORMAT_VERSION, jsonable, unit_names
from cpi_cl.volumes.ometiff import grid_record, volume_from_record
from cpi_cl.volumes.stack import Stack

FORMAT = f"{FORMAT_MARKER} ome-zarr {FORMAT_VERSION}"
#: Stop the pyramid when the smaller in-plane side would drop below this many pixels.
MIN_LEVEL_SIDE = 16
MAX_LEVELS = 8
#: Chunks: whole slices up to 512 x 512 pixels, as many slices as fit in about 2 MiB.
CHUNK_BYTES = 2 << 20
MAX_CHUNK_SIDE = 512


def _zarr():
    try:
        import zarr
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise CPIError("OME-Zarr needs the zarr package (>= 3, Python >= 3.11)") from exc
    if int(zarr.__version__.split(".")[0]) < 3:  # pragma: no cover
        raise CPIError(f"OME-Zarr needs zarr >= 3, found {zarr.__version__}")
    return zarr


def downsample2(a: np.ndarray) -> np.ndarray:
    """Mean of 2x2 blocks over the last two axes (2 along the last axis for ``[z, x]``);
    a trailing odd row/column is dropped. float64 accumulation, float32 result."""
    if a.ndim == 2:
        n = a.shape[1] // 2 * 2
        return a[:, :n].astype(np.float64).reshape(a.shape[0], -1, 2).mean(axis=2).astype(
            np.float32)
    ny, nx = a.shape[1] // 2 * 2, a.shape[2] // 2 * 2
    b = a[:, :ny, :nx].astype(np.float64).reshape(a.shape[0], ny // 2, 2, nx // 2, 2)
    return b.mean(axis=(2, 4)).astype(np.float32)


def pyramid(data: np.ndarray) -> list[np.ndarray]:
    """Level 0 = ``data``; each next level is :func:`downsample2` of the previous, while its
    smaller in-plane side stays >= :data:`MIN_LEVEL_SIDE` (at least one level when >= 2)."""
    levels = [data]
    while len(levels) < MAX_LEVELS:
        side = min(levels[-1].shape[1:])
        if side // 2 < 1 or (side // 2 < MIN_LEVEL_SIDE and len(levels) > 1):
            break
        levels.append(downsample2(levels[-1]))
    return levels


def chunk_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    """Chunks of whole slices (sides capped at :data:`MAX_CHUNK_SIDE`), about
    :data:`CHUNK_BYTES` each: few files, and one plane read decodes little."""
    plane = tuple(min(s, MAX_CHUNK_SIDE) for s in shape[1:])
    per_slice = 4 * int(np.prod(plane))
    return (int(np.clip(CHUNK_BYTES // per_slice, 1, shape[0])), *plane)


def level_transforms(vol: Volume, k: int) -> list[dict]:
    """NGFF ``coordinateTransformations`` of level ``k``: scale, then translation (ZYX)."""
    f = 2**k
    scale = [vol.spacing[0]] + [s * f for s in vol.spacing[1:]]
    trans = [vol.origin[0]] + [o + (f - 1) / 2 * s for o, s in zip(vol.origin[1:],
                                                                    vol.spacing[1:], strict=True)]
    return [{"type": "scale", "scale": scale}, {"type": "translation", "translation": trans}]


def multiscales(vol: Volume, n_levels: int, name: str) -> dict:
    """The NGFF 0.4 ``multiscales`` entry for ``vol`` with ``n_levels`` levels."""
    _, ngff, _ = unit_names(vol.unit)
    return {
        "version": "0.4",
        "name": name,
        "axes": [{"name": a, "type": "space", **({"unit": ngff} if ngff else {})}
                 for a in vol.axes],
        "datasets": [{"path": str(k), "coordinateTransformations": level_transforms(vol, k)}
                     for k in range(n_levels)],
        "type": "mean",
        "metadata": {"description": "mean of 2x2 blocks in y, x; z kept",
                     "method": "cpi_cl.volumes.omezarr.downsample2", "version": __version__},
    }


def _omero(data: np.ndarray) -> dict:
    lo, hi = float(data.min()), float(data.max())
    s0, s1 = (float(v) for v in np.percentile(data, [0.5, 99.5]))
    if s1 <= s0:
        s0, s1 = lo, hi if hi > lo else lo + 1.0
    return {"version": "0.4", "name": "cpi-cl stack",
            "channels": [{"label": "intensity", "color": "FFFFFF", "active": True,
                          "coefficient": 1, "family": "linear", "inverted": False,
                          "window": {"min": lo, "max": hi, "start": s0, "end": s1}}],
            "rdefs": {"defaultZ": data.shape[0] // 2, "defaultT": 0, "model": "greyscale"}}


def write_ome_zarr(path: str | os.PathLike, stack: Stack | Volume, *, overwrite: bool = False,
                   clevel: int = 3) -> Path:
    """Write the common-grid cube as an OME-Zarr 0.4 folder (built aside, then renamed)."""
    vol = stack if isinstance(stack, Volume) else volume_from_stack(stack, "OME-Zarr")
    zarr = _zarr()
    from numcodecs import Blosc

    levels = pyramid(vol.data)
    final = Path(path)
    with atomic_directory(final, overwrite=overwrite) as tmp:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=2)
        for k, level in enumerate(levels):
            chunks = chunk_shape(level.shape)
            arr = root.create_array(
                str(k), shape=level.shape, dtype="float32", chunks=chunks, fill_value=0.0,
                chunk_key_encoding={"name": "v2", "separator": "/"},
                compressors=Blosc(cname="zstd", clevel=clevel, shuffle=Blosc.SHUFFLE),
            )
            arr[...] = level
            arr.attrs["_ARRAY_DIMENSIONS"] = list(vol.axes)
        root.attrs.update({
            "multiscales": [multiscales(vol, len(levels), final.name)],
            "omero": _omero(vol.data),
            "cpi": jsonable(grid_record(vol, FORMAT)),
        })
    return final


@contextlib.contextmanager
def open_root(path: str | os.PathLike) -> Iterator[object]:
    """The root Zarr v2 group of an OME-Zarr folder, or of a zip holding the store at its root
    (the service's ``stack.ome.zarr.zip``; older ones hold it in one top folder), opened
    through ``zarr.storage.ZipStore``, read only. FileNotFoundError or CPIError for a missing
    or unreadable store."""
    p = Path(path)
    zipped = p.is_file() and p.name.lower().endswith(".zip")
    if not (zipped or p.is_dir()):
        raise FileNotFoundError(f"no such OME-Zarr folder or zipped store: {p}")
    zarr = _zarr()
    store = None
    try:
        if zipped:
            where = _zip_group_path(p)
            store = zarr.storage.ZipStore(str(p), mode="r")
            root = zarr.open_group(store, mode="r", zarr_format=2, path=where)
        else:
            root = zarr.open_group(str(p), mode="r", zarr_format=2)
    except CPIError:
        raise
    except Exception as exc:  # zarr (and zipfile) raise many types for damaged stores
        if store is not None:
            with contextlib.suppress(Exception):  # a store that never opened cannot close
                store.close()
        raise CPIError(f"{p} is not a readable Zarr v2 group: {exc}") from exc
    try:
        yield root
    finally:
        if store is not None:
            store.close()


def _zip_group_path(p: Path) -> str:
    """Where the root group of a zipped store is: ``""`` (the zip's root, as the service writes
    it now), or the one folder holding it (zips written before the group moved to the root)."""
    import zipfile

    with zipfile.ZipFile(p) as zf:
        names = set(zf.namelist())
    if ".zgroup" in names:
        return ""
    tops = sorted(n[: -len("/.zgroup")] for n in names
                  if n.endswith("/.zgroup") and n.count("/") == 1)
    if len(tops) != 1:
        raise CPIError(f"{p}: no Zarr group (.zgroup) at the zip's root or in one top folder")
    return tops[0]


def read_ome_zarr(path: str | os.PathLike, level: int = 0) -> Volume:
    """Read level ``level`` of a cube written by :func:`write_ome_zarr`, from its folder or a
    zip of it (level > 0: its own pitch and origin from the NGFF transformations)."""
    p = Path(path)
    with open_root(p) as root:
        try:
            attrs = root.attrs.asdict()
        except Exception as exc:
            raise CPIError(f"{p} is not a readable Zarr v2 group: {exc}") from exc
        rec = attrs.get("cpi")
        if not isinstance(rec, dict) or not str(rec.get("format", "")).startswith(FORMAT_MARKER):
            raise CPIError(f"{p} is not a cpi-cl OME-Zarr (no 'cpi' attributes)")
        try:
            ms = attrs["multiscales"][0]
            ds = ms["datasets"][level]
            data = np.asarray(root[ds["path"]][...])
        except (KeyError, IndexError, TypeError) as exc:
            raise CPIError(f"{p}: no level {level} in the multiscales metadata") from exc
        except Exception as exc:
            raise CPIError(f"{p} is truncated or corrupt: {exc}") from exc
    vol = volume_from_record(rec, np.ascontiguousarray(data, dtype=np.float32), str(p))
    if level:
        t = ds["coordinateTransformations"]
        vol.spacing = tuple(float(v) for v in t[0]["scale"])
        vol.origin = tuple(float(v) for v in t[1]["translation"])
    if vol.data.shape[0] != vol.z.size:
        raise CPIError(f"{p}: {vol.data.shape[0]} slices but {vol.z.size} z values")
    return vol


def level_shapes(path: str | os.PathLike) -> list[list[int]]:
    """The array shape of each pyramid level, from the ``multiscales`` metadata."""
    with open_root(path) as root:
        ms = root.attrs["multiscales"][0]
        return [list(root[d["path"]].shape) for d in ms["datasets"]]
