"""What the streaming correlators share: adding in-memory frames chunk by chunk
(:class:`ArrayUpdates`, the ``update`` of :class:`~cpi_cl.correlation.Correlator` and of the
popcount :class:`~cpi_cl.correlation.binary.BinaryCorrelator`) and the timing figures of a run
(:func:`run_stats`, also those of an out-of-core correlation,
:mod:`~cpi_cl.correlation.tiled`).

Frames are in storage layout over the full sensor: ``[frame, x]`` for 1D detectors,
``[frame, y, x]`` for image sensors (``x`` as packed bytes for bit-packed rows).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cpi_cl.correlation.result import QUANTITIES, _frame_format_ok, check_differential
from cpi_cl.errors import CPIError, FramesError
from cpi_cl.model.layout import DetectorLayout
from cpi_cl.system.memory import peak_rss


class ArrayUpdates:
    """Mixin: :meth:`update` for a correlator that has the layouts ``la``, ``lb``, the storage
    dtypes ``dtype_a``, ``dtype_b``, ``chunk_frames``, ``_closed``, the per-frame sums of each
    chunk in ``_sums_a``, ``_sums_b`` and ``add_chunk(chunk_a, chunk_b)`` (at most
    ``chunk_frames`` frames, not re-validated); :meth:`frame_sums` reads them."""

    la: DetectorLayout
    lb: DetectorLayout
    dtype_a: np.dtype
    dtype_b: np.dtype
    chunk_frames: int
    _closed: bool
    _sums_a: list[np.ndarray]
    _sums_b: list[np.ndarray]

    def add_chunk(self, chunk_a: np.ndarray, chunk_b: np.ndarray) -> None:  # pragma: no cover
        raise NotImplementedError

    def frame_sums(self) -> tuple[np.ndarray, np.ndarray]:
        """``(D_A, D_B)``: each frame's sum over the detector's binned ROI (its ``scale``
        applied), one value per frame added so far, in order."""
        return np.concatenate(self._sums_a), np.concatenate(self._sums_b)

    def update(self, frames_a, frames_b=None) -> None:
        """Add frames (storage layout, full sensor: ``[n, (h,) w]``); ``frames_b=None``: both
        detectors are ROIs of ``frames_a``."""
        if self._closed:
            raise CPIError("this correlator has been finished; start a new one")
        a = np.asarray(frames_a)
        b = a if frames_b is None else np.asarray(frames_b)
        _frame_format_ok(self.la, self.dtype_a, a, "D_A")
        _frame_format_ok(self.lb, self.dtype_b, b, "D_B")
        if a.shape[0] != b.shape[0]:
            raise FramesError(f"D_A has {a.shape[0]} frames and D_B {b.shape[0]}: the detectors "
                              "must have the same number of frames")
        if a.shape[0] == 0:
            raise FramesError("no frames given")
        for k0 in range(0, a.shape[0], self.chunk_frames):
            k1 = min(k0 + self.chunk_frames, a.shape[0])
            ca = a[k0:k1]
            self.add_chunk(ca, ca if frames_b is None else b[k0:k1])


def run_stats(seconds: float, product_seconds: float, pixel_pairs: int, n: int,
              chunk_frames: int, memory_budget: int, work: dict | None = None) -> dict:
    """The figures of a correlation of ``n`` frames over ``pixel_pairs`` (``P_A P_B``) binned
    pixel pairs: ``seconds`` (wall) and ``product_seconds`` (the products alone), rounded to
    0.1 ms; ``gflop`` = ``2 P_A P_B N / 1e9`` (the float path's figure of merit, also for the
    popcount path) and the rates ``gflops``, ``product_gflops`` (GFLOP/s) and ``frames_per_s``
    (None for a zero time); ``chunk_frames``, ``memory_budget`` (bytes) and the process's
    ``peak_rss`` (bytes). ``work``: further figures, placed before ``frames_per_s``."""
    gflop = 2.0 * pixel_pairs * n * 1e-9
    # rates to 4 significant digits, not decimals: a tiny run's 0.0004 GFLOP/s is no 0
    return {
        "seconds": round(seconds, 4),
        "product_seconds": round(product_seconds, 4),
        "gflop": float(f"{gflop:.4g}"),
        "gflops": float(f"{gflop / seconds:.4g}") if seconds > 0 else None,
        "product_gflops": (float(f"{gflop / product_seconds:.4g}") if product_seconds > 0
                           else None),
        **(work or {}),
        "frames_per_s": round(n / seconds, 2) if seconds > 0 else None,
        "chunk_frames": chunk_frames,
        "memory_budget": memory_budget,
        "peak_rss": peak_rss(),
    }


def check_options(layout_a: DetectorLayout, layout_b: DetectorLayout, kappa: int,
                  quantity: str, differential: bool) -> None:
    """Refuse what no correlator computes: ``kappa`` other than 0 or 1, ``differential`` with
    ``kappa=0``, a ``quantity`` outside :data:`~cpi_cl.correlation.result.QUANTITIES`, and a
    1D detector with an image sensor."""
    if kappa not in (0, 1):
        raise CPIError(f"kappa must be 0 or 1, got {kappa}")
    check_differential(differential, kappa)
    if quantity not in QUANTITIES:
        raise CPIError(f"quantity must be one of {QUANTITIES}, got {quantity!r}")
    if layout_a.ndim != layout_b.ndim:
        raise FramesError(
            f"D_A frames are {layout_a.ndim}D and D_B frames {layout_b.ndim}D: both detectors "
            "must be 1D ([frame, x]) or both image sensors ([frame, y, x])"
        )


def runtime_factory(runtime=None, device: str | None = None) -> Callable[[], object]:
    """The OpenCL runtime to use when a path needs one, made only then: ``runtime`` when given,
    else the runtime of ``device`` (``--device``), else the default one."""

    def factory():
        if runtime is not None:
            return runtime
        from cpi_cl.opencl.runtime import create_runtime, default_runtime

        return create_runtime(device) if device is not None else default_runtime()

    return factory
