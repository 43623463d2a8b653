"""The CPI dataset file: Gamma and all its metadata in one versioned HDF5 layout (or ``.npz``).

Layout version 1 (``docs/dataset-format.md`` has the full description and an h5py example)::

    /                     attrs  cpi_cl_format = "correlation-dataset", cpi_cl_format_version = 1,
                                 quantity ("gamma" | "g2-1"), kappa, differential (bool),
                                 definition (the formula, text), n_frames, axes, created,
                                 software, unit (length unit of the pitches and offsets:
                                 "um", "mm"...; absent when unknown), setup (JSON text of
                                 the setup the frames were taken with; absent when unknown)
    /gamma                float32 [xa, xb] or [ya, xa, yb, xb], chunked for slabs along the
                          first axis (:func:`gamma_chunks`); attrs axes, quantity, kappa,
                          differential, definition
    /pitch_a, /pitch_b    float64 (y, x) pitch of the binned pixels, detector length units
    /offset_a, /offset_b  float64 (y, x) detector-centre offsets
    /detectors/a, /b      attrs ndim, sensor, roi, requested_roi, bin, bin_mode, shape,
                          raw_pitch, pitch, bit_packed
    /diagnostics          mean_a, mean_b, pseudo_ghost_a, pseudo_ghost_b (binned images,
                          float64), frame_sums_a, frame_sums_b (float64 [n_frames]);
                          attrs compute_path, path_reason, device, g2_undefined, and JSON
                          strings calibration, stats; a differential Gamma adds k_a,
                          cov_a_bucket (D_A's image shape), k_b, cov_b_bucket (D_B's),
                          float64, and attrs mean_bucket_a, mean_bucket_b, cov_buckets
    /provenance           attrs inputs (JSON list: detector, source, file, sha256, ...),
                          input_sha256 (strings)

``cpi_cl.files.dataset.load_dataset`` reads the refocusing part (``gamma``, pitches, offsets) of
this
file; :func:`read_result` reads everything back.

The ``.npz`` form holds ``gamma``, ``pitch_a``, ``pitch_b``, ``offset_a``, ``offset_b`` (what
``cpi-cl refocus`` reads), the diagnostics arrays under the same names, ``kappa``, ``n_frames``,
``quantity``, ``unit`` (0-d string, only when the unit is known) and ``metadata`` (a JSON string
with the rest, ``differential`` and
``definition`` included); a differential Gamma adds the arrays ``k_a``, ``k_b``,
``cov_a_bucket``, ``cov_b_bucket`` and ``metadata["buckets"]`` (the three scalars); it loads
with ``allow_pickle=False``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from cpi_cl.correlation.correlator import CorrelationResult
from cpi_cl.errors import CPIError, DatasetError
from cpi_cl.files.chunked import gamma_chunks
from cpi_cl.files.dataset import dataset_setup, setup_text
from cpi_cl.files.dataset_version import FORMAT_VERSION, check_version
from cpi_cl.model.units import is_known, parse_unit
from cpi_cl.system.atomic import atomic_path

FORMAT_NAME = "correlation-dataset"
H5_SUFFIXES = (".h5", ".hdf5", ".cpi")
NPZ_SUFFIXES = (".npz",)
DIAGNOSTICS = ("mean_a", "mean_b", "pseudo_ghost_a", "pseudo_ghost_b", "frame_sums_a",
               "frame_sums_b")
#: diagnostics of a differential Gamma: arrays, then scalars (written only when differential)
BUCKET_ARRAYS = ("k_a", "k_b", "cov_a_bucket", "cov_b_bucket")
BUCKET_SCALARS = ("mean_bucket_a", "mean_bucket_b", "cov_buckets")


def definition(res: CorrelationResult) -> str:
    """The stored quantity as a formula (frame averages <.>, S_A, S_B the per-frame sums of the
    binned ROIs), for the file's ``definition`` attribute."""
    if res.differential:
        g = ("<IA IB> - [kA (x) <IB SB> + <IA SA> (x) kB - kA (x) kB <SA SB>], kA = <IA>/<SB>, "
             "kB = <IB>/<SA>, SA, SB per-frame sums of the binned ROIs (differential)")
        return f"Gamma_diff / (<IA><IB>), Gamma_diff = {g}" if res.quantity == "g2-1" else g
    if res.quantity == "g2-1":
        return "<IA IB> / (<IA><IB>) - 1"
    return "<IA IB> - <IA><IB>" if res.kappa == 1 else "<IA IB>"


