"""Describe any file the project writes: stacks, volumes and correlation datasets.

:func:`describe` returns a JSON-able dict (``format``, ``kind`` = ``stack`` | ``volume`` |
``dataset`` | ``depth`` (a ``depth.tif``), planes, z range and step, pitches, value range,
``unit`` (canonical, :mod:`cpi_cl.model.units`; ``unknown`` when the file does not say),
provenance); :func:`summary_lines` turns it into text for people, and says so when the unit is
unknown. A dataset (``.npz``, HDF5, or a Zarr v3 group ``x.zarr`` / ``x.zarr.zip``) also reports
how Gamma is stored (``chunking``) and the estimated peak memory of a refocus of it
(``refocus_memory``: in-core vs streamed); HDF5 and Zarr Gammas are read slab by slab for this.
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.model.units import is_known, symbol
from cpi_cl.volumes.grid import Volume
from cpi_cl.volumes.meta import correlation_line, correlation_provenance, jsonable, stack_unit
from cpi_cl.volumes.read import (
    CUBE_FORMATS,
    content_format,
    file_format,
    read_stack,
    read_volume,
)
from cpi_cl.volumes.stack import Stack

PROVENANCE = ("software", "dataset_sha256", "engine", "device", "correction", "interpolation")


def _size(p: Path) -> int:
    if p.is_dir():
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return p.stat().st_size


def _z_summary(z: np.ndarray) -> dict:
    known = z[np.isfinite(z)]
    out: dict = {"z_min": None, "z_max": None, "z_step": None}
    if known.size:
        out.update(z_min=float(known.min()), z_max=float(known.max()))
    if known.size == z.size and z.size > 1:
        steps = np.diff(np.sort(z))
        if np.ptp(steps) <= 1e-6 * abs(steps.mean()):
            out["z_step"] = float(steps.mean())
    return out


def _values(arrays) -> dict:
    lo = min(float(np.min(a)) for a in arrays)
    hi = max(float(np.max(a)) for a in arrays)
    finite = all(bool(np.all(np.isfinite(a))) for a in arrays)
    return {"value_min": lo, "value_max": hi, "finite": finite}


def describe_stack(st: Stack) -> dict:
    dx = [abs(p.dx) for p in st.planes]
    dy = [abs(p.dy) for p in st.planes if p.dy is not None]
    d = {"kind": "stack", "dims": "yx" if st.four_d else "x", "planes": len(st.planes),
         **_z_summary(st.z_values()), "unit": stack_unit(st.meta),
         "dx_min": min(dx), "dx_max": max(dx), "dy_min": min(dy) if dy else None,
         "dy_max": max(dy) if dy else None,
         "shapes": [list(p.image.shape) for p in st.planes],
         **_values([p.image for p in st.planes])}
    d["meta"] = jsonable(st.meta)
    return d


def describe_volume(vol: Volume) -> dict:
    return {"kind": "volume", "axes": vol.axes, "planes": int(vol.data.shape[0]),
            "shape": list(vol.data.shape), **_z_summary(vol.z), "unit": vol.unit,
            "origin": list(vol.origin), "spacing": list(vol.spacing),
            **_values([vol.data]), "meta": jsonable(vol.meta)}


#: in-core refocus peak / Gamma's float32 bytes: Gamma in RAM plus its padded device-layout copy
#: and the stage-1 intermediate (the CLM dataset: Gamma 0.87 GB, peak 2.1 GB)
IN_CORE_FACTOR = 2.4


def refocus_memory(shape, chunks, file_itemsize: int = 4) -> dict:
    """Estimated peak memory (bytes) of refocusing a Gamma of ``shape`` stored in ``chunks``:
    ``in_core`` (all of Gamma in one process and on the device: about
    :data:`IN_CORE_FACTOR` x its float32 bytes) and ``streamed_min`` (the smallest useful
    ``--memory-budget``: three slabs of one chunk's rows along axis 0 - one on the device, one
    read ahead, one being decoded - plus one decoded chunk). A streamed refocus stays within
    the budget it is given; the engine's ``MemoryPlan`` (``refocus -v``) has the exact figure
    for a given plan."""
    gamma = math.prod(int(s) for s in shape) * 4
    row = math.prod(int(s) for s in shape[1:]) * 4
    chunk_rows = int(chunks[0]) if chunks else 1
    chunk = math.prod(int(c) for c in chunks) * file_itemsize if chunks else row
    return {"gamma_bytes": gamma, "in_core": int(IN_CORE_FACTOR * gamma),
            "streamed_min": min(3 * chunk_rows * row + chunk, int(IN_CORE_FACTOR * gamma)),
            "basis": f"in-core ~{IN_CORE_FACTOR} x Gamma; streamed: 3 slabs of one chunk's "
                     "rows + one chunk, or the --memory-budget given"}


def describe_dataset(path: Path) -> dict:
    from cpi_cl.files.dataset import gamma_sha256, load_dataset

    ds = load_dataset(path, lazy=True)
    g = ds.gamma
    if getattr(g, "is_lazy", False):
        chunking = {"storage": g.storage, "chunks": list(g.chunks),
                    "chunk_bytes": g.chunk_bytes, "compression": g.compression,
                    "file_dtype": str(g.file_dtype.newbyteorder("="))}
        mem = refocus_memory(g.shape, g.chunks, g.file_dtype.itemsize)
        lo, hi, h = math.inf, -math.inf, hashlib.sha256()
        for _, slab in g.iter_slabs():  # each slab checked finite as it is read
            lo, hi = min(lo, float(slab.min())), max(hi, float(slab.max()))
            h.update(slab)
        g.close()
        values = {"value_min": lo, "value_max": hi, "finite": True}
        digest = h.hexdigest()
    else:
        chunking = {"storage": "in-memory (npz)", "chunks": None, "chunk_bytes": None,
                    "compression": [], "file_dtype": "float32"}
        mem = refocus_memory(g.shape, None)
        values, digest = _values([g]), gamma_sha256(g)
    fmt = {"format": "zarr"} if chunking["storage"] == "zarr" else {}
    return {**fmt, "kind": "dataset", "gamma_shape": list(g.shape), "four_d": ds.four_d,
            "pitch_a": list(ds.pitch_a), "pitch_b": list(ds.pitch_b),
            "offset_a": list(ds.offset_a), "offset_b": list(ds.offset_b), "unit": ds.unit,
            "setup": None if ds.setup is None else ds.setup.to_json(),
            "setup_text": None if ds.setup is None else ds.setup.describe(),
            "gamma_sha256": digest, **values, "chunking": chunking, "refocus_memory": mem,
            "correlation": correlation_provenance(path)}


def _is_dataset(path: Path, fmt: str) -> bool:
    if fmt == "npz":
        try:
            with np.load(path, allow_pickle=False) as f:
                return "gamma" in f.files
        except (OSError, ValueError, EOFError) as exc:
            raise CPIError(f"{path} is not a readable .npz file: {exc}") from exc
    if fmt == "ome-zarr":  # a Zarr v3 group holding a Gamma array is a dataset
        from cpi_cl.files.zarr_reader import open_store

        try:
            store = open_store(path)
        except CPIError:
            return False
        try:
            return store.size("gamma/zarr.json") is not None
        finally:
            store.close()
    if fmt == "hdf5":
        import h5py

        try:
            with h5py.File(path, "r") as f:
                return "gamma" in f and "cpi_format" not in f.attrs
        except OSError as exc:
            raise CPIError(f"{path} is not a readable HDF5 file: {exc}") from exc
    return False


def describe(path: str | os.PathLike) -> dict:
    """A description of ``path`` (see the module docstring); CPIError for unreadable files."""
    p = Path(path)
    file_format(p)  # an unknown suffix is refused before anything else
    if not p.exists():
        raise FileNotFoundError(f"no such file: {p}")
    fmt = content_format(p)
    head = {"path": str(p), "format": fmt, "bytes": _size(p)}
    if fmt == "depth-tiff":
        from cpi_cl.volumes.depthfile import describe_depth, read_depth_tiff

        return {**head, **describe_depth(read_depth_tiff(p))}
    if _is_dataset(p, fmt):
        return {**head, **describe_dataset(p)}
    if fmt in CUBE_FORMATS:
        out = {**head, **describe_volume(read_volume(p))}
        if fmt == "ome-zarr":
            out["levels"] = _zarr_levels(p)
        return out
    out = {**head, **describe_stack(read_stack(p))}
    if fmt == "exr":
        from cpi_cl.volumes.exr import read_exr_headers

        headers = read_exr_headers(p)
        out["compression"] = str(headers[0]["compression"]).split(".")[-1].replace(
            "_COMPRESSION", "").lower()
        out["parts"] = [h.get("name", "") for h in headers]
    if fmt == "hdf5":
        out["has_volume"] = _h5_has_volume(p)
    return out


def _zarr_levels(p: Path) -> list[list[int]]:
    from cpi_cl.volumes.omezarr import level_shapes

    return level_shapes(p)


def _h5_has_volume(p: Path) -> bool:
    import h5py

    with h5py.File(p, "r") as f:
        return "volume" in f


def _range(lo, hi, unit: str) -> str:
    if lo is None:
        return "unknown"
    tail = f" {unit}" if unit else ""
    return f"{lo:.6g}{tail}" if lo == hi else f"{lo:.6g} ... {hi:.6g}{tail}"


def unit_line(unit: str, what: str) -> str:
    """The line naming a file's length unit; an unknown one is said to be unknown."""
    if is_known(unit):
        return f"  lengths in {symbol(unit)}"
    return (f"  length unit: unknown (the {what} does not say; lengths are shown without a unit"
            + ("; give refocus --unit" if what == "dataset" else "") + ")")


