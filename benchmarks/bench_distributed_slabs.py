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

All runs are timed in interleaved rounds (every cluster stays up). Reported: wall seconds, the
ratio to the in-RAM single-process run, the largest relative L2 difference of any plane from
it, and each worker's peak RSS (``VmHWM``) next to Gamma's size.
On the 2-core development machine the workers share the cores that PoCL already uses for one
process, so the ratios measure the overhead of the split (scheduling, per-slab uploads, the
reduction), not scaling; run it on machines with a device per worker for that.

    .venv/bin/python benchmarks/bench_distributed_slabs.py [--n 64] [--planes 50] [--repeat 3]

``--gamma FILE``: an existing chunked HDF5 / Zarr Gamma instead of the demo scene (e.g. the
file of ``bench_out_of_core.py``), refocused with that benchmark's planes (arbitrary planes
f = 100, z_a = 210, z_b = 190 mm, ``--planes`` z in 185..205 mm, aperture transform); the
in-RAM row is then left out unless ``--ram``, and the ratios are to the lazy single-process run
(``--memory-budget`` bounds it, as ``cpi-cl refocus --memory-budget``). The largest absolute
difference of any pixel to that run is reported too.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpi_cl.distributed.plugin import OpenCLPlugin  # noqa: E402
from cpi_cl.distributed.slabs import refocus_dataset_distributed  # noqa: E402
from cpi_cl.engines.opencl import OpenCLEngine  # noqa: E402
from cpi_cl.files.dataset import load_dataset  # noqa: E402
from cpi_cl.model.planes import plan_layouts  # noqa: E402
from cpi_cl.scenes.demo import demo_dataset, demo_plan  # noqa: E402


def write_chunked(path: Path, ds, chunk_rows: int) -> Path:
    g = ds.gamma
    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=g, chunks=(chunk_rows, *g.shape[1:]))
        for k in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
            f.attrs[k] = getattr(ds, k)
    return path