def output_kind(path: str | os.PathLike) -> str:
    """``"h5"`` or ``"npz"`` from the file name, or :class:`CPIError`."""
    suffix = Path(path).suffix.lower()
    if suffix in H5_SUFFIXES:
        return "h5"
    if suffix in NPZ_SUFFIXES:
        return "npz"
    raise CPIError(f"unknown output format {suffix!r} for {Path(path).name}: use .h5 (dataset "
                   "file with all metadata) or .npz")


def axes_of(gamma: np.ndarray) -> str:
    return "ya,xa,yb,xb" if gamma.ndim == 4 else "xa,xb"


def write_result(path: str | os.PathLike, res: CorrelationResult, *,
                 overwrite: bool = False, chunked: bool = True) -> Path:
    """Write ``res`` atomically (temporary name, then rename) as ``.h5`` or ``.npz``.
    ``chunked`` (``.h5``): Gamma in :func:`gamma_chunks` (default), else contiguous (a file
    ``load_dataset(..., mmap=True)`` can map)."""
    p = Path(path)
    kind = output_kind(p)
    with atomic_path(p, overwrite=overwrite) as tmp:
        if kind == "h5":
            _write_h5(tmp, res, chunked)
        else:
            _write_npz(tmp, res)
    return p


def _layout_attrs(group, layout: dict) -> None:
    for key, value in layout.items():
        group.attrs[key] = "none" if value is None else value


def _write_h5(tmp: Path, res: CorrelationResult, chunked: bool = True) -> None:
    import h5py

    with h5py.File(tmp, "w") as f:
        g = f.create_dataset("gamma", data=res.gamma,
                             chunks=gamma_chunks(res.gamma.shape) if chunked else None)
        write_h5_metadata(f, g, res)


def write_h5_metadata(f, g, res: CorrelationResult) -> None:
    """Everything of the layout but Gamma's values into the open file ``f`` (``g``: its Gamma
    dataset, already created; ``res.gamma`` is only asked for its ``ndim``)."""
    f.attrs["cpi_cl_format"] = FORMAT_NAME
    f.attrs["cpi_cl_format_version"] = FORMAT_VERSION
    f.attrs["quantity"] = res.quantity
    f.attrs["kappa"] = res.kappa
    f.attrs["differential"] = bool(res.differential)
    f.attrs["definition"] = definition(res)
    f.attrs["n_frames"] = res.n_frames
    f.attrs["axes"] = axes_of(res.gamma)
    f.attrs["created"] = res.created
    f.attrs["software"] = res.software
    if is_known(res.unit):
        f.attrs["unit"] = res.unit
    if res.setup is not None:
        f.attrs["setup"] = setup_text(res.setup)
    g.attrs["axes"] = axes_of(res.gamma)
    g.attrs["quantity"] = res.quantity
    g.attrs["kappa"] = res.kappa
    g.attrs["differential"] = bool(res.differential)
    g.attrs["definition"] = definition(res)
    for name in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
        f.create_dataset(name, data=np.asarray(getattr(res, name), dtype=np.float64))
    det = f.create_group("detectors")
    _layout_attrs(det.create_group("a"), res.layout_a)
    _layout_attrs(det.create_group("b"), res.layout_b)
    d = f.create_group("diagnostics")
    for name in DIAGNOSTICS:
        d.create_dataset(name, data=getattr(res, name))
    d.attrs["compute_path"] = res.compute_path
    d.attrs["path_reason"] = res.path_reason
    d.attrs["device"] = res.device
    d.attrs["g2_undefined"] = res.g2_undefined
    d.attrs["calibration"] = json.dumps(res.calibration)
    d.attrs["stats"] = json.dumps(res.stats)
    if res.differential:
        for name in BUCKET_ARRAYS:
            d.create_dataset(name, data=np.asarray(res.buckets[name], dtype=np.float64))
        for name in BUCKET_SCALARS:
            d.attrs[name] = float(res.buckets[name])
    prov = f.create_group("provenance")
    prov.attrs["inputs"] = json.dumps(res.inputs)
    prov.attrs["input_sha256"] = [e.get("sha256") or "" for e in res.inputs]


