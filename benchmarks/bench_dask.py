"""Planes per second of one dataset refocused on a Dask cluster of 1 and 2 workers.

Starts a real ``dask scheduler`` and ``dask worker --nthreads 1`` processes on 127.0.0.1 (each
worker with its own OpenCL context), registers the cpi-cl worker plugin, warms every worker up
(kernel build, dataset read), then times ``--repeat`` runs of the whole path the batch command
takes: chunk tasks reading the dataset from disk and writing chunk files, then one task
assembling them into a ``.npz`` stack. The same planes refocused in this process without Dask
(same engine settings) give the baseline. On a machine whose cores the workers share (the 2-core
development machine: the PoCL device of each worker already uses every core), the figures
measure scheduling and file overhead, not scaling.

    .venv/bin/python benchmarks/bench_dask.py [--n 48] [--planes 240] [--chunk 8] [--repeat 3]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cpi_cl.distributed.plugin import OpenCLPlugin
from cpi_cl.distributed.tasks import (
    ChunkSpec,
    chunk_name,
    chunk_ranges,
    refocus_chunk,
    write_output,
)
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.files.dataset import save_dataset_npz
from cpi_cl.refocus import refocus_stack
from cpi_cl.scenes.demo import demo_dataset, demo_plan


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def cluster(folder: Path, workers: int):
    """A scheduler and ``workers`` workers as subprocesses; all killed on exit."""
    from distributed import Client

    dask = Path(sys.executable).parent / "dask"
    cmd = [str(dask)] if dask.exists() else [sys.executable, "-m", "dask"]
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = []
    log = open(folder / f"cluster-{workers}.log", "ab")
    try:
        procs.append(subprocess.Popen([*cmd, "scheduler", "--host", "127.0.0.1", "--port",
                                       str(port), "--no-dashboard"], stdout=log, stderr=log,
                                      start_new_session=True))
        for k in range(workers):
            procs.append(subprocess.Popen(
                [*cmd, "worker", address, "--nthreads", "1", "--name", f"w{k}", "--host",
                 "127.0.0.1", "--no-dashboard", "--death-timeout", "30",
                 "--local-directory", str(folder / f"w{k}")],
                stdout=log, stderr=log, start_new_session=True))
        client = Client(address, timeout=60)
        client.wait_for_workers(workers, timeout=60)
        try:
            yield client
        finally:
            client.close(timeout=10)
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
        log.close()


def run_once(client, dataset: Path, plan, root: Path, chunk: int, tag: str) -> dict:
    """Chunk tasks + the assembling task for one dataset; wall and compute seconds."""
    scratch = root / f"scratch-{tag}"
    scratch.mkdir()
    roots = (str(root),)
    t0 = time.perf_counter()
    futures = [client.submit(refocus_chunk,
                             ChunkSpec(str(dataset), plan, a, b, str(scratch / chunk_name(a, b)),
                                       roots), key=f"bench-{tag}-{a}", pure=False)
               for a, b in chunk_ranges(len(plan.planes), chunk)]
    final = client.submit(write_output, futures, str(root / f"out-{tag}.npz"), roots,
                          len(plan.planes), {}, str(scratch), key=f"bench-out-{tag}", pure=False)
    res = final.result(timeout=600)
    wall = time.perf_counter() - t0
    chunks = [f.result() for f in futures]
    assert res["planes"] == len(plan.planes)
    return {"wall": wall, "compute": sum(c["seconds"] for c in chunks),
            "workers": len({c["worker"] for c in chunks})}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=48, help="detector pixels per axis (demo scene)")
    ap.add_argument("--planes", type=int, default=240)
    ap.add_argument("--chunk", type=int, default=8, help="planes per task")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", default="1,2")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="cpi-bench-dask-"))
    try:
        ds = demo_dataset(args.n)
        path = save_dataset_npz(root / "scan.npz", ds)
        plan = demo_plan(np.linspace(189.0, 203.0, args.planes))
        engine = OpenCLEngine(h_budget_bytes=1)  # the worker plugin's setting
        refocus_stack(ds, plan, engine)
        base = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            refocus_stack(ds, plan, engine)
            base.append(time.perf_counter() - t)
        rows = [("in-process `refocus_stack` (no Dask)", min(base), min(base), "-")]
        for w in (int(x) for x in args.workers.split(",")):
            with cluster(root, w) as client:
                client.register_plugin(OpenCLPlugin())
                for k in range(w):  # warm-up: every worker builds its kernels, reads Gamma
                    run_once(client, path, plan, root, max(1, args.planes // max(1, w)),
                             f"warm{w}-{k}")
                runs = [run_once(client, path, plan, root, args.chunk, f"w{w}-{r}")
                        for r in range(args.repeat)]
            best = min(runs, key=lambda r: r["wall"])
            tasks = len(chunk_ranges(args.planes, args.chunk)) + 1
            rows.append((f"Dask, {w} worker{'s' if w > 1 else ''} "
                         f"({best['workers']} used), chunks of {args.chunk}",
                         best["wall"], best["compute"], str(tasks)))
        print(f"\ndataset: demo scene, gamma {ds.gamma.shape} "
              f"({ds.gamma.nbytes / 2**20:.1f} MiB), {args.planes} planes; best of {args.repeat}; "
              f"device: {engine.device_description()}; {os.cpu_count()} CPU cores\n")
        print("| run | tasks | wall (s) | planes/s | device compute (s) |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for name, wall, comp, tasks in rows:
            print(f"| {name} | {tasks} | {wall:.3f} | {args.planes / wall:.0f} | {comp:.3f} |")
        print("\nOn a machine whose CPU cores all the workers share (this one), a second worker "
              "adds no compute: the difference between the rows is scheduling and file "
              "overhead, not scaling.")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
