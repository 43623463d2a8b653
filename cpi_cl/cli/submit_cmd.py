"""``cpi-cl submit DATASET --z ... -o stack.exr --server URL``: refocus through the service.

The dataset is uploaded (resumably) unless one of the caller's datasets on the server already
has the file's sha256 (then that one is used; ``--reupload`` uploads anyway), the job submitted
with the same optics and plane flags as ``cpi-cl refocus``, its progress shown, and the result
downloaded in the format that the output's extension names.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from cpi_cl.cli.options import add_model_options, add_plane_options, add_unit_option
from cpi_cl.extras import require


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("submit", help="refocus a dataset on a cpi-cl service and download it")
    p.add_argument("dataset", help="dataset to upload: .npz, .h5/.hdf5, a Zarr v3 group "
                                   "(NAME.zarr folder, zipped on the way, or NAME.zarr.zip), or "
                                   "a dataset id with --dataset-id")
    p.add_argument("-o", "--output", required=True,
                   help="result file: .exr, .ome.tif, .ome.zarr.zip, .h5 or .npz")
    p.add_argument("--server", default=os.environ.get("CPI_CL_SERVER", "http://127.0.0.1:8765"),
                   help="service URL (default $CPI_CL_SERVER or http://127.0.0.1:8765)")
    p.add_argument("--token", default=None, help="bearer token (default $CPI_CL_TOKEN)")
    p.add_argument("--dataset-id", action="store_true",
                   help="DATASET is the id of a dataset already on the server")
    p.add_argument("--reupload", action="store_true",
                   help="upload the file even if one of your datasets on the server has the "
                        "same sha256 (default: reuse that dataset, nothing sent)")
    add_model_options(p)
    add_plane_options(p)
    add_unit_option(p, "length unit of the dataset's pitches and of all lengths given here "
                       "(--f, --z...), written into every result; overrides the unit the "
                       "dataset carries (nothing is rescaled). Default: the dataset's, or "
                       "unknown")
    p.add_argument("--no-correction", action="store_true",
                   help="skip step 9 (division by the refocused characteristic function)")
    p.add_argument("--interpolation", choices=("linear", "nearest"), default="linear",
                   help="how Gamma is sampled at the refocused detector coordinates: "
                        "linear (default: the two pixel centres around, weights 1-w "
                        "and w, per axis) or nearest (the closest pixel centre)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def inputs_from_args(args: argparse.Namespace, recorded=None) -> dict:
    """The service's ``inputs`` for the refocus flags (the same meanings: one request,
    :meth:`cpi_cl.request.requests.RefocusRequest.from_args`), less ``dataset``. ``recorded``:
    the dataset's own setup (:class:`~cpi_cl.model.setups.RecordedSetup`); when it applies
    (no setup flags) the inputs carry its optics but not its preset and flips, which the
    service takes from the same dataset and reports as ``setup_source: dataset``."""
    from cpi_cl.request.requests import RefocusRequest

    request = RefocusRequest.from_args(args, recorded).with_dataset(None)
    inputs = request.to_json()
    if request.setup_source == "dataset":
        for key in ("setup", "flip_a", "flip_b"):
            inputs.pop(key, None)
    return inputs


def local_setup(path: str):
    """The setup a local dataset file records (its headers only), or None."""
    from pathlib import Path

    from cpi_cl.files.dataset_files import extension, info_setup, inspect, kind_of

    p = Path(path)
    ext = extension(p.name)
    return info_setup(inspect(p, ext, kind_of(ext, {}), {}))


def run(args: argparse.Namespace) -> int:
    require("client")
    from cpi_cl.clients.client import Client, check_uploadable, format_for

    format_for(args.output)  # fail on a bad extension before any upload
    if os.path.exists(args.output) and not args.overwrite:
        raise FileExistsError(f"{args.output} exists (use --overwrite to replace it)")
    if not args.dataset_id:
        check_uploadable(args.dataset)  # a folder that is no Zarr group: refused before any request
        inputs = inputs_from_args(args, local_setup(args.dataset))
    client = Client(args.server, args.token)
    if args.dataset_id:
        from cpi_cl.files.dataset_files import info_setup

        inputs = inputs_from_args(args, info_setup(client.dataset(args.dataset)))
    reused = False
    if args.dataset_id:
        dataset = args.dataset
    else:
        dataset, reused = client.dataset_for(args.dataset, reuse=not args.reupload)
        if reused and not (args.quiet or args.json):
            print(f"dataset {dataset} on the server has the same sha256 as {args.dataset}; "
                  "not uploaded again (--reupload to send it anyway)", file=sys.stderr)
    job = client.submit(dataset, **inputs)
    status = client.wait(job, progress=not (args.quiet or args.json))
    path = client.download(job, args.output, overwrite=args.overwrite)
    summary = {"dataset": dataset, "reused": reused, "job": job, "status": status["status"],
               "output": str(path)}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"job {job} {status['status']}; wrote {path}")
    return 0
