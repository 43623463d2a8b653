"""Arguments of the refocus kernels by name: one dataclass per kernel of ``kernels/refocus.cl``.

Fields are in the kernel signature's order (tests/test_engine_operator.py checks it against the
source); :meth:`positional` gives the tuple pyopencl wants, with Python ints as ``cl_int`` and
numpy integers passed as they are (``np.int64`` for a ``long``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np


class _Args:
    def positional(self) -> tuple:
        return tuple(np.int32(v) if isinstance(v, int) and not isinstance(v, bool) else v
                     for v in (getattr(self, f.name) for f in fields(self)))


@dataclass
class ContractPairsArgs(_Args):
    """``contract_pairs``: stage 1 on CPUs (float16 blocks per work-item)."""

    n_rows: int
    row0: int
    xb_pitch: int
    stride_xa: int
    row_order: Any
    row_ptr: Any
    base: Any
    weight: Any
    gamma: Any
    threshold: Any
    out: Any


@dataclass
class ContractPairsLanesArgs(_Args):
    """``contract_pairs_lanes``: stage 1 on GPUs (one column per work-item)."""

    n_rows: int
    row0: int
    xb_pitch: int
    stride_xa: int
    n_cols: int
    row_order: Any
    row_ptr: Any
    base: Any
    weight: Any
    gamma: Any
    threshold: Any
    out: Any


@dataclass
class GatherRowsArgs(_Args):
    """``gather_rows``: stage 2 (and the whole of a 2D refocus)."""

    n_x: int
    n_y: int
    row0: int
    row_ptr: Any
    col: Any
    weight: Any
    h: Any
    h_row0: int
    h_stride: int
    out: Any
    out0: int


KERNEL_ARGS = {"contract_pairs": ContractPairsArgs,
               "contract_pairs_lanes": ContractPairsLanesArgs,
               "gather_rows": GatherRowsArgs}
