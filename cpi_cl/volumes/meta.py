"""Metadata shared by the writers: length units, JSON-safe provenance, the format marker."""

from __future__ import annotations

import json
import math
from typing import Any

from cpi_cl.errors import CPIError
from cpi_cl.units import imagej_unit, ngff_unit, ome_unit, parse_unit

#: Marker written by every cpi-cl volume file; readers refuse files without it.
FORMAT_MARKER = "cpi-cl stack"
FORMAT_VERSION = 1


def stack_unit(meta: dict) -> str:
    """The length unit of a stack's coordinates, canonical (:mod:`cpi_cl.units`):
    ``meta['unit']``, or ``unknown`` when the stack does not say (nothing is assumed mm)."""
    return parse_unit(meta.get("unit"), "stack length unit")


def unit_names(unit: str) -> tuple[str | None, str | None, str]:
    """``(ome, ngff, imagej)`` spellings of a length unit (:mod:`cpi_cl.units`); the OME and
    NGFF ones are None for an unknown unit. CPIError for a spelling that is no unit."""
    return ome_unit(unit), ngff_unit(unit), imagej_unit(unit)


def unit_from_name(name: str) -> str:
    """Our canonical unit from an OME, NGFF or ImageJ spelling (``unknown`` stays unknown)."""
    return parse_unit(name, "length unit in file")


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
