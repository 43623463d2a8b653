"""Streaming correlation of two detectors' frames (eq. 1 of the paper).

``Gamma(r_a, r_b) = <I_A(r_a) I_B(r_b)> - kappa <I_A(r_a)><I_B(r_b)>`` (kappa 0 or 1), or the
normalised ``g2 - 1 = <I_A I_B> / (<I_A><I_B>) - 1``, averaged over frames; or
(``differential=True``) the differential Gamma of the authors' analysis code, common-mode
source fluctuations cancelled with per-frame buckets ``S_A``, ``S_B``
(:mod:`~cpi_cl.correlation.moments` has the formula; ``g2 - 1`` is then
``Gamma_diff / (<I_A><I_B>)``; kappa must be 1). Output axis order:
``gamma[xa, xb]`` for 1D detectors (frames ``[frame, x]``), ``gamma[ya, xa, yb, xb]`` for image
sensors (frames ``[frame, y, x]``), pixels of the binned ROIs.

:class:`Correlator` consumes frames chunk by chunk (any number of :meth:`Correlator.update`
calls, e.g. as frames arrive) with memory bounded by a budget and independent of the frame count;
:meth:`Correlator.result` can be taken at any time. :func:`correlate_sources` drives it over
files, :func:`correlate_arrays` over in-memory stacks.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Callable

import numpy as np

from cpi_cl.correlation.binary import BinaryCorrelator, use_popcount
from cpi_cl.correlation.host_path import HostAccumulator
from cpi_cl.correlation.moments import MomentState, bucket_chunk, finalize_inplace
from cpi_cl.correlation.opencl_path import (
    DEFAULT_BAND_BYTES,
    OpenCLAccumulator,
    choose_path,
)
from cpi_cl.correlation.result import (  # noqa: F401 (re-exported: the public names)
    FINALIZE_ROWS,
    QUANTITIES,
    CorrelationResult,
    _frame_format_ok,
    bucket_images,
    check_differential,
    correlator_result,
)
from cpi_cl.correlation.sources import (
    ArraySource,
    FrameSource,
    packed_row_bytes,
)
from cpi_cl.correlation.streaming import ArrayUpdates, check_options, run_stats, runtime_factory
from cpi_cl.errors import CPIError, FramesError, ResourceLimitError
from cpi_cl.model.geometry import yx_pair
from cpi_cl.model.layout import Binning, DetectorLayout, Roi, resolve_layout
from cpi_cl.model.units import parse_unit
from cpi_cl.system.memory import current_rss, default_budget

DEFAULT_MAX_CHUNK = 1024
MARGIN_BYTES = 64 << 20


class Correlator(ArrayUpdates):
    """Incremental correlation of D_A and D_B frames (see the module docstring).

    ``path``: ``auto`` / ``numpy`` / ``opencl`` / ``measure`` (see
    :func:`cpi_cl.correlation.opencl_path.choose_path`); ``memory_budget``: bytes the whole
    process may use at its peak (default: 75 % of the memory available); ``chunk_frames``: frames
    per product (default: as many as the budget allows, at most 1024); ``differential``: also
    stream the bucket moments and finish into the differential Gamma (needs ``kappa=1``).
    ``bucket_layouts``: ``(layout, layout)`` of the whole detectors when ``layout_a``/``_b``
    are tiles of them (out-of-core correlation, :mod:`~cpi_cl.correlation.tiled`): the
    per-frame sums (``frame_sums_*``, the buckets ``S_A``, ``S_B``) are then of the whole ROIs;
    ``bucket_sums``: those per-frame sums already known (``[N]`` float64 each, frames counted
    from the first added), so that a tile does not read the rest of the ROIs again.
    """

    def __init__(self, layout_a: DetectorLayout, layout_b: DetectorLayout, dtype_a, dtype_b, *,
                 kappa: int = 1, quantity: str = "gamma", path: str = "auto",
                 memory_budget: int | None = None, chunk_frames: int | None = None,
                 device: str | None = None, runtime=None, band_bytes: int = DEFAULT_BAND_BYTES,
                 extra_frame_bytes: int = 0, differential: bool = False,
                 bucket_layouts: tuple[DetectorLayout, DetectorLayout] | None = None,
                 bucket_sums: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        check_options(layout_a, layout_b, kappa, quantity, differential)
        if chunk_frames is not None and chunk_frames < 1:
            raise CPIError(f"chunk frames must be >= 1, got {chunk_frames}")
        self.la, self.lb = layout_a, layout_b
        self.bucket_layouts = bucket_layouts
        self.bucket_sums = bucket_sums
        self.dtype_a, self.dtype_b = np.dtype(dtype_a), np.dtype(dtype_b)
        self.kappa, self.quantity = int(kappa), quantity
        self.differential = bool(differential)
        pa, pb = layout_a.n_pix, layout_b.n_pix

        self.path, self.path_reason, self.calibration, self.runtime = choose_path(
            path, pa, pb, runtime_factory(runtime, device))
        self.device = (self.runtime.describe() if self.path == "opencl"
                       else "host CPU (NumPy/SciPy BLAS)")
        self.memory_budget = int(memory_budget) if memory_budget else default_budget()
        self.chunk_frames = self._plan(chunk_frames, band_bytes, extra_frame_bytes)
        if self.path == "opencl":
            self.acc = OpenCLAccumulator(self.runtime, layout_a, layout_b, self.dtype_a,
                                         self.dtype_b, self.chunk_frames, band_bytes)
        else:
            self.acc = HostAccumulator(layout_a, layout_b, self.chunk_frames)
        self.state = MomentState(pa, pb, buckets=self.differential)
        self._sums_a: list[np.ndarray] = []
        self._sums_b: list[np.ndarray] = []
        self.seconds = 0.0
        self._closed = False

    # --------------------------------------------------------------------------------------------
    def _plan(self, chunk_frames: int | None, band_bytes: int, extra_frame_bytes: int) -> int:
        """Frames per chunk within the memory budget (see :meth:`memory_plan`)."""
        plan = self.memory_plan(band_bytes, extra_frame_bytes)
        room = self.memory_budget - plan["baseline"] - plan["fixed"] - MARGIN_BYTES
        fits = room // plan["per_frame"] if room > 0 else 0
        if fits < 1:
            raise ResourceLimitError(
                f"the correlation needs {plan['fixed'] / 2**20:.0f} MiB for Gamma "
                f"{self.la.shape} x {self.lb.shape} plus {plan['per_frame'] / 2**20:.2f} MiB per "
                f"frame of a chunk, and the process already uses {plan['baseline'] / 2**20:.0f} "
                f"MiB: more than the memory budget of {self.memory_budget / 2**20:.0f} MiB "
                "(raise --memory-budget, bin more, or use smaller ROIs)"
            )
        if self.path == "opencl" and not self.runtime.is_cpu:  # separate device memory
            acc_dev, fixed_dev, frame_dev = OpenCLAccumulator.device_bytes(
                self.la, self.lb, self.dtype_a.itemsize, self.dtype_b.itemsize)
            dev_room = int(0.9 * int(self.runtime.device.global_mem_size)) - acc_dev - fixed_dev
            if dev_room < frame_dev:
                raise ResourceLimitError(
                    f"Gamma needs {acc_dev / 2**20:.0f} MiB on {self.runtime.describe()}, which "
                    f"has {int(self.runtime.device.global_mem_size) / 2**20:.0f} MiB")
            fits = min(fits, dev_room // frame_dev)
        if chunk_frames is not None:
            if chunk_frames > fits:
                raise ResourceLimitError(
                    f"a chunk of {chunk_frames} frames does not fit the memory budget of "
                    f"{self.memory_budget / 2**20:.0f} MiB (at most {fits} frames)"
                )
            return int(chunk_frames)
        return int(min(fits, DEFAULT_MAX_CHUNK))

    def memory_plan(self, band_bytes: int = DEFAULT_BAND_BYTES, extra_frame_bytes: int = 0
                    ) -> dict:
        """Bytes: ``baseline`` (resident now), ``fixed`` (accumulator, final pass) and
        ``per_frame`` (chunk buffers per frame of a chunk, host + device-on-host)."""
        fixed, per_frame = memory_needs(self.la, self.lb, self.dtype_a, self.dtype_b, self.path,
                                        self.runtime, self.differential, band_bytes,
                                        extra_frame_bytes, self.bucket_layouts)
        return {"baseline": current_rss(), "fixed": int(fixed), "per_frame": int(per_frame)}

    # --------------------------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return self.state.n

    def add_chunk(self, chunk_a: np.ndarray, chunk_b: np.ndarray) -> None:
        """Add at most ``chunk_frames`` frames (native storage dtype, not re-validated)."""
        t0 = time.perf_counter()
        n = chunk_a.shape[0]
        if n > self.chunk_frames:
            raise CPIError(f"chunk of {n} frames exceeds chunk_frames={self.chunk_frames}")
        pa_vals, pb_vals = self.la.pixels(chunk_a), self.lb.pixels(chunk_b)
        sum_a, fs_a = self.la.sums(pa_vals)
        sum_b, fs_b = self.lb.sums(pb_vals)
        if self.bucket_sums is not None:  # a tile: the whole ROIs' per-frame sums, known
            k = self.state.n
            fs_a, fs_b = (s[k : k + n] for s in self.bucket_sums)
            if fs_a.size != n or fs_b.size != n:
                raise CPIError(f"bucket sums end before frame {k + n}")
        elif self.bucket_layouts is not None:  # a tile: per-frame sums of the whole ROIs
            full_a, full_b = self.bucket_layouts
            fs_a = full_a.sums(full_a.pixels(chunk_a))[1]
            fs_b = full_b.sums(full_b.pixels(chunk_b))[1]
        for who, fs in (("D_A", fs_a), ("D_B", fs_b)):
            bad = ~np.isfinite(fs)
            if bad.any():
                k = self.state.n + int(np.argmax(bad))
                raise FramesError(f"{who}: frame {k} contains NaN or Inf values "
                                  f"({int(bad.sum())} bad frames in frames {self.state.n}.."
                                  f"{self.state.n + n - 1})")
        terms = self.state.chunk_terms(sum_a, sum_b, n)
        if self.state.buckets is not None:
            terms.buckets = bucket_chunk(pa_vals, fs_a, terms.mean_a, self.la, pb_vals, fs_b,
                                         terms.mean_b, self.lb)
        self.acc.add(chunk_a, chunk_b, terms)
        self.state.commit(terms)
        self._sums_a.append(fs_a)
        self._sums_b.append(fs_b)
        self.seconds += time.perf_counter() - t0

    # --------------------------------------------------------------------------------------------
    def result(self, *, copy: bool = True) -> CorrelationResult:
        """Gamma of the frames so far. ``copy=False`` finishes the correlator and converts its
        accumulator in place (no second Gamma-sized buffer)."""
        if self.state.n == 0:
            raise FramesError("no frames have been correlated (empty stack)")
        t0 = time.perf_counter()
        # zero mean buckets fail here, before the accumulator is handed over
        buckets = bucket_images(self.state, self.la, self.lb) if self.differential else {}
        m = self.acc.comoment(copy=copy)
        if not copy:
            self._closed = True
        fin = finalize_inplace(m, self.state, self.kappa, self.quantity, FINALIZE_ROWS,
                               differential=self.differential)
        la, lb = self.la, self.lb
        gamma = m.reshape((*la.shape, *lb.shape))
        seconds = self.seconds + (time.perf_counter() - t0)
        n = self.state.n
        stats = run_stats(seconds, self.acc.product_seconds, la.n_pix * lb.n_pix, n,
                          self.chunk_frames, self.memory_budget)
        if self.path == "opencl":
            stats["opencl_kernel"] = self.acc.product.variant
        return correlator_result(self, gamma, n, self.state.mean_a, self.state.mean_b, fin,
                                 stats, buckets)

    def close(self) -> None:
        """Free the accumulator (device buffers included)."""
        self.acc.release()
        self._closed = True


def memory_needs(la: DetectorLayout, lb: DetectorLayout, dtype_a, dtype_b, path: str, runtime,
                 differential: bool, band_bytes: int = DEFAULT_BAND_BYTES,
                 extra_frame_bytes: int = 0,
                 bucket_layouts: tuple[DetectorLayout, DetectorLayout] | None = None
                 ) -> tuple[int, int]:
    """``(fixed, per_frame)`` host bytes of a correlation of ``la`` x ``lb`` on ``path``
    (``"numpy"`` or ``"opencl"`` with ``runtime``): the accumulator and final pass, and the
    chunk buffers per frame of a chunk (see :meth:`Correlator.memory_plan`)."""
    dtype_a, dtype_b = np.dtype(dtype_a), np.dtype(dtype_b)
    pa, pb = la.n_pix, lb.n_pix
    final_tmp = 3 * 8 * min(FINALIZE_ROWS, pa) * pb  # float64 row blocks of the final pass
    if differential:  # bucket moments: a float64 weighted ROI sum and its binned copy
        final_tmp += max(2 * 8 * lay.roi.h * lay.roi.w for lay in (la, lb))
    if bucket_layouts is not None:  # per-frame sums of the whole ROIs (int64/float64 images)
        final_tmp += sum(16 * lay.roi.h * lay.roi.w for lay in bucket_layouts)
    per_frame = extra_frame_bytes
    for lay, dt in ((la, dtype_a), (lb, dtype_b)):
        crop = lay.roi.h * (packed_row_bytes(lay.roi.w + 7) if lay.packed else lay.roi.w)
        per_frame += 2 * crop * dt.itemsize  # a contiguous or reshaped copy of the ROI
        if lay.packed:
            per_frame += lay.roi.h * lay.roi.w  # unpacked 0/1 bytes for the host sums
    if path == "opencl":
        acc_dev, fixed_dev, frame_dev = OpenCLAccumulator.device_bytes(
            la, lb, dtype_a.itemsize, dtype_b.itemsize)
        if runtime.is_cpu:  # device memory is host memory (PoCL)
            # during the run: the device accumulator; at the end its bands move one by one
            # into the host array, so at most one band is held twice
            fixed = acc_dev + min(band_bytes, acc_dev) + fixed_dev + final_tmp
            per_frame += frame_dev
        else:
            fixed = 4 * pa * pb + final_tmp
    else:
        fixed = 4 * pa * pb + final_tmp
        per_frame += 4 * (pa + pb)
    return int(fixed), int(per_frame)


# ------------------------------------------------------------------------------------------------
class _FileHasher:
    """sha256 of files, computed in a background thread while the frames are correlated."""

    def __init__(self, files) -> None:
        self.files = list(dict.fromkeys(files))
        self.digests: dict = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._error: BaseException | None = None

    def _run(self) -> None:
        try:
            for path in self.files:
                h = hashlib.sha256()
                with open(path, "rb") as fh:
                    while not self._stop.is_set():
                        block = fh.read(4 << 20)
                        if not block:
                            break
                        h.update(block)
                self.digests[path] = h.hexdigest()
        except OSError as exc:  # pragma: no cover - file vanished while hashing
            self._error = exc

    def start(self) -> _FileHasher:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def result(self) -> dict:
        self._thread.join()
        if self._error is not None:  # pragma: no cover
            raise FramesError(f"cannot hash the input: {self._error}")
        return self.digests


def correlate_sources(
    source_a: FrameSource,
    source_b: FrameSource | None,
    layout_a: DetectorLayout,
    layout_b: DetectorLayout,
    *,
    kappa: int = 1,
    quantity: str = "gamma",
    differential: bool = False,
    path: str = "auto",
    memory_budget: int | None = None,
    chunk_frames: int | None = None,
    max_frames: int | None = None,
    device: str | None = None,
    runtime=None,
    offset_a=(0.0, 0.0),
    offset_b=(0.0, 0.0),
    hash_inputs: bool = True,
    progress: Callable[[int, int], None] | None = None,
    unit: str | None = None,
) -> CorrelationResult:
    """Correlate two stacks (or, ``source_b=None``, two ROIs of one stack), reading each chunk
    of frames once. ``progress(done, total)`` after every chunk. ``unit``: the length unit of
    the pitches and offsets, recorded in the result (None: unknown)."""
    unit = parse_unit(unit)  # a bad spelling fails before any work
    same, sb, n, raw_bytes = _paired_sources(source_a, source_b, max_frames)
    cls = BinaryCorrelator if use_popcount(path, source_a, sb) else Correlator
    corr = cls(layout_a, layout_b, source_a.dtype, sb.dtype, kappa=kappa,
                      quantity=quantity, differential=differential, path=path,
                      memory_budget=memory_budget,
                      chunk_frames=chunk_frames, device=device, runtime=runtime,
                      extra_frame_bytes=2 * raw_bytes)
    files = [s.file for s in (source_a, sb) if s.file is not None]
    hasher = _FileHasher(files).start() if hash_inputs else None
    ok = False
    try:
        feed_frames(corr, source_a, None if same else sb, 0, n, progress)
        res = corr.result(copy=False)
        ok = True
    finally:
        if not ok:
            corr.close()
            if hasher is not None:
                hasher.stop()
    digests = hasher.result() if hasher is not None else {}
    res.offset_a = (float(offset_a[0]), float(offset_a[1]))
    res.offset_b = (float(offset_b[0]), float(offset_b[1]))
    res.inputs = _inputs(source_a, sb, same, digests, n)
    res.unit = unit
    return res


def _paired_sources(source_a: FrameSource, source_b: FrameSource | None,
                    max_frames: int | None) -> tuple[bool, FrameSource, int, int]:
    """``(same, source_b, n, raw_bytes)`` of a correlation of ``source_a`` with ``source_b``
    (``None`` or ``source_a`` itself: two ROIs of one stack, ``same``): the source read for D_B,
    the frames to correlate (all, at most ``max_frames``) and the stored bytes of one frame of
    both (one of a single stack). Different frame counts raise :class:`FramesError`."""
    same = source_b is None or source_b is source_a
    sb = source_a if same else source_b
    n = source_a.n_frames
    if not same and sb.n_frames != n:
        raise FramesError(f"D_A has {n} frames ({source_a.name}) and D_B {sb.n_frames} "
                          f"({sb.name}): the detectors must have the same number of frames")
    if max_frames is not None:
        if max_frames < 1:
            raise CPIError(f"max frames must be >= 1, got {max_frames}")
        n = min(n, max_frames)
    return same, sb, n, source_a.frame_bytes + (0 if same else sb.frame_bytes)


def feed_frames(corr: Correlator, source_a: FrameSource, source_b: FrameSource | None,
                start: int, stop: int,
                progress: Callable[[int, int], None] | None = None) -> None:
    """Add frames ``[start, stop)`` of the sources to ``corr``, one chunk read at a time
    (``source_b=None``: both detectors are ROIs of ``source_a``); ``progress(done, total)``
    after every chunk, counted from ``start``."""
    same = source_b is None or source_b is source_a
    sb = source_a if same else source_b
    for k0 in range(start, stop, corr.chunk_frames):
        k1 = min(k0 + corr.chunk_frames, stop)
        ca = source_a.read(k0, k1)
        cb = ca if same else sb.read(k0, k1)
        corr.add_chunk(ca, cb)
        del ca, cb
        source_a.release(k0, k1)
        if not same:
            sb.release(k0, k1)
        if progress is not None:
            progress(k1 - start, stop - start)


def _inputs(sa: FrameSource, sb: FrameSource, same: bool, digests: dict, n: int) -> list[dict]:
    out = []
    for det, src in (("a+b", sa),) if same else (("a", sa), ("b", sb)):
        out.append({
            "detector": det,
            "source": src.name,
            "file": None if src.file is None else str(src.file),
            "sha256": digests.get(src.file) if src.file is not None else None,
            "frames_used": n,
            "frames_in_file": src.n_frames,
            "dtype": str(src.file_dtype) if src.packed_width is None else "bit-packed 1-bit",
            "frame_shape": list(src.frame_shape),
        })
    return out


def correlate_arrays(
    frames_a,
    frames_b=None,
    *,
    roi_a: Roi | None = None,
    roi_b: Roi | None = None,
    bin_a: Binning | None = None,
    bin_b: Binning | None = None,
    pitch_a=(1.0, 1.0),
    pitch_b=(1.0, 1.0),
    packed_width_a: int | None = None,
    packed_width_b: int | None = None,
    **options,
) -> CorrelationResult:
    """Correlate in-memory stacks (``frames_b=None``: two ROIs of ``frames_a``); ``options`` as
    for :func:`correlate_sources`. Input hashes are of the arrays' bytes."""
    sa = ArraySource(frames_a, name="frames_a", packed_width=packed_width_a)
    sb = sa if frames_b is None else ArraySource(frames_b, name="frames_b",
                                                 packed_width=packed_width_b)
    if frames_b is None and (roi_a is None or roi_b is None):
        raise FramesError("one stack for both detectors needs both ROIs (roi_a and roi_b)")
    la = resolve_layout("a", sa, roi_a, bin_a or Binning(), _pair(pitch_a))
    lb = resolve_layout("b", sb, roi_b, bin_b or Binning(), _pair(pitch_b))
    hash_inputs = options.pop("hash_inputs", True)
    res = correlate_sources(sa, None if sb is sa else sb, la, lb, hash_inputs=False, **options)
    if hash_inputs:
        for entry, src in zip(res.inputs, (sa,) if sb is sa else (sa, sb), strict=True):
            entry["sha256"] = hashlib.sha256(np.ascontiguousarray(src._a).data).hexdigest()
    return res


def _pair(v) -> tuple[float, float]:
    return yx_pair(v, "pitch/offset", CPIError)