def summary_lines(d: dict) -> list[str]:
    """Human-readable lines of a :func:`describe` dict."""
    lines = [f"{d['path']}: {d['format']} {d['kind']}, {d['bytes'] / 1e6:.3g} MB"]
    if d["kind"] == "dataset":
        unit = d.get("unit", "unknown")
        lines += [f"  gamma {tuple(d['gamma_shape'])} ({'4D' if d['four_d'] else '2D'})",
                  unit_line(unit, "dataset"),
                  f"  pitch_a {d['pitch_a']}, pitch_b {d['pitch_b']}"
                  + (f" {symbol(unit)}" if is_known(unit) else ""),
                  f"  setup: {d['setup_text']}" if d.get("setup_text") else
                  "  setup: not recorded (orientation unknown: a refocus flips nothing unless "
                  "told)",
                  f"  values {d['value_min']:.6g} ... {d['value_max']:.6g}",
                  f"  gamma sha256 {d['gamma_sha256']}"]
        ch, mem = d.get("chunking"), d.get("refocus_memory")
        if ch:
            chunks = f", chunks {tuple(ch['chunks'])}" if ch.get("chunks") else ""
            comp = f", {'+'.join(ch['compression'])}" if ch.get("compression") else ""
            lines.append(f"  storage {ch['storage']}{chunks}{comp}")
        if mem:
            lines.append(f"  refocus peak memory: in-core ~{mem['in_core'] / 1e6:.4g} MB, "
                         f"streamed from ~{mem['streamed_min'] / 1e6:.4g} MB "
                         "(--memory-budget)")
        corr = correlation_line(d.get("correlation", {}))
        return lines + ([corr] if corr else [])
    if d["kind"] == "depth":
        from cpi_cl.volumes.depthfile import depth_summary_lines

        return lines + depth_summary_lines(d)
    lines.append(unit_line(d["unit"], "file"))
    unit = symbol(d["unit"]) if is_known(d["unit"]) else ""
    step = f", step {_range(d['z_step'], d['z_step'], unit)}" if d.get("z_step") else ""
    lines.append(f"  planes {d['planes']}, z = {_range(d['z_min'], d['z_max'], unit)}{step}")
    if d["kind"] == "volume":
        sp = ", ".join(f"d{a} = {s:.6g}" for a, s in zip(d["axes"], d["spacing"], strict=True))
        org = ", ".join(f"{a}0 = {o:.6g}" for a, o in zip(d["axes"], d["origin"], strict=True))
        lines += [f"  cube {d['axes'].upper()} {tuple(d['shape'])}; {sp} {unit}",
                  f"  centre of voxel [0, 0, 0]: {org} {unit}"]
        if "levels" in d:
            lines.append(f"  pyramid levels {[tuple(s) for s in d['levels']]}")
    else:
        shapes = {tuple(s) for s in d["shapes"]}
        size = (f"{min(shapes)} ... {max(shapes)}" if len(shapes) > 1 else f"{shapes.pop()}")
        lines.append(f"  image shapes {size} ({'[y, x]' if d['dims'] == 'yx' else '[x]'})")
        lines.append(f"  dx = {_range(d['dx_min'], d['dx_max'], unit)}")
        if d["dy_min"] is not None:
            lines.append(f"  dy = {_range(d['dy_min'], d['dy_max'], unit)}")
        if "compression" in d:
            lines.append(f"  EXR parts {d['parts'][0]} ... {d['parts'][-1]}, {d['compression']}")
    lines.append(f"  values {d['value_min']:.6g} ... {d['value_max']:.6g}"
                 + ("" if d["finite"] else " (contains NaN/Inf)"))
    meta = d.get("meta", {})
    for key in PROVENANCE:
        if key in meta and meta[key] not in (None, ""):
            lines.append(f"  {key}: {meta[key]}")
    return [ln.rstrip() for ln in lines]
