"""Refocus plans from the options of a request: the ``cpi-cl refocus`` flags, or the same fields
of a service job or batch manifest, as one attribute object (an ``argparse.Namespace``).

The attributes are the argparse destinations of :func:`cpi_cl.cli.options.add_model_options`
and :func:`cpi_cl.cli.options.add_plane_options`: ``optics`` (model name or None), ``f``,
``za``, ``zb``, ``ma``, ``mb``, ``alpha``, ``beta``, ``p1``, ``p2``, ``flip_a``, ``flip_b``
(tuples of axes), ``z`` (list) or ``z_range`` (start, stop, step; stop inclusive),
``transform`` or ``c`` and ``d``, ``aperture``, and optionally ``interpolation``,
``no_correction`` and ``grid_origin``. Lengths are in the dataset's unit; errors name the CLI
flags (the service answers them as they are).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.optics import (
    MAX_PLANES,
    ArbitraryPlanes,
    CorrelationLightFieldMicroscope,
    Orientation,
    RefocusPlan,
    plan_from_coefficients,
    plan_from_model,
)


def z_values(args: argparse.Namespace) -> list[float] | None:
    if args.z is not None and args.z_range is not None:
        raise CPIError("give either --z or --z-range, not both")
    if args.z_range is not None:
        start, stop, step = args.z_range
        if step == 0 or (stop - start) / step < 0:
            raise CPIError(f"--z-range {start} {stop} {step} gives no planes")
        n = int(np.floor((stop - start) / step + 1e-9)) + 1
        if n > MAX_PLANES:
            raise CPIError(f"--z-range gives {n} planes (limit {MAX_PLANES})")
        return [start + i * step for i in range(n)]
    return args.z


def model_from_args(args: argparse.Namespace):
    name = args.optics or (
        "explicit"
        if args.alpha is not None
        else "clm"
        if args.ma is not None
        else "arbitrary-planes"
    )
    if name == "arbitrary-planes":
        missing = [f"--{k}" for k in ("f", "za", "zb") if getattr(args, k) is None]
        if missing:
            raise CPIError(f"--optics arbitrary-planes needs {' '.join(missing)}")
        return ArbitraryPlanes(args.f, args.za, args.zb)
    if name == "clm":
        missing = [f"--{k}" for k in ("f", "ma", "mb") if getattr(args, k) is None]
        if missing:
            raise CPIError(f"--optics clm needs {' '.join(missing)}")
        return CorrelationLightFieldMicroscope(args.f, args.ma, args.mb)
    return None


def plan_from_args(args: argparse.Namespace, *, four_d: bool) -> RefocusPlan:
    """The refocus plan described by the model, plane, transform and aperture flags."""
    if (args.c is None) != (args.d is None):
        raise CPIError("--c and --d go together")
    p = None
    if args.p1 is not None or args.p2 is not None:
        if args.p1 is None or args.p2 is None:
            raise CPIError("--p1 and --p2 go together")
        p = (args.p1, args.p2)
    orientation = Orientation(tuple(args.flip_a), tuple(args.flip_b))
    common = dict(
        aperture_radius=args.aperture,
        p=p,
        orientation=orientation,
        four_d=four_d,
        interpolation=getattr(args, "interpolation", "linear"),
        correction=not getattr(args, "no_correction", False),
    )
    model = model_from_args(args)
    if model is None:
        if args.alpha is None or args.beta is None:
            raise CPIError("explicit coefficients need both --alpha and --beta")
        transform = (
            (args.c, args.d)
            if args.c is not None
            else (args.transform or ("aperture" if p is not None else "shear-a"))
        )
        return _with_grid_origin(plan_from_coefficients(
            args.alpha, args.beta, z=z_values(args), transform=transform, **common
        ), args)
    z = z_values(args)
    if z is None:
        raise CPIError("give the planes with --z Z1,Z2,... or --z-range START STOP STEP")
    transform = (args.c, args.d) if args.c is not None else (args.transform or "aperture")
    return _with_grid_origin(plan_from_model(model, z, transform=transform, **common), args)


def _with_grid_origin(plan: RefocusPlan, args: argparse.Namespace) -> RefocusPlan:
    origin = getattr(args, "grid_origin", None) or "centre"
    return plan if origin == plan.grid_origin else dataclasses.replace(plan, grid_origin=origin)
