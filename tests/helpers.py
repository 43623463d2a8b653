"""Small test helpers."""

from __future__ import annotations

import numpy as np


def rel_err(a: np.ndarray, ref: np.ndarray) -> float:
    """``||a - ref|| / ||ref||`` in float64."""
    ref = np.asarray(ref, dtype=np.float64)
    return float(np.linalg.norm(np.asarray(a, dtype=np.float64) - ref) / np.linalg.norm(ref))
