"""napari readers of the stack files cpi-cl writes: layer data tuples on the physical grid.

Every format of the registry (:data:`cpi_cl.volumes.formats.FORMATS`: OpenEXR, OME-TIFF, ImageJ
TIFF, OME-Zarr, HDF5, npz) is picked by its suffix through the registry and checked to be ours
by its format marker before anything is read; a file that is not ours gets no reader, so
napari asks its other plugins. A stack file gives:

* one ``"image"`` layer of the stack's common-grid cube ``data[z, y, x]`` (``[z, x]`` for a
  2D-gamma stack), float32, slice 0 the smallest z, row 0 the smallest y, column 0 the smallest
  x (:mod:`cpi_cl.volumes.grid`); ``scale`` = the voxel steps ``(dz, dy, dx)`` and
  ``translate`` = the centre of voxel ``[0, 0, 0]`` ``(z0, y0, x0)``, both in the stack's
  length unit; ``units`` = that unit's UDUNITS-2 name, as OME-Zarr writes it (``millimeter``,
  ``micrometer``...), left out for a stack of unknown unit (napari then shows pixels);
  ``axis_labels``; ``metadata`` with the z of every plane (``z``), ``unit`` (the canonical id,
  ``mm``, ``um``... or ``unknown``), ``z_uniform``, ``z_step``, the format, the path and the
  provenance;
* equally spaced z: a physical z axis, ``scale[0]`` = the step and ``translate[0]`` = the first
  z. Unequal steps (the per-plane formats keep them) or unknown z (planes refocused from
  explicit coefficients): the z axis counts planes (scale 1, label ``plane``, unit ``pixel``)
  and ``metadata["z"]`` gives each plane's own z (None where unknown): nothing is resampled
  along z;
* a second layer, hidden at first, with the depth map (z of best focus in the stack's unit, NaN
  where not measured) when a ``depth.tif`` that cpi-cl wrote with the stack's previews lies
  beside the file (:data:`DEPTH_PLACES`) on the stack's grid and in its unit. No stack format
  holds a depth map inside; ``cpi-cl preview FILE`` writes one.

A depth map TIFF opened by itself is one layer ``[y, x]`` on its own grid.

Lazy where the format allows: OME-Zarr gives its zarr arrays (every level of its pyramid, as a
napari multiscale image), HDF5 its h5py ``/volume`` dataset, OME-TIFF and ImageJ TIFF a zarr
view of their pages (tifffile's); napari reads the planes it shows, and the display range is
taken from the file's ``omero`` window or from a few planes. The per-plane formats (OpenEXR, an
HDF5 stack of unequal z steps, npz) keep each plane on its own grid and are read whole by the
project's reader: the OpenEXR bindings decode every part of a file in one call (they have no
per-part read). Their planes are resampled in the plane only onto their common grid, as for the
cube formats and the previews (:func:`cpi_cl.volumes.previews.preview_volume`).
"""

from __future__ import annotations

import os
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.model.units import ngff_unit
from cpi_cl.volumes.checks import StackError
from cpi_cl.volumes.depthfile import DepthImage, read_depth_tiff
from cpi_cl.volumes.formats import FORMATS, format_of
from cpi_cl.volumes.grid import Volume, regular_z
from cpi_cl.volumes.meta import FORMAT_MARKER, loads, meta_text, unit_from_name

#: napari's layer data tuple: ``(data, layer keyword arguments, layer type)``
LayerData = tuple[Any, dict[str, Any], str]
PathArg = str | os.PathLike | Sequence[str | os.PathLike]
Reader = Callable[[PathArg], list[LayerData]]

