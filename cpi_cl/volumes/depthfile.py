"""The depth map TIFF that previews and the service write (``depth.tif``), read back.

The file (see :func:`cpi_cl.volumes.previews.write_depth_tiff`) is a float32 ImageJ TIFF
``[y, x]``: value = z of best focus in the stack's unit, NaN where not measured; calibration
``XResolution``/``YResolution`` = pixels per unit, ImageJ ``unit``, ``xorigin``/``yorigin`` in
pixels (pixel index i is at ``(i - xorigin) * dx``), and an ImageJ ``Info`` that starts with
``depth map``. :func:`read_depth_tiff` gives it back with its grid; :func:`describe_depth` and
:func:`render_depth_image` serve ``cpi-cl info`` and ``cpi-cl preview``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.volumes.meta import unit_from_name
from cpi_cl.volumes.tiffutil import check_complete, open_tiff, read_pages

#: how the ImageJ ``Info`` of a depth map starts
INFO_PREFIX = "depth map"


@dataclass
class DepthImage:
    """``depth[y, x]`` (z in ``unit``, NaN = not measured) on the grid ``x0 + i * dx``,
    ``y0 + j * dy`` (centres of pixels, in ``unit``)."""

    depth: np.ndarray
    x0: float
    dx: float
    y0: float
    dy: float
    unit: str


def _ij_info(tif) -> str:
    ij = tif.imagej_metadata or {}
    return str(ij.get("Info", ""))


def is_depth_tiff(path: str | os.PathLike) -> bool:
    """True for a readable TIFF whose ImageJ ``Info`` marks it as a cpi-cl depth map."""
    try:
        with open_tiff(path) as tif:
            return _ij_info(tif).startswith(INFO_PREFIX)
    except (CPIError, FileNotFoundError):
        return False


def _pitch(page, tag: str, path: Path) -> float:
    res = page.tags.get(tag)
    try:
        num, den = res.value
        pitch = float(den) / float(num)
    except (AttributeError, TypeError, ValueError, ZeroDivisionError) as exc:
        raise CPIError(f"{path}: depth map without a usable {tag}") from exc
    if not (np.isfinite(pitch) and pitch > 0):
        raise CPIError(f"{path}: depth map with {tag} {res.value}")
    return pitch


def read_depth_tiff(path: str | os.PathLike) -> DepthImage:
    """Read a ``depth.tif``; CPIError if it is not a cpi-cl depth map or is damaged."""
    p = Path(path)
    with open_tiff(p) as tif:
        if not _ij_info(tif).startswith(INFO_PREFIX):
            raise CPIError(f"{p} is a TIFF file but not a cpi-cl depth map")
        ij = tif.imagej_metadata
        page = tif.pages.first
        if len(page.shape) != 2:
            raise CPIError(f"{p}: a depth map is one [y, x] image, found shape {page.shape}")
        check_complete(tif, p, 1)
        depth = read_pages(tif, p, tuple(page.shape))
        dx, dy = _pitch(page, "XResolution", p), _pitch(page, "YResolution", p)
    raw_unit = str(ij.get("unit", ""))
    try:
        unit = unit_from_name(raw_unit)
    except CPIError:
        unit = raw_unit  # a spelling we do not map: shown as written
    x0 = -float(ij.get("xorigin", 0.0)) * dx
    y0 = -float(ij.get("yorigin", 0.0)) * dy
    return DepthImage(depth, x0, dx, y0, dy, unit)


def describe_depth(d: DepthImage) -> dict:
    """JSON-able description: shape, grid, z range of the measured pixels, measured fraction."""
    ok = np.isfinite(d.depth)
    known = d.depth[ok]
    return {"kind": "depth", "shape": list(d.depth.shape), "unit": d.unit,
            "origin": [d.y0, d.x0], "spacing": [d.dy, d.dx],
            "z_min": float(known.min()) if known.size else None,
            "z_max": float(known.max()) if known.size else None,
            "measured_fraction": float(ok.mean()) if ok.size else 0.0}


def depth_summary_lines(info: dict) -> list[str]:
    """Text lines (after the header line) of a :func:`describe_depth` dict."""
    unit = info["unit"]
    (y0, x0), (dy, dx) = info["origin"], info["spacing"]
    z = ("none measured" if info["z_min"] is None
         else f"{info['z_min']:.6g} ... {info['z_max']:.6g} {unit}")
    return [f"  depth map [y, x] {tuple(info['shape'])}; dy = {dy:.6g}, dx = {dx:.6g} {unit}",
            f"  centre of pixel [0, 0]: y0 = {y0:.6g}, x0 = {x0:.6g} {unit}",
            f"  z of best focus {z}; measured in {100 * info['measured_fraction']:.3g} % of "
            "the pixels (NaN elsewhere)"]


def render_depth_image(d: DepthImage):
    """The depth map in colour (the measured z range; grey = no depth), a scale bar and a
    colour bar in ``d.unit``: the same rendering as the stack preview's ``depth.png``."""
    from cpi_cl.volumes import render

    known = d.depth[np.isfinite(d.depth)]
    lo, hi = (float(known.min()), float(known.max())) if known.size else (0.0, 1.0)
    zoom = render.upscale_factor(d.depth.shape)
    pil = render.to_pil(render.colormap(d.depth, lo, hi), zoom)
    render.label_text(pil, "depth (z of best focus)", (6, 4))
    render.draw_scale_bar(pil, d.dx, d.unit, zoom)
    return render.side_by_side(pil, render.colorbar(pil.height, lo, hi, d.unit))
