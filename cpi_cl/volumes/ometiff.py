"""OME-TIFF of the common-grid cube: BigTIFF, float32, one page per z slice (ZYX).

OME-XML (read by Fiji/Bio-Formats, napari, QuPath, tifffile): ``DimensionOrder="XYCZT"``,
``SizeC=SizeT=1``, ``PhysicalSizeX/Y/Z`` = voxel steps with ``PhysicalSize*Unit`` (the OME
``UnitsLength`` symbol of the stack's unit: ``µm``, ``mm``...); per plane ``PositionX/Y`` =
centre of pixel [0, 0] and ``PositionZ`` = the plane's z. A stack of unknown unit has no
``PhysicalSize*`` nor ``Position*`` at all (OME's default unit is µm, so numbers without a unit
would claim µm): Fiji and napari then show it uncalibrated, in pixels. The Image ``Description``
holds the exact grid and provenance as JSON (``format``, ``origin``, ``spacing``, ``z``,
``unit``, ``meta``) and a ``MapAnnotation`` (namespace ``cpi-cl``) lists the provenance as
key/value strings. A 2D-gamma stack has no y axis and is refused (write ``.ome.zarr``, ``.exr``,
``.h5`` or ``.npz``)."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.system.atomic import atomic_path
from cpi_cl.volumes.grid import Volume, require_image_planes, volume_from_stack
from cpi_cl.volumes.meta import (
    FORMAT_MARKER,
    FORMAT_VERSION,
    dumps,
    loads,
    meta_text,
    unit_from_name,
    unit_names,
)
from cpi_cl.volumes.stack import Stack
from cpi_cl.volumes.tiffutil import check_complete, open_tiff, read_pages

FORMAT = f"{FORMAT_MARKER} ome-tiff {FORMAT_VERSION}"
NAMESPACE = "cpi-cl"


def grid_record(vol: Volume, fmt: str) -> dict:
    """The exact grid and provenance of ``vol`` as a JSON-able dict (TIFF descriptions)."""
    return {"format": fmt, "axes": vol.axes, "origin": list(vol.origin),
            "spacing": list(vol.spacing), "z": [float(v) for v in vol.z], "unit": vol.unit,
            "meta": vol.meta}


def volume_from_record(rec: dict, data: np.ndarray, what: str) -> Volume:
    """Inverse of :func:`grid_record`."""
    try:
        return Volume(data, tuple(float(v) for v in rec["origin"]),
                      tuple(float(v) for v in rec["spacing"]),
                      np.asarray(rec["z"], dtype=np.float64),
                      unit_from_name(rec.get("unit")),
                      dict(rec.get("meta", {})))
    except (KeyError, TypeError, ValueError, CPIError) as exc:
        raise CPIError(f"{what}: incomplete cpi-cl grid metadata ({exc})") from exc


def write_ome_tiff(path: str | os.PathLike, stack: Stack | Volume, *, overwrite: bool = False,
                   compression: str | None = None) -> Path:
    """Write the common-grid cube as OME-TIFF (atomically). ``compression``: a tifffile
    compression name (``zlib``, ``zstd``...) or None (default, fastest and most portable)."""
    vol = stack if isinstance(stack, Volume) else volume_from_stack(stack, "OME-TIFF")
    require_image_planes(vol.axes == "zyx", "OME-TIFF")
    import tifffile

    ome, _, _ = unit_names(vol.unit)
    (_, y0, x0), (dz, dy, dx) = vol.origin, vol.spacing
    n = vol.data.shape[0]
    metadata = {
        "axes": "ZYX",
        "Name": "cpi-cl stack",
        "Description": dumps(grid_record(vol, FORMAT)),
        "MapAnnotation": {"Namespace": NAMESPACE,
                          "Value": {**{str(k): meta_text(v) for k, v in vol.meta.items()
                                       if not isinstance(v, (list, dict))},
                                    "unit": vol.unit}},
    }
    if ome is not None:
        metadata.update({
            "PhysicalSizeX": dx, "PhysicalSizeXUnit": ome,
            "PhysicalSizeY": dy, "PhysicalSizeYUnit": ome,
            "PhysicalSizeZ": dz, "PhysicalSizeZUnit": ome,
            "Plane": {
                "PositionX": [x0] * n, "PositionXUnit": [ome] * n,
                "PositionY": [y0] * n, "PositionYUnit": [ome] * n,
                "PositionZ": [float(v) for v in vol.z], "PositionZUnit": [ome] * n,
            },
        })
    final = Path(path)
    with atomic_path(final, overwrite=overwrite) as tmp:
        tifffile.imwrite(tmp, vol.data, bigtiff=True, ome=True, photometric="minisblack",
                         compression=compression, metadata=metadata)
    return final


def _ns(tag: str, root: ET.Element) -> str:
    ns = root.tag.split("}")[0] + "}" if root.tag.startswith("{") else ""
    return ns + tag


def read_ome_xml(path: str | os.PathLike) -> tuple[ET.Element, dict]:
    """The OME ``Pixels`` element and our grid record, checked to be a cpi-cl OME-TIFF."""
    with open_tiff(path) as tif:
        return _parse(tif, Path(path))


def _parse(tif, p: Path) -> tuple[ET.Element, dict]:
    xml = tif.ome_metadata
    if not xml:
        raise CPIError(f"{p} is a TIFF file but not an OME-TIFF (no OME-XML), or it is truncated")
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise CPIError(f"{p}: unreadable OME-XML ({exc})") from exc
    image = root.find(_ns("Image", root))
    pixels = None if image is None else image.find(_ns("Pixels", root))
    desc = None if image is None else image.find(_ns("Description", root))
    if pixels is None or desc is None or not (desc.text or "").startswith("{"):
        raise CPIError(f"{p} is an OME-TIFF but not a cpi-cl volume (no cpi-cl description)")
    rec = loads(desc.text, str(p))
    if not str(rec.get("format", "")).startswith(FORMAT_MARKER):
        raise CPIError(f"{p} is an OME-TIFF but not a cpi-cl volume")
    return pixels, rec


def read_ome_tiff(path: str | os.PathLike) -> Volume:
    """Read a cube written by :func:`write_ome_tiff`; CPIError if not ours or damaged."""
    p = Path(path)
    with open_tiff(p) as tif:
        pixels, rec = _parse(tif, p)
        shape = tuple(int(pixels.get(k, 0)) for k in ("SizeZ", "SizeY", "SizeX"))
        if pixels.get("Type") != "float" or int(pixels.get("SizeC", 1)) != 1:
            raise CPIError(f"{p}: expected one float32 channel, got Type={pixels.get('Type')}")
        check_complete(tif, p, shape[0])
        data = read_pages(tif, p, shape)
    return volume_from_record(rec, data, str(p))