#: where a stack file ``NAME``'s depth map lies, relative to the file's folder: ``cpi-cl
#: preview``'s default folder, a job's results folder, ``cpi-cl demo``'s folder; the first one
#: on the stack's grid is taken
DEPTH_PLACES = ("{name}.previews/depth.tif", "depth.tif", "previews/depth.tif")
#: a depth map is on the stack's grid when its origin and pitch agree to this fraction of the
#: pitch (the depth TIFF keeps the pitch as a rational number, the stack as a double)
GRID_RTOL = 1e-4
#: the kind :func:`file_kind` answers for a depth map TIFF (no stack format of the registry)
DEPTH_TIFF = "depth-tiff"
#: napari's unit of an axis that counts samples
PIXEL = "pixel"
#: colour map of the depth layers (a perceptual map: colour = z)
DEPTH_COLORMAP = "turbo"
#: planes read from a lazy stack for its display range (:func:`value_range`)
SAMPLE_PLANES = 5


@dataclass
class OpenedStack:
    """A stack file opened for viewing: ``volume`` is its common-grid cube, whose ``data`` is
    an array-like (numpy, zarr or h5py: lazy where the format allows); ``levels`` the arrays of
    an OME-Zarr pyramid, finest first (empty for one level); ``z_known`` False when the planes
    have no z (``volume.z`` then counts them); ``contrast`` a display range the file records
    (OME-Zarr's ``omero`` window), else None."""

    fmt: str
    volume: Volume
    levels: list = field(default_factory=list)
    z_known: bool = True
    contrast: tuple[float, float] | None = None


# --- the reader napari asks for ---------------------------------------------------------------
def napari_get_reader(path: PathArg) -> Reader | None:
    """The npe2 reader getter: :func:`read_layers` when ``path`` is one stack or depth map file
    written by cpi-cl, else None (napari then tries its other readers). A list of several
    paths (napari's "stack these files") is not ours to merge: None."""
    one = _single(path)
    return read_layers if one is not None and file_kind(one) is not None else None


def read_layers(path: PathArg) -> list[LayerData]:
    """The layers of one cpi-cl file (see the module docstring): the stack, then its depth map
    when one lies beside it; or the depth map alone for a depth map TIFF. CPIError for a file
    that is not ours or is damaged."""
    one = _single(path)
    kind = None if one is None else file_kind(one)
    if kind is None:
        raise CPIError(f"{path} is not one stack or depth map file written by cpi-cl")
    p = Path(one)  # type: ignore[arg-type]
    if kind == DEPTH_TIFF:
        return [depth_layer(read_depth_tiff(p), p, name=_label(p, kind))]
    opened = OPENERS[kind](p)
    layers = [stack_layer(opened, p)]
    found = depth_beside(p, opened.volume)
    if found is not None:
        where, depth = found
        layers.append(depth_layer(depth, where, name=f"{_label(p, kind)} depth",
                                  on=opened.volume))
    return layers


def _single(path: PathArg) -> str | os.PathLike | None:
    if isinstance(path, (str, os.PathLike)):
        return path
    paths = list(path)
    return paths[0] if len(paths) == 1 else None


def file_kind(path: str | os.PathLike) -> str | None:
    """The registry name of the cpi-cl file ``path`` (``exr``, ``ome-tiff``, ``ome-zarr``...,
    or :data:`DEPTH_TIFF`), or None when it is none of ours: its suffix picks the format
    (:func:`cpi_cl.volumes.formats.format_of`), its metadata must carry our format marker.
    Reads metadata only."""
    p = Path(path)
    fmt = format_of(p)
    if fmt is None or not p.exists():
        return None
    kind = fmt.name
    try:
        if kind == "imagej-tiff":
            from cpi_cl.volumes.read import content_format

            kind = content_format(p)
        PROBES[kind](p)
    except (ValueError, OSError, ImportError, KeyError, TypeError):  # CPIError is a ValueError
        return None
    return kind


def _label(path: Path, kind: str) -> str:
    """The layer name: the file name without its format suffix (``stack`` of ``stack.exr``)."""
    name = path.name
    suffixes = FORMATS[kind if kind in FORMATS else "imagej-tiff"].all_suffixes
    for s in suffixes:  # longest first
        if name.lower().endswith(s):
            return name[: -len(s)] or name
    return name


