"""Service overhead and upload throughput on loopback.

    .venv/bin/python benchmarks/bench_service.py [--jobs 10] [--upload-mib 128]

* overhead: a small job (the demo scene at 16 px, 15 planes) submitted ``--jobs`` times; for
  each, the time from ``POST .../execution`` to the results document being available, minus the
  worker's own compute time (``compute_seconds``: loading, refocusing, writing every output).
  What is left is queueing, claiming, per-plane store updates, the rename and the polling.
* upload: a ``--upload-mib`` MiB ``.npy`` Gamma through the tus client (8 MiB chunks, sha256
  per chunk, whole-file sha256), and through bare PATCHes without checksums.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import requests

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpi_cl.cli.service_demo import embedded_server  # noqa: E402
from cpi_cl.clients.client import Client  # noqa: E402
from cpi_cl.files.dataset import save_dataset_npz  # noqa: E402
from cpi_cl.scenes.demo import demo_dataset  # noqa: E402

MiB = 1 << 20


def bench_overhead(c: Client, dataset: str, n: int) -> dict:
    latencies, computes, refocus = [], [], []
    for k in range(n):
        z = [189.0 + j + 0.01 * k for j in range(15)]
        t0 = time.perf_counter()
        job = c.submit(dataset, optics={"model": "arbitrary-planes", "f": 100.0, "za": 210.0,
                                        "zb": 190.0}, z=z, aperture=50.0, flip_b="y")
        while c.status(job)["status"] not in ("successful", "failed"):
            time.sleep(0.005)
        res = c.results(job)
        latencies.append(time.perf_counter() - t0)
        computes.append(res["compute_seconds"])
        refocus.append(res["refocus_seconds"])
    over = [a - b for a, b in zip(latencies, computes, strict=True)]
    return {"jobs": n, "latency_median_s": statistics.median(latencies),
            "compute_median_s": statistics.median(computes),
            "refocus_median_s": statistics.median(refocus),
            "overhead_median_s": statistics.median(over), "overhead_max_s": max(over)}


def bench_upload(c: Client, url: str, folder: Path, mib: int) -> dict:
    n = int(np.sqrt(mib * MiB / 4 / 64 / 64))
    gamma = np.random.default_rng(0).random((64, 64, n, n), dtype=np.float32)
    path = folder / "big.npy"
    np.save(path, gamma)
    size = path.stat().st_size
    t0 = time.perf_counter()
    c.upload(path, chunk_size=8 * MiB, resume=False,
             metadata={"pitch_a": "0.2", "pitch_b": "0.2"})
    tus_s = time.perf_counter() - t0
    tus = {"Tus-Resumable": "1.0.0"}
    r = requests.post(f"{url}/uploads", headers={**tus, "Upload-Length": str(size),
                                                 "Upload-Metadata": "filename YmlnLm5weQ==,"
                                                 "pitch_a MC4y,pitch_b MC4y"})
    loc = r.headers["location"]
    t0 = time.perf_counter()
    with open(path, "rb") as fh:
        offset = 0
        while offset < size:
            chunk = fh.read(8 * MiB)
            p = requests.patch(loc, data=chunk, headers={
                **tus, "Upload-Offset": str(offset),
                "Content-Type": "application/offset+octet-stream"})
            p.raise_for_status()
            offset = int(p.headers["upload-offset"])
    raw_s = time.perf_counter() - t0
    return {"bytes": size, "tus_client_MiB_per_s": size / MiB / tus_s,
            "bare_patch_MiB_per_s": size / MiB / raw_s}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=10)
    ap.add_argument("--upload-mib", type=int, default=128)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = tmp / "data"
        data.mkdir()
        with embedded_server(data) as url:
            c = Client(url, token="")
            ds_path = save_dataset_npz(tmp / "demo16.npz", demo_dataset(16))
            dataset = c.upload(ds_path, resume=False)
            c.submit(dataset, optics={"model": "arbitrary-planes", "f": 100.0, "za": 210.0,
                                      "zb": 190.0}, z=[190.0])  # warm the worker up
            time.sleep(2)
            out = {"overhead": bench_overhead(c, dataset, args.jobs),
                   "upload": bench_upload(c, url, tmp, args.upload_mib)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
