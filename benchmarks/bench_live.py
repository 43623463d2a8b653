"""Live acquisition throughput and preview latency on loopback.

    .venv/bin/python benchmarks/bench_live.py [--side 64] [--frames 4096] [--block 256]
                                             [--planes 50] [--preview-every 1024]
                                             [--clm | --shape-a H W --shape-b H W]
                                             [--dtype uint16|bit1]

``--clm``: the correlation light-field microscope's shapes of BENCHMARKS.md (D_A 155 x 155, D_B
95 x 95: Gamma 0.87 GB float32, within the service's default live memory, sized from the
machine). ``--dtype bit1``: random 0/1 frames sent
bit-packed (the popcount path).

Starts ``cpi-cl serve --no-auth`` (no workers), creates an acquisition of two ``side x side``
uint16 detectors (0.2 mm pitch, the demo's optics, ``--planes`` planes 189-203 mm), and pushes
``--frames`` random frames in blocks of ``--block`` through :class:`cpi_cl.clients.live_client.
LiveSession` while an event-stream reader runs. Reported: frames/s ingested (pushes' wall time,
previews running meanwhile in the server), the time per block (merge + checkpoint + answer), and
per preview the server's ``latency_s`` (first frame of the preview acknowledged -> preview
ready) and the reader's (the block that completed the preview acknowledged -> its SSE event
read).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpi_cl.cli.service_demo import embedded_server  # noqa: E402
from cpi_cl.clients.live_client import LiveSession  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=64)
    ap.add_argument("--shape-a", type=int, nargs=2, metavar=("H", "W"))
    ap.add_argument("--shape-b", type=int, nargs=2, metavar=("H", "W"))
    ap.add_argument("--clm", action="store_true", help="--shape-a 155 155 --shape-b 95 95")
    ap.add_argument("--dtype", choices=("uint16", "bit1"), default="uint16")
    ap.add_argument("--frames", type=int, default=4096)
    ap.add_argument("--block", type=int, default=256)
    ap.add_argument("--planes", type=int, default=50)
    ap.add_argument("--preview-every", type=int, default=1024)
    ap.add_argument("--checkpoint-seconds", type=float, default=30.0,
                    help="the acquisition's checkpoint_seconds (0: checkpoint every block)")
    ap.add_argument("--offline", action="store_true",
                    help="then also time `cpi-cl correlate` of the same frames as a whole "
                         "process (the rate live ingest is compared with)")
    ap.add_argument("--quiet-previews", type=int, default=2,
                    help="then this many blocks of --preview-every frames, each pushed alone "
                         "after the previous preview: latency without ingest running")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    n, side = args.frames, args.side
    sa = [155, 155] if args.clm else list(args.shape_a or (side, side))
    sb = [95, 95] if args.clm else list(args.shape_b or (side, side))
    if args.dtype == "bit1":
        a = rng.random((n, *sa)) < 0.3
        b = rng.random((n, *sb)) < 0.3
    else:
        a = rng.integers(900, 1100, (n, *sa), dtype=np.uint16)
        b = rng.integers(900, 1100, (n, *sb), dtype=np.uint16)
    gamma_bytes = 4 * int(np.prod(sa)) * int(np.prod(sb))
    geometry = {"shape_a": sa, "shape_b": sb, "dtype": args.dtype,
                "pitch_a": 0.2, "pitch_b": 0.2, "unit": "mm",
                "optics": {"model": "arbitrary-planes", "f": 100.0, "za": 210.0, "zb": 190.0},
                "z": [float(z) for z in np.linspace(189.0, 203.0, args.planes)],
                "aperture": 50.0, "flip_b": "y", "preview_every": args.preview_every,
                "max_block_frames": args.block, "checkpoint_seconds": args.checkpoint_seconds}
    with tempfile.TemporaryDirectory() as tmp, embedded_server(Path(tmp), workers=0) as url:
        s = LiveSession(url, "", geometry, finish_on_exit=False).open()
        acked: dict[int, float] = {}
        seen: list[tuple[float, dict]] = []
        want = (n // args.preview_every) * args.preview_every

        def read() -> None:
            for kind, doc in s.events(timeout=600):
                if kind == "preview":
                    seen.append((time.perf_counter(), doc))
                    if doc["frames"] >= want:
                        return

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        time.sleep(0.5)
        per_block = []
        t0 = time.perf_counter()
        for k0 in range(0, n, args.block):
            t = time.perf_counter()
            s.push(a[k0:k0 + args.block], b[k0:k0 + args.block])
            acked[s.frames] = time.perf_counter()
            per_block.append(time.perf_counter() - t)
        wall = time.perf_counter() - t0
        reader.join(600)
        quiet = []
        for _ in range(args.quiet_previews):
            k = rng.integers(0, n - args.preview_every + 1)
            s.push(a[k:k + args.preview_every], b[k:k + args.preview_every])
            t_ack = time.perf_counter()
            for kind, doc in s.events(timeout=600):
                if kind == "preview" and doc["frames"] == s.frames:
                    quiet.append({"client_s": round(time.perf_counter() - t_ack, 3),
                                  "refocus_s": doc["seconds"]})
                    break
        s.close()
        offline = offline_rate(Path(tmp), a, b, args.dtype) if args.offline else None
    warm = warm_refocus_seconds(geometry)
    client_lat = [t - acked[d["frames"]] for t, d in seen if d["frames"] in acked]
    out = {
        "shape_a": sa, "shape_b": sb, "dtype": args.dtype,
        "gamma_mib": round(gamma_bytes / 2**20, 1), "planes": args.planes,
        "frames": n, "block": args.block, "preview_every": args.preview_every,
        "ingest_frames_per_s": round(n / wall, 1),
        "block_seconds_median": round(statistics.median(per_block), 4),
        "previews": len(seen),
        "preview_refocus_s_median": round(statistics.median(d["seconds"] for _, d in seen), 3)
        if seen else None,
        "server_latency_s": [d["latency_s"] for _, d in seen],
        "client_latency_s": [round(x, 3) for x in client_lat],
        "quiet_latency": quiet,
        "checkpoint_seconds": args.checkpoint_seconds,
        "offline_frames_per_s": offline,
        "warm_refocus_s": warm,
        "live_vs_offline": None if offline is None else round(n / wall / offline, 2),
    }
    print(json.dumps(out, indent=1))
    return 0


def warm_refocus_seconds(geometry: dict) -> float:
    """Best of 3 applies of the previews' own operator (same engine, same planes, built once)
    to a Gamma of the acquisition's shape: the warm refocus a preview's latency is compared
    with."""
    from cpi_cl.server.live.inputs import LiveRequest, layouts_of, pair, plan_of
    from cpi_cl.server.live.previews import Previewer

    from cpi_cl.files.dataset_files import header_dataset

    req = LiveRequest(**geometry)
    la, lb = layouts_of(req)
    template = header_dataset({
        "shape": [*la.shape, *lb.shape], "pitch_a": list(la.pitch), "pitch_b": list(lb.pitch),
        "offset_a": list(pair(req.offset_a)), "offset_b": list(pair(req.offset_b))})
    previewer = Previewer("auto", template, plan_of(req))
    gamma = np.random.default_rng(1).random(tuple(template.gamma.shape), dtype=np.float32)
    times = []
    for _ in range(4):  # the first builds the operator
        t = time.perf_counter()
        previewer.apply(gamma)
        times.append(time.perf_counter() - t)
    return round(min(times[1:]), 3)


def offline_rate(folder: Path, a: np.ndarray, b: np.ndarray, dtype: str) -> float:
    """Frames/s of ``cpi-cl correlate`` of ``a`` and ``b`` (saved as .npy; bit1: packed rows)
    timed as a whole process, start-up and hashing included: what a user pays."""
    fa, fb, out = folder / "a.npy", folder / "b.npy", folder / "offline.h5"
    extra = []
    if dtype == "bit1":
        if a.shape[-1] != b.shape[-1]:
            raise SystemExit("--offline with bit1 needs detectors of one width")
        np.save(fa, np.packbits(a, axis=-1))
        np.save(fb, np.packbits(b, axis=-1))
        extra = ["--bit-packed", str(a.shape[-1])]
    else:
        np.save(fa, a)
        np.save(fb, b)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "correlate", str(fa), str(fb),
                    "-o", str(out), "--overwrite", *extra], check=True,
                   stdout=subprocess.DEVNULL)
    return round(a.shape[0] / (time.perf_counter() - t), 1)


if __name__ == "__main__":
    sys.exit(main())