def cli_plan(ds, planes: int):
    """The plan ``cpi-cl refocus`` builds for bench_out_of_core.py's options."""
    from cpi_cl.cli.options import add_model_options, add_plane_options, plan_from_args

    p = argparse.ArgumentParser()
    add_model_options(p)
    add_plane_options(p)
    z = np.linspace(185.0, 205.0, planes)
    args, _ = p.parse_known_args([
        "--optics", "arbitrary-planes", "--f", "100", "--za", "210", "--zb", "190",
        "--z", ",".join(f"{v:.6g}" for v in z), "--transform", "aperture"])
    return plan_from_args(args, four_d=ds.four_d)


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def peak_rss_mib(dask_worker=None) -> float:
    """This process's peak resident memory (``VmHWM``: of its own address space, unlike
    ``ru_maxrss``, which a spawned worker inherits from the parent that started it)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=64, help="detector pixels per axis (demo scene)")
    ap.add_argument("--planes", type=int, default=50)
    ap.add_argument("--chunk-rows", type=int, default=1, help="rows of axis 0 per HDF5 chunk")
    ap.add_argument("--slab-rows", type=int, default=None, help="rows per slab task")
    ap.add_argument("--fan-in", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3, help="interleaved rounds after a warm-up")
    ap.add_argument("--runs", default="1x1,2x1,2x2",
                    help="clusters to time: WORKERSxTHREADS, comma separated")
    ap.add_argument("--gamma", type=Path, default=None,
                    help="an existing chunked HDF5/Zarr Gamma (default: the demo scene)")
    ap.add_argument("--ram", action="store_true",
                    help="with --gamma: also the in-RAM single-process run")
    ap.add_argument("--memory-budget", default=None,
                    help="bytes for the lazy single-process run's operator (e.g. 1G)")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="cpi-bench-slabs-"))
    stack_ = contextlib.ExitStack()
    try:
        from distributed import Client, LocalCluster

        from cpi_cl.system.memory import parse_size

        budget = parse_size(args.memory_budget) if args.memory_budget else None
        if args.gamma is not None:
            path = args.gamma
            lazy = load_dataset(path, lazy=True)
            plan = cli_plan(lazy, args.planes)
            ds = load_dataset(path) if args.ram else None
        else:
            ds = demo_dataset(args.n)
            path = write_chunked(root / "gamma.h5", ds, args.chunk_rows)
            plan = demo_plan(np.linspace(189.0, 203.0, args.planes))
            lazy = load_dataset(path, lazy=True)
        layouts = plan_layouts(lazy, plan)
        # every cluster up at once (idle ones cost nothing): the rounds interleave all runs,
        # so a change of load on a shared machine hits every row alike
        clusters = {}
        for spec in args.runs.split(","):
            w, threads = (int(x) for x in spec.split("x"))
            lc = stack_.enter_context(LocalCluster(
                n_workers=w, threads_per_worker=threads, processes=True,
                dashboard_address=":0", local_directory=str(root / spec)))
            client = stack_.enter_context(Client(lc))
            client.register_plugin(OpenCLPlugin())
            clusters[spec] = (w, threads, client)
        engine = OpenCLEngine(h_budget_bytes=256 << 20)  # the worker plugin's default
        calls = {"ram": lambda: engine.refocus(ds, plan, layouts)} if ds is not None else {}
        calls["lazy"] = lambda: engine.prepare(lazy, plan, layouts,
                                               memory_budget=budget).apply(lazy.gamma)
        for spec, (_w, _t, client) in clusters.items():
            calls[spec] = (lambda c=client: refocus_dataset_distributed(
                c, path, plan, slab_rows=args.slab_rows, fan_in=args.fan_in,
                gamma_sha256=None, timeout=600))
        times: dict[str, list[float]] = {k: [] for k in calls}
        out = {k: call() for k, call in calls.items()}  # warm-up: kernels, operators
        for _ in range(args.repeat):
            for k, call in calls.items():
                t = time.perf_counter()
                out[k] = call()
                times[k].append(time.perf_counter() - t)
        first = "ram" if "ram" in calls else "lazy"
        t_ref = min(times[first])
        want = out[first]

        def diffs(images) -> tuple[float, float]:
            pairs = list(zip(images, want, strict=True))
            return (max(rel(g, w) for g, w in pairs),
                    max(float(np.abs(np.asarray(g, np.float64) - w).max()) for g, w in pairs))

        rows = []
        if "ram" in calls:
            rows.append(("one process, Gamma in RAM (`engine.refocus`)", t_ref, (0.0, 0.0), "-"))
        rows.append((f"one process, lazy {lazy.gamma.storage} (`prepare(...).apply`"
                     + (f", budget {args.memory_budget}" if budget else "") + ")",
                     min(times["lazy"]), diffs(out["lazy"]), "-"))
        for spec, (w, threads, client) in clusters.items():
            stack = out[spec]
            rss = client.run(peak_rss_mib)
            rows.append((f"Dask, {w} worker{'s' if w > 1 else ''} x {threads} thread"
                         f"{'s' if threads > 1 else ''}, "
                         f"{stack.meta['distributed_slabs']} slabs of "
                         f"{stack.meta['distributed_slab_rows']} rows, fan-in {args.fan_in}",
                         min(times[spec]), diffs([p.image for p in stack.planes]),
                         " / ".join(f"{v:.0f}" for v in rss.values())))
        g = lazy.gamma
        load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
        print(f"\ngamma {g.shape} float32 ({g.nbytes / 2**20:.0f} MiB), {g.storage} "
              f"({g.chunks[0]} row(s) of axis 0 per chunk), {args.planes} planes; best "
              f"of {args.repeat} interleaved rounds after a warm-up; device: "
              f"{engine.device_description()}; "
              f"{os.cpu_count()} CPU cores, load average {load}\n")
        name = "in RAM" if first == "ram" else "lazy"
        print(f"| run | wall (s) | vs {name} | max rel. L2 vs {name} | max abs diff | "
              "worker peak RSS (MiB) |")
        print("| --- | ---: | ---: | ---: | ---: | ---: |")
        for label, t, (err, absd), rss in rows:
            print(f"| {label} | {t:.3f} | {t / t_ref:.2f}x | {err:.1e} | {absd:.1e} | {rss} |")
    finally:
        stack_.close()
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
