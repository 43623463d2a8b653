"""The record of one correlation (:class:`CorrelationResult`) and the checks both correlators
share (the float :class:`~cpi_cl.correlation.correlator.Correlator` and the popcount
:class:`~cpi_cl.correlation.binary.BinaryCorrelator`): a module below both, so neither imports
the other's module to build its result."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from cpi_cl import __version__
from cpi_cl.correlation.moments import MomentState
from cpi_cl.correlation.sources import packed_row_bytes, storage_dtype
from cpi_cl.errors import CPIError, FramesError
from cpi_cl.model.layout import DetectorLayout
from cpi_cl.model.setups import RecordedSetup
from cpi_cl.model.units import UNKNOWN

QUANTITIES = ("gamma", "g2-1")
FINALIZE_ROWS = 256


@dataclass
class CorrelationResult:
    """Gamma (or g2 - 1) with everything needed to use and audit it.

    ``gamma`` float32 in the module's axis order; ``mean_*`` and ``pseudo_ghost_*`` float64
    binned images of each detector (``pseudo_ghost_a[r_a] = sum_rb Gamma(r_a, r_b)`` of Gamma
    with ``kappa``, also when g2 - 1 is stored); ``frame_sums_*`` float64 per-frame sums of the
    binned ROI (drift; the buckets ``S_A``, ``S_B`` of a differential Gamma); pitches ``(y, x)``
    of the binned pixels in detector length units, ``unit`` (:mod:`cpi_cl.model.units`: ``um``,
    ``mm``...
    or ``unknown``). ``differential``: Gamma is Gamma_diff, with
    ``buckets`` its diagnostics (:func:`~cpi_cl.correlation.moments.bucket_diagnostics`: ``k_a``
    and ``cov_a_bucket`` images of D_A's shape, ``k_b``, ``cov_b_bucket`` of D_B's, scalars).
    ``setup``: the setup the frames were taken with (the dataset file records it), or None.
    """

    gamma: np.ndarray
    quantity: str
    kappa: int
    n_frames: int
    mean_a: np.ndarray
    mean_b: np.ndarray
    pseudo_ghost_a: np.ndarray
    pseudo_ghost_b: np.ndarray
    frame_sums_a: np.ndarray
    frame_sums_b: np.ndarray
    layout_a: dict
    layout_b: dict
    pitch_a: tuple[float, float]
    pitch_b: tuple[float, float]
    offset_a: tuple[float, float] = (0.0, 0.0)
    offset_b: tuple[float, float] = (0.0, 0.0)
    compute_path: str = ""
    path_reason: str = ""
    device: str = ""
    calibration: dict = field(default_factory=dict)
    inputs: list[dict] = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    g2_undefined: int = 0
    created: str = ""
    software: str = f"cpi-cl {__version__}"
    differential: bool = False
    buckets: dict = field(default_factory=dict)
    unit: str = UNKNOWN
    setup: RecordedSetup | None = None

    def to_dataset(self):
        """The :class:`cpi_cl.files.dataset.Dataset` that refocusing reads."""
        from cpi_cl.files.dataset import Dataset

        return Dataset.create(self.gamma, self.pitch_a, self.pitch_b, self.offset_a,
                              self.offset_b, unit=self.unit, setup=self.setup)

    def summary(self) -> dict:
        """A JSON-friendly summary (no arrays)."""
        return {
            "quantity": self.quantity,
            "kappa": self.kappa,
            "differential": self.differential,
            "frames": self.n_frames,
            "gamma_shape": list(self.gamma.shape),
            "shape_a": self.layout_a["shape"],
            "shape_b": self.layout_b["shape"],
            "pitch_a": list(self.pitch_a),
            "pitch_b": list(self.pitch_b),
            "unit": self.unit,
            "setup": None if self.setup is None else self.setup.to_json(),
            "compute_path": self.compute_path,
            "path_reason": self.path_reason,
            "device": self.device,
            "calibration": self.calibration,
            "g2_undefined": self.g2_undefined,
            "inputs": self.inputs,
            **self.stats,
        }


def _frame_format_ok(layout: DetectorLayout, dtype: np.dtype, frames: np.ndarray, who: str):
    if frames.ndim != layout.ndim + 1:
        raise FramesError(f"{who}: expected frames [frame, {'y, ' if layout.ndim == 2 else ''}x]"
                          f", got shape {frames.shape}")
    h, w = layout.sensor
    want = ((w,) if layout.ndim == 1 else (h, w))
    if layout.packed:
        want = (*want[:-1], packed_row_bytes(w))
    if tuple(frames.shape[1:]) != want:
        raise FramesError(f"{who}: frames of shape {tuple(frames.shape[1:])}, the layout expects "
                          f"{want}")
    if storage_dtype(frames.dtype, who) != dtype:
        raise FramesError(f"{who}: dtype {frames.dtype} differs from the declared {dtype}")


def check_differential(differential: bool, kappa: int) -> None:
    """Refuse ``differential`` with ``kappa=0``: the mean products cancel in Gamma_diff, so it is
    the kappa = 1 form only."""
    if differential and int(kappa) != 1:
        raise CPIError("--differential is the kappa = 1 form (the <I_A><I_B> terms cancel in "
                       "it); kappa 0 is not defined for it")


def bucket_images(state: MomentState, la: DetectorLayout, lb: DetectorLayout) -> dict:
    """:func:`~cpi_cl.correlation.moments.bucket_diagnostics` with the per-pixel vectors shaped
    as each detector's binned image; zero mean buckets raise :class:`FramesError`."""
    from cpi_cl.correlation.moments import bucket_diagnostics

    try:
        diag = bucket_diagnostics(state)
    except FramesError as exc:
        raise FramesError(f"differential correlation: {exc}") from exc
    for key, shape in (("k_a", la.shape), ("cov_a_bucket", la.shape), ("k_b", lb.shape),
                       ("cov_b_bucket", lb.shape)):
        diag[key] = diag[key].reshape(shape)
    return diag