def _metadata(res: CorrelationResult) -> dict:
    return {
        "cpi_cl_format": FORMAT_NAME,
        "cpi_cl_format_version": FORMAT_VERSION,
        "axes": axes_of(res.gamma),
        "differential": bool(res.differential),
        "definition": definition(res),
        **({"buckets": {k: float(res.buckets[k]) for k in BUCKET_SCALARS}}
           if res.differential else {}),
        "layout_a": res.layout_a,
        "layout_b": res.layout_b,
        "compute_path": res.compute_path,
        "path_reason": res.path_reason,
        "device": res.device,
        "calibration": res.calibration,
        "g2_undefined": res.g2_undefined,
        "inputs": res.inputs,
        "stats": res.stats,
        "created": res.created,
        "software": res.software,
        "unit": res.unit,
    }


def _write_npz(tmp: Path, res: CorrelationResult) -> None:
    arrays = {
        "gamma": res.gamma,
        "pitch_a": np.asarray(res.pitch_a, dtype=np.float64),
        "pitch_b": np.asarray(res.pitch_b, dtype=np.float64),
        "offset_a": np.asarray(res.offset_a, dtype=np.float64),
        "offset_b": np.asarray(res.offset_b, dtype=np.float64),
        "kappa": np.asarray(res.kappa),
        "n_frames": np.asarray(res.n_frames),
        "quantity": np.asarray(res.quantity),
        "metadata": np.asarray(json.dumps(_metadata(res))),
        **({"unit": np.asarray(res.unit)} if is_known(res.unit) else {}),
        **({"setup": np.asarray(setup_text(res.setup))} if res.setup is not None else {}),
    }
    arrays.update({name: getattr(res, name) for name in DIAGNOSTICS})
    if res.differential:
        arrays.update({name: np.asarray(res.buckets[name], dtype=np.float64)
                       for name in BUCKET_ARRAYS})
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