# --- layers ---------------------------------------------------------------------------------
def z_step(z: np.ndarray) -> float | None:
    """The z step when ``z`` (ascending) is equally spaced as the cube formats require
    (:func:`cpi_cl.volumes.grid.regular_z`: 1.0 for one plane), else None."""
    try:
        return regular_z(np.asarray(z, dtype=np.float64))
    except StackError:
        return None


def napari_unit(unit: str) -> str | None:
    """The name napari (pint) takes for a length unit: its UDUNITS-2 name, as OME-Zarr writes
    it (``millimeter``, ``micrometer``...); None for an unknown unit or a spelling that is no
    unit of ours (a depth TIFF's unit is kept as written: :mod:`cpi_cl.volumes.depthfile`)."""
    try:
        return ngff_unit(unit)
    except CPIError:
        return None


def stack_layer(opened: OpenedStack, path: Path) -> LayerData:
    """The image layer of ``opened`` (see the module docstring for scale, units and z)."""
    vol = opened.volume
    z = np.asarray(vol.z, dtype=np.float64)
    step = z_step(z) if opened.z_known else None
    inplane_scale = tuple(float(s) for s in vol.spacing[1:])
    inplane_origin = tuple(float(o) for o in vol.origin[1:])
    unit = napari_unit(vol.unit)
    if step is not None:  # a physical z axis
        z_scale, z_origin, z_label, z_unit = step, float(z[0]), "z", unit
    else:  # an axis of plane indices; each plane's z is in the metadata
        z_scale, z_origin, z_label, z_unit = 1.0, 0.0, "plane", PIXEL
    scale, translate = (z_scale, *inplane_scale), (z_origin, *inplane_origin)
    kwargs: dict[str, Any] = {
        "name": _label(path, opened.fmt),
        "scale": scale,
        "translate": translate,
        "axis_labels": (z_label, *vol.axes[1:]),
        "metadata": {
            "cpi_format": opened.fmt,
            "path": str(path),
            "unit": vol.unit,
            "axes": vol.axes,
            "z": [float(v) for v in z] if opened.z_known else [None] * z.size,
            "z_uniform": step is not None,
            "z_step": step,
            "provenance": vol.meta,
        },
    }
    if unit is not None:
        kwargs["units"] = (z_unit, *(unit,) * (len(vol.axes) - 1))
    # napari gives a float array it cannot scan cheaply (zarr, h5py) the range 0..1
    kwargs["contrast_limits"] = opened.contrast or value_range(vol.data)
    if opened.levels:
        kwargs["multiscale"] = True
        return opened.levels, kwargs, "image"
    return vol.data, kwargs, "image"


def value_range(data, planes: int = SAMPLE_PLANES) -> tuple[float, float]:
    """``(min, max)`` of the finite values of ``data[z, ...]``: of all of it when it is in
    memory (numpy), else of ``planes`` planes spread over z (a lazy array is not read whole);
    ``(lo, lo + 1)`` when they are all equal, ``(0, 1)`` when none is finite."""
    if isinstance(data, np.ndarray):
        sample = data
    else:
        n = int(data.shape[0])
        sample = np.stack([np.asarray(data[int(k)]) for k in
                           np.unique(np.linspace(0, n - 1, min(planes, n)).round())])
    finite = sample[np.isfinite(sample)]
    if not finite.size:
        return 0.0, 1.0
    lo, hi = float(finite.min()), float(finite.max())
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def depth_layer(depth: DepthImage, path: Path, *, name: str,
                on: Volume | None = None) -> LayerData:
    """The image layer ``[y, x]`` of a depth map (value = z of best focus in its unit, NaN
    where not measured), on the grid of the stack ``on`` it belongs to (hidden, colours over
    the stack's z range) or on its own (shown, colours over its measured range)."""
    if on is not None:
        scale = tuple(float(s) for s in on.spacing[1:])
        translate = tuple(float(o) for o in on.origin[1:])
        z = np.asarray(on.z, dtype=np.float64)
        lo, hi = float(z.min()), float(z.max())
    else:
        scale, translate = (depth.dy, depth.dx), (depth.y0, depth.x0)
        known = depth.depth[np.isfinite(depth.depth)]
        lo, hi = (float(known.min()), float(known.max())) if known.size else (0.0, 1.0)
    if not hi > lo:
        hi = lo + 1.0  # one z (or none measured): napari needs a range
    unit = napari_unit(depth.unit)
    kwargs: dict[str, Any] = {
        "name": name,
        "scale": scale,
        "translate": translate,
        "axis_labels": ("y", "x"),
        "colormap": DEPTH_COLORMAP,
        "contrast_limits": (lo, hi),
        "visible": on is None,
        "metadata": {"cpi_format": DEPTH_TIFF, "path": str(path), "unit": depth.unit,
                     "quantity": "z of best focus (NaN: not measured)"},
    }
    if unit is not None:
        kwargs["units"] = (unit, unit)
    return depth.depth, kwargs, "image"


