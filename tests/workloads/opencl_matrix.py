"""The OpenCL matrix workload: a small subset of the OpenCL-vs-float64-reference checks, run in a
fresh process per (implementation, host path) by ``tests/test_opencl_matrix.py`` with the
implementation chosen through ``OCL_ICD_VENDORS`` / ``PYOPENCL_CTX`` and the kernel variants
through ``CPI_CL_FORCE_GPU_PATH``. Prints one JSON line (``MATRIX {...}``): the device, why it
was chosen, the host path, the local sizes chosen and the worst relative error of each check;
exits 1 when a check fails.

``python -m tests.workloads.opencl_matrix SEED``.
"""

from __future__ import annotations

import json
import sys
import warnings

import numpy as np

REFOCUS_BOUND = 1e-5
CORRELATION_BOUND = 1e-4


def _rel(a, ref) -> float:
    ref = np.asarray(ref, dtype=np.float64)
    return float(np.linalg.norm(np.asarray(a, np.float64) - ref) / np.linalg.norm(ref))


def _refocus(rng, rt) -> dict[str, float]:
    from cpi_cl.engines.opencl import OpenCLEngine
    from cpi_cl.files.dataset import Dataset
    from cpi_cl.model.optics import plan_from_coefficients
    from cpi_cl.refocus import refocus_stack

    out = {}
    # 2D, 4D with the aperture-mask correction, 4D with a pitch that is not a multiple of 16
    for shape, radius in (((13, 9), 2.0), ((5, 6, 4, 7), 2.0), ((4, 5, 6, 35), None)):
        g = rng.normal(size=shape).astype(np.float32)
        ds = Dataset.create(g, (0.2, 0.3), (0.25, 0.15), offset_a=(0.05, -0.1))
        plan = plan_from_coefficients(
            [0.4, -0.7, 1.1], [0.6, 0.3, -0.2],
            transform="aperture" if radius else "rotation", p=(1.3, -2.1),
            aperture_radius=radius, four_d=len(shape) == 4, correction=True,
        )
        ref = refocus_stack(ds, plan, "reference")
        # h_budget_bytes=1: one plane per stage-1 batch, so the batched path runs too
        got = refocus_stack(ds, plan, OpenCLEngine(rt, h_budget_bytes=1 if radius else 256 << 20))
        out[f"refocus{shape}"] = max(
            _rel(o.image, r.image) for o, r in zip(got.planes, ref.planes, strict=True))
    return out


def _correlation(rng, rt) -> dict[str, float]:
    from cpi_cl.correlation import Binning, Roi, correlate_arrays, resolve_layout
    from cpi_cl.correlation.moments import MomentState
    from cpi_cl.correlation.opencl_path import OpenCLAccumulator
    from cpi_cl.correlation.sources import ArraySource
    from tests.test_correlation_numerics import cpi_frames, flat, reference

    out = {}
    a, b = cpi_frames(rng, 150, (9, 13), (6, 70))
    r = correlate_arrays(a, b, path="opencl", chunk_frames=64, runtime=rt)
    out["correlate-uint16"] = _rel(flat(r), reference(a, b))
    assert r.compute_path == "opencl", r.path_reason

    # the product alone, M split into several row bands, accumulated twice
    xa = rng.standard_normal((50, 130)).astype(np.float32)
    xb = rng.standard_normal((50, 70)).astype(np.float32)
    la = resolve_layout("a", ArraySource(xa), None, Binning())
    lb = resolve_layout("b", ArraySource(xb), None, Binning())
    acc = OpenCLAccumulator(rt, la, lb, np.float32, np.float32, 50, band_bytes=4 * 64 * 128)
    terms = MomentState(130, 70).chunk_terms(np.zeros(130), np.zeros(70), 50)
    acc.add(xa, xb, terms)
    acc.add(xa, xb, terms)
    out["product-bands"] = _rel(acc.comoment(copy=False),
                                2 * xa.astype(np.float64).T @ xb.astype(np.float64))

    a, b = cpi_frames(rng, 90, (8, 21), (7, 10), dtype=np.float32)
    r = correlate_arrays(a, b, path="opencl", chunk_frames=40, runtime=rt,
                         roi_a=Roi(1, 2, 18, 6), bin_a=Binning(2, 3, "mean"))
    crop = a[:, 2:8, 1:19].astype(np.float64).reshape(90, 3, 2, 6, 3).mean(axis=(2, 4))
    out["correlate-float32-roi-binned"] = _rel(flat(r), reference(crop, b))

    bits_a = rng.integers(0, 2, size=(120, 5, 19), dtype=np.uint8)
    bits_b = rng.integers(0, 2, size=(120, 4, 11), dtype=np.uint8)
    r = correlate_arrays(np.packbits(bits_a, axis=-1), np.packbits(bits_b, axis=-1),
                         packed_width_a=19, packed_width_b=11, path="opencl", chunk_frames=50,
                         runtime=rt)
    out["correlate-packed1"] = _rel(flat(r), reference(bits_a, bits_b))

    # auto never raises from the device: it either runs OpenCL or falls back with a reason
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = correlate_arrays(a, b, path="auto", runtime=rt)
    out["correlate-auto"] = _rel(flat(r), reference(a, b))
    return out


def main() -> int:
    from cpi_cl.opencl.runtime import create_runtime

    rng = np.random.default_rng(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
    rt = create_runtime()
    errors = {**_refocus(rng, rt), **_correlation(rng, rt)}
    bounds = {k: REFOCUS_BOUND if k.startswith("refocus") else CORRELATION_BOUND for k in errors}
    failed = sorted(k for k, e in errors.items() if not e <= bounds[k])
    print("MATRIX " + json.dumps({
        "device": rt.describe(), "choice": rt.choice, "host_path": rt.host_path(),
        "is_cpu": rt.is_cpu, "work_sizes": {k: v["local"] for k, v in rt.work_sizes.items()},
        "errors": {k: float(f"{e:.3g}") for k, e in errors.items()}, "failed": failed,
    }))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
