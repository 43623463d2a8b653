"""Kept only for older imports (tasks.py and some tests): use ``sources`` and ``layout``."""

from cpi_cl.correlation.layout import Binning, DetectorLayout, Roi, resolve_layout
from cpi_cl.correlation.sources import (
    RAW_DTYPES,
    ArraySource,
    FrameSource,
    RawSpec,
    open_frames,
)

__all__ = ["RAW_DTYPES", "ArraySource", "Binning", "DetectorLayout", "FrameSource", "RawSpec",
           "Roi", "open_frames", "resolve_layout"]
