"""Chunked Gamma benchmark: out-of-core correlation and lazy slab reads.

1. ``cpi-cl correlate`` of synthetic uint16 frames (D_A, D_B ``side x side``, ``--path numpy``),
   in core and out of core with ``--tile-size`` of 1/4 and 1/16 of Gamma, each in a fresh
   process (peak RSS is that run's ``VmHWM``): wall time, peak RSS, passes over the frames,
   and the largest difference from the in-core Gamma.
2. One pass over a Gamma ``(g, g, g, g)`` float32 slab by slab (``ChunkedGamma.sha256``: read,
   check finite, hash) from chunked HDF5, Zarr (uncompressed and zstd) and a contiguous HDF5,
   against reading the contiguous file whole (``load_dataset``); ``cpi-cl rechunk`` times.

    .venv/bin/python benchmarks/bench_chunked.py --frames 2000 --side 48 --gamma-side 72
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))


def cli(*args: str) -> tuple[dict, float]:
    cmd = [sys.executable, "-m", "cpi_cl.cli.main", *args]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout), wall


def correlation(tmp: Path, frames: int, side: int) -> list[dict]:
    import h5py
    from bench_correlate import write_frames

    write_frames(tmp / "a.npy", frames, (side, side), 1)
    write_frames(tmp / "b.npy", frames, (side, side), 2)
    gamma_bytes = 4 * side ** 4
    rows = []
    ref = None
    for label, extra in (("in core", []),
                         ("tiles of 1/4", ["--tile-size", str(gamma_bytes // 4)]),
                         ("tiles of 1/16", ["--tile-size", str(gamma_bytes // 16)])):
        out = tmp / f"g-{len(rows)}.h5"
        res, wall = cli("correlate", str(tmp / "a.npy"), str(tmp / "b.npy"), "-o", str(out),
                        "--path", "numpy", "--json", "--quiet", "--no-hash", "--chunk-frames",
                        "256", *extra)
        with h5py.File(out) as f:
            g = f["gamma"][()]
        ref = g if ref is None else ref
        ooc = res.get("out_of_core") or {"frame_passes": 1, "tiles": [1, 1]}
        rows.append({"case": label, "wall_s": round(wall, 2), "seconds": res["seconds"],
                     "peak_rss_mib": round(res["peak_rss"] / 2**20), "tiles": ooc["tiles"],
                     "frame_passes": ooc["frame_passes"],
                     "max_rel_diff": float(np.abs(g - ref).max() / np.abs(ref).max())})
        print(rows[-1], flush=True)
    return rows


def slab_reads(tmp: Path, side: int) -> list[dict]:
    import h5py

    from cpi_cl.files.chunked import open_gamma
    from cpi_cl.files.dataset import load_dataset

    shape = (side,) * 4
    rng = np.random.default_rng(3)
    src = tmp / "contiguous.h5"
    with h5py.File(src, "w") as f:
        d = f.create_dataset("gamma", shape=shape, dtype=np.float32)
        for a in range(side):
            d[a] = rng.standard_normal(shape[1:], dtype=np.float32)
        f.attrs["pitch_a"] = 1.0
        f.attrs["pitch_b"] = 1.0
    rows = []
    t0 = time.perf_counter()
    eager = load_dataset(src)
    digest = eager.sha256
    rows.append({"case": "contiguous HDF5, whole (load_dataset + sha256)",
                 "seconds": round(time.perf_counter() - t0, 3)})
    del eager
    outputs = {"chunked HDF5": (tmp / "c.h5", []),
               "Zarr dir, uncompressed": (tmp / "c.zarr", []),
               "Zarr dir, zstd": (tmp / "z.zarr", ["--compression", "zstd"])}
    for label, (path, extra) in outputs.items():
        rep, wall = cli("rechunk", str(src), str(path), "--json", "--memory-budget", "256M",
                        *extra)
        assert rep["gamma_sha256"] == digest
        rows.append({"case": f"rechunk -> {label}", "seconds": round(wall, 3),
                     "chunks": rep["chunks"]})
    for label, path in (("contiguous HDF5", src), *((k, v[0]) for k, v in outputs.items())):
        g = open_gamma(path)
        t0 = time.perf_counter()
        assert g.sha256() == digest
        rows.append({"case": f"slab pass: {label}", "seconds": round(time.perf_counter() - t0, 3),
                     "chunks": list(g.chunks)})
        g.close()
    for r in rows:
        print(r, flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--side", type=int, default=48, help="detector side (pixels)")
    ap.add_argument("--gamma-side", type=int, default=72, help="side of the read benchmark")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out = {"correlation": correlation(tmp, args.frames, args.side),
               "slab_reads": slab_reads(tmp, args.gamma_side),
               "gamma_bytes_correlation": 4 * args.side ** 4,
               "gamma_bytes_reads": 4 * args.gamma_side ** 4}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
