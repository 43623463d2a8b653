"""``cpi-cl demo``: the main job on the embedded default (simulate, refocus, write, report)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from cpi_cl.cli.options import add_engine_option
from cpi_cl.cli.progress import plane_progress
from cpi_cl.errors import CPIError
from cpi_cl.extras import require
from cpi_cl.files.dataset import save_dataset_npz
from cpi_cl.refocus import refocus_stack
from cpi_cl.scenes.demo import demo_dataset, demo_plan
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.previews import write_previews

#: seconds between the live demo's blocks when someone may be watching the page
LIVE_PACE = 2.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate a CPI scene, refocus a stack, write it out")
    p.add_argument("--out", default="cpi-cl-demo", help="output folder (default: cpi-cl-demo)")
    p.add_argument("--size", type=int, default=48, help="pixels per detector side (default 48)")
    add_engine_option(p)
    p.add_argument("--json", action="store_true")
    p.add_argument("--service", action="store_true",
                   help="run the job through an embedded cpi-cl service (upload, submit, EXR)")
    p.add_argument("--live", action="store_true",
                   help="a simulated live acquisition on an embedded service: frames pushed "
                   "block by block, the page shows the planes sharpen (prints its address)")
    p.add_argument("--blocks", type=int, default=8, help="--live: frame blocks (default 8)")
    p.add_argument("--block", type=int, default=128, help="--live: frames per block "
                   "(default 128)")
    p.add_argument("--hold", type=float, default=0.0, metavar="SECONDS",
                   help="--live: keep the server up this long after the acquisition, to look "
                   "at the page (default 0)")
    p.add_argument("--pace", type=float, default=None, metavar="SECONDS",
                   help="--live: seconds between blocks, to watch the volume form on the page "
                   f"(default {LIVE_PACE:g}; 0 with --json)")
    p.add_argument("--port", type=int, default=None,
                   help="--live, --service: the embedded server's port on 127.0.0.1 "
                   "(default: a free one)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "live", False) or getattr(args, "service", False):
        require("service")  # the embedded server
        require("client")  # and the client that talks to it
    if getattr(args, "live", False):
        from cpi_cl.cli.live_demo import run_live_demo

        if args.blocks < 1 or args.block < 1:
            raise CPIError("--blocks and --block must be >= 1")
        pace = args.pace if args.pace is not None else (0.0 if args.json else LIVE_PACE)
        if not pace >= 0 or not args.hold >= 0:
            raise CPIError("--pace and --hold must be >= 0 seconds")
        size = args.size if args.size != 48 else 16  # the live default: 16² detectors
        summary = run_live_demo(args.out, size, args.blocks, args.block, hold=args.hold, seed=0,
                                say=(lambda _line: None) if args.json else print,
                                port=args.port, pace=pace)
        print(json.dumps(summary) if args.json else
              f"pushed {summary['frames']} frames in {summary['seconds']:.2f} s; wrote "
              f"{summary['saved']} (the acquired Gamma: cpi-cl refocus or cpi-cl info it)")
        return 0
    if getattr(args, "service", False):
        from cpi_cl.cli.service_demo import run_demo_via_service

        summary = run_demo_via_service(args.out, args.size, progress=not args.json,
                                       port=args.port)
        print(json.dumps(summary) if args.json else
              f"wrote {summary['dataset']} (the simulated dataset) and {summary['output']} (the "
              f"stack, refocused by job {summary['job']} of the embedded service) in "
              f"{summary['seconds']:.2f} s")
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ds = demo_dataset(args.size)
    t_sim = time.perf_counter() - t0
    dataset_path = save_dataset_npz(out / "dataset.npz", ds)
    plan = demo_plan()
    update, close = plane_progress(len(plan.planes), enabled=not args.json)
    t0 = time.perf_counter()
    try:
        stack = refocus_stack(ds, plan, args.engine, progress=update)
    finally:
        close()
    t_ref = time.perf_counter() - t0
    written = [write_stack(out / n, stack, overwrite=True) for n in ("stack.npz", "stack.exr")]
    written += write_previews(stack, out / "previews", overwrite=True)
    summary = {
        "dataset": str(dataset_path),
        "gamma_shape": list(ds.gamma.shape),
        "planes": len(stack),
        "z": [p.z for p in stack.planes],
        "engine": stack.meta["engine"],
        "device": stack.meta["device"],
        "simulate_seconds": round(t_sim, 3),
        "refocus_seconds": round(t_ref, 3),
        "outputs": [str(p) for p in written],
    }
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"simulated gamma {tuple(ds.gamma.shape)} in {t_sim:.2f} s -> {dataset_path}")
    print(
        f"refocused {len(stack)} planes (z = {plan.planes[0].z:g} ... {plan.planes[-1].z:g} mm) "
        f"in {t_ref:.2f} s on {summary['device']}"
    )
    for p in written[:2]:
        print(f"wrote {p.resolve()}")
    print(f"wrote {len(written) - 2} previews to {(out / 'previews').resolve()}")
    return 0
