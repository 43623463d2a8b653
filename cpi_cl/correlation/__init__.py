"""Correlation function Gamma from frame stacks: streaming, numerically stable, OpenCL.

Modules: :mod:`~cpi_cl.correlation.sources` (frame readers),
:mod:`~cpi_cl.correlation.layout` (ROI, binning),
:mod:`~cpi_cl.correlation.moments` (centred co-moments, Chan et al. merging),
:mod:`~cpi_cl.correlation.host_path` (NumPy BLAS), :mod:`~cpi_cl.correlation.opencl_path`
(``kernels/correlate.cl`` and the per-device path choice),
:mod:`~cpi_cl.correlation.correlator` (the streaming driver),
:mod:`~cpi_cl.correlation.tiled` (out-of-core: Gamma tile by tile into a chunked file) and
:mod:`~cpi_cl.correlation.h5file` (the versioned dataset file).
"""

from cpi_cl.correlation.correlator import (
    CorrelationResult,
    Correlator,
    correlate_arrays,
    correlate_sources,
)
from cpi_cl.correlation.h5file import read_result, write_result
from cpi_cl.correlation.layout import Binning, DetectorLayout, Roi, resolve_layout
from cpi_cl.correlation.sources import ArraySource, FrameSource, RawSpec, open_frames

__all__ = [
    "ArraySource",
    "Binning",
    "CorrelationResult",
    "Correlator",
    "DetectorLayout",
    "FrameSource",
    "RawSpec",
    "Roi",
    "correlate_arrays",
    "correlate_sources",
    "open_frames",
    "read_result",
    "resolve_layout",
    "write_result",
]
