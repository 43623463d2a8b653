"""``cpi-cl rechunk IN OUT``: convert a Gamma dataset to chunked HDF5 or Zarr v3, streaming.

IN: ``.npz``, ``.h5``/``.hdf5`` (any layout, e.g. a contiguous ``cpi-cl correlate`` file of an
older version) or a Zarr v3 group (``.zarr`` directory, ``.zarr.zip``); OUT: ``.h5`` or
``.zarr``/``.zarr.zip`` (:mod:`cpi_cl.files.rechunk`). Memory is bounded by ``--memory-budget``, not
by Gamma.
"""

from __future__ import annotations

import argparse
import json


def _chunks(text: str) -> tuple[int, ...]:
    try:
        v = tuple(int(s) for s in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}"
                                         ) from exc
    if not v or min(v) < 1:
        raise argparse.ArgumentTypeError(f"chunk sizes must be positive, got {text!r}")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    from cpi_cl.files.rechunk import COMPRESSIONS

    p = sub.add_parser(
        "rechunk", help="convert a Gamma dataset (npz/HDF5/Zarr) to chunked HDF5 or Zarr v3",
        description="Copy a Gamma dataset into chunked HDF5 (.h5) or a Zarr v3 group (.zarr, "
                    ".zarr.zip), slab by slab along Gamma's first axis (ya of [ya, xa, yb, xb], "
                    "xa of [xa, xb]) with bounded memory. Default chunks: whole rows of the "
                    "first axis, ~4 MiB each (what a streamed refocus reads). Metadata of a "
                    "cpi-cl correlate file is copied to an .h5 output; a Zarr output keeps the "
                    "refocusing part (pitches, offsets, unit).")
    p.add_argument("input", metavar="IN", help="dataset: .npz, .h5/.hdf5, .zarr or .zarr.zip")
    p.add_argument("output", metavar="OUT", help="output: .h5, .zarr (folder) or .zarr.zip")
    p.add_argument("--chunks", type=_chunks, metavar="C0,C1,...",
                   help="chunk shape, one size per axis of Gamma (clipped to its shape)")
    p.add_argument("--compression", choices=COMPRESSIONS, default="none",
                   help="none (default), gzip (HDF5 deflate+shuffle, Zarr gzip), zstd (Zarr)")
    p.add_argument("--level", type=int, help="compression level")
    p.add_argument("--memory-budget", metavar="SIZE", default="256M",
                   help="bytes of Gamma held at a time, about 3 slabs (default 256M)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cpi_cl.files.rechunk import rechunk
    from cpi_cl.system.memory import parse_size

    rep = rechunk(args.input, args.output, chunks=args.chunks, compression=args.compression,
                  level=args.level, memory_budget=parse_size(args.memory_budget),
                  overwrite=args.overwrite)
    if args.json:
        print(json.dumps(rep.as_dict()))
    else:
        print(f"wrote {rep.path}: {rep.format} gamma {rep.shape}, chunks {rep.chunks}, "
              f"{rep.compression}; {rep.slabs} slabs of {rep.slab_rows} rows; sha256 "
              f"{rep.sha256}")
    return 0
