"""Binary-frame correlation benchmark: exact popcount counts vs the float correlation paths.

Side by side in one run, on the same random 1-bit frames (two S x S ROIs, density 0.2 and 0.3):

* ``popcount``          ``CooccurrenceCounter`` (``kernels/popcount.cl``, the device's default
                        variant and options), device time of the count kernels for all frames,
                        frames already packed 64 per word;
* ``popcount builtin``  the same CPU kernel with the builtin ``popcount`` (``SWAR=0``), the
                        variant a first prototype found slow on PoCL; beside it the
                        written-out count without carry-save adders (``CSA_LEVELS=0``) and
                        the default kernel in one launch over all columns (no column bands);
* ``correlate_binary``  the whole array-level call (packing, uploads, counts, Gamma in float64);
* ``NumPy SGEMM``       ``sgemm`` of the frames as float32 0/1 (``[N, P_A]^T [N, P_B]``: what the
                        host float path does per chunk), on ``--float-frames`` frames;
* ``float OpenCL``      the float correlation path's product kernel (``--path opencl``) via
                        ``correlate_arrays`` on ``--float-frames`` frames (whole call).

Rates are frames/s and word-ops/s, a word-op being one AND + popcount of 64 frames of one pixel
pair: ``P_A P_B ceil(N / 64)`` word-ops (for the float paths the same count per frame, i.e.
"equivalent" word-ops/s). Ratios are against the best float path. Each case: the first call
(kernel builds) and the best of ``--repeats`` more, the cases interleaved round by round so that
load from other processes hits them alike. The host's popcount floor is ``np.bitwise_count`` on
an L2-sized block of words, one thread, times the cores.

    .venv/bin/python benchmarks/bench_popcount.py --size 64 --frames 16384
    .venv/bin/python benchmarks/bench_popcount.py --size 128 --frames 4096 --quick
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def host_popcount_floor(repeats: int = 5) -> float:
    """Words/s of ``np.bitwise_count`` on 32 Ki words (256 KiB), one thread, best of repeats."""
    words = np.random.default_rng(0).integers(0, 2**63, size=1 << 15, dtype=np.uint64)
    out = np.empty_like(words, dtype=np.uint8)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(64):
            np.bitwise_count(words, out=out)
        best = min(best, time.perf_counter() - t0)
    return 64 * words.size / best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64, help="ROI side S (pixels; two S x S ROIs)")
    ap.add_argument("--frames", type=int, default=16384, help="frames N (popcount cases)")
    ap.add_argument("--float-frames", type=int, default=4096,
                    help="frames for the float paths (rates scale linearly in N)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--quick", action="store_true",
                    help="only the default popcount kernel, correlate_binary and SGEMM (large "
                         "ROIs: the float OpenCL path on PoCL takes minutes there)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON too")
    args = ap.parse_args(argv)

    from scipy.linalg import blas

    from cpi_cl.correlation import correlate_arrays
    from cpi_cl.correlation.binary import (
        CooccurrenceCounter,
        correlate_binary,
        pack_pixels,
    )
    from cpi_cl.opencl.runtime import default_runtime

    rt = default_runtime()
    s, n, nf = args.size, args.frames, min(args.float_frames, args.frames)
    p = s * s
    rng = np.random.default_rng(1)
    a = (rng.random((n, s, s)) < 0.2).astype(np.uint8)
    b = (rng.random((n, s, s)) < 0.3).astype(np.uint8)
    words_a, words_b = pack_pixels(a.reshape(n, p)), pack_pixels(b.reshape(n, p))
    fa = a[:nf].reshape(nf, p).astype(np.float32)
    fb = b[:nf].reshape(nf, p).astype(np.float32)

    def word_ops(frames: int) -> float:
        return float(p) * p * -(-frames // 64)

    counters = {}

    def popcount_case(name: str, vec_options: dict | None, **kw):
        def run() -> float:
            c = counters.get(name)
            if c is None:
                c = counters[name] = CooccurrenceCounter(rt, p, p, vec_options=vec_options,
                                                         **kw)
            before = c.product_seconds
            c.add(words_a, words_b, n)
            c.counts()
            return c.product_seconds - before  # device time of the count kernels
        return run

    def binary_case() -> float:
        t0 = time.perf_counter()
        correlate_binary(a, b, runtime=rt)
        return time.perf_counter() - t0

    m = np.zeros((p, p), dtype=np.float32)

    def sgemm_case() -> float:
        t0 = time.perf_counter()
        blas.sgemm(1.0, fb.T, fa.T, beta=1.0, c=m.T, trans_b=1, overwrite_c=1)
        return time.perf_counter() - t0

    def float_opencl_case() -> float:
        t0 = time.perf_counter()
        correlate_arrays(fa.reshape(nf, s, s), fb.reshape(nf, s, s), path="opencl",
                         runtime=rt, hash_inputs=False)
        return time.perf_counter() - t0

    cases = [
        ("popcount (default kernel)", n, popcount_case("swar", None)),
        ("popcount, builtin popcount", n, popcount_case("builtin",
                                                        {"SWAR": 0, "CSA_LEVELS": 0})),
        ("popcount, no carry-save adders", n, popcount_case("nocsa", {"CSA_LEVELS": 0})),
        ("popcount, no column bands", n, popcount_case("noband", None, col_band_bytes=0)),
        ("correlate_binary (whole call)", n, binary_case),
        ("NumPy SGEMM (float32 0/1)", nf, sgemm_case),
        ("float OpenCL path (correlate)", nf, float_opencl_case),
    ]
    if not rt.is_cpu or args.quick:
        del cases[1:4]  # CPU-kernel variants (the GPU kernel uses the builtin)
    if args.quick:
        del cases[-1]
    first = {name: None for name, _, _ in cases}
    best = {name: float("inf") for name, _, _ in cases}
    for rnd in range(args.repeats + 1):
        for name, _, call in cases:
            t = call()
            if rnd == 0:
                first[name] = t
            else:
                best[name] = min(best[name], t)
    for c in counters.values():
        c.release()

    floor = host_popcount_floor()
    cores = os.cpu_count() or 1
    rows = []
    for name, frames, _ in cases:
        t = best[name]
        rows.append({"case": name, "frames": frames, "first_s": round(first[name], 4),
                     "best_s": round(t, 4), "frames_per_s": frames / t,
                     "word_ops_per_s": word_ops(frames) / t})
    best_float = max(r["frames_per_s"] for r in rows if r["case"].startswith(("NumPy", "float")))
    for r in rows:
        r["vs_best_float"] = r["frames_per_s"] / best_float

    print(f"# popcount correlation: two {s}x{s} ROIs ({p} x {p} pixel pairs), {n} frames "
          f"(float paths {nf}); device {rt.describe()}")
    print(f"# host {platform.processor() or platform.machine()}, {cores} cores; host popcount "
          f"floor (np.bitwise_count, 1 thread) {floor / 1e9:.2f} G words/s x {cores} cores = "
          f"{floor * cores / 1e9:.2f} G")
    print("| case | frames | first s | best s | frames/s | G word-ops/s | vs best float |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['case']} | {r['frames']} | {r['first_s']:.3f} | {r['best_s']:.3f} | "
              f"{r['frames_per_s']:.0f} | {r['word_ops_per_s'] / 1e9:.2f} | "
              f"{r['vs_best_float']:.2f}x |")
    if args.json:
        print(json.dumps({"size": s, "frames": n, "float_frames": nf, "device": rt.describe(),
                          "host_popcount_words_per_s": floor, "cores": cores, "rows": rows},
                         indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
