"""``cpi-cl optics``: print alpha, beta, p1, p2, FOV, dx, dt per plane for a setup."""

from __future__ import annotations

import argparse
import json

from cpi_cl.cli.options import (
    add_model_options,
    add_plane_options,
    add_unit_option,
    pair,
    plan_from_args,
    shape,
)
from cpi_cl.files.dataset import Dataset, load_dataset
from cpi_cl.model.planes import plane_layout


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("optics", help="print the refocusing geometry of each plane")
    add_model_options(p)
    add_plane_options(p)
    g = p.add_argument_group("detectors (or give --dataset)")
    g.add_argument("--dataset", help="take detector sizes, pitches and offsets from this file")
    g.add_argument("--shape-a", type=shape, help="D_A pixels: N (1D) or NY,NX")
    g.add_argument("--shape-b", type=shape, help="D_B pixels: N (1D) or NY,NX")
    g.add_argument("--pitch-a", type=pair, help="D_A pixel pitch (or y,x)")
    g.add_argument("--pitch-b", type=pair, help="D_B pixel pitch (or y,x)")
    g.add_argument("--offset-a", type=pair, default=(0.0, 0.0))
    g.add_argument("--offset-b", type=pair, default=(0.0, 0.0))
    add_unit_option(p, "length unit of the pitches and offsets, and so of z, FOV, dx and dt in "
                       "the table; default: the dataset's (--dataset), else unknown")
    p.add_argument("--json", action="store_true",
                   help="a JSON list, one object per plane (with its length unit)")
    p.set_defaults(func=run)


def _detectors(args: argparse.Namespace) -> Dataset:
    import numpy as np

    from cpi_cl.errors import CPIError

    if args.dataset:
        return load_dataset(args.dataset)
    if not (args.shape_a and args.shape_b and args.pitch_a and args.pitch_b):
        raise CPIError("give --shape-a, --shape-b, --pitch-a and --pitch-b (or --dataset)")
    if len(args.shape_a) != len(args.shape_b):
        raise CPIError("--shape-a and --shape-b must both be N or both NY,NX")
    if len(args.shape_a) == 1:
        dims = (args.shape_a[0], args.shape_b[0])
    else:
        dims = (args.shape_a[0], args.shape_a[1], args.shape_b[0], args.shape_b[1])
    # geometry only: a broadcast zero array stands in for gamma (no memory is used)
    gamma = np.broadcast_to(np.float32(0), dims)
    return Dataset(gamma, args.pitch_a, args.pitch_b, args.offset_a, args.offset_b)


def _axis_info(grid, p1, p2) -> dict:
    co = grid.coefficients
    return {
        "alpha": co.alpha,
        "beta": co.beta,
        "p1": p1,
        "p2": p2,
        "c": co.c,
        "d": co.d,
        "fov": grid.fov,
        "dx": grid.dx,
        "dt": grid.dt,
        "n_x": grid.n_x,
        "n_t": grid.n_t,
        "t_span": grid.t_span,
    }


def run(args: argparse.Namespace) -> int:
    ds = _detectors(args)
    for name in ("pitch_a", "pitch_b"):
        if min(getattr(ds, name)) <= 0:
            from cpi_cl.errors import CPIError

            raise CPIError(f"{name} must be positive")
    from cpi_cl.model.units import UNKNOWN, symbol

    unit = args.unit or (ds.unit if args.dataset else UNKNOWN)
    plan = plan_from_args(args, four_d=ds.four_d)
    rows = []
    for spec in plan.planes:
        lay = plane_layout(ds, spec, plan.aperture)
        p1, p2 = _aperture_p(args, plan, spec.x)
        row = {"z": spec.z, "unit": unit, **_axis_info(lay.gx, p1, p2)}
        if lay.gy is not None:
            py1, py2 = _aperture_p(args, plan, spec.y, axis="y")
            row["y"] = _axis_info(lay.gy, py1, py2)
        rows.append(row)
    if args.json:
        print(json.dumps(rows))
        return 0
    # z, FOV, dx and dt are lengths in the unit of the pitches; alpha, beta, p1, p2 are ratios
    lengths = ("z", "FOV", "dx", "dt")
    label = "" if unit == UNKNOWN else f" ({symbol(unit)})"
    names = (("z", 10), ("alpha", 10), ("beta", 10), ("p1", 9), ("p2", 9), ("FOV", 10),
             ("dx", 10), ("dt", 10), ("M", 6), ("N_t", 6))
    print(" ".join(f"{n + (label if n in lengths else ''):>{w}}" for n, w in names))
    for r in rows:
        z = "-" if r["z"] is None else f"{r['z']:.4g}"
        p1 = "-" if r["p1"] is None else f"{r['p1']:.4g}"
        p2 = "-" if r["p2"] is None else f"{r['p2']:.4g}"
        print(
            f"{z:>10} {r['alpha']:>10.5g} {r['beta']:>10.5g} {p1:>9} {p2:>9} {r['fov']:>10.5g} "
            f"{r['dx']:>10.5g} {r['dt']:>10.5g} {r['n_x']:>6} {r['n_t']:>6}"
        )
    if unit == UNKNOWN:
        print("(z, FOV, dx, dt in the unit of the pitches, which none gave: --unit names it)")
    return 0


def _aperture_p(args, plan, co, axis: str = "x"):
    """p1, p2 of this axis: from the aperture, the model, or the explicit flags."""
    ap = plan.aperture
    if ap is not None:
        return (ap.p1_x, ap.p2_x) if axis == "x" else (ap.p1_y, ap.p2_y)
    from cpi_cl.request.requests import model_from_args, orientation_from_args

    if args.p1 is not None:
        p = (args.p1, args.p2)
    else:
        model = model_from_args(args)
        if model is None:
            return None, None
        p = model.aperture_coefficients()
    sa, sb = orientation_from_args(args).signs(axis)
    return sa * p[0], sb * p[1]
