"""The processes (OGC API - Processes): input models, descriptions, and plan building.

The JSON inputs mean exactly what the ``cpi-cl refocus`` flags mean: they are turned into the
same ``argparse.Namespace`` and planned by :func:`cpi_cl.cli.options.plan_from_args`.
"""

from __future__ import annotations

import argparse
import importlib.util
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema
from pydantic.json_schema import SkipJsonSchema

from cpi_cl.cli.options import plan_from_args
from cpi_cl.errors import CPIError
from cpi_cl.optics import MAX_PLANES, RefocusPlan
from cpi_cl.planes import plan_layouts
from server.artifacts import FORMATS, available_formats
from server.datasets import header_dataset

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


class Subscriber(BaseModel):
    """Part 1's callback URIs (subscriber.yaml): accepted as a shape, refused with 501."""

    successUri: str  # noqa: N815 (OGC names)
    inProgressUri: str | None = None  # noqa: N815
    failedUri: str | None = None  # noqa: N815


class _Execute(BaseModel):
    """The OGC execute request (execute.yaml) less its inputs: ``response`` ``raw`` and a
    ``subscriber`` parse, so that they are refused with the standard's 501, not a 422. The
    OpenAPI document offers neither (only what the service does)."""

    model_config = ConfigDict(extra="forbid")
    outputs: dict | None = None
    response: Annotated[Literal["document", "raw"] | None, WithJsonSchema(
        {"anyOf": [{"enum": ["document"], "type": "string"}, {"type": "null"}],
         "description": "document (the default); raw is refused with 501"})] = None
    subscriber: SkipJsonSchema[Subscriber | None] = None


class RefocusRequest(_Execute):
    """``POST /processes/refocus/execution`` body (OGC execute request)."""

    inputs: RefocusInputs


class ReconstructRequest(_Execute):
    """``POST /processes/reconstruct/execution`` body (OGC execute request)."""

    inputs: ReconstructInputs


PROCESSES = {
    "refocus": {
        "title": "Refocus a correlation dataset into a 3D stack",
        "description": "Refocus Gamma onto the requested planes (the cpi-cl refocus command).",
        "model": RefocusInputs,
        "kind": "gamma",
    },
    "reconstruct": {
        "title": "Correlate camera frames, then refocus",
        "description": "Correlate a [t, y, x] frame stack into Gamma on the two ROIs, then "
                       "refocus it onto the requested planes.",
        "model": ReconstructInputs,
        "kind": "frames",
    },
}


def reconstruct_available() -> bool:
    """True once the frame-correlation module is installed."""
    try:
        return importlib.util.find_spec("cpi_cl.correlation.correlator") is not None
    except ImportError:
        return False


def process_available(pid: str) -> bool:
    """Whether this server runs ``pid`` now: what every process's ``available`` announces, and
    what execution checks (501 when False)."""
    return reconstruct_available() if pid == "reconstruct" else True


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


def ogc_schema(schema: dict) -> dict:
    """A pydantic (JSON Schema 2020-12) schema as the OpenAPI 3.0 schema object that a Part 1
    (1.0) process description holds (schema.yaml): ``$ref``s to ``$defs`` inlined and the
    ``$defs`` and ``discriminator`` (whose mapping names ``#/$defs/...``, there no more) dropped;
    ``const`` as a one-value ``enum``; ``anyOf [X, null]`` as X with ``nullable``; a numeric
    ``exclusiveMinimum``/``exclusiveMaximum`` as the bound with the boolean flag."""
    defs = schema.get("$defs", {})

    def walk(node):
        if isinstance(node, list):
            return [walk(v) for v in node]
        if not isinstance(node, dict):
            return node
        if "$ref" in node:
            extra = {k: v for k, v in node.items() if k != "$ref"}
            return walk({**defs[node["$ref"].rsplit("/", 1)[-1]], **extra})
        out = {}
        for k, v in node.items():
            if k in ("$defs", "discriminator"):
                continue
            if k == "const":
                out["enum"] = [v]
            elif k in ("exclusiveMinimum", "exclusiveMaximum") and not isinstance(v, bool):
                out["minimum" if k == "exclusiveMinimum" else "maximum"] = v
                out[k] = True
            else:
                out[k] = walk(v)
        branches = out.get("anyOf")
        if branches and {"type": "null"} in branches:
            rest = [b for b in branches if b != {"type": "null"}]
            del out["anyOf"]
            out = {**(rest[0] if len(rest) == 1 else {"anyOf": rest}), **out, "nullable": True}
        return out

    return walk(schema)


def describe(pid: str, base: str, summary: bool = False) -> dict:
    """The OGC process (summary) document."""
    spec = PROCESSES[pid]
    doc = {
        "id": pid,
        "title": spec["title"],
        "description": spec["description"],
        "version": "1.0.0",
        "jobControlOptions": ["async-execute"],
        "outputTransmission": ["reference"],
        "links": [
            {"href": f"{base}/processes/{pid}", "rel": "self", "type": "application/json"},
            {"href": f"{base}/processes/{pid}/execution",
             "rel": "http://www.opengis.net/def/rel/ogc/1.0/execute", "type": "application/json"},
        ],
    }
    doc["available"] = process_available(pid)
    if summary:
        return doc
    schema = ogc_schema(spec["model"].model_json_schema())
    required = set(schema.get("required", ()))
    doc["inputs"] = {
        name: {"title": prop.get("title", name), "description": prop.get("description", ""),
               "schema": prop, "minOccurs": 1 if name in required else 0, "maxOccurs": 1}
        for name, prop in schema["properties"].items()
    }
    # the results document holds exactly these; the job's document lists every format
    stack_type = FORMATS["exr" if "exr" in available_formats() else "npz"][2]
    png = {"type": "string", "contentEncoding": "binary", "contentMediaType": "image/png"}
    doc["outputs"] = {
        "stack": {"title": "refocused stack",
                  "description": "EXR when this server writes it, else npz (the job's "
                                 "manifest links every format)",
                  "schema": {"type": "string", "contentEncoding": "binary",
                             "contentMediaType": stack_type}},
        "previews": {"title": "one PNG per plane, ascending z",
                     "schema": {"type": "array", "items": png}},
        "depth": {"title": "depth map", "schema": png},
    }
    return doc
