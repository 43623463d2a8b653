"""OpenEXR multi-part stacks: one part per plane, each on its own grid.

Layout: parts ``z0000``, ``z0001``, ... in ascending z (in the given order when some plane has no
z), each a scanline image with one FLOAT channel ``Y`` holding ``image[y, x]``: EXR row 0 (the
top of the data window) is the smallest y, column 0 the smallest x. Each part's data window is
its own size, ``(0, 0)-(nx-1, ny-1)``; the shared display window is the union of them. A 2D
(1D-detector) plane is a part of height 1 with ``cpi.dims = "x"`` and no ``cpi.dy``/``cpi.y0``.

Per-part attributes (doubles unless noted; lengths in ``cpi.unit``): ``cpi.z`` (NaN when the
plane has no z), ``cpi.dx``, ``cpi.dy`` (object-space pitch), ``cpi.x0``, ``cpi.y0``
(coordinates of the centre of pixel [0, 0]), ``cpi.alpha``, ``cpi.beta`` (x-axis coefficients),
``cpi.unit`` (string: the canonical unit of :mod:`cpi_cl.model.units`, ``mm``, ``um``..., or
``unknown``), ``cpi.dims`` (string ``"yx"`` or ``"x"``), ``cpi.coefficients`` (JSON
string, B of each axis). First part only: ``cpi.format`` (string), ``cpi.software``,
``cpi.dataset_sha256``, ``cpi.engine``, ``cpi.device`` (strings), ``cpi.correction`` (int 0/1),
``cpi.meta`` (JSON string of the whole provenance dict), ``cpi.planes`` (int).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.system.atomic import atomic_path
from cpi_cl.volumes.checks import check_stack, z_sorted
from cpi_cl.volumes.meta import FORMAT_MARKER, FORMAT_VERSION, dumps, loads, meta_text, stack_unit
from cpi_cl.volumes.stack import Plane, Stack

#: Compression names accepted by :func:`write_exr`; ``pxr24`` is lossy (24-bit floats).
COMPRESSIONS = ("zip", "zips", "piz", "rle", "none", "pxr24")
LOSSY = ("pxr24",)
FORMAT = f"{FORMAT_MARKER} exr {FORMAT_VERSION}"


def _exr():
    import OpenEXR

    return OpenEXR


def _compression(name: str):
    ex = _exr()
    table = {"zip": ex.ZIP_COMPRESSION, "zips": ex.ZIPS_COMPRESSION, "piz": ex.PIZ_COMPRESSION,
             "rle": ex.RLE_COMPRESSION, "none": ex.NO_COMPRESSION, "pxr24": ex.PXR24_COMPRESSION}
    key = str(name).lower()
    if key not in table:
        raise CPIError(f"unknown EXR compression {name!r}; use one of {', '.join(COMPRESSIONS)}")
    return table[key]


def _double(v: float | None) -> np.ndarray:
    """A 1-element float64 array: the bindings store it as an EXR ``double`` attribute."""
    return np.array([float("nan") if v is None else float(v)], dtype=np.float64)


def _grid(c: np.ndarray) -> tuple[float, float]:
    """``(first centre, step)`` of an ascending coordinate array (step NaN for one pixel)."""
    return float(c[0]), float(c[1] - c[0]) if c.size > 1 else float("nan")


def _ascending(p: Plane) -> Plane:
    """``p`` with x (and y) ascending, so that row 0 / column 0 are the smallest y / x."""
    img, x, y = np.asarray(p.image), p.x, p.y
    if x.size > 1 and x[1] < x[0]:
        x, img = x[::-1], np.flip(img, axis=-1)
    if y is not None and y.size > 1 and y[1] < y[0]:
        y, img = y[::-1], np.flip(img, axis=0)
    return Plane(p.z, p.alpha, p.beta, img, x, y, p.coefficients)


def write_exr(path: str | os.PathLike, stack: Stack, *, overwrite: bool = False,
              compression: str = "zip") -> Path:
    """Write ``stack`` as a multi-part EXR (atomically). ``compression``: one of
    :data:`COMPRESSIONS` (``zip`` default; ``pxr24`` is lossy and used only when asked)."""
    check_stack(stack)
    ex = _exr()
    comp = _compression(compression)
    st = z_sorted(stack)
    planes = [_ascending(p) for p in st.planes]
    images = [np.ascontiguousarray(np.atleast_2d(p.image), dtype=np.float32) for p in planes]
    width = max(im.shape[1] for im in images)
    height = max(im.shape[0] for im in images)
    display = (np.array([0, 0], dtype=np.int32), np.array([width - 1, height - 1], np.int32))
    unit = stack_unit(st.meta)
    parts = []
    for k, (p, im) in enumerate(zip(planes, images, strict=True)):
        x0, dx = _grid(p.x)
        header = {
            "type": ex.scanlineimage,
            "compression": comp,
            "displayWindow": display,
            "cpi.z": _double(p.z),
            "cpi.x0": _double(x0),
            "cpi.dx": _double(dx),
            "cpi.alpha": _double(p.alpha),
            "cpi.beta": _double(p.beta),
            "cpi.unit": unit,
            "cpi.dims": "x" if p.y is None else "yx",
            "cpi.coefficients": dumps(p.coefficients),
        }
        if p.y is not None:
            y0, dy = _grid(p.y)
            header["cpi.y0"] = _double(y0)
            header["cpi.dy"] = _double(dy)
        if k == 0:
            header.update(_file_attributes(st.meta, len(planes)))
        parts.append(ex.Part(header, {"Y": im}, f"z{k:04d}"))
    final = Path(path)
    with atomic_path(final, overwrite=overwrite) as tmp:
        try:
            ex.File(parts).write(str(tmp))
        except (RuntimeError, ValueError) as exc:
            raise CPIError(f"cannot write {final}: {exc}") from exc
    return final


def _file_attributes(meta: dict, n: int) -> dict:
    return {
        "cpi.format": FORMAT,
        "cpi.planes": int(n),
        "cpi.software": meta_text(meta.get("software")),
        "cpi.dataset_sha256": meta_text(meta.get("dataset_sha256")),
        "cpi.engine": meta_text(meta.get("engine")),
        "cpi.device": meta_text(meta.get("device")),
        "cpi.correction": int(bool(meta.get("correction", False))),
        "cpi.meta": dumps(meta),
        "comments": "cpi-cl refocused stack: one part per z plane, channel Y, row 0 = smallest y",
    }


def _scalar(header: dict, key: str, what: str) -> float:
    if key not in header:
        raise CPIError(f"{what}: attribute {key} is missing")
    v = header[key]
    return float(np.asarray(v, dtype=np.float64).reshape(-1)[0])


def _axis(first: float, step: float, n: int) -> np.ndarray:
    """Pixel-centre coordinates ``first + k * step`` (just ``[first]`` for one pixel)."""
    return first + np.arange(n) * step if n > 1 else np.array([first])


def read_exr_headers(path: str | os.PathLike) -> list[dict]:
    """The headers of every part (no pixels), checked to be a cpi-cl stack."""
    p = _check_file(path)
    ex = _exr()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            f = ex.File(str(p), header_only=True)
    except (RuntimeError, ValueError, OSError) as exc:
        raise CPIError(f"{p} is not a readable OpenEXR file: {exc}") from exc
    headers = [dict(part.header) for part in f.parts]
    _check_ours(p, headers)
    return headers


def _check_file(path: str | os.PathLike) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {p}")
    if not _exr().isOpenExrFile(str(p)):
        raise CPIError(f"{p} is not an OpenEXR file")
    return p


def _check_ours(p: Path, headers: list[dict]) -> None:
    if not headers or not str(headers[0].get("cpi.format", "")).startswith(FORMAT_MARKER):
        raise CPIError(f"{p} is an OpenEXR file but not a cpi-cl stack (no cpi.format attribute)")
    declared = int(headers[0].get("cpi.planes", len(headers)))
    if declared != len(headers):
        raise CPIError(f"{p}: header declares {declared} planes but the file has {len(headers)}")


def read_exr(path: str | os.PathLike) -> Stack:
    """Read a stack written by :func:`write_exr`; CPIError if it is not ours or is damaged."""
    headers = read_exr_headers(path)
    p = Path(path)
    ex = _exr()
    log = io.StringIO()
    try:
        with contextlib.redirect_stdout(log):
            f = ex.File(str(p), separate_channels=True)
    except (RuntimeError, ValueError, OSError) as exc:
        raise CPIError(f"{p} is truncated or corrupt: {exc}") from exc
    parts = f.parts
    if len(parts) != len(headers):
        raise CPIError(
            f"{p} is truncated or corrupt: pixels of {len(headers) - len(parts)} of "
            f"{len(headers)} parts cannot be read ({log.getvalue().strip()[:200]})"
        )
    planes = [_plane(p, part.name(), dict(part.header), part.channels) for part in parts]
    meta = loads(headers[0]["cpi.meta"], f"{p}") if "cpi.meta" in headers[0] else {}
    meta.setdefault("unit", _text(headers[0].get("cpi.unit")))
    return Stack(planes, meta)


def _text(v) -> str | None:
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else None if v is None else str(v)


def _plane(path: Path, name: str, header: dict, channels: dict) -> Plane:
    what = f"{path} part {name}"
    if "Y" not in channels:
        raise CPIError(f"{what}: no channel Y (channels: {', '.join(channels)})")
    img = np.asarray(channels["Y"].pixels)
    if img.dtype != np.float32 or img.ndim != 2:
        raise CPIError(f"{what}: channel Y must be FLOAT 2D, got {img.dtype} {img.shape}")
    z = _scalar(header, "cpi.z", what)
    x = _axis(_scalar(header, "cpi.x0", what), _scalar(header, "cpi.dx", what), img.shape[1])
    y = None
    if header.get("cpi.dims", "yx") == "x":
        if img.shape[0] != 1:
            raise CPIError(f"{what}: a 2D-gamma plane must have height 1, got {img.shape[0]}")
        img = img[0]
    else:
        y = _axis(_scalar(header, "cpi.y0", what), _scalar(header, "cpi.dy", what), img.shape[0])
    coeffs = loads(header["cpi.coefficients"], what) if "cpi.coefficients" in header else {}
    return Plane(z=None if math.isnan(z) else z, alpha=_scalar(header, "cpi.alpha", what),
                 beta=_scalar(header, "cpi.beta", what), image=img, x=x, y=y,
                 coefficients=coeffs)
