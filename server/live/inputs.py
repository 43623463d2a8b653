"""What a client sends to create and finish a live acquisition, and what follows from it alone:
the request models, the frames' storage, the detectors' layouts and the previews' plan.

Lengths are in the request's ``unit``; shapes are full sensors in pixels, ``[h, w]`` or ``[w]``.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cpi_cl.correlation import ArraySource, Binning, DetectorLayout, Roi, resolve_layout
from cpi_cl.errors import CPIError
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.setups import RecordedSetup
from cpi_cl.request.requests import build_plan
from cpi_cl.request.schema import Optics, RefocusInputs

from ..problems import Problem

MAX_SENSOR_SIDE = 16384
#: what the correlation reads (cpi_cl.correlation); ``bit1``: bit-packed 1-bit frames
DTYPES = ("uint8", "uint16", "float32", "bit1")


class LiveRequest(RefocusInputs):
    """``POST /live``: the acquisition's geometry, the planes of its previews, and its pace.

    Lengths (pitches, offsets, optics, z) are in ``unit``. Shapes are the full sensors in
    pixels, ``[h, w]`` for image sensors or ``[w]`` for 1D detectors (both detectors alike)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    dataset: Annotated[None, Field(description="not used: the acquisition becomes the "
                                   "dataset")] = None
    optics: Annotated[Optics, Field(description="the optics model and its parameters (an "
                                    "acquisition has no recorded setup to take them from: "
                                    "its own is what its dataset will record)")]
    shape_a: Annotated[list[Annotated[int, Field(ge=1, le=MAX_SENSOR_SIDE)]],
                       Field(min_length=1, max_length=2)]
    shape_b: Annotated[list[Annotated[int, Field(ge=1, le=MAX_SENSOR_SIDE)]] | None,
                       Field(min_length=1, max_length=2, description="D_B's sensor; null: "
                             "D_A and D_B are roi_a and roi_b of the one sensor shape_a, "
                             "whose frames are pushed once")] = None
    dtype: Literal[DTYPES] = "uint16"  # type: ignore[valid-type]
    pitch_a: Annotated[float, Field(gt=0)] | Annotated[
        list[Annotated[float, Field(gt=0)]], Field(min_length=2, max_length=2)] = 1.0
    pitch_b: Annotated[float, Field(gt=0)] | Annotated[
        list[Annotated[float, Field(gt=0)]], Field(min_length=2, max_length=2)] = 1.0
    offset_a: float | Annotated[list[float], Field(min_length=2, max_length=2)] = 0.0
    offset_b: float | Annotated[list[float], Field(min_length=2, max_length=2)] = 0.0
    roi_a: Annotated[list[int] | None, Field(min_length=4, max_length=4,
                                             description="[x, y, w, h] of D_A")] = None
    roi_b: Annotated[list[int] | None, Field(min_length=4, max_length=4,
                                             description="[x, y, w, h] of D_B")] = None
    binning: Annotated[int | None, Field(ge=1, le=64)] = None
    kappa: Literal[0, 1] = 1
    preview_every: Annotated[int, Field(ge=1, le=10**9, description="frames between "
                                        "previews")] = 256
    preview_seconds: Annotated[float | None, Field(gt=0, le=86400, description="also a "
                               "preview when this many seconds passed since the last one and "
                               "frames came in since")] = None
    retention_seconds: Annotated[float, Field(ge=0, le=365 * 86400, description="an expired "
                                 "or finished acquisition is removed this long after it "
                                 "expired or finished (its files too; a finished one's "
                                 "dataset stays)")] = 7 * 86400.0
    noise_block: Annotated[int, Field(ge=1, le=10**6, description="frames per block of the "
                                      "even/odd half-sums")] = 32
    expire_seconds: Annotated[float, Field(gt=0, le=30 * 86400)] = 600.0
    max_block_frames: Annotated[int | None, Field(ge=1, le=10**7)] = None
    checkpoint_seconds: Annotated[float, Field(ge=0, le=86400, description="seconds between "
                                  "checkpoints of the moments (0: after every block); blocks "
                                  "in between are journalled before they are acknowledged")
                                  ] = 30.0


class FinishRequest(BaseModel):
    """``POST /live/{id}/finish``: ``refocus`` also submits a refocus job at the planes."""

    model_config = ConfigDict(extra="forbid")
    refocus: bool = False


def refocus_inputs(req: LiveRequest, dataset: str) -> dict:
    """The ``refocus`` inputs of ``req``'s planes for dataset ``dataset``."""
    fields = set(RefocusInputs.model_fields) - {"dataset"}
    return {**req.model_dump(include=fields, exclude_none=True), "dataset": dataset}


def plan_of(req: LiveRequest) -> RefocusPlan:
    """The refocus plan of the previews (the planes and optics of ``req``)."""
    return build_plan(refocus_inputs(req, "live"), four_d=len(req.shape_a) == 2)


def setup_of(req: LiveRequest) -> RecordedSetup | None:
    """The setup the acquisition's request describes (preset, optics model and lengths, flips,
    aperture radius), which its dataset records; None for explicit coefficients."""
    from cpi_cl.request.requests import RefocusRequest

    return RefocusRequest.from_json(refocus_inputs(req, "live")).recorded(req.aperture)


def pair(v: float | list[float]) -> tuple[float, float]:
    """``(x, y)`` of a scalar or a two-item list."""
    return (float(v[0]), float(v[1])) if isinstance(v, list) else (float(v), float(v))


def storage_shape(shape: list[int], dtype: str) -> tuple[int, ...]:
    """One frame's storage shape: ``shape``, or for ``bit1`` the rows packed to
    ``ceil(w / 8)`` bytes (MSB first, as :mod:`cpi_cl.correlation.sources` reads them)."""
    if dtype != "bit1":
        return tuple(shape)
    from cpi_cl.correlation.sources import packed_row_bytes

    return (*shape[:-1], packed_row_bytes(shape[-1]))


def storage_dtype(dtype: str) -> np.dtype:
    """The NumPy dtype frames of ``dtype`` are stored in (``bit1``: packed bytes)."""
    return np.dtype(np.uint8 if dtype == "bit1" else dtype)


def layouts_of(req: LiveRequest) -> tuple[DetectorLayout, DetectorLayout]:
    """D_A's and D_B's layouts after ROI and binning (a 400 problem for a bad geometry)."""
    shape_b = req.shape_a if req.shape_b is None else req.shape_b
    if len(req.shape_a) != len(shape_b):
        raise Problem(400, "invalid-geometry", "shape_a and shape_b must both be [h, w] or "
                      "both [w]")
    out = []
    b = req.binning or 1
    dt = storage_dtype(req.dtype)
    for name, shape, roi, pitch in (("a", req.shape_a, req.roi_a, req.pitch_a),
                                    ("b", shape_b, req.roi_b, req.pitch_b)):
        try:
            probe = ArraySource(np.broadcast_to(np.zeros((), dt),
                                                (1, *storage_shape(shape, req.dtype))),
                                name=f"D_{name.upper()}",
                                packed_width=shape[-1] if req.dtype == "bit1" else None)
            binning = Binning(1 if len(shape) == 1 else b, b)
            r = None if roi is None else (Roi(*roi) if len(shape) == 2 else
                                          Roi(roi[0], 0, roi[2], 1))
            out.append(resolve_layout(name, probe, r, binning, pair(pitch)))
        except CPIError as exc:
            raise Problem(400, "invalid-geometry", str(exc)) from exc
    return out[0], out[1]
