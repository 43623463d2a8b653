"""The same refocus and correlation figures on every installed OpenCL implementation, in one run.

    .venv/bin/python benchmarks/bench_implementations.py            # 48^4 x 50 + product
    .venv/bin/python benchmarks/bench_implementations.py --clm      # also the CLM case (0.87 GB)
    .venv/bin/python benchmarks/bench_implementations.py --clm --rounds 3   # best of 3 rounds

Implementations and how each is selected are those of the test matrix
(``tests/test_opencl_matrix.py``: a private ``OCL_ICD_VENDORS`` folder per implementation);
each measurement runs in its own process with the implementation's default kernel variants
(``--gpu-path`` forces the GPU ones). Figures:

* ``48^4``: Gamma (48, 48, 48, 48) float32, 50 planes of the arbitrary-planes setup of
  ``benchmarks/run.py`` (aperture transform, correction on); best of 3 after a warm-up;
* ``clm``: ``benchmarks/run.py``'s CLM case, Gamma (155, 155, 95, 95), 50 planes; best of 2;
* ``product``: the correlation product ``M += XA^T XB`` at 1024 x 1024 pixels x 256 frames in
  GFLOP/s (the calibration of ``--path measure``), with the host BLAS of the same process;
* ``probe``: the device probe's rate (``cpi_cl/opencl/probe.py``), by which the default ranking
  orders CPU runtimes, and its verdict: an implementation that cannot build here (the PyPI PoCL
  on AMD Zen 5) is listed with the reason;
* ``host``: the host engine (NumPy/SciPy, no OpenCL; what ``--engine auto`` falls back to) on
  the same refocus cases, in the same run.

Each refocus figure is the best warm call and the first call of a fresh process (kernel build
or PoCL cache hit, first touches, the operator's host work): a user pays the first.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from timing import first_and_best  # benchmarks/timing.py (this script's folder)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _refocus(shape, planes: int, model: str, pitch, z, repeats: int,
             engine_name: str = "opencl") -> dict:
    from cpi_cl.engines import make_engine
    from cpi_cl.files.dataset import Dataset
    from cpi_cl.model.optics import (
        ArbitraryPlanes,
        CorrelationLightFieldMicroscope,
        plan_from_model,
    )
    from cpi_cl.refocus import refocus_stack

    gamma = np.random.default_rng(1).random(shape, dtype=np.float32)
    ds = Dataset.create(gamma, pitch[0], pitch[1])
    m = (ArbitraryPlanes(100.0, 210.0, 190.0) if model == "arbitrary"
         else CorrelationLightFieldMicroscope(30.0, 4.2, 0.32))
    plan = plan_from_model(m, np.linspace(*z, planes), transform="aperture")
    engine = make_engine(engine_name)
    first, best = first_and_best(lambda: refocus_stack(ds, plan, engine), repeats)
    engine.release()
    return {"seconds": best, "first_call": first, "stage1": getattr(engine, "stage1", "-")}


REFOCUS_CASES = {
    "48^4": ((48, 48, 48, 48), 50, "arbitrary", (0.2, 0.2), (185.0, 205.0), 3),
    "clm": ((155, 155, 95, 95), 50, "clm", (0.013, 0.026), (28.0, 30.0), 2),
}


def worker(case: str) -> dict:
    if case.startswith("host:"):  # the host engine: no OpenCL in this process
        from cpi_cl.engines.host import HostEngine

        out = {"device": HostEngine().device_description(), "host_path": "host"}
        out.update(_refocus(*REFOCUS_CASES[case[5:]], engine_name="host"))
        return out
    from cpi_cl.opencl.runtime import default_runtime

    rt = default_runtime()
    out = {"device": rt.describe(), "host_path": rt.host_path()}
    if case in REFOCUS_CASES:
        out.update(_refocus(*REFOCUS_CASES[case]))
    elif case == "product":
        from cpi_cl.correlation.opencl_path import calibrate

        out.update(calibrate(rt, 1024, 1024, 256))
    return out


def _worker(case: str, env: dict, timeout: float) -> dict:
    try:
        proc = subprocess.run([sys.executable, __file__, "--worker", case], env=env,
                              capture_output=True, text=True, cwd=ROOT, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"skipped": f"over {timeout:.0f} s"}
    if proc.returncode != 0:
        return {"skipped": f"failed: {proc.stderr.strip().splitlines()[-1:]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(impl: str, case: str, gpu_path: bool, timeout: float) -> dict:
    from tests.test_opencl_matrix import IMPLEMENTATIONS

    if impl == "host":
        if case == "product":
            return {"skipped": "the host correlation is NumPy's BLAS (the last column)"}
        if case == "probe":
            return {"skipped": "no OpenCL device"}
        return _worker(f"host:{case}", dict(os.environ), timeout)
    find, extra, hint = IMPLEMENTATIONS[impl]
    lib = find()
    if lib is None:
        return {"skipped": f"not installed ({hint})"}
    with tempfile.TemporaryDirectory() as vendors:
        if lib != "bundled":
            Path(vendors, f"{impl}.icd").write_text(lib + "\n")
        env = {k: v for k, v in os.environ.items()
               if k not in ("PYOPENCL_CTX", "OCL_ICD_FILENAMES", "CPI_CL_FORCE_GPU_PATH")}
        env.update(extra, OCL_ICD_VENDORS=vendors)
        if gpu_path:
            env["CPI_CL_FORCE_GPU_PATH"] = "1"
        listing = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "devices", "--json"],
                                 env=env, capture_output=True, text=True, cwd=ROOT, timeout=600)
        devices = json.loads(listing.stdout)["devices"]
        want = [d for d in devices if d["bundled"] == (impl == "pypi-pocl")]
        if not want:
            return {"skipped": "the library reports no device here"}
        if not want[0]["usable"]:
            return {"skipped": f"unusable here: {want[0]['probe']}"}
        if case == "probe":
            return {"gflops": want[0]["probe_gflops"], "verdict": want[0]["probe"]}
        env["PYOPENCL_CTX"] = want[0]["spec"]
        return _worker(case, env, timeout)


def better(new: dict, old: dict | None) -> bool:
    """Whether ``new`` beats ``old`` (less time, or a higher product rate)."""
    if old is None or "skipped" in new:
        return old is None
    if "seconds" in new:
        return new["seconds"] < old["seconds"]
    if "gflops" in new:  # the probe: measured once per machine (cached), kept as found
        return False
    return new["opencl_gflops"] > old["opencl_gflops"]


def main() -> int:
    from tests.test_opencl_matrix import IMPLEMENTATIONS

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--clm", action="store_true", help="also the CLM case (0.87 GB Gamma)")
    p.add_argument("--gpu-path", action="store_true", help="force the GPU kernel variants")
    p.add_argument("--only", nargs="*", default=None, help="implementations to run")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per measurement")
    p.add_argument("--rounds", type=int, default=1,
                   help="run every measurement this many times, interleaved across the "
                   "implementations, and keep each one's best (a shared machine's load moves)")
    p.add_argument("--json", type=Path, help="also write the figures to this file")
    args = p.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker)))
        return 0
    cases = ["probe", "48^4", "product"] + (["clm"] if args.clm else [])
    rows: dict[str, dict] = {}
    for _ in range(max(1, args.rounds)):
        for impl in args.only or [*IMPLEMENTATIONS, "host"]:
            row = rows.setdefault(impl, {})
            for case in cases:
                if "skipped" in row.get(case, {}):
                    continue
                got = run(impl, case, args.gpu_path, args.timeout)
                if better(got, row.get(case)):
                    row[case] = got
            print(impl, json.dumps(row), flush=True)
    timed = [r for r in rows.values() if "seconds" in r.get("48^4", {})]
    base = min(timed, key=lambda r: r["48^4"]["seconds"]) if timed else {}
    print(f"\n{'implementation':18} {'probe GF/s':>10} {'48^4 x 50 (s)':>14} {'first':>7} "
          f"{'vs best':>8} {'CLM x 50 (s)':>13} {'first':>7} {'product GFLOP/s':>16} "
          f"{'host BLAS':>10}")
    for impl, r in rows.items():
        def sec(case, key="seconds", r=r):
            v = r.get(case, {}).get(key)
            return "-" if v is None else f"{v:.3f}"

        rel = (f"{r['48^4']['seconds'] / base['48^4']['seconds']:.2f}x"
               if "seconds" in r["48^4"] and base else "-")
        prod, probe = r.get("product", {}), r.get("probe", {}).get("gflops")
        print(f"{impl:18} {'-' if probe is None else f'{probe:.1f}':>10} {sec('48^4'):>14} "
              f"{sec('48^4', 'first_call'):>7} {rel:>8} {sec('clm'):>13} "
              f"{sec('clm', 'first_call'):>7} {prod.get('opencl_gflops', '-'):>16} "
              f"{prod.get('numpy_gflops', '-'):>10}")
        for case, v in r.items():
            if "skipped" in v:
                print(f"    {case}: skipped ({v['skipped']})")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