# ------------------------------------------------------------------------------------------------
def read_result(path: str | os.PathLike, *, lazy: bool = False) -> CorrelationResult:
    """Read a file written by :func:`write_result` (all metadata). ``lazy`` (``.h5``): Gamma
    stays on disk as a :class:`~cpi_cl.files.chunked.ChunkedGamma` (an out-of-core result)."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"dataset file not found: {p}")
    kind = output_kind(p)
    try:
        return _read_h5(p, lazy) if kind == "h5" else _read_npz(p)
    except (KeyError, OSError, ValueError) as exc:
        if isinstance(exc, CPIError):
            raise
        raise DatasetError(f"{p}: not a cpi-cl correlation dataset ({exc})") from exc


def _str(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _read_h5(p: Path, lazy: bool = False) -> CorrelationResult:
    import h5py

    with h5py.File(p, "r") as f:
        if "cpi_cl_format_version" not in f.attrs:
            raise DatasetError(f"{p}: no cpi_cl_format_version attribute (not written by "
                               "cpi-cl correlate)")
        check_version(f.attrs["cpi_cl_format_version"], p)

        def layout(group) -> dict:
            out = {}
            for k, v in group.attrs.items():
                if isinstance(v, (str, bytes)) and _str(v) == "none":
                    out[k] = None
                elif isinstance(v, np.ndarray):
                    out[k] = v.tolist()
                elif isinstance(v, np.generic):
                    out[k] = v.item()
                else:
                    out[k] = v
            return out

        d = f["diagnostics"]
        differential = bool(f.attrs.get("differential", False))
        buckets = ({**{n: d[n][()] for n in BUCKET_ARRAYS},
                    **{n: float(d.attrs[n]) for n in BUCKET_SCALARS}} if differential else {})
        if lazy:
            from cpi_cl.files.chunked import open_gamma

            gamma = open_gamma(p, kind="hdf5")
        else:
            gamma = f["gamma"][()]
        return CorrelationResult(
            gamma=gamma,
            quantity=_str(f.attrs["quantity"]),
            kappa=int(f.attrs["kappa"]),
            n_frames=int(f.attrs["n_frames"]),
            **{name: d[name][()] for name in DIAGNOSTICS},
            layout_a=layout(f["detectors/a"]),
            layout_b=layout(f["detectors/b"]),
            pitch_a=tuple(float(v) for v in f["pitch_a"][()]),
            pitch_b=tuple(float(v) for v in f["pitch_b"][()]),
            offset_a=tuple(float(v) for v in f["offset_a"][()]),
            offset_b=tuple(float(v) for v in f["offset_b"][()]),
            compute_path=_str(d.attrs["compute_path"]),
            path_reason=_str(d.attrs["path_reason"]),
            device=_str(d.attrs["device"]),
            calibration=json.loads(_str(d.attrs["calibration"])),
            inputs=json.loads(_str(f["provenance"].attrs["inputs"])),
            stats=json.loads(_str(d.attrs["stats"])),
            g2_undefined=int(d.attrs["g2_undefined"]),
            created=_str(f.attrs["created"]),
            software=_str(f.attrs["software"]),
            unit=parse_unit(_str(f.attrs["unit"]) if "unit" in f.attrs else None),
            setup=dataset_setup(_str(f.attrs["setup"]) if "setup" in f.attrs else None),
            differential=differential,
            buckets=buckets,
        )


def _read_npz(p: Path) -> CorrelationResult:
    with np.load(p, allow_pickle=False) as z:
        if "metadata" not in z.files:
            raise DatasetError(f"{p}: no metadata array (not written by cpi-cl correlate)")
        meta = json.loads(str(z["metadata"]))
        check_version(meta.get("cpi_cl_format_version"), p)
        differential = bool(meta.get("differential", False))
        buckets = ({**{n: z[n] for n in BUCKET_ARRAYS},
                    **{n: float(meta["buckets"][n]) for n in BUCKET_SCALARS}}
                   if differential else {})
        return CorrelationResult(
            gamma=z["gamma"],
            quantity=str(z["quantity"]),
            kappa=int(z["kappa"]),
            n_frames=int(z["n_frames"]),
            **{name: z[name] for name in DIAGNOSTICS},
            layout_a=meta["layout_a"],
            layout_b=meta["layout_b"],
            pitch_a=tuple(float(v) for v in z["pitch_a"]),
            pitch_b=tuple(float(v) for v in z["pitch_b"]),
            offset_a=tuple(float(v) for v in z["offset_a"]),
            offset_b=tuple(float(v) for v in z["offset_b"]),
            compute_path=meta["compute_path"],
            path_reason=meta["path_reason"],
            device=meta["device"],
            calibration=meta["calibration"],
            inputs=meta["inputs"],
            stats=meta["stats"],
            g2_undefined=int(meta["g2_undefined"]),
            created=meta["created"],
            software=meta["software"],
            unit=parse_unit(str(z["unit"]) if "unit" in z.files else meta.get("unit")),
            setup=dataset_setup(str(z["setup"]) if "setup" in z.files else None),
            differential=differential,
            buckets=buckets,
        )
