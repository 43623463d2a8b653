"""``cpi-cl info FILE``: describe a stack, volume or dataset file the project writes."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info", help="describe a stack, volume or dataset file (planes, z range, pitches, values)",
        description="Describe any file cpi-cl writes (.exr, .ome.tif, .tif, .ome.zarr, "
                    ".ome.zarr.zip (the service's zipped store), .h5, .npz stacks; the "
                    "depth.tif depth map; .npz/.h5 datasets). Exit codes: 0 ok, 2 unreadable "
                    "or not a cpi-cl file.")
    p.add_argument("file", help="the file (or .ome.zarr folder) to describe")
    p.add_argument("--json", action="store_true", help="print the description as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cpi_cl.volumes.info import describe, summary_lines

    d = describe(args.file)
    if args.json:
        print(json.dumps(d))
    else:
        print("\n".join(summary_lines(d)))
    return 0
