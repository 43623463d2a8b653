"""The inputs of a refocus (or reconstruct) request, validated, and the plan they give.

One schema for the service's JSON inputs (the OGC ``inputs`` of ``POST
/processes/{refocus,reconstruct}/execution``: the schema published there is generated from these
models) and the jobs of a batch manifest. Each field means what the ``cpi-cl refocus`` flag of the
same name means: validated inputs are turned into the flags' ``argparse.Namespace`` and planned
by :func:`cpi_cl.planning.plan_from_args`. Lengths are in the dataset's unit.
"""

from __future__ import annotations

import argparse
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from cpi_cl.dataset_files import header_dataset
from cpi_cl.errors import CPIError
from cpi_cl.optics import MAX_PLANES, RefocusPlan
from cpi_cl.planes import plan_layouts
from cpi_cl.planning import plan_from_args

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
Transform = Literal["aperture", "rotation", "shear-a", "shear-b"]
Axes = Annotated[str, Field(pattern=r"^(|x|y|xy|yx)$", description="mirrored axes: x, y or xy")]


class ArbitraryPlanes(BaseModel):
    """CPI between arbitrary planes: lens of focal length f imaging za onto D_A, zb onto D_B."""

    model_config = _STRICT
    model: Literal["arbitrary-planes"]
    f: float
    za: float
    zb: float


class CorrelationLightFieldMicroscope(BaseModel):
    """Correlation light-field microscope: objective f, magnifications ma (D_A), mb (D_B)."""

    model_config = _STRICT
    model: Literal["clm"]
    f: float
    ma: float
    mb: float


class Explicit(BaseModel):
    """Per-plane coefficients alpha, beta given directly."""

    model_config = _STRICT
    model: Literal["explicit"]
    alpha: Annotated[list[float], Field(min_length=1, max_length=MAX_PLANES)]
    beta: Annotated[list[float], Field(min_length=1, max_length=MAX_PLANES)]


Optics = Annotated[ArbitraryPlanes | CorrelationLightFieldMicroscope | Explicit,
                   Field(discriminator="model")]


class RefocusInputs(BaseModel):
    """Inputs of ``refocus``; each field is the CLI flag of the same name."""

    model_config = _STRICT
    dataset: Annotated[str, Field(min_length=1, max_length=64,
                                  description="id of a dataset (GET /datasets)")]
    optics: Optics
    z: Annotated[list[float] | None, Field(min_length=1, max_length=MAX_PLANES,
                                           description="planes to refocus (--z)")] = None
    z_range: Annotated[list[float] | None, Field(
        min_length=3, max_length=3, description="[start, stop, step], stop inclusive")] = None
    transform: Transform | Annotated[list[float], Field(min_length=2, max_length=2)] | None = None
    aperture: Annotated[float | None, Field(gt=0, description="aperture radius")] = None
    p: Annotated[list[float] | None, Field(min_length=2, max_length=2,
                                           description="[p1, p2] overriding the model")] = None
    flip_a: Axes = ""
    flip_b: Axes = ""
    correction: bool = True
    interpolation: Literal["linear", "nearest"] = "linear"
    grid_origin: Annotated[Literal["centre", "edge"], Field(
        description="where the output grids start: centred, or the paper's x0 = -FOV/2 "
                    "(--grid-origin)")] = "centre"
    unit: Annotated[Literal["m", "cm", "mm", "um", "µm", "nm"] | None, Field(
        description="length unit of the dataset's pitches and of every length here (f, z, "
                    "aperture...), overriding the dataset's own (--unit; nothing is "
                    "rescaled). Default: the dataset's unit, or unknown")] = None


class ReconstructInputs(RefocusInputs):
    """Inputs of ``reconstruct``: a frames dataset, correlated, then refocused."""

    roi_a: Annotated[list[int] | None, Field(min_length=4, max_length=4,
                                             description="[x, y, w, h] of D_A")] = None
    roi_b: Annotated[list[int] | None, Field(min_length=4, max_length=4,
                                             description="[x, y, w, h] of D_B")] = None
    binning: Annotated[int | None, Field(ge=1, le=64)] = None


class InputError(CPIError):
    """Inputs that are well-formed JSON but give no plan; ``kind`` is the problem type."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def _namespace(inputs: dict) -> argparse.Namespace:
    optics = inputs["optics"]
    transform = inputs.get("transform")
    c = d = None
    if isinstance(transform, list):
        c, d = transform
        transform = None
    p = inputs.get("p") or (None, None)
    return argparse.Namespace(
        optics=optics["model"],
        f=optics.get("f"), za=optics.get("za"), zb=optics.get("zb"),
        ma=optics.get("ma"), mb=optics.get("mb"),
        alpha=optics.get("alpha"), beta=optics.get("beta"),
        p1=p[0], p2=p[1],
        flip_a=tuple(inputs.get("flip_a") or ""), flip_b=tuple(inputs.get("flip_b") or ""),
        z=inputs.get("z"), z_range=inputs.get("z_range"),
        transform=transform, c=c, d=d,
        aperture=inputs.get("aperture"),
        interpolation=inputs.get("interpolation", "linear"),
        no_correction=not inputs.get("correction", True),
        grid_origin=inputs.get("grid_origin", "centre"),
    )


def build_plan(inputs: dict, four_d: bool) -> RefocusPlan:
    """The refocus plan for validated ``inputs`` (a dict of :class:`RefocusInputs`)."""
    if inputs.get("z") is not None and inputs.get("z_range") is not None:
        raise InputError("invalid-parameter", "give either z or z_range, not both")
    zr = inputs.get("z_range")
    if zr is not None and (zr[2] == 0 or (zr[1] - zr[0]) / zr[2] < 0):
        raise InputError("no-valid-plane", f"z_range {zr} gives no planes")
    try:
        return plan_from_args(_namespace(inputs), four_d=four_d)
    except CPIError as exc:
        msg = str(exc)
        kind = "no-valid-plane" if ("no planes" in msg or "gives no" in msg) else \
            "invalid-parameter"
        raise InputError(kind, str(exc)) from exc


def check_plan(inputs: dict, dataset_info: dict) -> RefocusPlan:
    """Plan against the dataset's header: every plane must give a valid grid."""
    if dataset_info["kind"] == "gamma":
        ds = header_dataset(dataset_info)
    else:
        ds = None
    plan = build_plan(inputs, four_d=True if ds is None else ds.four_d)
    if ds is not None:
        try:
            plan_layouts(ds, plan)
        except CPIError as exc:
            raise InputError("no-valid-plane", f"no valid plane for this dataset: {exc}") from exc
    return plan
