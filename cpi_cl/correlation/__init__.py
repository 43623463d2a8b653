"""Correlation function Gamma from frame stacks: streaming, numerically stable, OpenCL.

Modules: :mod:`~cpi_cl.correlation.sources` (frame readers),
:mod:`~cpi_cl.model.layout` (ROI, binning),
:mod:`~cpi_cl.correlation.moments` (centred co-moments, Chan et al. merging),
:mod:`~cpi_cl.correlation.host_path` (NumPy BLAS), :mod:`~cpi_cl.correlation.opencl_path`
(``kernels/correlate.cl`` and the per-device path choice),
:mod:`~cpi_cl.correlation.correlator` (the streaming driver),
:mod:`~cpi_cl.correlation.tiled` (out-of-core: Gamma tile by tile into a chunked file) and
:mod:`~cpi_cl.correlation.h5file` (the versioned dataset file).

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.system`, :mod:`cpi_cl.model`,
:mod:`cpi_cl.files`, :mod:`cpi_cl.opencl`.
"""

from importlib import import_module

#: the package's names and the module of each, imported on first use: a process that only
#: sizes memory (``cpi_cl.system.memory``, e.g. ``cpi-cl refocus --memory-budget``) does
#: not load the correlators (60 ms of ``cpi-cl refocus``'s start-up, issue 13)
_EXPORTS = {
    "CorrelationResult": "correlator", "Correlator": "correlator",
    "correlate_arrays": "correlator", "correlate_sources": "correlator",
    "read_result": "h5file", "write_result": "h5file",
    # the detectors' pixel layout is part of the model (cpi_cl.model.layout), named here too
    # because every correlation call takes one
    "Binning": "cpi_cl.model.layout", "DetectorLayout": "cpi_cl.model.layout",
    "Roi": "cpi_cl.model.layout", "resolve_layout": "cpi_cl.model.layout",
    "ArraySource": "sources", "FrameSource": "sources", "RawSpec": "sources",
    "open_frames": "sources",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    full = module if module.startswith("cpi_cl.") else f"{__name__}.{module}"
    return getattr(import_module(full), name)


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
