"""Partial co-moments of frame ranges, for correlation split across processes or machines.

A :class:`PartialMoments` holds what the streaming :class:`~cpi_cl.correlation.Correlator`
accumulates over frames ``[start, stop)``: the count ``n``, the float64 means of both detectors
and the float32 centred co-moment ``M`` (plus the per-frame sums, for the drift record). Partials
of disjoint, contiguous ranges merge exactly with Chan et al.'s pairwise formula
(:func:`~cpi_cl.correlation.moments.merge_states`), so Gamma of the merged partials is the
single-process Gamma to float32 rounding, whatever the split. Merging is done in frame order
(sorted by ``start``), which makes the result deterministic.

:func:`correlate_range` computes a partial through the same readers, ROI, binning and
compute-path choice as :func:`~cpi_cl.correlation.correlate_sources`; :func:`save_partial` /
:func:`load_partial` store one atomically as ``.npz``; :func:`merge_partials` and
:func:`merge_partial_files` merge; :func:`finalize_partial` turns the merged partial into a
:class:`~cpi_cl.correlation.CorrelationResult`.

With ``differential=True`` a partial also carries the bucket moments of a differential Gamma
(:class:`~cpi_cl.correlation.moments.BucketMoments`: arrays ``bucket_c_a``, ``bucket_c_b`` and
``bucket_scalars`` = ``[mean_sa, mean_sb, c_s]``, float64), merged with the same formula. Files
without them (written before, or without ``differential``) load and merge as before; finishing
them into a differential Gamma is refused.

A partial may be of a *tile* (``layout_a``/``layout_b`` smaller ROIs of the whole detectors,
:func:`~cpi_cl.correlation.tiled.sub_layout`): with ``bucket_layouts=(whole_a, whole_b)`` its
per-frame sums - the diagnostics and the buckets ``S_A``, ``S_B`` of a differential Gamma - are
those of the whole ROIs, so that the bucket moments of every (tile, frame range) partial are
the whole-detector ones restricted to the tile's pixels and merge exactly across frame ranges
(the distributed correlation, :mod:`cpi_cl.distributed.tiles`). The header's
``meta["bucket_layouts"]`` then records the whole layouts.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from cpi_cl.correlation.binary import BinaryCorrelator, use_popcount
from cpi_cl.correlation.correlator import (
    FINALIZE_ROWS,
    QUANTITIES,
    CorrelationResult,
    Correlator,
    bucket_images,
    check_differential,
    feed_frames,
)
from cpi_cl.correlation.moments import BucketMoments, MomentState, finalize_inplace, merge_states
from cpi_cl.correlation.sources import FrameSource
from cpi_cl.errors import CPIError, FramesError
from cpi_cl.model.layout import DetectorLayout
from cpi_cl.system.atomic import atomic_path

FORMAT = "cpi-cl-partial/1"


@dataclass
class PartialMoments:
    """Co-moment of frames ``start:stop``: ``state`` (``n``, float64 means, bucket moments or
    None), ``m`` float32 ``[P_A, P_B]``, per-frame sums and ``meta`` (layouts, compute path,
    device)."""

    start: int
    stop: int
    state: MomentState
    m: np.ndarray
    frame_sums_a: np.ndarray
    frame_sums_b: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.state.n


def correlate_range(source_a: FrameSource, source_b: FrameSource | None,
                    layout_a: DetectorLayout, layout_b: DetectorLayout, start: int, stop: int,
                    *, path: str = "auto", memory_budget: int | None = None,
                    chunk_frames: int | None = None, device: str | None = None, runtime=None,
                    progress: Callable[[int, int], None] | None = None,
                    differential: bool = False,
                    bucket_layouts: tuple[DetectorLayout, DetectorLayout] | None = None,
                    bucket_sums: tuple[np.ndarray, np.ndarray] | None = None
                    ) -> PartialMoments:
    """The partial co-moment of frames ``[start, stop)`` (``source_b=None``: two ROIs of one
    stack). ``progress(done, total)`` after every chunk; it may raise to stop early.
    ``differential``: also stream the bucket moments (for a differential Gamma).
    ``bucket_layouts``: the whole detectors' layouts when ``layout_a``/``layout_b`` are a tile
    of them: per-frame sums (and buckets) of the whole ROIs (module docstring). Not with the
    popcount path (1-bit frames): pass ``path="opencl"`` or ``"numpy"`` for such a tile.
    ``bucket_sums``: those whole-ROI per-frame sums of frames ``[start, stop)``, already known
    (float64 ``[stop - start]`` each; needs ``bucket_layouts``): the tile then reads only its
    own pixels of a memory-mapped stack."""
    same = source_b is None or source_b is source_a
    sb = source_a if same else source_b
    n = source_a.n_frames
    if not same and sb.n_frames != n:
        raise FramesError(f"D_A has {n} frames and D_B {sb.n_frames}: the detectors must have "
                          "the same number of frames")
    if not 0 <= start < stop <= n:
        raise CPIError(f"frame range {start}:{stop} is empty or outside the {n} frames")
    raw_bytes = source_a.frame_bytes + (0 if same else sb.frame_bytes)
    options: dict = {}
    cls: type = Correlator
    if bucket_layouts is not None:
        full_a, full_b = bucket_layouts
        if (full_a.ndim, full_b.ndim) != (layout_a.ndim, layout_b.ndim):
            raise CPIError("bucket layouts must have the dimensions of the tile's layouts")
        if use_popcount(path, source_a, sb):
            raise CPIError("a tile with whole-ROI buckets is not computed on the popcount path "
                           "(1-bit frames): correlate it with path 'opencl' or 'numpy'")
        options["bucket_layouts"] = (full_a, full_b)
        if bucket_sums is not None:
            sums = tuple(np.asarray(v, dtype=np.float64).reshape(-1) for v in bucket_sums)
            if any(v.size != stop - start for v in sums):
                raise CPIError(f"bucket sums of {[v.size for v in sums]} frames for the "
                               f"{stop - start} frames {start}:{stop}")
            options["bucket_sums"] = sums
    elif bucket_sums is not None:
        raise CPIError("bucket sums need the whole layouts they are of (bucket_layouts)")
    elif use_popcount(path, source_a, sb):
        cls = BinaryCorrelator
    corr = cls(layout_a, layout_b, source_a.dtype, sb.dtype, path=path,
               memory_budget=memory_budget, chunk_frames=chunk_frames, device=device,
               runtime=runtime, extra_frame_bytes=2 * raw_bytes,
               differential=differential, **options)
    try:
        feed_frames(corr, source_a, None if same else sb, start, stop, progress)
        m = corr.acc.comoment(copy=False)
    finally:
        corr.close()
    meta = {"layout_a": layout_a.describe(), "layout_b": layout_b.describe(),
            "compute_path": corr.path, "path_reason": corr.path_reason, "device": corr.device,
            "calibration": corr.calibration, "chunk_frames": corr.chunk_frames,
            "seconds": round(corr.seconds, 4)}
    if bucket_layouts is not None:
        meta["bucket_layouts"] = [lay.describe() for lay in bucket_layouts]
    return PartialMoments(start, stop, corr.state, m, *corr.frame_sums(), meta)


def save_partial(path: str | os.PathLike, p: PartialMoments) -> Path:
    """Write ``p`` atomically as an ``.npz`` (arrays + one JSON header)."""
    bm = p.state.buckets
    header = {"format": FORMAT, "start": int(p.start), "stop": int(p.stop), "n": int(p.n),
              "meta": p.meta, "buckets": bm is not None}
    extra = {} if bm is None else {
        "bucket_c_a": bm.c_a, "bucket_c_b": bm.c_b,
        "bucket_scalars": np.array([bm.mean_sa, bm.mean_sb, bm.c_s], dtype=np.float64)}
    final = Path(path)
    with atomic_path(final, overwrite=True) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, header=np.array(json.dumps(header)), m=p.m, mean_a=p.state.mean_a,
                     mean_b=p.state.mean_b, frame_sums_a=p.frame_sums_a,
                     frame_sums_b=p.frame_sums_b, **extra)
    return final


def read_partial_header(path: str | os.PathLike) -> dict:
    """The JSON header of a partial file (``start``, ``stop``, ``n``, ``meta``)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            header = json.loads(str(f["header"]))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise CPIError(f"unreadable partial-moment file {path}: {exc}") from exc
    if header.get("format") != FORMAT:
        raise CPIError(f"{path} is not a {FORMAT} file")
    return header


