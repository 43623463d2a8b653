"""The names older code imports for the service's request inputs; everything lives in
:mod:`cpi_cl.request` (the typed request, its rules and its plan) and
:mod:`cpi_cl.request_schema` (the JSON schema of the inputs).

``build_plan(inputs, four_d)`` and ``check_plan(inputs, dataset_info)`` take a dict of validated
inputs (:class:`RefocusInputs`) and return the plan of
:meth:`cpi_cl.request.RefocusRequest.to_plan`.
"""

from __future__ import annotations

from cpi_cl.optics import RefocusPlan
from cpi_cl.request import InputError, ReconstructRequest, RefocusRequest
from cpi_cl.request_schema import (  # noqa: F401 (re-exported)
    ArbitraryPlanes,
    CorrelationLightFieldMicroscope,
    Explicit,
    Optics,
    ReconstructInputs,
    RefocusInputs,
)

__all__ = ["ArbitraryPlanes", "CorrelationLightFieldMicroscope", "Explicit", "InputError",
           "Optics", "ReconstructInputs", "RefocusInputs", "build_plan", "check_plan"]


def _request(inputs: dict) -> RefocusRequest:
    keys = ("roi_a", "roi_b", "binning")
    cls = ReconstructRequest if any(k in inputs for k in keys) else RefocusRequest
    return cls.from_json(inputs)


def build_plan(inputs: dict, four_d: bool) -> RefocusPlan:
    """The refocus plan for validated ``inputs`` (a dict of :class:`RefocusInputs`)."""
    return _request(inputs).to_plan(bool(four_d))


def check_plan(inputs: dict, dataset_info: dict) -> RefocusPlan:
    """Plan against the dataset's header: every plane must give a valid grid."""
    from cpi_cl.dataset_files import header_dataset

    req = _request(inputs)
    if dataset_info["kind"] != "gamma":
        return req.to_plan(True)
    return req.to_plan(header_dataset(dataset_info))
