"""Length units: the one vocabulary of the project, and its spelling in each file format.

Every length of a dataset (pitches, offsets) and of what is refocused from it (x, y, z, dx...) is
in the dataset's unit. A unit is kept as its canonical id, ASCII: ``m``, ``cm``, ``mm``, ``um``,
``nm``; or :data:`UNKNOWN` when the data do not say (files written before units were carried,
datasets made without ``--unit``). Nothing assumes a unit: an unknown unit stays unknown, and
the writers then make no physical claim (see :func:`ome_unit`, :func:`ngff_unit`,
:func:`nexus_unit`).

Spellings accepted by :func:`parse_unit` (case-sensitive where SI needs it, ``M`` is not ``m``):
the ids, the symbols ``µm`` (micro sign U+00B5 or Greek mu U+03BC), the names ``micron``,
``micrometer``/``micrometre``, ``millimeter``/``millimetre``..., and ``unknown`` / empty.
"""

from __future__ import annotations

from typing import NamedTuple

from cpi_cl.errors import CPIError

#: The label of a length unit that the data do not give.
UNKNOWN = "unknown"


class UnitNames(NamedTuple):
    """One unit in each vocabulary."""

    symbol: str  #: for people (``µm``)
    ome: str  #: OME-XML ``UnitsLength`` enumeration symbol (``µm``, micro sign U+00B5)
    ngff: str  #: OME-NGFF axis unit, UDUNITS-2 name (``micrometer``)
    nexus: str  #: NeXus ``units`` attribute, UDUNITS-2 symbol (``um``)
    imagej: str  #: ImageJ calibration unit (``micron``: Fiji shows "microns")


UNITS: dict[str, UnitNames] = {
    "m": UnitNames("m", "m", "meter", "m", "m"),
    "cm": UnitNames("cm", "cm", "centimeter", "cm", "cm"),
    "mm": UnitNames("mm", "mm", "millimeter", "mm", "mm"),
    "um": UnitNames("µm", "µm", "micrometer", "um", "micron"),
    "nm": UnitNames("nm", "nm", "nanometer", "nm", "nm"),
}

_WORDS = {"meter": "m", "centimeter": "cm", "millimeter": "mm", "micrometer": "um",
          "micron": "um", "nanometer": "nm"}
ALIASES: dict[str, str] = {
    "µm": "um", "μm": "um",  # micro sign, Greek mu
    **_WORDS, **{w[:-2] + "re": u for w, u in _WORDS.items() if w.endswith("er")},
    **{w + "s": u for w, u in _WORDS.items()},
    **{w[:-2] + "res": u for w, u in _WORDS.items() if w.endswith("er")},
}
#: every spelling :func:`parse_unit` takes for a known unit
SPELLINGS = tuple(sorted({*UNITS, *ALIASES, *(n.ome for n in UNITS.values()),
                          *(n.imagej for n in UNITS.values())}))


def parse_unit(text: object, what: str = "length unit") -> str:
    """The canonical id of ``text`` (see the module docstring); :data:`UNKNOWN` for None, an
    empty string or ``unknown``. CPIError for anything else (no guess)."""
    if text is None:
        return UNKNOWN
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    s = str(text).strip()
    if s in ("", UNKNOWN):
        return UNKNOWN
    if s in UNITS:
        return s
    low = s.lower()
    if s in ALIASES or (low in ALIASES and low not in ("m", "mm")):
        return ALIASES.get(s) or ALIASES[low]
    for u, names in UNITS.items():
        if s in (names.ome, names.imagej):
            return u
    raise CPIError(f"unknown {what} {s!r}; use one of {', '.join(UNITS)} (or µm, micron, "
                   "micrometer, ...), or leave it unknown")


def is_known(unit: str) -> bool:
    """Whether ``unit`` (a canonical id) is a physical unit, not :data:`UNKNOWN`."""
    return unit != UNKNOWN


def names(unit: str) -> UnitNames | None:
    """The spellings of canonical ``unit``; None when unknown."""
    u = parse_unit(unit)
    return UNITS[u] if is_known(u) else None


def symbol(unit: str) -> str:
    """``unit`` for people: ``µm``, ``mm``...; ``unknown unit`` when unknown."""
    n = names(unit)
    return n.symbol if n else "unknown unit"


def ome_unit(unit: str) -> str | None:
    """OME ``UnitsLength`` symbol, or None when unknown: OME's default length unit is µm, so an
    unknown unit must leave ``PhysicalSize*`` out rather than write numbers without a unit."""
    n = names(unit)
    return n.ome if n else None


def ngff_unit(unit: str) -> str | None:
    """OME-NGFF axis unit, or None when unknown (the optional ``unit`` key is then left out)."""
    n = names(unit)
    return n.ngff if n else None


def nexus_unit(unit: str) -> str | None:
    """NeXus/UDUNITS ``units`` symbol, or None when unknown (no ``units`` attribute then)."""
    n = names(unit)
    return n.nexus if n else None


def imagej_unit(unit: str) -> str:
    """ImageJ calibration unit; the free-text ``unknown`` when unknown (Fiji shows it as is)."""
    n = names(unit)
    return n.imagej if n else UNKNOWN


def argparse_unit(text: str) -> str:
    """``type=`` of a ``--unit`` option: the canonical id, or argparse's error."""
    import argparse

    try:
        u = parse_unit(text)
    except CPIError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc
    return u
