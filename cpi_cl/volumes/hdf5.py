"""HDF5 stacks: the native planes (exact grids) and, when the z steps allow, the common cube.

Layout (all lengths in the root attribute ``unit``):

* root attributes: ``cpi_format`` (``"cpi-cl stack hdf5 1"``), ``unit``, ``meta`` (JSON of the
  provenance) and each provenance item as its own attribute (``software``, ``engine``,
  ``dataset_sha256``, ...);
* ``/planes/z0000``, ``/planes/z0001``, ... (ascending z): groups with datasets ``image``
  (float32 ``[y, x]`` or ``[x]``), ``x`` and ``y`` (float64 pixel centres) and attributes ``z``
  (NaN if unknown), ``alpha``, ``beta``, ``x0``, ``dx``, ``y0``, ``dy``, ``coefficients`` (JSON);
* ``/volume``: float32 ``[z, y, x]`` (``[z, x]`` in 2D) on the common grid, attributes ``axes``
  (``"zyx"``), ``origin``, ``spacing`` (ZYX), ``unit``, with dimension scales ``/grid/z``,
  ``/grid/y``, ``/grid/x`` attached. Absent (root attribute ``volume_skipped`` says why) when
  the planes have no z or unequal z steps.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from cpi_cl.atomic import atomic_path
from cpi_cl.errors import CPIError
from cpi_cl.stack import Plane, Stack
from cpi_cl.volumes.checks import StackError, check_stack, z_sorted
from cpi_cl.volumes.grid import Volume, volume_from_stack
from cpi_cl.volumes.meta import FORMAT_MARKER, FORMAT_VERSION, dumps, loads, meta_text, stack_unit

FORMAT = f"{FORMAT_MARKER} hdf5 {FORMAT_VERSION}"
#: root attributes of the layout itself; provenance items of these names live in ``meta`` only
RESERVED = ("cpi_format", "unit", "meta", "volume_skipped")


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
        f.attrs["cpi_format"] = FORMAT
        f.attrs["unit"] = stack_unit(st.meta)
        f.attrs["meta"] = dumps(st.meta)
        for k, v in st.meta.items():
            if str(k) not in RESERVED:
                f.attrs[str(k)] = meta_text(v)
        planes = f.create_group("planes")
        for k, p in enumerate(st.planes):
            _write_plane(planes.create_group(f"z{k:04d}"), p, opts)
        if vol is not None:
            _write_volume(f, vol, opts)
        else:
            f.attrs["volume_skipped"] = skipped
    return final


def _write_plane(g, p: Plane, opts: dict) -> None:
    img = np.asarray(p.image, dtype=np.float32)
    g.create_dataset("image", data=img, **(opts if img.size > 1 else {}))
    g.create_dataset("x", data=np.asarray(p.x, dtype=np.float64))
    g.attrs.update({"z": np.nan if p.z is None else float(p.z), "alpha": float(p.alpha),
                    "beta": float(p.beta), "x0": float(p.x[0]), "dx": p.dx,
                    "coefficients": dumps(p.coefficients)})
    if p.y is not None:
        g.create_dataset("y", data=np.asarray(p.y, dtype=np.float64))
        g.attrs.update({"y0": float(p.y[0]), "dy": p.dy})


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
                          str(d.attrs["unit"]), loads(d.attrs["meta"], str(path)))
        except (KeyError, OSError, ValueError) as exc:
            raise CPIError(f"{path} is truncated or corrupt: {exc}") from exc
