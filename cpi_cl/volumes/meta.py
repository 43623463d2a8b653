"""Metadata shared by the writers: length units, JSON-safe provenance, the format marker."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.model.units import imagej_unit, ngff_unit, ome_unit, parse_unit

#: Marker written by every cpi-cl volume file; readers refuse files without it.
FORMAT_MARKER = "cpi-cl stack"
FORMAT_VERSION = 1


def stack_unit(meta: dict) -> str:
    """The length unit of a stack's coordinates, canonical (:mod:`cpi_cl.model.units`):
    ``meta['unit']``, or ``unknown`` when the stack does not say (nothing is assumed mm)."""
    return parse_unit(meta.get("unit"), "stack length unit")


def unit_names(unit: str) -> tuple[str | None, str | None, str]:
    """``(ome, ngff, imagej)`` spellings of a length unit (:mod:`cpi_cl.model.units`); the OME and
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


#: the correlation-dataset attributes that ``cpi-cl info`` reports (file root attrs / npz keys)
CORRELATION_KEYS = ("quantity", "kappa", "differential", "n_frames", "definition")
#: the scalar bucket diagnostics of a differential Gamma
BUCKET_SCALARS = ("mean_bucket_a", "mean_bucket_b", "cov_buckets")


def _plain(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if hasattr(v, "item") and getattr(v, "ndim", 1) == 0:
        return v.item()
    return v


def correlation_provenance(path: str | os.PathLike) -> dict:
    """What ``cpi-cl correlate`` recorded about a dataset file (``.h5``/``.hdf5``/``.cpi`` or
    ``.npz``, layout of :mod:`cpi_cl.correlation.h5file`): ``quantity``, ``kappa``,
    ``differential``, ``n_frames``, ``definition`` and, for a differential Gamma, ``buckets``
    (``mean_bucket_a``, ``mean_bucket_b``, ``cov_buckets``: per-frame sums S_A, S_B in counts).
    ``{}`` for a dataset without that record (``cpi-cl simulate``'s, a hand-made npz, a
    Zarr Gamma)."""
    p = Path(path)
    out: dict = {}
    suffix = p.suffix.lower()
    if suffix not in (".npz", ".h5", ".hdf5", ".cpi") or not p.is_file():
        return {}  # a Zarr Gamma (rechunk's) carries no correlate record
    if suffix == ".npz":
        with np.load(p, allow_pickle=False) as z:
            if "metadata" not in z.files:
                return {}
            meta = loads(str(z["metadata"]), str(p))
            if not isinstance(meta, dict):
                return {}
            for key in CORRELATION_KEYS:
                if key in z.files and z[key].ndim == 0:
                    out[key] = _plain(z[key])
                elif key in meta:
                    out[key] = meta[key]
            buckets = meta.get("buckets")
    else:
        import h5py

        with h5py.File(p, "r") as f:
            if "cpi_cl_format_version" not in f.attrs:
                return {}
            out = {k: _plain(f.attrs[k]) for k in CORRELATION_KEYS if k in f.attrs}
            d = f.get("diagnostics")
            buckets = ({k: _plain(d.attrs[k]) for k in BUCKET_SCALARS if k in d.attrs}
                       if d is not None else None)
    if "differential" in out:
        out["differential"] = bool(out["differential"])
    for key in ("kappa", "n_frames"):
        if key in out:
            out[key] = int(out[key])
    if out.get("differential") and buckets:
        out["buckets"] = {k: float(buckets[k]) for k in BUCKET_SCALARS if k in buckets}
    return out


def correlation_line(prov: dict) -> str | None:
    """One text line of :func:`correlation_provenance` for ``cpi-cl info`` (None if empty)."""
    if not prov:
        return None
    parts = [str(prov.get("quantity", "gamma"))]
    if "kappa" in prov:
        parts.append(f"kappa {prov['kappa']}")
    if "n_frames" in prov:
        parts.append(f"{prov['n_frames']} frames")
    if prov.get("differential"):
        b = prov.get("buckets", {})
        mean = (f" (buckets <S_A> = {b['mean_bucket_a']:.6g}, <S_B> = {b['mean_bucket_b']:.6g}"
                f", Cov(S_A, S_B) = {b['cov_buckets']:.6g})" if len(b) == 3 else "")
        parts.append("differential" + mean)
    else:
        parts.append("not differential")
    return "  correlation: " + ", ".join(parts)
