"""Chunk files: the planes one task refocused, on shared storage, and their assembly.

A chunk file is an ``.npz`` (written atomically) holding each plane's image and grid plus one
JSON header with everything else (z, alpha, beta, coefficients, the stack metadata), so that a
stack assembled from chunks is the stack :func:`cpi_cl.refocus.refocus_stack` returns for the
whole plan: same planes in the same order, same arrays, same metadata types.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.system.atomic import atomic_path
from cpi_cl.volumes.stack import Plane, Stack

FORMAT = "cpi-cl-chunk/1"


def save_chunk(path: str | os.PathLike, stack: Stack, first: int) -> Path:
    """Write the planes of ``stack`` (plane ``first`` of the full plan onwards) atomically."""
    header = {
        "format": FORMAT,
        "first": int(first),
        "meta": stack.meta,
        "planes": [{"z": p.z, "alpha": p.alpha, "beta": p.beta, "coefficients": p.coefficients,
                    "four_d": p.y is not None} for p in stack.planes],
    }
    arrays: dict[str, np.ndarray] = {"header": np.array(json.dumps(header, default=_plain))}
    for k, p in enumerate(stack.planes):
        arrays[f"image_{k}"] = np.asarray(p.image)
        arrays[f"x_{k}"] = np.asarray(p.x)
        if p.y is not None:
            arrays[f"y_{k}"] = np.asarray(p.y)
    final = Path(path)
    with atomic_path(final, overwrite=True) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return final


def _plain(value):
    """NumPy scalars and arrays as JSON numbers and lists."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot store {type(value).__name__} in a chunk header")


def load_chunk(path: str | os.PathLike) -> tuple[int, Stack]:
    """``(first, stack)`` of a chunk file."""
    try:
        with np.load(path, allow_pickle=False) as f:
            header = json.loads(str(f["header"]))
            if header.get("format") != FORMAT:
                raise CPIError(f"{path} is not a {FORMAT} file")
            planes = [
                Plane(z=h["z"], alpha=h["alpha"], beta=h["beta"], image=f[f"image_{k}"],
                      x=f[f"x_{k}"], y=f[f"y_{k}"] if h["four_d"] else None,
                      coefficients=h["coefficients"])
                for k, h in enumerate(header["planes"])
            ]
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise CPIError(f"unreadable chunk file {path}: {exc}") from exc
    return int(header["first"]), Stack(planes, header["meta"])


def assemble(paths: Sequence[str | os.PathLike], total: int | None = None) -> Stack:
    """One stack from chunk files (in plan order, whatever order ``paths`` are in).

    ``total`` (planes expected) makes a missing or overlapping chunk an error. The metadata is
    the first chunk's; when chunks ran on different devices ``device`` lists them all.
    """
    chunks = sorted((load_chunk(p) for p in paths), key=lambda c: c[0])
    if not chunks:
        raise CPIError("no chunks to assemble")
    planes: list[Plane] = []
    devices: list[str] = []
    for first, st in chunks:
        if first != len(planes):
            raise CPIError(f"chunks do not tile the plan: got plane {first}, "
                           f"expected {len(planes)}")
        planes.extend(st.planes)
        dev = str(st.meta.get("device", ""))
        if dev not in devices:
            devices.append(dev)
    if total is not None and len(planes) != total:
        raise CPIError(f"chunks hold {len(planes)} planes, expected {total}")
    meta = dict(chunks[0][1].meta)
    if len(devices) > 1:
        meta["device"] = "; ".join(devices)
    return Stack(planes, meta)