def depth_beside(path: Path, vol: Volume) -> tuple[Path, DepthImage] | None:
    """``(file, depth map)`` of the first :data:`DEPTH_PLACES` beside ``path`` that holds a
    cpi-cl depth map on the grid of ``vol`` (same unit, shape, origin and pitch; its z within
    the stack's), or None (a 2D-gamma stack has none)."""
    if vol.axes != "zyx":
        return None
    for place in DEPTH_PLACES:
        where = path.parent / place.format(name=path.name)
        if not where.is_file():
            continue
        try:
            depth = read_depth_tiff(where)
        except (CPIError, OSError):
            continue
        if on_grid(depth, vol):
            return where, depth
    return None


def on_grid(depth: DepthImage, vol: Volume) -> bool:
    """Whether ``depth`` belongs to the cube ``vol``: same unit and ``[y, x]`` shape, origin
    and pitch within :data:`GRID_RTOL` of the pitch, measured z within the stack's z range."""
    (y0, x0), (dy, dx) = vol.origin[1:], vol.spacing[1:]
    if depth.unit != vol.unit or tuple(depth.depth.shape) != tuple(vol.data.shape[1:]):
        return False
    pairs = ((depth.x0, x0, dx), (depth.dx, dx, dx), (depth.y0, y0, dy), (depth.dy, dy, dy))
    if not all(abs(a - b) <= GRID_RTOL * abs(pitch) for a, b, pitch in pairs):
        return False
    known = depth.depth[np.isfinite(depth.depth)]
    z = np.asarray(vol.z, dtype=np.float64)
    tol = GRID_RTOL * max(float(np.ptp(z)), 1.0)
    return not known.size or bool(known.min() >= z.min() - tol and known.max() <= z.max() + tol)


# --- per format: is it ours (metadata only), and open it -----------------------------------
def _probe_exr(path: Path) -> None:
    from cpi_cl.volumes.exr import read_exr_headers

    read_exr_headers(path)


def _probe_npz(path: Path) -> None:
    with np.load(path, allow_pickle=False) as f:
        # the keys of cpi_cl.volumes.stack.save_stack_npz (a Gamma .npz has none of them)
        if not {"z", "alpha", "beta", "image_0000", "x_0000"} <= set(f.files):
            raise CPIError(f"{path} is an npz file but not a cpi-cl stack")


def _probe_ome_tiff(path: Path) -> None:
    from cpi_cl.volumes.ometiff import read_ome_xml

    read_ome_xml(path)


def _probe_hdf5(path: Path) -> None:
    _open_h5(path).close()


def _probe_none(path: Path) -> None:
    """Nothing more to check (:func:`file_kind` looked inside already)."""


