"""Small refocus workload run in a subprocess (under oclgrind, or PoCL with another work-group
method). Compares the OpenCL engine with the reference and prints one line per case; exits 1 on
a mismatch."""

from __future__ import annotations

import sys

import numpy as np

from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import plan_from_coefficients
from cpi_cl.refocus import refocus_stack

CASES = [
    ((13, 9), None),
    ((13, 9), 2.0),
    ((5, 6, 4, 7), None),
    ((5, 6, 4, 7), 2.0),
    ((4, 5, 6, 35), 1.5),
]


def main() -> int:
    """``refocus_small SEED [CASE [STAGE1]]``: all cases and both stage-1 kernels, or one."""
    rng = np.random.default_rng(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
    cases = CASES if len(sys.argv) < 3 else [CASES[int(sys.argv[2])]]
    variants = ("blocks", "lanes") if len(sys.argv) < 4 else (sys.argv[3],)
    worst = 0.0
    for shape, radius in cases:
        g = rng.normal(size=shape).astype(np.float32)
        ds = Dataset.create(g, (0.2, 0.3), (0.25, 0.15), offset_a=(0.05, -0.1))
        plan = plan_from_coefficients(
            [0.4, -0.7],
            [0.6, 0.3],
            transform="aperture" if radius else "rotation",
            p=(1.3, -2.1),
            aperture_radius=radius,
            four_d=len(shape) == 4,
            correction=True,
        )
        ref = refocus_stack(ds, plan, "reference")
        for stage1 in variants:
            out = refocus_stack(ds, plan, OpenCLEngine(stage1=stage1))
            for r, o in zip(ref.planes, out.planes, strict=True):
                err = np.linalg.norm(o.image - r.image) / np.linalg.norm(r.image)
                worst = max(worst, err)
                print(
                    f"shape={shape} radius={radius} stage1={stage1} rel_err={err:.2e} "
                    f"device={out.meta['device']}"
                )
    return 0 if worst <= 1e-5 else 1


if __name__ == "__main__":
    sys.exit(main())
