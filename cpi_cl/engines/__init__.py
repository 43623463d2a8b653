"""Refocus engines: the :class:`Engine` protocol and :func:`make_engine`, the one factory.

An engine turns a dataset's Gamma and a :class:`~cpi_cl.model.optics.RefocusPlan` into images. It
does so in two steps that callers may also take apart:

``op = engine.prepare(ds, plan, layouts, memory_budget=...)``
    everything that depends on the geometry only (pitches, offsets, Gamma's shape, the planes):
    sparse weights, visiting orders, batches of planes, device buffers, work sizes and the
    memory plan (in-core or slabs of Gamma along axis 0). Gamma is never read.
``op.apply(gamma, progress)``
    refocus any Gamma of the prepared shape (an ndarray or a lazy chunked array with ``shape``,
    ``dtype`` and ``g[a0:a1]`` slicing along axis 0, contract C1); the images are float32
    (opencl) or float64 (reference), ``[y, x]`` in 4D and ``[x]`` in 2D.

``op.partial(slab, start)`` / ``op.finish(sum_of_partials)`` split ``apply`` over slabs of
Gamma along axis 0 (``ya`` in 4D ``gamma[ya, xa, yb, xb]``, ``xa`` in 2D ``gamma[xa, xb]``):
each partial is a :class:`Stage1Partial` (additive, picklable), so slabs can be refocused where
they are read and summed by a tree reduction.

``engine.refocus(ds, plan, layouts, progress)`` is ``prepare`` then ``apply(ds.gamma)``.

A new engine goes in a module of this package: a class with ``name``,
``device_description()``, ``prepare()`` returning an object with ``layouts``, ``apply()``,
``partial()`` and ``finish()``, and ``refocus()``; add its name to :data:`ENGINES` and a branch
to :func:`make_engine`; test it against :class:`~cpi_cl.engines.reference.ReferenceEngine`
(tests/test_engines.py's random geometry).

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.system`, :mod:`cpi_cl.model`,
:mod:`cpi_cl.files`, :mod:`cpi_cl.opencl`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from cpi_cl.engines.partial import Stage1Partial
from cpi_cl.errors import CPIError

if TYPE_CHECKING:  # pragma: no cover - typing only
    import numpy as np

    from cpi_cl.files.dataset import Dataset
    from cpi_cl.model.optics import RefocusPlan
    from cpi_cl.model.planes import PlaneLayout

#: engine names accepted by :func:`make_engine` (and ``cpi-cl refocus --engine``); ``auto``
#: is OpenCL when a device can build and run the kernels, else the host engine
ENGINES = ("auto", "opencl", "host", "reference")

__all__ = ["ENGINES", "Engine", "PreparedRefocus", "Stage1Partial", "host_fallback",
           "make_engine"]


@runtime_checkable
class PreparedRefocus(Protocol):
    """A refocus operator built once from geometry, applied to any Gamma of its shape."""

    layouts: list[PlaneLayout]

    def apply(self, gamma: Any, progress: Callable[[int], None] | None = None
              ) -> list[np.ndarray]: ...

    def partial(self, gamma_slab: np.ndarray, start: int) -> Stage1Partial: ...

    def finish(self, partial: Stage1Partial) -> list[np.ndarray]: ...


@runtime_checkable
class Engine(Protocol):
    """What :func:`cpi_cl.refocus.refocus_stack`, the service and the Dask tasks use."""

    name: str

    def device_description(self) -> str: ...

    def prepare(self, ds: Dataset, plan: RefocusPlan, layouts: list[PlaneLayout] | None = None,
                *, memory_budget: int | None = None) -> PreparedRefocus: ...

    def refocus(self, ds: Dataset, plan: RefocusPlan, layouts: list[PlaneLayout],
                progress: Callable[[int], None] | None = None) -> list[np.ndarray]: ...


def make_engine(name: str = "auto", runtime=None, **options) -> Engine:
    """The engine called ``name``:

    ``auto`` (default)
        the OpenCL engine on the chosen device (``runtime``, else the process-wide one) when
        that device builds the refocus kernels; otherwise, when the device was the ranking's
        choice (not named by the user), with a :class:`RuntimeWarning` and the reason in its
        ``device_choice()`` (every output's provenance), the host engine;
    ``opencl``
        the OpenCL engine, no fallback: a device that cannot build is a
        :class:`~cpi_cl.errors.DeviceError` (exit code 3 in the CLI); ``options`` as
        :class:`~cpi_cl.engines.opencl.OpenCLEngine` (``memory_budget``, ``h_budget_bytes``,
        ``profile``...);
    ``host``
        NumPy/SciPy float32 on the host's cores (:class:`~cpi_cl.engines.host.HostEngine`;
        ``memory_budget``, ``threads``); the OpenCL engine's results without OpenCL;
    ``reference``
        NumPy float64 on the host, slow: the yardstick of the tests (no options).
    """
    if name == "auto":
        return _auto_engine(runtime, **options)
    if name == "opencl":
        from cpi_cl.engines.opencl import OpenCLEngine

        return OpenCLEngine(runtime, **options)
    if name == "host":
        from cpi_cl.engines.host import HostEngine

        if runtime is not None:
            raise CPIError("the host engine runs no OpenCL runtime")
        return HostEngine(**_host_options(options))
    if name == "reference":
        from cpi_cl.engines.reference import ReferenceEngine

        unknown = sorted(set(options) - {"memory_budget"})
        if unknown or runtime is not None:
            raise CPIError(f"the reference engine takes no options (got {unknown or 'runtime'})")
        return ReferenceEngine()
    raise CPIError(f"unknown engine {name!r}; choose one of {', '.join(ENGINES)}")


#: options of the OpenCL engine that the host engine also takes
_HOST_OPTIONS = ("memory_budget", "threads")


def _host_options(options: dict) -> dict:
    """The options that apply to the host engine (the OpenCL engine's device tuning, such as
    ``h_budget_bytes`` or ``profile``, has no meaning there and is dropped)."""
    return {k: v for k, v in options.items() if k in _HOST_OPTIONS}


def _auto_engine(runtime=None, **options) -> Engine:
    """OpenCL when the device can build and run the refocus kernels, else the host engine
    with the reason (see :func:`make_engine`). A device named by the user (``PYOPENCL_CTX``,
    or a runtime opened from a spec) is never replaced: its failure is the DeviceError."""
    import os

    from cpi_cl.errors import DeviceError

    if runtime is not None:
        named = runtime.choice.startswith("requested")
    else:
        named = bool(os.environ.get("PYOPENCL_CTX", "").strip())
    try:
        from cpi_cl.engines.opencl import OpenCLEngine

        engine = OpenCLEngine(runtime, **{k: v for k, v in options.items() if k != "threads"})
        engine.work_sizes()  # builds refocus.cl: a driver whose compiler fails says so here
        return engine
    except DeviceError as exc:
        if named:
            raise
        return host_fallback(exc, **options)


def host_fallback(error: Exception, **options) -> Engine:
    """The host engine in place of an OpenCL engine that could not be made (``error``): a
    :class:`RuntimeWarning`, and the reason in its ``device_choice()``."""
    import warnings

    from cpi_cl.engines.host import HostEngine

    text = str(error).strip()
    reason = text.splitlines()[0] if text else type(error).__name__
    why = f"host engine: no OpenCL device could run the refocus kernels ({reason})"
    warnings.warn(f"cpi-cl: {why}", RuntimeWarning, stacklevel=3)
    return HostEngine(**_host_options(options), choice=why)
