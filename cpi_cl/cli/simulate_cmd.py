"""``cpi-cl simulate -o DATASET``: a simulated CPI dataset (eq. 3 with pixel integration).

The dataset records the setup it simulates (``setup``: the preset, optics model with its
lengths, flips and aperture radius; ``docs/dataset-format.md``), so that ``cpi-cl refocus``
without setup flags refocuses it as it was simulated.
"""

from __future__ import annotations

import argparse
import json

from cpi_cl.cli.options import (
    add_model_options,
    add_unit_option,
    float_list,
    pair,
    shape,
)
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import save_dataset_npz
from cpi_cl.model.optics import plan_from_model
from cpi_cl.model.units import symbol
from cpi_cl.request.requests import (
    model_from_args,
    orientation_from_args,
    setup_record_from_args,
)
from cpi_cl.scenes.simulate import PROFILES, Layer, simulate


def layer_spec(text: str) -> tuple[float, str, list[float]]:
    """``Z:KIND[:P1,P2,...]``, e.g. ``195:slits`` or ``200:slits:0.2,1.0,3``."""
    parts = text.split(":")
    if len(parts) < 2 or parts[1] not in PROFILES:
        raise argparse.ArgumentTypeError(
            f"layer must be Z:KIND[:PARAMS] with KIND in {sorted(PROFILES)}, got {text!r}"
        )
    try:
        z = float(parts[0])
        params = float_list(parts[2]) if len(parts) > 2 and parts[2] else []
    except (ValueError, argparse.ArgumentTypeError) as exc:
        raise argparse.ArgumentTypeError(f"bad layer {text!r}: {exc}") from exc
    return z, parts[1], params


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate a CPI correlation dataset")
    p.add_argument("-o", "--output", required=True, help="dataset file (.npz)")
    add_model_options(p)
    p.add_argument(
        "--layer",
        type=layer_spec,
        action="append",
        required=True,
        help="an object Z:KIND[:PARAMS] (repeat for a 3D scene); KIND: "
        + ", ".join(sorted(PROFILES)),
    )
    p.add_argument("--shape-a", type=shape, required=True, help="D_A pixels: N (2D gamma) or NY,NX")
    p.add_argument("--shape-b", type=shape, required=True, help="D_B pixels: N or NY,NX")
    p.add_argument("--pitch-a", type=pair, required=True,
                   help="D_A pixel pitch: P or PY,PX (in the length unit of all lengths)")
    p.add_argument("--pitch-b", type=pair, required=True,
                   help="D_B pixel pitch: P or PY,PX")
    add_unit_option(p, "the length unit of every length given (--f, --za, --pitch-a, layer "
                       "positions...), recorded in the dataset. Default: unknown")
    p.add_argument("--aperture", type=float, metavar="RADIUS", help="limiting aperture radius")
    p.add_argument("--supersample", type=int, default=2, help="sub-samples per pixel axis")
    p.add_argument("--noise", type=float, default=0.0, help="gaussian noise, relative to max")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the --noise generator (default 0: the same noise each run)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--json", action="store_true")
    # no --alpha/--beta here: explicit coefficients describe a refocus, not a setup to simulate
    p.set_defaults(func=run, alpha=None)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    out = Path(args.output)
    if out.suffix.lower() != ".npz":
        raise CPIError("simulate writes .npz datasets")
    if out.exists() and not args.overwrite:
        raise FileExistsError(f"{out} exists (use --overwrite to replace it)")
    no_model = all(getattr(args, k) is None
                   for k in ("optics", "setup", "f", "za", "zb", "ma", "mb"))
    model = None if no_model else model_from_args(args)
    if model is None:
        raise CPIError("simulate needs an optics model: --optics arbitrary-planes --f F --za ZA "
                       "--zb ZB, or --optics clm --f F --ma MA --mb MB")
    orientation = orientation_from_args(args)
    record = setup_record_from_args(args, args.aperture)
    layers = [
        Layer(PROFILES[kind](*params), *model.coefficients(z), z=z)
        for z, kind, params in args.layer
    ]
    aperture = None
    if args.aperture is not None:
        if (args.p1 is None) != (args.p2 is None):
            raise CPIError("--p1 and --p2 go together")
        p = None if args.p1 is None else (args.p1, args.p2)
        # the aperture of a refocus plan of this setup: one sign rule for both (optics.py)
        aperture = plan_from_model(model, [args.layer[0][0]], aperture_radius=args.aperture, p=p,
                                   orientation=orientation,
                                   four_d=len(args.shape_a) == 2).aperture
    ds = simulate(
        layers,
        args.shape_a,
        args.shape_b,
        args.pitch_a,
        args.pitch_b,
        aperture=aperture,
        orientation=orientation,
        supersample=args.supersample,
        noise=args.noise,
        seed=args.seed,
        unit=args.unit,
    )
    path = save_dataset_npz(out, ds.with_setup(record))
    if args.json:
        print(json.dumps({"output": str(path), "gamma_shape": list(ds.gamma.shape),
                          "unit": ds.unit, "setup": record.to_json()}))
    else:
        print(f"wrote {path} (gamma {tuple(ds.gamma.shape)}, lengths in {symbol(ds.unit)}; "
              f"setup {record.describe()})")
    return 0
