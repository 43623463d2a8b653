"""1D interpolation stencils on a detector axis (linear or nearest), zero beyond the edges."""

from __future__ import annotations

import numpy as np

from cpi_cl.model.geometry import EDGE_TOLERANCE, DetectorAxis

METHODS = ("linear", "nearest")


def stencil(
    coord: np.ndarray, det: DetectorAxis, method: str
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Interpolate detector axis ``det`` at coordinates ``coord``: a list of (index, weight).

    ``linear``: the two pixel centres around ``coord`` with weights ``1 - w`` and ``w``;
    ``nearest``: the closest pixel centre (halves round up) with weight 1. Weights are zero where
    ``coord`` lies beyond the outermost pixel centres (more than ``EDGE_TOLERANCE`` pixels out).
    Indices may equal ``det.n`` (one past the end) only where their weight is zero, so callers
    index an array padded with one zero sample or drop zero weights.
    """
    f = (np.asarray(coord, dtype=np.float64) - det.first_centre) / det.pitch
    inside = (f >= -EDGE_TOLERANCE) & (f <= det.n - 1 + EDGE_TOLERANCE)
    f = np.clip(f, 0.0, det.n - 1)
    if method == "nearest":
        i = np.floor(f + 0.5).astype(np.int64)
        return [(i, inside.astype(np.float64))]
    i = np.minimum(np.floor(f).astype(np.int64), max(det.n - 2, 0))
    w = f - i
    return [(i, np.where(inside, 1.0 - w, 0.0)), (i + 1, np.where(inside, w, 0.0))]