def _open_h5(path: Path):
    """The ``h5py.File`` of a cpi-cl HDF5 stack, read only; CPIError for any other file."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise CPIError(f"{path} is not a readable HDF5 file: {exc}") from exc
    if not str(meta_text(f.attrs.get("cpi_format", ""))).startswith(FORMAT_MARKER):
        f.close()
        raise CPIError(f"{path} is an HDF5 file but not a cpi-cl stack")
    return f


def _imagej_record(path: Path) -> tuple[dict, tuple[int, int, int]]:
    """The grid record (the ImageJ ``Info`` JSON) and ``(nz, ny, nx)`` of a cpi-cl ImageJ cube."""
    from cpi_cl.volumes.tiffutil import open_tiff

    with open_tiff(path) as tif:
        info = str((tif.imagej_metadata or {}).get("Info", ""))
        rec = loads(info, str(path)) if info.startswith("{") else None
        if not isinstance(rec, dict) or not str(rec.get("format", "")).startswith(FORMAT_MARKER):
            raise CPIError(f"{path} is a TIFF file but not a cpi-cl ImageJ cube")
        page = tif.pages.first
        return rec, (len(rec.get("z", [])), int(page.shape[0]), int(page.shape[-1]))


def _zarr_levels(path: Path) -> tuple[dict, list, tuple[float, float] | None]:
    """The grid record (``cpi`` attributes), the arrays of every level and the display window
    (``omero``: start, end; None if absent) of a cpi-cl OME-Zarr folder or zipped store
    (:func:`cpi_cl.volumes.omezarr.open_root`)."""
    from cpi_cl.volumes.omezarr import open_root

    with open_root(path) as root:
        try:
            attrs = root.attrs.asdict()
            rec = attrs.get("cpi")
            if not isinstance(rec, dict) or not str(rec.get("format", "")).startswith(
                    FORMAT_MARKER):
                raise CPIError(f"{path} is a Zarr store but not a cpi-cl OME-Zarr")
            levels = [root[d["path"]] for d in attrs["multiscales"][0]["datasets"]]
            window = _window(attrs.get("omero"))
        except CPIError:
            raise
        except Exception as exc:  # zarr raises many types for damaged metadata
            raise CPIError(f"{path}: unreadable OME-Zarr metadata ({exc})") from exc
    # a zipped store closes with open_root; zarr's ZipStore opens its zip again on the next
    # read, so the arrays stay readable for napari (the tests read them after this returns)
    return rec, levels, window


def _window(omero) -> tuple[float, float] | None:
    """``(start, end)`` of the first channel's window in OME-Zarr ``omero`` metadata."""
    try:
        w = omero["channels"][0]["window"]
        lo, hi = float(w["start"]), float(w["end"])
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    return (lo, hi) if np.isfinite(lo) and np.isfinite(hi) and hi > lo else None


def _probe_ome_zarr(path: Path) -> None:
    _zarr_levels(path)


def _probe_imagej(path: Path) -> None:
    _imagej_record(path)


def _open_planes(path: Path, fmt: str) -> OpenedStack:
    """A per-plane format read whole by the project's reader, its planes resampled in the
    plane onto their common grid (z as they are)."""
    from cpi_cl.volumes.previews import preview_volume
    from cpi_cl.volumes.read import read_stack

    st, vol = preview_volume(read_stack(path))
    return OpenedStack(fmt, vol, z_known=all(p.z is not None for p in st.planes))


def _checked(data, shape: tuple[int, ...], path: Path):
    if np.dtype(data.dtype) != np.float32 or tuple(data.shape) != tuple(shape):
        raise CPIError(f"{path}: expected float32 data of shape {tuple(shape)}, got "
                       f"{data.dtype} {tuple(data.shape)}")
    return data


