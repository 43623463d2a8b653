"""``cpi-cl check-setup DATASET --z Z [optics flags]``: which detector flips a dataset needs.

Given a calibration target at a known plane (``--z``, measured on the bench), the plane is
refocused once per physically distinct orientation of the detectors and the sharpness of each
image is reported, best first, with the flags the best one stands for.

What sharpness can tell: mirroring D_B relative to D_A along an axis reverses the parallax
along it, so a target that is sharp with the right relative orientation is blurred with the
wrong one (unless the plane is in focus on a detector, where the other detector's orientation
does not matter). Mirroring *both* detectors along an axis only mirrors the refocused image
along it: its sharpness is the same, and no sharpness measure tells the two apart. So D_A keeps
the orientation the flags (or ``--setup``) give it and D_B is tried along every subset of the
dataset's axes (``none``, ``x``, ``y``, ``xy``; ``none``, ``x`` for a 2D Gamma). Whether the
image as a whole is mirrored is a fact about the optics (a single lens inverts both images:
``--setup single-lens``) or needs an asymmetric target; the report says so.

Sharpness: the variance of the refocused image (its energy at non-zero spatial frequencies,
which a wrong orientation blurs away), relative to the best choice's; with several planes the
mean of those ratios. All choices refocus the same Gamma on grids of the same size, so the
variances compare directly.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import TYPE_CHECKING

from cpi_cl.cli.options import (
    add_engine_option,
    add_model_options,
    add_plane_options,
    add_unit_option,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    import numpy as np

    from cpi_cl.files.dataset import Dataset
    from cpi_cl.model.setups import Setup
    from cpi_cl.request.requests import RefocusRequest

#: Below this relative margin between the best two choices the answer is reported as undecided.
MIN_MARGIN = 0.02


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check-setup",
        help="find the detector flips of a dataset from a target at a known plane",
        description="Refocus a calibration target's plane (--z: its measured distance) with "
        "each physically distinct orientation of D_B relative to D_A and report the sharpness "
        "of each, best first, with the flags it implies. Give the optics as for refocus "
        "(--setup, or --optics and its lengths); D_A keeps the orientation they give.",
    )
    p.add_argument("dataset", help="dataset file (.npz, .h5, Zarr), as refocus reads")
    add_model_options(p)
    add_plane_options(p)
    add_unit_option(p, "length unit of the dataset's pitches and of all lengths given here; "
                       "overrides the dataset's (nothing is rescaled)")
    p.add_argument("--no-correction", action="store_true",
                   help="skip step 9 (division by the refocused characteristic function)")
    p.add_argument("--interpolation", choices=("linear", "nearest"), default="linear",
                   help="how Gamma is sampled (as refocus; default linear)")
    add_engine_option(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=run)


def _axes(v: tuple[str, ...]) -> str:
    return "".join(v) or "none"


def _subsets(axes: tuple[str, ...]) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = [()]
    for a in axes:
        out += [(*s, a) for s in out]
    return out


def implied_flags(setup: Setup | None, flip_a: tuple[str, ...], flip_b: tuple[str, ...]) -> str:
    """The flags that give these flips: ``--setup NAME`` where one was used, then each
    detector's flips where they differ from the setup's (``none`` to undo the setup's)."""
    parts = [] if setup is None else [f"--setup {setup.name}"]
    for flag, want, preset in (("--flip-a", flip_a, setup.flip_a if setup else ()),
                               ("--flip-b", flip_b, setup.flip_b if setup else ())):
        if set(want) != set(preset):
            parts.append(f"{flag} {_axes(want)}")
    return " ".join(parts)


def sharpness(image: np.ndarray) -> float:
    """Variance of a refocused image about its mean (float64; in Gamma's units squared)."""
    import numpy as np

    return float(np.var(np.asarray(image, dtype=np.float64)))


def check(ds: Dataset, request: RefocusRequest, engine: object) -> dict:
    """The report of :func:`run` for dataset ``ds`` and the request of the flags (its planes
    are the calibration planes; ``engine`` an engine object of :func:`cpi_cl.refocus.make_engine`,
    reused for every choice): every choice of D_B's flips, best first, each with its
    sharpness (relative to the best), its per-plane variances, the flags that give it and
    whether it is the one the request gives (``given``)."""
    from cpi_cl.refocus import refocus_stack

    axes = ("x", "y") if ds.four_d else ("x",)
    flip_a = tuple(a for a in request.orientation.flip_a if a in axes)
    tried = []
    for flip_b in _subsets(axes):
        plan = dataclasses.replace(request, flip_a=flip_a, flip_b=flip_b).to_plan(ds)
        stack = refocus_stack(ds, plan, engine)
        tried.append((flip_b, [sharpness(p.image) for p in stack.planes]))
    best_per_plane = [max(var[k] for _, var in tried) for k in range(len(plan.planes))]
    setup = request.setup_info
    ranked = []
    for flip_b, var in tried:
        rel = [v / b if b > 0 else 0.0 for v, b in zip(var, best_per_plane, strict=True)]
        ranked.append((sum(rel) / len(rel), flip_b, var))
    ranked.sort(key=lambda r: -r[0])
    given = set(request.orientation.flip_b) & set(axes)
    choices = [{"flip_a": _axes(flip_a), "flip_b": _axes(flip_b), "sharpness": score,
                "variance": var, "flags": implied_flags(setup, flip_a, flip_b),
                "given": set(flip_b) == given}
               for score, flip_b, var in ranked]
    (s1, b1, _), (s2, b2, _) = ranked[0], ranked[1]
    margin = 1.0 - s2 / s1 if s1 > 0 else 0.0
    twin_a = tuple(a for a in axes if a not in flip_a)
    twin_b = tuple(a for a in axes if a not in b1)
    lens = ("" if request.optics.name == "single-lens"
            else " (one lens with both detectors behind it inverts both images: --setup "
                 "single-lens)")
    notes = [f"flipping D_A and D_B together along an axis mirrors the image along it and "
             f"leaves its sharpness unchanged: {implied_flags(setup, twin_a, twin_b) or 'no flags'}"
             f" gives the best image mirrored on {'both axes' if ds.four_d else 'x'}; only the "
             f"optics{lens} or an asymmetric target tells which is upright"]
    decided = margin >= MIN_MARGIN
    if not decided:
        along = "".join(a for a in axes if (a in b1) != (a in b2))
        notes.append(f"the best two choices (they differ along {along}) differ by "
                     f"{100 * margin:.1f} % only: the target has little detail along {along}, "
                     "or the plane is in focus on a detector (where D_B's orientation does not "
                     "matter); a target with detail along both axes, away from the detectors' "
                     "planes, gives a clearer answer")
    return {"dataset": request.dataset, "z": [s.z for s in plan.planes], "unit": ds.unit,
            "setup": request.setup, "setup_source": request.setup_source,
            "metric": "variance of the refocused image, relative to the best choice (mean "
            "over the planes)", "choices": choices, "best": choices[0],
            "flags": choices[0]["flags"], "margin": margin, "decided": decided, "notes": notes}


def run(args: argparse.Namespace) -> int:
    from cpi_cl.files.dataset import load_dataset
    from cpi_cl.model.units import UNKNOWN, symbol
    from cpi_cl.refocus import make_engine
    from cpi_cl.request.requests import RefocusRequest

    ds = load_dataset(args.dataset, mmap=True)
    # without setup flags the dataset's recorded setup is the orientation checked
    request = RefocusRequest.from_args(args, ds.setup)
    if args.unit is not None:
        ds = ds.with_unit(args.unit)
    report = check(ds, request, make_engine(args.engine))
    if args.json:
        print(json.dumps(report))
        return 0
    unit = "" if ds.unit == UNKNOWN else f" {symbol(ds.unit)}"
    zs = ", ".join("-" if z is None else f"{z:g}{unit}" for z in report["z"])
    print(f"{args.dataset}: plane z = {zs}; D_A flipped: {report['choices'][0]['flip_a']}; "
          f"sharpness = {report['metric']}")
    print(f"{'rank':>4}  {'flip-a':<6}  {'flip-b':<6}  {'sharpness':>9}  flags")
    for k, c in enumerate(report["choices"], 1):
        mine = "  <- the flags given" if c["given"] else ""
        print(f"{k:>4}  {c['flip_a']:<6}  {c['flip_b']:<6}  {c['sharpness']:>9.4f}  "
              f"{c['flags'] or '(no flip flags)'}{mine}")
    verdict = "best" if report["decided"] else "undecided; best"
    print(f"{verdict}: flip-a {report['best']['flip_a']}, flip-b {report['best']['flip_b']}: "
          f"{report['flags'] or 'no flip flags'} (margin {100 * report['margin']:.1f} %)")
    for note in report["notes"]:
        print(f"note: {note}")
    return 0
