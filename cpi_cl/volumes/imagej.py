"""ImageJ hyperstack TIFF of the common-grid cube (classic TIFF, float32, ZYX slices).

Fiji reads the calibration directly: ``XResolution``/``YResolution`` = pixels per unit (1/dx,
1/dy), and the ImageJ description carries ``unit``, ``spacing`` (= dz) and ``xorigin``,
``yorigin``, ``zorigin`` (in pixels: the physical coordinate of pixel index i is ``(i - xorigin)
* dx``, so index 0 is the centre of pixel [0, 0] at ``x0``). Each slice is labelled ``z=<value>
<unit>``. ``unit`` is ImageJ's spelling of the stack's unit (``micron`` for µm: Fiji shows
"microns"; ``mm``, ``nm``...), or the free text ``unknown`` for a stack of unknown unit (Fiji
shows "unknown" on every length, keeping the voxel proportions). The exact grid and provenance
are kept as JSON in the ImageJ ``Info`` property (shown by Image > Show Info). ImageJ shows row
0 (the smallest y) at the top. 2D-gamma stacks are refused. Classic TIFF: files must stay under
4 GB."""

from __future__ import annotations

import os
from pathlib import Path

from cpi_cl.errors import CPIError
from cpi_cl.model.units import symbol
from cpi_cl.system.atomic import atomic_path
from cpi_cl.volumes.checks import StackError
from cpi_cl.volumes.grid import Volume, require_image_planes, volume_from_stack
from cpi_cl.volumes.meta import FORMAT_MARKER, FORMAT_VERSION, dumps, loads, unit_names
from cpi_cl.volumes.ometiff import grid_record, volume_from_record
from cpi_cl.volumes.stack import Stack
from cpi_cl.volumes.tiffutil import check_complete, open_tiff, read_pages

FORMAT = f"{FORMAT_MARKER} imagej-tiff {FORMAT_VERSION}"
MAX_BYTES = (1 << 32) - (1 << 24)


def write_imagej_tiff(path: str | os.PathLike, stack: Stack | Volume, *,
                      overwrite: bool = False) -> Path:
    """Write the common-grid cube as an ImageJ hyperstack (atomically)."""
    vol = stack if isinstance(stack, Volume) else volume_from_stack(stack, "ImageJ TIFF")
    require_image_planes(vol.axes == "zyx", "ImageJ TIFF")
    if vol.data.nbytes > MAX_BYTES:
        raise StackError(f"the cube is {vol.data.nbytes / 2**30:.1f} GiB; ImageJ TIFF is limited "
                         "to 4 GB: write .ome.tif (BigTIFF) or .ome.zarr")
    import tifffile

    _, _, ij_unit = unit_names(vol.unit)
    (z0, y0, x0), (dz, dy, dx) = vol.origin, vol.spacing
    metadata = {
        "axes": "ZYX", "unit": ij_unit, "spacing": dz,
        "xorigin": -x0 / dx, "yorigin": -y0 / dy, "zorigin": -z0 / dz,
        "Labels": [f"z={v:.6g} {symbol(vol.unit)}" for v in vol.z],
        "Info": dumps(grid_record(vol, FORMAT)),
    }
    final = Path(path)
    with atomic_path(final, overwrite=overwrite) as tmp:
        tifffile.imwrite(tmp, vol.data, imagej=True, resolution=(1.0 / dx, 1.0 / dy),
                         photometric="minisblack", metadata=metadata)
    return final


def read_imagej_tiff(path: str | os.PathLike) -> Volume:
    """Read a cube written by :func:`write_imagej_tiff`; CPIError if not ours or damaged."""
    p = Path(path)
    with open_tiff(p) as tif:
        ij = tif.imagej_metadata
        if not ij:
            raise CPIError(f"{p} is a TIFF file but not an ImageJ hyperstack, or it is truncated")
        info = str(ij.get("Info", ""))
        if not info.startswith("{"):
            raise CPIError(f"{p} is an ImageJ TIFF but not a cpi-cl volume (no cpi-cl Info)")
        rec = loads(info, str(p))
        if not str(rec.get("format", "")).startswith(FORMAT_MARKER):
            raise CPIError(f"{p} is an ImageJ TIFF but not a cpi-cl volume")
        nz = len(rec.get("z", []))
        page = tif.pages.first
        shape = (nz, int(page.shape[0]), int(page.shape[1]))
        check_complete(tif, p, nz)
        data = read_pages(tif, p, shape)
    return volume_from_record(rec, data, str(p))
