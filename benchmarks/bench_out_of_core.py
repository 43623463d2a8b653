"""Out-of-core refocusing (issue 14): in-core vs ``--memory-budget`` runs of ``cpi-cl refocus``
on one chunked HDF5 Gamma, side by side in one run.

    .venv/bin/python benchmarks/bench_out_of_core.py                      # 96^4 (340 MB)
    .venv/bin/python benchmarks/bench_out_of_core.py --side 160 --budgets 1G,512M   # 6.6 GB

Each run is its own ``cpi-cl refocus FILE -o o.npz --json`` process (wall time and its peak RSS
from ``wait4``), median of ``--repeats``, modes alternating; the file (random Gamma, seed 1,
chunks of one ``ya`` row) is written once under ``$CPI_BENCH_DIR`` (default
``/tmp/cpi-cl-bench``) and read from the page cache. Planes: the paper's arbitrary-planes setup
(f = 100, z_a = 210, z_b = 190 mm, 0.2 mm pixels), ``--planes`` z values in 185..205 mm, the
aperture transform, correction on. Reported per mode: seconds, ratio to in-core, peak RSS, the
memory plan (slabs, loop order, Gamma bytes read and their ratio to the file: 1.00 = the I/O
floor of reading Gamma once) and the largest relative L2 difference to the in-core stack. The
I/O floor itself (reading every slab once with h5py, in this process) is timed too.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def dataset(side: int) -> Path:
    import h5py

    shape = (side,) * 4
    folder = Path(os.environ.get("CPI_BENCH_DIR", "/tmp/cpi-cl-bench"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"ooc-{side}.h5"
    if path.is_file():
        with h5py.File(path, "r") as f:
            if f["gamma"].shape == shape and f["gamma"].chunks == (1, *shape[1:]):
                return path
    tmp = path.with_suffix(".tmp.h5")
    rng = np.random.default_rng(1)
    with h5py.File(tmp, "w") as f:
        d = f.create_dataset("gamma", shape=shape, dtype=np.float32, chunks=(1, *shape[1:]))
        for ya in range(side):
            d[ya] = rng.random(shape[1:], dtype=np.float32)
        f.attrs["pitch_a"] = 0.2
        f.attrs["pitch_b"] = 0.2
        f.attrs["unit"] = "mm"
    os.replace(tmp, path)
    return path


def run_measured(data: Path, out: Path, planes: int, budget: str | None) -> dict:
    """One process: seconds and peak RSS (GiB, wait4 of that process alone)."""
    z = np.linspace(185.0, 205.0, planes)
    argv = [str(ROOT / ".venv" / "bin" / "cpi-cl"), "refocus", str(data), "-o", str(out),
            "--optics", "arbitrary-planes", "--f", "100", "--za", "210", "--zb", "190",
            "--z", ",".join(f"{v:.6g}" for v in z), "--transform", "aperture", "--json",
            "--overwrite", *(["--memory-budget", budget] if budget else [])]
    with tempfile.TemporaryFile() as so, tempfile.TemporaryFile() as se:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=so, stderr=se, cwd=out.parent)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
        so.seek(0)
        se.seek(0)
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"cpi-cl refocus failed:\n{se.read().decode(errors='replace')}")
        summary = json.loads(so.read().decode().strip().splitlines()[-1])
    return {"seconds": seconds, "rss_gb": usage.ru_maxrss / 2**20, "memory": summary["memory"]}


def io_floor(data: Path) -> float:
    """Seconds to read every slab of Gamma once (h5py, page cache)."""
    import h5py

    t0 = time.perf_counter()
    with h5py.File(data, "r") as f:
        g = f["gamma"]
        for a in range(g.shape[0]):
            g[a]
    return time.perf_counter() - t0


def main() -> int:
    from cpi_cl.stack import load_stack_npz
    from tests.helpers import rel_err

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--side", type=int, default=96, help="Gamma is side^4 float32")
    p.add_argument("--planes", type=int, default=50)
    p.add_argument("--budgets", default="128M,64M,32M",
                   help="comma-separated --memory-budget values to run next to in-core")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    data = dataset(args.side)
    gamma_gb = 4 * args.side**4 / 2**30
    modes = [None, *args.budgets.split(",")]
    runs: dict = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        outs = {m: Path(tmp) / f"o-{m or 'in-core'}.npz" for m in modes}
        for m in modes:  # untimed: page cache, kernel builds, operator disk cache
            run_measured(data, outs[m], args.planes, m)
        for _ in range(args.repeats):
            for m in modes:
                runs[m].append(run_measured(data, outs[m], args.planes, m))
        stacks = {m: load_stack_npz(outs[m]) for m in modes}
    floor = min(io_floor(data) for _ in range(2))
    base = float(np.median([r["seconds"] for r in runs[None]]))
    print(f"Gamma {args.side}^4 float32 ({gamma_gb:.2f} GiB, chunked HDF5, page cache), "
          f"{args.planes} planes; I/O floor (read once) {floor:.2f} s")
    print("| mode | time s | / in-core | peak RSS GiB | slabs x rows | loop | batches | "
          "Gamma read (x file) | max rel L2 vs in-core |")
    print("|---|---|---|---|---|---|---|---|---|")
    for m in modes:
        t = float(np.median([r["seconds"] for r in runs[m]]))
        rss = max(r["rss_gb"] for r in runs[m])
        mem = runs[m][-1]["memory"]
        err = max(rel_err(a.image, b.image) for a, b in
                  zip(stacks[m].planes, stacks[None].planes, strict=True))
        print(f"| {m or 'in-core (' + mem['budget_source'] + ')'} | {t:.2f} | {t / base:.2f} | "
              f"{rss:.2f} | {mem['n_slabs']} x {mem['slab_rows']} | {mem['loop_order']} | "
              f"{mem['n_batches']} | {mem['gamma_reads']:.2f} | {err:.1e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
