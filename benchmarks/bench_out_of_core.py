"""Out-of-core refocusing: in-core vs ``--memory-budget`` runs of ``cpi-cl refocus``
on one chunked HDF5 Gamma, side by side in one run.

    .venv/bin/python benchmarks/bench_out_of_core.py                      # 96^4 (340 MB)
    .venv/bin/python benchmarks/bench_out_of_core.py --side 160 --budgets 1G,512M --kinds hdf5,zarr
                                        # 160^4: 2.6 GB (2.44 GiB); --side 200: 6.4 GB

``--kinds hdf5,zarr``: also (``zarr``: only) a Zarr v3 copy of the file (``cpi-cl rechunk``,
same chunks) and the budget modes on it (its in-core run only with ``--zarr-in-core``);
``--no-in-core``: leave the in-core run out (it holds about 2.4x Gamma: skip it where that
does not fit), ratios are then to the first budget; ``--cleanup``: remove the files this run
wrote.

Each run is its own ``cpi-cl refocus FILE -o o.npz --json`` process (wall time and its peak RSS
from ``wait4``), median of ``--repeats``, modes alternating; the file (random Gamma, seed 1,
chunks of one ``ya`` row) is written once under ``$CPI_BENCH_DIR`` (default
``/tmp/cpi-cl-bench``) and read from the page cache. Planes: the paper's arbitrary-planes setup
(f = 100, z_a = 210, z_b = 190 mm, 0.2 mm pixels), ``--planes`` z values in 185..205 mm, the
aperture transform, correction on. Reported per mode: seconds, ratio to in-core, peak RSS, the
memory plan (slabs, loop order, Gamma bytes read and their ratio to the file: 1.00 = the I/O
floor of reading Gamma once), the time over the I/O floor, peak RSS over the budget, and the
largest relative L2 difference to the in-core stack. The I/O floor itself - reading every slab
once, in this process, through the library's reader (finiteness check included; HDF5 also raw
h5py) - is timed in the same run, as are the load average and the free memory.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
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


def zarr_copy(data: Path) -> Path:
    """A Zarr v3 copy of ``data`` next to it (``cpi-cl rechunk``, same chunks), reused."""
    out = data.with_suffix(".zarr")
    if not (out / "zarr.json").is_file():
        import h5py

        with h5py.File(data, "r") as f:
            side = f["gamma"].shape[1]
        subprocess.run([str(ROOT / ".venv" / "bin" / "cpi-cl"), "rechunk", str(data), str(out),
                        "--chunks", f"1,{side},{side},{side}", "--overwrite"], check=True,
                       stdout=subprocess.DEVNULL)
    return out


def io_floor(data: Path, raw: bool = False) -> float:
    """Seconds to read every slab (one chunk row) of Gamma once, page cache: the library's
    reader (:func:`cpi_cl.files.chunked.open_gamma`, finiteness check included), or raw h5py."""
    t0 = time.perf_counter()
    if raw:
        import h5py

        with h5py.File(data, "r") as f:
            g = f["gamma"]
            for a in range(g.shape[0]):
                g[a]
    else:
        from cpi_cl.files.chunked import open_gamma

        g = open_gamma(data)
        for a in range(g.shape[0]):
            g[a : a + 1]
    return time.perf_counter() - t0


def machine() -> str:
    """Cores, load average, free memory (what the numbers ran beside)."""
    avail = "?"
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            avail = f"{int(line.split()[1]) / 2**20:.1f} GiB"
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    return f"{os.cpu_count()} cores, load average {load}, {avail} available"


def main() -> int:
    from cpi_cl.system.memory import parse_size
    from cpi_cl.volumes.stack import load_stack_npz
    from tests.helpers import rel_err

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--side", type=int, default=96, help="Gamma is side^4 float32")
    p.add_argument("--planes", type=int, default=50)
    p.add_argument("--budgets", default="128M,64M,32M",
                   help="comma-separated --memory-budget values to run next to in-core")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-in-core", action="store_true", help="leave the in-core run out")
    p.add_argument("--kinds", default="hdf5",
                   help="hdf5, zarr or hdf5,zarr: the file(s) to run on (Zarr: a copy)")
    p.add_argument("--zarr-in-core", action="store_true", help="and in-core on the Zarr copy")
    p.add_argument("--cleanup", action="store_true", help="remove the files written")
    args = p.parse_args()
    print(f"before: {machine()}", flush=True)
    data = dataset(args.side)
    kinds = [k.strip().lower() for k in args.kinds.split(",")]
    files = {}
    if "hdf5" in kinds:
        files["HDF5"] = data
    if "zarr" in kinds:
        files["Zarr"] = zarr_copy(data)
    gamma_gb = 4 * args.side**4 / 2**30
    modes = ([] if args.no_in_core else [None]) + args.budgets.split(",")
    cases = [(kind, m) for kind in files for m in modes
             if m is not None or kind == "HDF5" or args.zarr_in_core]
    if not cases:
        raise SystemExit("nothing to run: Zarr runs the budgets only unless --zarr-in-core")
    runs: dict = {c: [] for c in cases}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            outs = {c: Path(tmp) / f"o-{c[0]}-{c[1] or 'in-core'}.npz" for c in cases}
            for c in cases:  # untimed: page cache, kernel builds, operator disk cache
                run_measured(files[c[0]], outs[c], args.planes, c[1])
            for _ in range(args.repeats):
                for c in cases:
                    runs[c].append(run_measured(files[c[0]], outs[c], args.planes, c[1]))
                    print(f"  {c[0]} {c[1] or 'in-core'}: {runs[c][-1]['seconds']:.1f} s, "
                          f"{runs[c][-1]['rss_gb']:.2f} GiB", file=sys.stderr, flush=True)
            stacks = {c: load_stack_npz(outs[c]) for c in cases}
        floors = {kind: min(io_floor(f) for _ in range(2)) for kind, f in files.items()}
        raw = min(io_floor(data, raw=True) for _ in range(2)) if "HDF5" in files else None
    finally:
        if args.cleanup:  # the HDF5 file too (a Zarr-only run's source)
            for f in {data, *files.values()}:
                shutil.rmtree(f) if f.is_dir() else f.unlink(missing_ok=True)
    base_case = cases[0]
    base = float(np.median([r["seconds"] for r in runs[base_case]]))
    print(f"after: {machine()}")
    print(f"Gamma {args.side}^4 float32 ({gamma_gb:.2f} GiB, chunks of one ya row, page "
          f"cache), {args.planes} planes, median of {args.repeats} after a warm-up; I/O floor "
          "(every slab read once through the library's reader): "
          + ", ".join(f"{k} {v:.2f} s" for k, v in floors.items())
          + (f" (raw h5py {raw:.2f} s)" if raw is not None else "")
          + f"; ratios to {base_case[0]} "
          f"{base_case[1] or 'in-core'}")
    print("| file | mode | time s | / " + (base_case[1] or "in-core") + " | / I/O floor | "
          "peak RSS GiB | RSS - budget MiB | slabs x rows | loop | batches | "
          "Gamma read (x file) | max rel L2 vs first |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for c in cases:
        kind, m = c
        t = float(np.median([r["seconds"] for r in runs[c]]))
        rss = max(r["rss_gb"] for r in runs[c])
        over = f"{rss * 1024 - parse_size(m) / 2**20:.0f}" if m else "-"
        mem = runs[c][-1]["memory"]
        err = max(rel_err(a.image, b.image) for a, b in
                  zip(stacks[c].planes, stacks[base_case].planes, strict=True))
        label = m or "in-core (" + mem["budget_source"] + ")"
        print(f"| {kind} | {label} | {t:.2f} | {t / base:.2f} | {t / floors[kind]:.1f} | "
              f"{rss:.2f} | {over} | {mem['n_slabs']} x {mem['slab_rows']} | "
              f"{mem['loop_order']} | {mem['n_batches']} | {mem['gamma_reads']:.2f} | "
              f"{err:.1e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