def _tiff_pages(path: Path, shape: tuple[int, int, int]):
    """The pages of a cpi-cl TIFF cube ``[z, y, x]`` as a zarr view of them (tifffile's
    store: napari reads the pages it shows). CPIError for a truncated file."""
    import tifffile
    import zarr

    from cpi_cl.volumes.tiffutil import check_complete, open_tiff, quiet_tifffile

    with open_tiff(path) as tif:
        check_complete(tif, path, shape[0])
    with quiet_tifffile():
        try:
            store = tifffile.imread(str(path), aszarr=True)
            data = zarr.open(store, mode="r")
        except Exception as exc:  # tifffile and zarr raise many types for damaged files
            raise CPIError(f"{path} is truncated or corrupt: {exc}") from exc
    weakref.finalize(data, store.close)  # the store holds the file open while napari reads
    if shape[0] == 1 and tuple(data.shape) == shape[1:]:
        return np.asarray(data[...]).reshape(shape)  # tifffile squeezes a single slice
    return _checked(data, shape, path)


def _open_ome_tiff(path: Path) -> OpenedStack:
    from cpi_cl.volumes.ometiff import read_ome_xml, volume_from_record

    pixels, rec = read_ome_xml(path)
    shape = tuple(int(pixels.get(k, 0)) for k in ("SizeZ", "SizeY", "SizeX"))
    if pixels.get("Type") != "float" or int(pixels.get("SizeC", 1)) != 1:
        raise CPIError(f"{path}: expected one float32 channel, got Type={pixels.get('Type')}")
    data = _tiff_pages(path, shape)  # type: ignore[arg-type]
    return OpenedStack("ome-tiff", volume_from_record(rec, data, str(path)))


def _open_imagej(path: Path) -> OpenedStack:
    from cpi_cl.volumes.ometiff import volume_from_record

    rec, shape = _imagej_record(path)
    data = _tiff_pages(path, shape)
    return OpenedStack("imagej-tiff", volume_from_record(rec, data, str(path)))


def _open_ome_zarr(path: Path) -> OpenedStack:
    from cpi_cl.volumes.ometiff import volume_from_record

    rec, levels, window = _zarr_levels(path)
    vol = volume_from_record(rec, levels[0], str(path))
    _checked(levels[0], (vol.z.size, *levels[0].shape[1:]), path)
    return OpenedStack("ome-zarr", vol, levels if len(levels) > 1 else [], contrast=window)


def _open_hdf5(path: Path) -> OpenedStack:
    """The lazy ``/volume`` of a cpi-cl HDF5 stack (the file stays open while napari holds
    the dataset), or its native planes when it has no ``/volume`` (unequal z steps)."""
    f = _open_h5(path)
    if "volume" not in f:
        f.close()
        return _open_planes(path, "hdf5")
    try:
        d = f["volume"]
        z = np.asarray(f["grid"]["z"][()], dtype=np.float64)
        vol = Volume(d, tuple(float(v) for v in d.attrs["origin"]),
                     tuple(float(v) for v in d.attrs["spacing"]), z,
                     unit_from_name(meta_text(d.attrs.get("unit"))),
                     loads(d.attrs["meta"], str(path)))
        _checked(d, (z.size, *d.shape[1:]), path)
    except CPIError:
        f.close()
        raise
    except (KeyError, OSError, ValueError, TypeError) as exc:
        f.close()
        raise CPIError(f"{path} is truncated or corrupt: {exc}") from exc
    return OpenedStack("hdf5", vol)


#: format -> check that a file is ours, reading metadata only (CPIError/OSError if not)
PROBES: dict[str, Callable[[Path], None]] = {
    "exr": _probe_exr,
    "ome-tiff": _probe_ome_tiff,
    "ome-zarr": _probe_ome_zarr,
    "npz": _probe_npz,
    "hdf5": _probe_hdf5,
    "imagej-tiff": _probe_imagej,
    DEPTH_TIFF: _probe_none,
}
#: format -> open a file of it for viewing; one entry per format of the registry
OPENERS: dict[str, Callable[[Path], OpenedStack]] = {
    "exr": lambda p: _open_planes(p, "exr"),
    "ome-tiff": _open_ome_tiff,
    "ome-zarr": _open_ome_zarr,
    "npz": lambda p: _open_planes(p, "npz"),
    "hdf5": _open_hdf5,
    "imagej-tiff": _open_imagej,
}
