"""Small correlation workload run in a subprocess (under oclgrind): the OpenCL path against the
float64 reference for integer, float and bit-packed frames with ROIs, binning and several
chunks; prints one line per case and exits 1 on a mismatch.

``python -m tests.workloads.correlate_small SEED [CASE]``: every case, or one (under oclgrind
one correlation per process: a second one in the same Oclgrind context reports uninitialised
reads of buffers that PoCL results contradict, as for the refocus workload). The kernel
variants follow the device, or ``CPI_CL_FORCE_GPU_PATH=1``: the tiled product with local
memory and barriers.
"""

from __future__ import annotations

import sys

import numpy as np

from cpi_cl.correlation import Binning, Roi, correlate_arrays
from tests.test_correlation_numerics import cpi_frames, flat, reference

BOUND = 1e-4


def uint16_chunks(rng):
    a, b = cpi_frames(rng, 40, (5, 9), (3, 70))
    return correlate_arrays(a, b, path="opencl", chunk_frames=24), reference(a, b)


def float32_rois_binned(rng):
    f = cpi_frames(rng, 30, (6, 8), (4, 5), dtype=np.float32)[0]
    r = correlate_arrays(f, roi_a=Roi(0, 0, 6, 4), roi_b=Roi(2, 4, 6, 2),
                         bin_a=Binning(2, 3, "mean"), path="opencl", chunk_frames=20)
    fa = f[:, 0:4, 0:6].astype(np.float64).reshape(30, 2, 2, 2, 3).mean(axis=(2, 4))
    return r, reference(fa, f[:, 4:6, 2:8])


def packed1(rng):
    bits = rng.integers(0, 2, size=(2, 25, 3, 13), dtype=np.uint8)
    r = correlate_arrays(np.packbits(bits[0], axis=-1), np.packbits(bits[1], axis=-1),
                         packed_width_a=13, packed_width_b=13, path="opencl", chunk_frames=16)
    return r, reference(bits[0], bits[1])


CASES = [uint16_chunks, float32_rois_binned, packed1]


def main() -> int:
    rng = np.random.default_rng(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
    cases = CASES if len(sys.argv) < 3 else [CASES[int(sys.argv[2])]]
    worst = 0.0
    for case in cases:
        res, ref = case(rng)
        err = float(np.linalg.norm(flat(res) - ref) / np.linalg.norm(ref))
        worst = max(worst, err)
        print(f"case={case.__name__} rel_err={err:.2e} device={res.device}")
    return 0 if worst <= BOUND else 1


if __name__ == "__main__":
    sys.exit(main())
