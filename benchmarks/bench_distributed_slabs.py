"""One chunked dataset refocused in one process vs. split into slabs across Dask workers.

Writes the demo scene's Gamma (``--n`` pixels per detector axis, 4D) as chunked HDF5 (one row of
axis 0 per stored chunk unless ``--chunk-rows``), then times, warm (best of ``--repeat`` after one
warm-up run each):

* one process, Gamma in RAM: ``OpenCLEngine.refocus`` (``engine.prepare(...).apply(gamma)``);
* one process, Gamma lazy from the same file (``load_dataset(lazy=True)``, ``apply`` streams it);
* :func:`cpi_cl.distributed.slabs.refocus_dataset_distributed` on a real Dask
  ``LocalCluster(processes=True)`` of 1 and 2 worker processes with 1 thread each (and with 2
  threads: a slab is read while the previous one is refocused, the device lock keeps one
  refocus at a time): slab tasks read their rows from the file, partials summed by a tree
  reduction, stage 2 on one worker (no Gamma hash, as the single-process rows).

Reported: wall seconds, the ratio to the in-RAM single-process run, the largest relative L2
difference of any plane from it, and each worker's peak RSS (``ru_maxrss``) next to Gamma's size.
On the 2-core development machine the workers share the cores that PoCL already uses for one
process, so the ratios measure the overhead of the split (scheduling, per-slab uploads, the
reduction), not scaling; run it on machines with a device per worker for that.

    .venv/bin/python benchmarks/bench_distributed_slabs.py [--n 64] [--planes 50] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpi_cl.dataset import load_dataset  # noqa: E402
from cpi_cl.demo import demo_dataset, demo_plan  # noqa: E402
from cpi_cl.distributed.plugin import OpenCLPlugin  # noqa: E402
from cpi_cl.distributed.slabs import refocus_dataset_distributed  # noqa: E402
from cpi_cl.engines.opencl import OpenCLEngine  # noqa: E402
from cpi_cl.planes import plan_layouts  # noqa: E402


def write_chunked(path: Path, ds, chunk_rows: int) -> Path:
    g = ds.gamma
    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=g, chunks=(chunk_rows, *g.shape[1:]))
        for k in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
            f.attrs[k] = getattr(ds, k)
    return path


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def best(call, repeat: int):
    """``(best seconds, last result)`` of ``repeat`` calls after one warm-up call."""
    out = call()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - t)
    return min(times), out


def peak_rss_mib(dask_worker=None) -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=64, help="detector pixels per axis (demo scene)")
    ap.add_argument("--planes", type=int, default=50)
    ap.add_argument("--chunk-rows", type=int, default=1, help="rows of axis 0 per HDF5 chunk")
    ap.add_argument("--slab-rows", type=int, default=None, help="rows per slab task")
    ap.add_argument("--fan-in", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--runs", default="1x1,2x1,2x2",
                    help="clusters to time: WORKERSxTHREADS, comma separated")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="cpi-bench-slabs-"))
    try:
        ds = demo_dataset(args.n)
        path = write_chunked(root / "gamma.h5", ds, args.chunk_rows)
        plan = demo_plan(np.linspace(189.0, 203.0, args.planes))
        layouts = plan_layouts(ds, plan)
        engine = OpenCLEngine(h_budget_bytes=256 << 20)  # the worker plugin's default
        t_ram, want = best(lambda: engine.refocus(ds, plan, layouts), args.repeat)
        lazy = load_dataset(path, lazy=True)
        t_lazy, got = best(lambda: engine.prepare(lazy, plan, layouts).apply(lazy.gamma),
                           args.repeat)
        rows = [("one process, Gamma in RAM (`engine.refocus`)", t_ram, 0.0, "-"),
                ("one process, lazy HDF5 (`prepare(...).apply`)", t_lazy,
                 max(rel(g, w) for g, w in zip(got, want, strict=True)), "-")]
        from distributed import Client, LocalCluster

        for spec in args.runs.split(","):
            w, threads = (int(x) for x in spec.split("x"))
            with LocalCluster(n_workers=w, threads_per_worker=threads, processes=True,
                              dashboard_address=None, local_directory=str(root / spec)
                              ) as lc, Client(lc) as client:
                client.register_plugin(OpenCLPlugin())

                def run(client=client):
                    return refocus_dataset_distributed(
                        client, path, plan, slab_rows=args.slab_rows, fan_in=args.fan_in,
                        gamma_sha256=None, timeout=600)

                t, stack = best(run, args.repeat)
                rss = client.run(peak_rss_mib)
            err = max(rel(p.image, x) for p, x in zip(stack.planes, want, strict=True))
            rows.append((f"Dask, {w} worker{'s' if w > 1 else ''} x {threads} thread"
                         f"{'s' if threads > 1 else ''}, "
                         f"{stack.meta['distributed_slabs']} slabs of "
                         f"{stack.meta['distributed_slab_rows']} rows, fan-in {args.fan_in}",
                         t, err, " / ".join(f"{v:.0f}" for v in rss.values())))
        print(f"\ngamma {ds.gamma.shape} float32 ({ds.gamma.nbytes / 2**20:.0f} MiB), chunked "
              f"HDF5 ({args.chunk_rows} row(s) of axis 0 per chunk), {args.planes} planes; best "
              f"of {args.repeat} after a warm-up; device: {engine.device_description()}; "
              f"{os.cpu_count()} CPU cores\n")
        print("| run | wall (s) | vs in RAM | max rel. L2 vs in RAM | worker peak RSS (MiB) |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for name, t, err, rss in rows:
            print(f"| {name} | {t:.3f} | {t / t_ram:.2f}x | {err:.1e} | {rss} |")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
