"""``cpi-cl refocus DATASET -o OUT``: refocus a dataset into a stack file."""

from __future__ import annotations

import argparse
import json
import time

from cpi_cl.cli.options import (
    add_engine_option,
    add_model_options,
    add_plane_options,
    add_unit_option,
)
from cpi_cl.cli.progress import plane_progress
from cpi_cl.files.dataset import load_dataset
from cpi_cl.model.units import symbol
from cpi_cl.refocus import make_engine, refocus_stack
from cpi_cl.request.requests import RefocusRequest
from cpi_cl.volumes.outputs import output_format, write_stack


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("refocus", help="refocus a correlation dataset into a z-stack")
    p.add_argument("dataset", help="dataset file (.npz or .h5: gamma, pitch_a, pitch_b, ...)")
    p.add_argument(
        "-o", "--output", required=True, help="stack file; the extension picks the format"
    )
    add_model_options(p)
    add_plane_options(p)
    add_unit_option(p, "length unit of the dataset's pitches and of all lengths given here "
                       "(--f, --z...), written into every output; overrides the unit the "
                       "dataset carries (nothing is rescaled). Default: the dataset's, or "
                       "unknown")
    p.add_argument(
        "--no-correction",
        action="store_true",
        help="skip step 9 (division by the refocused characteristic function)",
    )
    p.add_argument("--interpolation", choices=("linear", "nearest"), default="linear",
                   help="how Gamma is sampled at the refocused detector coordinates: "
                        "linear (default: the two pixel centres around, weights 1-w "
                        "and w, per axis) or nearest (the closest pixel centre)")
    add_engine_option(p)
    p.add_argument("--memory-budget", metavar="SIZE",
                   help="bytes the refocus may allocate, host and device together, e.g. 512M, "
                        "4G (as correlate's flag); a Gamma larger than fits is streamed through "
                        "the device in slabs. Default: half the available host memory (at most "
                        "80%% of a GPU's memory); -v/--json print the choice")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="print the memory plan (budget, in-core or slabs, Gamma reads)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    from cpi_cl.engines.budget import ONE_SHOT_H_BUDGET
    from cpi_cl.system.memory import parse_size

    output_format(args.output)  # fail on a bad extension before any work
    budget = parse_size(args.memory_budget) if args.memory_budget else None
    # one refocus per process: the smaller stage-1 batch lowers the peak, which matters
    # here more than the per-call time of an engine that is not kept
    options = {} if args.engine == "reference" else {"memory_budget": budget,
                                                     "h_budget_bytes": ONE_SHOT_H_BUDGET}
    engine = make_engine(args.engine, **options)
    # mapped or lazy, never read whole up front: the engine's one pass over Gamma copies it from
    # the file's pages (or slab by slab from HDF5/Zarr chunks) into its device layout, checks
    # it finite and hashes it (in a thread, beside the copy), so the process never holds a
    # second copy (issue 13). A Gamma larger than the budget is streamed in slabs (C1); a
    # digest remembered for the same unchanged file is not computed again
    lazy = args.engine != "reference"
    ds = load_dataset(args.dataset, mmap=True, lazy=lazy)
    if args.unit is not None:
        ds = ds.with_unit(args.unit)
    # without setup flags the dataset's recorded setup applies (its preset, flips, optics)
    request = RefocusRequest.from_args(args, ds.setup)
    plan = request.to_plan(ds.four_d)
    update, close = plane_progress(len(plan.planes), enabled=not (args.quiet or args.json))
    t0 = time.perf_counter()
    try:
        stack = refocus_stack(ds, plan, engine, progress=update)
    finally:
        close()
    elapsed = time.perf_counter() - t0
    path = write_stack(args.output, stack, overwrite=args.overwrite)
    summary = {
        "output": str(path),
        "planes": len(stack),
        "engine": stack.meta["engine"],
        "device": stack.meta["device"],
        "unit": ds.unit,
        "setup_source": request.setup_source,
        "setup": setup_summary(request),
        "seconds": round(elapsed, 4),
        "shapes": [list(p.image.shape) for p in stack.planes],
    }
    memory = getattr(engine, "last_memory_plan", None)
    if memory is not None:
        summary["memory"] = memory.as_dict()
    if args.json:
        print(json.dumps(summary))
    else:
        if args.verbose and memory is not None:
            how = ("in core" if memory.in_core else
                   f"{memory.n_slabs} slabs of {memory.slab_rows} rows, {memory.loop_order}")
            print(f"memory budget {memory.budget / 2**20:.0f} MiB ({memory.budget_source}): "
                  f"{how}, {memory.n_batches} batch(es) of planes, gamma read "
                  f"{memory.gamma_reads:.2f} times, planned peak "
                  f"{memory.peak_bytes / 2**20:.0f} MiB")
        print(setup_line(request))
        print(f"refocused {len(stack)} planes in {elapsed:.2f} s on {summary['device']}")
        print(f"wrote {path} (lengths in {symbol(ds.unit)})")
    return 0


def setup_summary(request: RefocusRequest) -> dict:
    """The setup a refocus used: ``setup`` (preset or None), ``optics`` (model name),
    ``flip_a``/``flip_b`` (``none`` when not mirrored)."""
    o = request.orientation
    return {"setup": request.setup, "optics": request.optics.name,
            "flip_a": "".join(o.flip_a) or "none", "flip_b": "".join(o.flip_b) or "none"}


def setup_line(request: RefocusRequest) -> str:
    """Where the refocus's setup came from, for people."""
    s = setup_summary(request)
    what = (f"--setup {s['setup']}" if s["setup"] else f"--optics {s['optics']}") + (
        f", flip-a {s['flip_a']}, flip-b {s['flip_b']}")
    if request.setup_source == "dataset":
        return f"setup from the dataset: {what}"
    if request.setup_source == "none":
        return ("the dataset records no setup and none was given: orientation unknown, "
                f"nothing flipped (--optics {s['optics']}; docs/setups.md)")
    return f"setup from the flags: {what}"