def load_partial(path: str | os.PathLike) -> PartialMoments:
    """A partial written by :func:`save_partial`."""
    header = read_partial_header(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            m = np.ascontiguousarray(f["m"], dtype=np.float32)
            state = MomentState(m.shape[0], m.shape[1])
            state.n = int(header["n"])
            state.mean_a[:] = f["mean_a"]
            state.mean_b[:] = f["mean_b"]
            sums_a, sums_b = f["frame_sums_a"], f["frame_sums_b"]
            if header.get("buckets"):
                bm = BucketMoments(m.shape[0], m.shape[1])
                bm.c_a[:], bm.c_b[:] = f["bucket_c_a"], f["bucket_c_b"]
                bm.mean_sa, bm.mean_sb, bm.c_s = (float(v) for v in f["bucket_scalars"])
                state.buckets = bm
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise CPIError(f"unreadable partial-moment file {path}: {exc}") from exc
    return PartialMoments(int(header["start"]), int(header["stop"]), state, m, sums_a, sums_b,
                          header["meta"])


def merge_partials(parts: Iterable[PartialMoments]) -> PartialMoments:
    """Merge partials of contiguous frame ranges, in the order given (each must start where the
    previous stopped); the first partial's buffers are reused for the result."""
    acc: PartialMoments | None = None
    sums_a: list[np.ndarray] = []
    sums_b: list[np.ndarray] = []
    for p in parts:
        if acc is None:
            acc = p
        else:
            if p.start != acc.stop:
                raise CPIError(f"partials do not tile the frames: got frames {p.start}:{p.stop}"
                               f" after {acc.start}:{acc.stop}")
            if p.m.shape != acc.m.shape:
                raise CPIError(f"partials of different shapes: {p.m.shape} and {acc.m.shape}")
            if p.meta.get("bucket_layouts") != acc.meta.get("bucket_layouts"):
                raise CPIError("partials with per-frame sums of different ROIs (bucket "
                               "layouts) do not merge")
            merge_states(acc.m, acc.state, p.m, p.state)
            acc.stop = p.stop
            devices = acc.meta.get("devices") or [acc.meta.get("device")]
            if p.meta.get("device") not in devices:
                devices.append(p.meta.get("device"))
            acc.meta["devices"] = devices
        sums_a.append(p.frame_sums_a)
        sums_b.append(p.frame_sums_b)
    if acc is None:
        raise CPIError("no partial moments to merge")
    acc.frame_sums_a, acc.frame_sums_b = np.concatenate(sums_a), np.concatenate(sums_b)
    return acc


def merge_partial_files(paths: Sequence[str | os.PathLike]) -> PartialMoments:
    """Merge partial files in frame order (sorted by ``start``, whatever order ``paths`` are
    in), loading one at a time."""
    ordered = sorted(paths, key=lambda p: int(read_partial_header(p)["start"]))
    return merge_partials(load_partial(p) for p in ordered)


def finalize_partial(p: PartialMoments, layout_a: DetectorLayout, layout_b: DetectorLayout, *,
                     kappa: int = 1, quantity: str = "gamma",
                     offset_a=(0.0, 0.0), offset_b=(0.0, 0.0),
                     differential: bool = False) -> CorrelationResult:
    """Gamma (or g2 - 1) of a (merged) partial; converts ``p.m`` in place. ``differential``
    needs partials that all carry bucket moments (``correlate_range(differential=True)``)."""
    if kappa not in (0, 1):
        raise CPIError(f"kappa must be 0 or 1, got {kappa}")
    check_differential(differential, kappa)
    if differential and p.state.buckets is None:
        raise CPIError("a differential Gamma needs bucket moments in every partial; these "
                       "partials were computed without them (correlate_range(..., "
                       "differential=True))")
    if quantity not in QUANTITIES:
        raise CPIError(f"quantity must be one of {QUANTITIES}, got {quantity!r}")
    if p.n == 0:
        raise FramesError("no frames have been correlated (empty stack)")
    la, lb = layout_a, layout_b
    if p.m.shape != (la.n_pix, lb.n_pix):
        raise CPIError(f"partial of shape {p.m.shape} does not match the layouts "
                       f"({la.n_pix}, {lb.n_pix})")
    buckets = bucket_images(p.state, la, lb) if differential else {}  # checks before m changes
    fin = finalize_inplace(p.m, p.state, kappa, quantity, FINALIZE_ROWS,
                           differential=differential)
    meta = p.meta
    devices = meta.get("devices") or [meta.get("device", "")]
    return CorrelationResult(
        gamma=p.m.reshape((*la.shape, *lb.shape)),
        quantity=quantity,
        kappa=int(kappa),
        n_frames=p.n,
        mean_a=p.state.mean_a.reshape(la.shape).copy(),
        mean_b=p.state.mean_b.reshape(lb.shape).copy(),
        pseudo_ghost_a=fin.ghost_a.reshape(la.shape),
        pseudo_ghost_b=fin.ghost_b.reshape(lb.shape),
        frame_sums_a=p.frame_sums_a,
        frame_sums_b=p.frame_sums_b,
        layout_a=la.describe(),
        layout_b=lb.describe(),
        pitch_a=la.pitch,
        pitch_b=lb.pitch,
        offset_a=(float(offset_a[0]), float(offset_a[1])),
        offset_b=(float(offset_b[0]), float(offset_b[1])),
        compute_path=str(meta.get("compute_path", "")),
        path_reason=str(meta.get("path_reason", "")),
        device="; ".join(str(d) for d in devices),
        calibration=dict(meta.get("calibration") or {}),
        stats={"frame_ranges": "merged partial moments"},
        g2_undefined=fin.undefined,
        created=datetime.now(UTC).isoformat(timespec="seconds"),
        differential=bool(differential),
        buckets=buckets,
    )