def correlator_result(corr, gamma: np.ndarray, n: int, mean_a: np.ndarray, mean_b: np.ndarray,
                      fin, stats: dict, buckets: dict) -> CorrelationResult:
    """The :class:`CorrelationResult` of a finished correlator ``corr`` (float or popcount:
    ``la``/``lb`` layouts, ``quantity``, ``kappa``, ``path``, ``path_reason``, ``device``,
    ``calibration``, ``differential`` and its per-frame sums ``frame_sums()``): ``gamma``
    in the module's axis order, ``mean_*`` flat per-pixel means, ``fin`` the finalisation's
    pseudo-ghost images and g2-undefined count."""
    la, lb = corr.la, corr.lb
    sums_a, sums_b = corr.frame_sums()
    return CorrelationResult(
        gamma=gamma,
        quantity=corr.quantity,
        kappa=corr.kappa,
        n_frames=n,
        mean_a=mean_a.reshape(la.shape).copy(),
        mean_b=mean_b.reshape(lb.shape).copy(),
        pseudo_ghost_a=fin.ghost_a.reshape(la.shape),
        pseudo_ghost_b=fin.ghost_b.reshape(lb.shape),
        frame_sums_a=sums_a.astype(np.float64),
        frame_sums_b=sums_b.astype(np.float64),
        layout_a=la.describe(),
        layout_b=lb.describe(),
        pitch_a=la.pitch,
        pitch_b=lb.pitch,
        compute_path=corr.path,
        path_reason=corr.path_reason,
        device=corr.device,
        calibration=corr.calibration,
        stats=stats,
        g2_undefined=fin.undefined,
        created=datetime.now(UTC).isoformat(timespec="seconds"),
        differential=corr.differential,
        buckets=buckets,
    )
