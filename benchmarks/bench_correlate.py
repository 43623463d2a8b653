"""Correlation benchmark: ``cpi-cl correlate`` throughput and peak memory at the CLM size.

Cases (synthetic uint16 frames written as ``.npy`` to a scratch folder, then correlated by the
CLI in a fresh process each, so every peak RSS is that run's own -- ``VmHWM``):

* ``clm``     D_A 310 x 310 binned x2 -> 155 x 155, D_B 380 x 380 binned x4 -> 95 x 95
              (notes Sec. 3): Gamma (155, 155, 95, 95), 0.87 GB, with ``--path auto`` and
              ``--path opencl`` (fewer frames: the PoCL product is slow), 2 GB budget.
* ``two-roi`` one camera stack of 310 x 620 (two 310 x 310 sensors side by side), D_A binned x2,
              D_B binned x4 with ``--crop`` (308 -> 77): Gamma (155, 155, 77, 77), 2 GB budget.

Beside them, NumPy's SGEMM (the host BLAS) on the same shapes ``[P_A, K] x [K, P_B]`` with K
the chunk the correlation used, in the same run. GFLOP counts ``2 P_A P_B N``.

    .venv/bin/python benchmarks/bench_correlate.py --frames 10000 --opencl-frames 500
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def write_frames(path: Path, n: int, shape: tuple[int, int], seed: int) -> None:
    """``n`` uint16 frames around 1000 counts with 1 % fluctuations, chunk by chunk."""
    rng = np.random.default_rng(seed)
    mm = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint16, shape=(n, *shape))
    for k in range(0, n, 500):
        m = min(500, n - k)
        common = rng.standard_normal((m, 1, 1)) * 6
        mm[k : k + m] = np.rint(1000 + common + rng.standard_normal((m, *shape)) * 8
                                ).astype(np.uint16)
    mm.flush()
    del mm


def run_cli(args: list[str]) -> dict:
    cmd = [sys.executable, "-m", "cpi_cl.cli.main", "correlate", *args, "--json", "--overwrite"]
    print("  $", " ".join(cmd[2:]), flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"correlate failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout)
    out["wall_s"] = round(wall, 2)
    return out


def sgemm_gflops(pa: int, pb: int, k: int, repeats: int = 3) -> float:
    """NumPy/SciPy SGEMM ``M[pa, pb] += Xa^T Xb`` (the product the host path runs)."""
    from cpi_cl.correlation.opencl_path import gemm_numpy_seconds

    return 2.0 * pa * pb * k / gemm_numpy_seconds(pa, pb, k, repeats) * 1e-9


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=10_000, help="frames for the host-path cases")
    ap.add_argument("--opencl-frames", type=int, default=500,
                    help="frames for the OpenCL-path case (0: skip it)")
    ap.add_argument("--budget", default="2G", help="--memory-budget of every run")
    ap.add_argument("--scratch", default=None, help="folder for the frame files (default: tmp)")
    ap.add_argument("--keep", action="store_true", help="keep the frame files")
    ap.add_argument("--skip-two-roi", action="store_true")
    args = ap.parse_args()

    scratch = Path(args.scratch or tempfile.mkdtemp(prefix="cpi-bench-"))
    scratch.mkdir(parents=True, exist_ok=True)
    n = args.frames
    rows = []
    try:
        t0 = time.perf_counter()
        fa, fb, fc = scratch / "clm_a.npy", scratch / "clm_b.npy", scratch / "camera.npy"
        write_frames(fa, n, (310, 310), 1)
        write_frames(fb, n, (380, 380), 2)
        if not args.skip_two_roi:
            write_frames(fc, n, (310, 620), 3)
        print(f"wrote frame files in {time.perf_counter() - t0:.0f} s to {scratch}", flush=True)
        out = scratch / "gamma.h5"
        common = ["--memory-budget", args.budget, "-o", str(out)]
        clm = [str(fa), str(fb), "--bin-a", "2", "--bin-b", "4", "--pitch-a", "6.5",
               "--pitch-b", "6.5"]
        rows.append(("clm", run_cli([*clm, "--path", "auto", *common])))
        if args.opencl_frames:
            rows.append(("clm", run_cli([*clm, "--path", "opencl", "--max-frames",
                                         str(args.opencl_frames), *common])))
        if not args.skip_two_roi:
            rows.append(("two-roi", run_cli([str(fc), "--roi-a", "0,0,310,310", "--roi-b",
                                             "310,0,310,310", "--bin-a", "2", "--bin-b", "4",
                                             "--crop", "--path", "auto", *common])))
        out.unlink(missing_ok=True)
    finally:
        if not args.keep:
            shutil.rmtree(scratch, ignore_errors=True)

    print()
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, NumPy {np.__version__}")
    head = (f"{'case':8} {'path':11} {'frames':>6} {'gamma shape':>20} {'chunk':>5} {'s':>7} "
            f"{'frames/s':>9} {'GFLOP/s':>8} {'prod GF/s':>9} {'SGEMM GF/s':>10} "
            f"{'peak MiB':>8} {'budget':>7}")
    print(head)
    print("-" * len(head))
    for case, r in rows:
        pa = int(np.prod(r["shape_a"]))
        pb = int(np.prod(r["shape_b"]))
        ref = sgemm_gflops(pa, pb, r["chunk_frames"])
        print(f"{case:8} {r['compute_path']:11} {r['frames']:>6} "
              f"{'x'.join(map(str, r['gamma_shape'])):>20} {r['chunk_frames']:>5} "
              f"{r['seconds']:>7.1f} {r['frames_per_s']:>9.1f} {r['gflops']:>8.1f} "
              f"{r['product_gflops']:>9.1f} {ref:>10.1f} {r['peak_rss'] / 2**20:>8.0f} "
              f"{r['memory_budget'] / 2**30:>6.1f}G")
    print()
    for case, r in rows:
        print(f"{case} / {r['compute_path']}: {r['path_reason']}  (device: {r['device']}; "
              f"wall incl. start-up {r['wall_s']} s)")
    try:
        from cpi_cl.correlation.opencl_path import calibrate
        from cpi_cl.opencl.runtime import default_runtime

        rt = default_runtime()
        cal = calibrate(rt, 24025, 9025)
        print(f"calibration (--path measure) on {rt.describe()}: {cal}")
    except Exception as exc:  # noqa: BLE001 - report, do not fail the benchmark
        print(f"calibration skipped: {exc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
