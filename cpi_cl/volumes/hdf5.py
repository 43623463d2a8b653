"""HDF5 stacks: the native planes (exact grids) and, when the z steps allow, the common cube.

Layout (all lengths in the root attribute ``unit``: the canonical unit of :mod:`cpi_cl.model.units`,
``mm``, ``um``..., or ``unknown``):

* root attributes: ``cpi_format`` (``"cpi-cl stack hdf5 1"``), ``unit``, ``meta`` (JSON of the
  provenance, what the reader uses) and each provenance item as its own attribute in its own
  type (:func:`attribute_value`: numbers as numbers, booleans as booleans, lists of numbers as
  arrays, lists of strings as string arrays, mappings as JSON text, None omitted);
* ``/planes/z0000``, ``/planes/z0001``, ... (ascending z): groups with datasets ``image``
  (float32 ``[y, x]`` or ``[x]``), ``x`` and ``y`` (float64 pixel centres) and attributes ``z``
  (NaN if unknown), ``alpha``, ``beta``, ``x0``, ``dx``, ``y0``, ``dy``, ``coefficients`` (JSON);
* ``/volume``: float32 ``[z, y, x]`` (``[z, x]`` in 2D) on the common grid, attributes ``axes``
  (``"zyx"``), ``origin``, ``spacing`` (ZYX), ``unit``, with dimension scales ``/grid/z``,
  ``/grid/y``, ``/grid/x`` attached. Absent (root attribute ``volume_skipped`` says why) when
  the planes have no z or unequal z steps.

NeXus (so that silx, h5web and nexusformat show the axes): the root is ``NXroot`` with
``default = "entry"``; ``/entry`` is an ``NXentry`` and, with a volume, ``default = "data"``;
``/entry/data`` is an ``NXdata`` whose ``volume``, ``z``, ``y``, ``x`` are hard links to
``/volume`` and ``/grid/*`` (no copy), with ``signal = "volume"``, ``axes = ["z", "y", "x"]``
and ``z_indices = 0``, ... ; ``/planes`` is an ``NXcollection`` and each plane group an
``NXdata`` (``signal = "image"``, ``axes = ["y", "x"]``). Every coordinate dataset has
``long_name`` (``"x (µm)"``) and ``units``, the NeXus/UDUNITS symbol of the stack's unit
(``um``, ``mm``...); a stack of unknown unit has no ``units`` attribute (and ``long_name``
``"x (unknown unit)"``): nothing claims a unit the data do not have.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.model.units import nexus_unit, symbol
from cpi_cl.system.atomic import atomic_path
from cpi_cl.volumes.checks import StackError, check_stack, z_sorted
from cpi_cl.volumes.grid import Volume, volume_from_stack
from cpi_cl.volumes.meta import (
    FORMAT_MARKER,
    FORMAT_VERSION,
    dumps,
    loads,
    meta_text,
    stack_unit,
    unit_from_name,
)
from cpi_cl.volumes.stack import Plane, Stack

FORMAT = f"{FORMAT_MARKER} hdf5 {FORMAT_VERSION}"
#: root attributes of the layout itself; provenance items of these names live in ``meta`` only
RESERVED = ("cpi_format", "unit", "meta", "volume_skipped")
#: root attributes that NeXus gives a meaning; provenance items of these names stay in ``meta``
NEXUS_RESERVED = ("NX_class", "default", "file_name", "file_time", "HDF5_Version", "h5py_version")


def write_h5(path: str | os.PathLike, stack: Stack, *, overwrite: bool = False,
             compression: str | None = "gzip") -> Path:
    """Write ``stack`` as HDF5 (atomically). ``compression``: ``gzip`` (level 4, shuffle),
    ``lzf`` or None."""
    import h5py

    check_stack(stack)
    if compression not in (None, "gzip", "lzf"):
        raise CPIError(f"unknown HDF5 compression {compression!r}; use gzip, lzf or none")
    opts = {"compression": compression}
    if compression == "gzip":
        opts.update(compression_opts=4, shuffle=True)
    st = z_sorted(stack)
    try:
        vol: Volume | None = volume_from_stack(st, "the HDF5 /volume")
        skipped = ""
    except StackError as exc:
        vol, skipped = None, str(exc)
    final = Path(path)
    with atomic_path(final, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as f:
        unit = stack_unit(st.meta)
        f.attrs["cpi_format"] = FORMAT
        f.attrs["unit"] = unit
        f.attrs["meta"] = dumps(st.meta)
        for k, v in st.meta.items():
            value = attribute_value(v)
            if str(k) not in RESERVED + NEXUS_RESERVED and value is not None:
                f.attrs[str(k)] = value
        f.attrs.update({"NX_class": "NXroot", "default": "entry"})
        entry = f.create_group("entry")
        entry.attrs["NX_class"] = "NXentry"
        planes = f.create_group("planes")
        planes.attrs["NX_class"] = "NXcollection"
        for k, p in enumerate(st.planes):
            _write_plane(planes.create_group(f"z{k:04d}"), p, opts, unit)
        if vol is not None:
            _write_volume(f, vol, opts)
            _link_nxdata(entry, f, vol)
        else:
            f.attrs["volume_skipped"] = skipped
    return final


def attribute_value(v: Any) -> Any:
    """A provenance value as an HDF5 attribute of its own type: None -> None (not written),
    bool -> numpy bool, numbers -> numbers, strings -> strings, a rectangular list of numbers
    (or of booleans) -> a numpy array, a list of strings -> a string array; anything else
    (mappings, mixed lists, lists with None) -> its JSON text."""
    import h5py

    v = v.tolist() if isinstance(v, np.ndarray) else v
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)):
        return np.bool_(v)
    if isinstance(v, (int, float, np.integer, np.floating, str)):
        return v
    if isinstance(v, (list, tuple)) and v:
        if all(isinstance(x, str) for x in v):
            return np.array(v, dtype=h5py.string_dtype())
        try:
            arr = np.asarray(v)
        except ValueError:  # ragged
            arr = None
        if arr is not None and arr.dtype.kind in "biuf":
            return arr
    return dumps(v)


def _nx_axes(g, names: str | tuple[str, ...], signal: str, unit: str) -> None:
    """NXdata attributes of group ``g``: ``signal``, ``axes`` and ``<axis>_indices``, and
    ``long_name`` and (known unit only) ``units`` on each axis dataset."""
    import h5py

    g.attrs.update({"NX_class": "NXdata", "signal": signal,
                    "axes": np.array(list(names), dtype=h5py.string_dtype())})
    units = nexus_unit(unit)
    for i, a in enumerate(names):
        g.attrs[f"{a}_indices"] = np.int64(i)
        g[a].attrs["long_name"] = f"{a} ({symbol(unit)})"
        if units is not None:
            g[a].attrs["units"] = units


def _write_plane(g, p: Plane, opts: dict, unit: str) -> None:
    img = np.asarray(p.image, dtype=np.float32)
    g.create_dataset("image", data=img, **(opts if img.size > 1 else {}))
    g.create_dataset("x", data=np.asarray(p.x, dtype=np.float64))
    g.attrs.update({"z": np.nan if p.z is None else float(p.z), "alpha": float(p.alpha),
                    "beta": float(p.beta), "x0": float(p.x[0]), "dx": p.dx,
                    "coefficients": dumps(p.coefficients)})
    if p.y is not None:
        g.create_dataset("y", data=np.asarray(p.y, dtype=np.float64))
        g.attrs.update({"y0": float(p.y[0]), "dy": p.dy})
    _nx_axes(g, ("x",) if p.y is None else ("y", "x"), "image", unit)
    g["image"].attrs["long_name"] = "intensity"


def _link_nxdata(entry, f, vol: Volume) -> None:
    """``/entry/data``: the NXdata view of ``/volume`` and ``/grid/*`` through hard links."""
    data = entry.create_group("data")
    data["volume"] = f["volume"]
    for a in vol.axes:
        data[a] = f["grid"][a]
    _nx_axes(data, tuple(vol.axes), "volume", vol.unit)
    f["volume"].attrs["long_name"] = "intensity"
    entry.attrs["default"] = "data"


def _write_volume(f, vol: Volume, opts: dict) -> None:
    chunks = (1,) + vol.data.shape[1:]
    d = f.create_dataset("volume", data=vol.data, chunks=chunks, **opts)
    d.attrs.update({"axes": vol.axes, "origin": np.array(vol.origin), "unit": vol.unit,
                    "spacing": np.array(vol.spacing), "meta": dumps(vol.meta)})
    grid = f.create_group("grid")
    for i, axis in enumerate(vol.axes):
        s = grid.create_dataset(axis, data=vol.coords(axis))
        s.make_scale(axis)
        d.dims[i].attach_scale(s)
        d.dims[i].label = axis


def _open(path: str | os.PathLike):
    import h5py

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {p}")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise CPIError(f"{p} is not a readable HDF5 file (truncated or not HDF5): {exc}") from exc
    if not str(f.attrs.get("cpi_format", "")).startswith(FORMAT_MARKER):
        f.close()
        raise CPIError(f"{p} is an HDF5 file but not a cpi-cl stack (no cpi_format attribute)")
    return f


def read_h5(path: str | os.PathLike) -> Stack:
    """The native planes of a file written by :func:`write_h5`."""
    with _open(path) as f:
        try:
            meta = loads(f.attrs["meta"], str(path))
            meta.setdefault("unit", meta_text(f.attrs.get("unit")) or None)
            planes = [_read_plane(f["planes"][name]) for name in sorted(f["planes"])]
        except (KeyError, OSError, ValueError) as exc:
            raise CPIError(f"{path} is truncated or corrupt: {exc}") from exc
    return Stack(planes, meta)


def _read_plane(g) -> Plane:
    z = float(g.attrs["z"])
    return Plane(z=None if math.isnan(z) else z, alpha=float(g.attrs["alpha"]),
                 beta=float(g.attrs["beta"]), image=g["image"][()], x=g["x"][()],
                 y=g["y"][()] if "y" in g else None,
                 coefficients=loads(g.attrs.get("coefficients", "{}"), g.name))


def read_h5_volume(path: str | os.PathLike) -> Volume:
    """The ``/volume`` cube of a file written by :func:`write_h5`."""
    with _open(path) as f:
        if "volume" not in f:
            why = meta_text(f.attrs.get("volume_skipped", ""))
            raise CPIError(f"{path} has no /volume: {why or 'not written'}")
        try:
            d = f["volume"]
            return Volume(d[()], tuple(float(v) for v in d.attrs["origin"]),
                          tuple(float(v) for v in d.attrs["spacing"]), f["grid"]["z"][()],
                          unit_from_name(meta_text(d.attrs.get("unit"))),
                          loads(d.attrs["meta"], str(path)))
        except (KeyError, OSError, ValueError) as exc:
            raise CPIError(f"{path} is truncated or corrupt: {exc}") from exc
