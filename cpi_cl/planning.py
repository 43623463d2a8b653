"""Refocus plans from the ``cpi-cl refocus`` flags (an ``argparse.Namespace``): thin names over
:meth:`cpi_cl.request.RefocusRequest.from_args` and :meth:`~cpi_cl.request.RefocusRequest.to_plan`,
for the commands that plan from their flags.

The attributes are the argparse destinations of :func:`cpi_cl.cli.options.add_model_options`
and :func:`cpi_cl.cli.options.add_plane_options`; errors name the flags.
"""

from __future__ import annotations

import argparse

from cpi_cl.optics import RefocusPlan
from cpi_cl.request import RefocusRequest, model_from_args

__all__ = ["model_from_args", "plan_from_args"]


def plan_from_args(args: argparse.Namespace, *, four_d: bool) -> RefocusPlan:
    """The refocus plan described by the model, plane, transform and aperture flags."""
    return RefocusRequest.from_args(args).to_plan(bool(four_d))
