"""The JSON schema of a refocus (or reconstruct) request: pydantic models of the service's OGC
``inputs`` (``POST /processes/{refocus,reconstruct}/execution``; the process descriptions' input
schemas are generated from these models) and of the jobs of a batch manifest.

Shape only: types, names, bounds, the models' discriminator. What the fields mean, and every rule
that involves more than one field, is :class:`cpi_cl.request.requests.RefocusRequest` (which
validates a
dict with these models first: :meth:`~cpi_cl.request.requests.RefocusRequest.from_json`). Each
field is
the ``cpi-cl refocus`` flag of the same name; lengths are in the dataset's unit.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from cpi_cl.model.geometry import GRID_ORIGINS
from cpi_cl.model.optics import MAX_PLANES, TRANSFORMS
from cpi_cl.model.setups import SETUPS

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
Transform = Literal[TRANSFORMS]  # the named second rows of B (cpi_cl.model.optics.second_row)
Axes = Annotated[str, Field(pattern=r"^(|none|x|y|xy|yx)$",
                            description="mirrored axes: x, y or xy; none: no mirror (over a "
                                        "setup's); empty: not given (the setup's, or none)")]
SetupName = Literal[tuple(SETUPS)]  # cpi_cl.model.setups.SETUPS


class ArbitraryPlanes(BaseModel):
    """CPI between arbitrary planes: lens of focal length f imaging za onto D_A, zb onto D_B."""

    model_config = _STRICT
    model: Literal["arbitrary-planes"]
    f: float
    za: float
    zb: float


class SingleLens(BaseModel):
    """One lens of focal length f, D_A and D_B behind it conjugate to za and zb: both images
    inverted (signed magnifications; the paper's Fig. 1)."""

    model_config = _STRICT
    model: Literal["single-lens"]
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


Optics = Annotated[ArbitraryPlanes | SingleLens | CorrelationLightFieldMicroscope | Explicit,
                   Field(discriminator="model")]


class RefocusInputs(BaseModel):
    """Inputs of ``refocus``; each field is the CLI flag of the same name."""

    model_config = _STRICT
    dataset: Annotated[str, Field(min_length=1, max_length=64,
                                  description="id of a dataset (GET /datasets)")]
    optics: Annotated[Optics | None, Field(
        description="the optics model and its parameters; absent: the dataset's recorded "
                    "setup's (when it records every parameter, and the inputs give no "
                    "setup, flip_a or flip_b)")] = None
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
    setup: Annotated[SetupName | None, Field(
        description="a known instrument (--setup): its optics model (optics.model must be "
                    "it), and its flips and second row of B where flip_a, flip_b, transform "
                    "are not given. With none of setup, flip_a, flip_b the dataset's recorded "
                    "setup applies (its preset, flips and optics model; the job's "
                    "setup_source says so); a dataset that records none flips nothing")] = None
    correction: bool = True
    interpolation: Literal["linear", "nearest"] = "linear"
    grid_origin: Annotated[Literal[GRID_ORIGINS], Field(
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

