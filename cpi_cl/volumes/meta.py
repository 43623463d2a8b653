"""Metadata shared by the writers: length units, JSON-safe provenance, the format marker."""

from __future__ import annotations

import json
import math
from typing import Any

from cpi_cl.errors import CPIError

#: Marker written by every cpi-cl volume file; readers refuse files without it.
FORMAT_MARKER = "cpi-cl stack"
FORMAT_VERSION = 1
DEFAULT_UNIT = "mm"

# our unit -> (OME-XML UnitsLength symbol, NGFF/UDUNITS-2 name, ImageJ unit)
_UNITS = {
    "m": ("m", "meter", "m"),
    "cm": ("cm", "centimeter", "cm"),
    "mm": ("mm", "millimeter", "mm"),
    "um": ("µm", "micrometer", "micron"),
    "nm": ("nm", "nanometer", "nm"),
}
_ALIASES = {"µm": "um", "μm": "um", "micron": "um", "micrometer": "um", "millimeter": "mm",
            "nanometer": "nm", "meter": "m", "centimeter": "cm"}


def stack_unit(meta: dict) -> str:
    """The length unit of a stack's coordinates: ``meta['unit']`` or ``mm`` (the paper's)."""
    u = str(meta.get("unit") or DEFAULT_UNIT)
    return _ALIASES.get(u, u)


def unit_names(unit: str) -> tuple[str, str, str]:
    """``(ome, ngff, imagej)`` spellings of a length unit; CPIError if unknown."""
    u = _ALIASES.get(unit, unit)
    if u not in _UNITS:
        raise CPIError(f"unknown length unit {unit!r}; use one of {', '.join(_UNITS)}")
    return _UNITS[u]


def unit_from_name(name: str) -> str:
    """Our unit from an OME, NGFF or ImageJ spelling."""
    u = _ALIASES.get(name, name)
    if u not in _UNITS:
        raise CPIError(f"unknown length unit {name!r} in file")
    return u


def jsonable(value: Any) -> Any:
    """``value`` as JSON types: numpy scalars/arrays to Python, non-finite floats to strings."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def dumps(value: Any) -> str:
    """Compact JSON of :func:`jsonable` ``value`` (floats round-trip exactly)."""
    return json.dumps(jsonable(value), separators=(",", ":"), sort_keys=True, allow_nan=False)


def loads(text: str, what: str) -> Any:
    """Parse JSON written by :func:`dumps`; CPIError naming ``what`` if it is not JSON."""
    try:
        return json.loads(text)
    except (TypeError, ValueError) as exc:
        raise CPIError(f"{what}: unreadable cpi-cl metadata ({exc})") from exc


def meta_text(value: Any) -> str:
    """A metadata value as a short string for formats that only store strings."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)
