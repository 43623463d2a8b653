"""Command-line options shared by commands: optics model, planes, transform, aperture.

Numbers may be negative; use the ``=`` form for them (``--alpha=-0.3,0.2``).
"""

from __future__ import annotations

import argparse

from cpi_cl.model.geometry import GRID_ORIGINS
from cpi_cl.model.optics import MODELS as OPTICS_MODELS
from cpi_cl.model.optics import TRANSFORMS, RefocusPlan
from cpi_cl.model.setups import SETUPS
from cpi_cl.request.requests import RefocusRequest

MODELS = (*OPTICS_MODELS, "explicit")


def float_list(text: str) -> list[float]:
    """``"1,2.5,-3"`` -> ``[1.0, 2.5, -3.0]``."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from exc
    if not values:
        raise argparse.ArgumentTypeError("empty list")
    return values


def pair(text: str) -> tuple[float, float]:
    """``"0.2"`` -> ``(0.2, 0.2)``; ``"0.2,0.3"`` -> ``(y, x) = (0.2, 0.3)``."""
    v = float_list(text)
    if len(v) == 1:
        return (v[0], v[0])
    if len(v) == 2:
        return (v[0], v[1])
    raise argparse.ArgumentTypeError(f"expected one number or a 'y,x' pair, got {text!r}")


def shape(text: str) -> tuple[int, ...]:
    """``"50"`` -> ``(50,)``; ``"64,48"`` -> ``(ny, nx) = (64, 48)``."""
    try:
        v = tuple(int(s) for s in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected 'n' or 'ny,nx', got {text!r}") from exc
    if len(v) not in (1, 2) or min(v) < 1:
        raise argparse.ArgumentTypeError(f"expected 'n' or 'ny,nx' positive, got {text!r}")
    return v


def flip_axes(text: str) -> tuple[str, ...]:
    """``--flip-a``/``--flip-b``: ``x``, ``y``, ``xy`` -> the axes; ``none`` -> ``()`` (no
    mirror, over a ``--setup``'s)."""
    if text.strip().lower() == "none":
        return ()
    axes = tuple(c for c in text.lower() if c in "xy")
    if not axes or len(axes) != len(text.strip()):
        raise argparse.ArgumentTypeError(f"expected x, y, xy or none, got {text!r}")
    return axes


def add_unit_option(p, help_text: str) -> None:
    """``--unit U``: a length unit (``mm``, ``um``/``µm``/``micron``, ``nm``, ``m``...), parsed
    to its canonical id by :func:`cpi_cl.model.units.parse_unit`; default None (not given)."""
    from cpi_cl.model.units import argparse_unit

    p.add_argument("--unit", type=argparse_unit, default=None, metavar="UNIT",
                   help=help_text + " (mm, um or µm or micron, nm, m, cm)")


def add_engine_option(p: argparse.ArgumentParser) -> None:
    """``--engine`` (:data:`cpi_cl.engines.ENGINES`, default ``auto``)."""
    from cpi_cl.engines import ENGINES

    p.add_argument("--engine", choices=ENGINES, default="auto",
                   help="auto (default): float32 on the OpenCL device (PYOPENCL_CTX or the "
                        "best usable one), or on the host engine when no device can run the "
                        "kernels (a warning, and the reason in the output's device_choice); "
                        "opencl: the device or an error (exit 3); host: NumPy/SciPy float32 "
                        "on the host's cores; reference: NumPy float64, slow, the ground "
                        "truth of the tests")


def add_model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("optics model")
    g.add_argument(
        "--optics",
        choices=MODELS,
        default=None,
        help="model giving alpha(z), beta(z), p1, p2 (default: --setup's, else "
        "arbitrary-planes if --f is given, explicit if --alpha is given). arbitrary-planes "
        "takes both images upright; single-lens: one lens with both detectors behind it, "
        "whose images are inverted (signed magnifications)",
    )
    g.add_argument("--f", type=float, help="focal length (lengths in the detector pitch unit)")
    g.add_argument("--za", type=float,
                   help="arbitrary-planes, single-lens: plane imaged on D_A (its distance "
                        "from the lens)")
    g.add_argument("--zb", type=float,
                   help="arbitrary-planes, single-lens: plane imaged on D_B")
    g.add_argument("--ma", type=float, help="clm: microscope magnification onto D_A")
    g.add_argument("--mb", type=float, help="clm: magnification of the objective onto D_B")
    g.add_argument("--p1", type=float, help="aperture coefficient p1 (overrides the model)")
    g.add_argument("--p2", type=float, help="aperture coefficient p2 (overrides the model)")
    g.add_argument(
        "--flip-a",
        type=flip_axes,
        default=None,
        metavar="AXES",
        help="detector axes (x, y, xy) along which D_A is mirrored relative to the object "
        "frame (an extra reflection in its arm); none: not mirrored (over --setup's). "
        "Default: --setup's, else none. cpi-cl check-setup measures which flips a dataset needs",
    )
    g.add_argument(
        "--flip-b",
        type=flip_axes,
        default=None,
        metavar="AXES",
        help="axes along which D_B is mirrored (x, y, xy, none); default: --setup's, else none",
    )
    g.add_argument(
        "--setup",
        choices=tuple(SETUPS),
        default=None,
        help="a known instrument: "
        + "; ".join(f"{k} = {s.flags()}" for k, s in SETUPS.items())
        + ". Flags given explicitly (--optics excepted: it must be the setup's) win; give the "
        "acquisition's --f and --za --zb or --ma --mb as usual (docs/setups.md). Without "
        "--setup, --flip-a and --flip-b a dataset that records its setup is refocused with "
        "it (its preset, flips, optics model and the lengths not given); one that records "
        "none is not flipped",
    )


def add_setup_record_options(p: argparse.ArgumentParser) -> None:
    """The flags of the setup an acquisition was taken with, which its dataset records
    (:func:`cpi_cl.request.requests.setup_record_from_args`): ``--setup``, ``--optics`` and its
    lengths, ``--flip-a``/``--flip-b``, ``--aperture``; all optional (None: not given)."""
    from cpi_cl.model.optics import MODELS as RECORDABLE

    g = p.add_argument_group("setup (recorded in the dataset: refocus, the service and batch "
                             "use it when given none; docs/setups.md)")
    g.add_argument("--setup", choices=tuple(SETUPS), default=None,
                   help="the known instrument the frames were taken with: "
                   + "; ".join(f"{k} = {s.flags()}" for k, s in SETUPS.items()))
    g.add_argument("--optics", choices=tuple(RECORDABLE), default=None,
                   help="its optics model (default: --setup's, else clm with --ma, else "
                        "arbitrary-planes)")
    g.add_argument("--f", type=float, help="focal length, in --unit")
    g.add_argument("--za", type=float, help="plane imaged on D_A, in --unit")
    g.add_argument("--zb", type=float, help="plane imaged on D_B, in --unit")
    g.add_argument("--ma", type=float, help="clm: magnification onto D_A")
    g.add_argument("--mb", type=float, help="clm: magnification of the objective onto D_B")
    g.add_argument("--flip-a", type=flip_axes, default=None, metavar="AXES",
                   help="axes (x, y, xy, none) along which D_A is mirrored relative to the "
                        "object frame (default: --setup's, else none)")
    g.add_argument("--flip-b", type=flip_axes, default=None, metavar="AXES",
                   help="axes along which D_B is mirrored (default: --setup's, else none)")
    g.add_argument("--aperture", type=float, metavar="RADIUS",
                   help="radius of the limiting aperture, in --unit (information: a refocus "
                        "cuts Gamma only with its own --aperture)")


def add_plane_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("planes")
    g.add_argument("--z", type=float_list, help="planes to refocus, e.g. --z 190,195,200")
    g.add_argument(
        "--z-range",
        type=float,
        nargs=3,
        metavar=("START", "STOP", "STEP"),
        help="planes START, START+STEP, ... up to STOP inclusive",
    )
    g.add_argument("--alpha", type=float_list, help="explicit per-plane alpha list")
    g.add_argument("--beta", type=float_list, help="explicit per-plane beta list")
    g.add_argument(
        "--transform",
        choices=TRANSFORMS,
        default=None,
        help="second row (c, d) of B (default: aperture when the model gives p1, p2, "
        "otherwise shear-a)",
    )
    g.add_argument("--c", type=float, help="explicit second row of B: c (with --d)")
    g.add_argument("--d", type=float, help="explicit second row of B: d (with --c)")
    g.add_argument(
        "--aperture",
        type=float,
        metavar="RADIUS",
        help="cut gamma to the aperture |p1 r_a + p2 r_b| <= RADIUS",
    )
    g.add_argument(
        "--grid-origin",
        choices=GRID_ORIGINS,
        default="centre",
        help="where the output x (and t) grids start: centre (default, centred on the field of "
        "view) or edge (the paper's x_j = x0 + j dx with x0 = -FOV/2, for comparison with "
        "published results)",
    )


def slab_threshold(text: str) -> int | None:
    """``--slab-threshold``: ``off`` -> None (never split one dataset into slabs), ``0`` ->
    always (when its Gamma is chunked HDF5 or Zarr), else a size such as ``2G`` (bytes)."""
    if text.strip().lower() == "off":
        return None
    if text.strip() == "0":
        return 0
    from cpi_cl.errors import CPIError
    from cpi_cl.system.memory import parse_size

    try:
        return parse_size(text)
    except CPIError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def plan_from_args(args: argparse.Namespace, *, four_d: bool, recorded=None) -> RefocusPlan:
    """The refocus plan described by the model, plane, transform and aperture flags (the
    argparse destinations of :func:`add_model_options` and :func:`add_plane_options`; errors
    name the flags); ``recorded``: the dataset's own setup
    (:class:`~cpi_cl.model.setups.RecordedSetup`), for the flags that give none."""
    return RefocusRequest.from_args(args, recorded).to_plan(bool(four_d))
