"""Time writing a CLM-sized stack in every volume format (and, optionally, refocusing it).

The stack: 50 planes z = 28 ... 30 mm of the correlation light-field microscope (f = 30 mm,
M_A = 4.2, M_B = 0.32) for a Gamma of shape (155, 155, 95, 95) with 5.5 um pixels: the planes'
real grids (168-182 px a side, each its own pitch) filled with random float32 (incompressible:
the worst case for the compressed formats). ``--refocus`` also refocuses a random Gamma of that
shape with the OpenCL engine, for the "writing takes less time than refocusing" comparison.

    .venv/bin/python benchmarks/bench_volumes.py [--repeat 3] [--refocus] [--gamma 155,155,95,95]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import CorrelationLightFieldMicroscope, plan_from_model
from cpi_cl.model.planes import plan_layouts
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.stack import Plane, Stack

FORMATS = (".npz", ".exr", ".ome.tif", ".tif", ".ome.zarr", ".h5")
EXR_EXTRA = ("piz", "none")


def clm_plan(n_planes: int):
    model = CorrelationLightFieldMicroscope(f=30.0, ma=4.2, mb=0.32)
    return plan_from_model(model, np.linspace(28.0, 30.0, n_planes), transform="aperture")


def clm_stack(shape: tuple[int, ...], n_planes: int, seed: int = 0) -> Stack:
    """The CLM planes' grids (no refocusing) with random float32 pixels."""
    ds = Dataset.create(np.zeros((1, 1, 1, 1), np.float32), 0.0055, 0.0055, check_finite=False)
    ds = Dataset(np.broadcast_to(np.float32(0), shape), ds.pitch_a, ds.pitch_b)
    rng = np.random.default_rng(seed)
    planes = []
    for lay in plan_layouts(ds, clm_plan(n_planes)):
        img = rng.random(lay.shape, dtype=np.float32)
        planes.append(Plane(z=lay.spec.z, alpha=lay.spec.x.alpha, beta=lay.spec.x.beta,
                            image=img, x=lay.gx.x, y=lay.gy.x))
    return Stack(planes, {"software": "bench", "engine": "none", "correction": True,
                          "dataset_sha256": "0" * 64})


def size_of(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*")) if p.is_dir() else p.stat().st_size


def time_write(stack: Stack, folder: Path, ext: str, repeat: int, **options) -> tuple[float, int]:
    best, size = float("inf"), 0
    for _ in range(repeat):
        out = folder / f"stack{ext}"
        if out.is_dir():  # removing the previous run's output is not part of writing
            shutil.rmtree(out)
        elif out.exists():
            out.unlink()
        t0 = time.perf_counter()
        write_stack(out, stack, overwrite=True, **options)
        best = min(best, time.perf_counter() - t0)
        size = size_of(out)
    return best, size


def time_refocus(shape: tuple[int, ...], n_planes: int) -> float:
    from cpi_cl.refocus import refocus_stack

    rng = np.random.default_rng(1)
    ds = Dataset.create(rng.random(shape, dtype=np.float32), 0.0055, 0.0055)
    refocus_stack(ds, clm_plan(2), "opencl")  # build the kernels once
    t0 = time.perf_counter()
    refocus_stack(ds, clm_plan(n_planes), "opencl")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planes", type=int, default=50)
    ap.add_argument("--gamma", default="155,155,95,95", help="Gamma shape ya,xa,yb,xb")
    ap.add_argument("--repeat", type=int, default=3, help="best of N writes")
    ap.add_argument("--refocus", action="store_true", help="also time the refocus itself")
    args = ap.parse_args()
    shape = tuple(int(v) for v in args.gamma.split(","))
    stack = clm_stack(shape, args.planes)
    sides = [p.image.shape[0] for p in stack.planes]
    mb = sum(p.image.nbytes for p in stack.planes) / 1e6
    print(f"stack: {len(stack)} planes, {min(sides)}-{max(sides)} px a side, {mb:.1f} MB float32"
          f" (CPU: {os.cpu_count()} cores)")
    print(f"{'format':<22}{'write s':>10}{'MB':>9}{'MB/s':>9}")
    folder = Path(tempfile.mkdtemp(prefix="bench-volumes-"))
    try:
        rows = [(ext, {}) for ext in FORMATS] + [(".exr", {"compression": c}) for c in EXR_EXTRA]
        total = 0.0
        for ext, opts in rows:
            t, size = time_write(stack, folder, ext, args.repeat, **opts)
            if not opts:
                total += t
            name = ext + (f" ({opts['compression']})" if opts else "")
            print(f"{name:<22}{t:>10.3f}{size / 1e6:>9.1f}{mb / t:>9.0f}")
        print(f"{'all six formats':<22}{total:>10.3f}")
        if args.refocus:
            t = time_refocus(shape, args.planes)
            print(f"refocus Gamma {shape}, {args.planes} planes (OpenCL): {t:.2f} s")
    finally:
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
