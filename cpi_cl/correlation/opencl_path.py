"""The OpenCL path: raw frames uploaded as stored, converted, binned and centred on the device
(``prepare_frames``), the product accumulated in float32 by ``accumulate_products`` (tiled, local
memory: GPUs and other accelerators) or ``accumulate_products_vec`` (float16 vectors, no
barriers: CPU devices), all in ``kernels/correlate.cl``.

The co-moment lives on the device as bands of rows of ``M`` (each at most ``band_bytes`` and
within the device's ``max_mem_alloc_size``), padded to 64 x 64 tiles. Reading it back copies band
by band straight into the host array (rectangular reads) and can release each band as it goes,
so host + device never hold much more than one ``M`` (PoCL's device memory is host memory).

Path choice (:func:`choose_path`): on a CPU OpenCL device (PoCL) the OpenCL product competes
for the same cores as the host BLAS, which is ~5x faster there (233 vs 50 GFLOP/s measured in
``BENCHMARKS.md``), so ``auto`` takes the host path without measuring. On any
other device ``auto`` runs a short calibration (both products on the problem's own pixel counts,
capped at 1024 x 1024 pixels and 256 frames, best of two) and takes the faster; the timings are
reported in the diagnostics. Before that, :func:`probe` runs the whole OpenCL pipeline once on a
few tiny frames. Any OpenCL failure while choosing (a kernel that does not build or launch, a
wrong probe result, a calibration that fails) makes ``auto`` and ``measure`` fall back to the host
path with a warning, and the reason says why.

The detectors, the accumulator and the product kernel are processing objects
(:class:`~cpi_cl.opencl.processing.OpenCLProcessing`) on the runtime's queue, so their work runs
in one order and the product's device time comes from that queue's profiling. Work sizes come
from the device (``CL_KERNEL_WORK_GROUP_SIZE`` of each compiled kernel, see
:meth:`~cpi_cl.opencl.processing.OpenCLProcessing.local_size` and
:meth:`~cpi_cl.opencl.processing.OpenCLProcessing.work_group_2d`): ``prepare_frames`` runs with
the largest power of two <= 64 the kernel allows, the tiled product with the largest LX x LY
work-group of :data:`TILED_SHAPES` that fits (its ``reqd_work_group_size`` is compiled from the
same ``-D`` values, so the device can always honour it), the vector product with the largest
of 16/8/4/2/1.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from cpi_cl.correlation.moments import N_EXTRA, ChunkTerms
from cpi_cl.errors import CPIError, DeviceError, ResourceLimitError
from cpi_cl.model.layout import DetectorLayout
from cpi_cl.opencl.processing import OpenCLProcessing
from cpi_cl.opencl.runtime import Runtime

KERNELS = "correlate.cl"
TILE = 64  # rows and columns of M per work-group
K_STEP = 16  # frames per local-memory step
PREP_LOCAL = 64  # preferred local size of prepare_frames (the device may allow less)
#: work-group shapes (LX, LY) of the tiled product, best first; each tile (4 LY x 4 LX) divides
#: the 64-padding of M, and 16 frames x (4 LX + 4 LY) floats of local memory (<= 8 KiB)
TILED_SHAPES = ((16, 16), (16, 8), (8, 8), (8, 4), (4, 4), (4, 2), (2, 2), (2, 1), (1, 1))
DEFAULT_BAND_BYTES = 128 << 20

_RAW_TYPES = {
    np.dtype(np.uint8): ("uchar", "uint"),
    np.dtype(np.uint16): ("ushort", "uint"),
    np.dtype(np.float32): ("float", "float"),
}

_CALIBRATION: dict[tuple, dict] = {}


INT32_MAX = (1 << 31) - 1


def i32(value: int, what: str) -> np.int32:
    """``value`` as a kernel's ``int`` argument; ResourceLimitError past 2**31 - 1 (never a
    silent wrap). The kernels' ``int`` arguments are pixel counts, frame counts, strides and
    offsets within one detector; every index into a buffer is formed in ``size_t`` from them
    (``kernels/correlate.cl``), so Gamma and its bands may exceed 2**31 elements."""
    v = int(value)
    if not 0 <= v <= INT32_MAX:
        raise ResourceLimitError(f"{what} = {v} does not fit the correlation kernels' 32-bit "
                                 "int argument (at most 2**31 - 1): bin or use a smaller ROI")
    return np.int32(v)


def prepare_args(layout: DetectorLayout, n: int, frame_elems: int, row_elems: int, bit0: int,
                 ld: int) -> tuple[np.int32, ...]:
    """The integer arguments of ``prepare_frames`` in kernel order (n, frame_stride,
    row_stride, bit0, bw, by, bx), then (n_extra, n_pix, ld), each checked by :func:`i32`."""
    return (i32(n, "frames per chunk"), i32(frame_elems, "frame stride"),
            i32(row_elems, "row stride"), i32(bit0, "bit offset"),
            i32(layout.shape[-1], "binned width"), i32(layout.by, "bin y"),
            i32(layout.bx, "bin x"), i32(N_EXTRA, "extra rows"),
            i32(layout.n_pix, "pixels"), i32(ld, "padded pixels"))


def product_args(k_pad: int, lda: int, a_col0: int, ldb: int) -> tuple[np.int32, ...]:
    """The integer arguments of the product kernels (k_pad, lda, a_col0, ldb, ldm = ldb)."""
    return (i32(k_pad, "padded frames"), i32(lda, "padded D_A pixels"),
            i32(a_col0, "band offset"), i32(ldb, "padded D_B pixels"))


def _round_up(n: int, m: int) -> int:
    return -(-int(n) // m) * m


def build_options(dtype: np.dtype, packed: bool) -> tuple[str, ...]:
    """Compile options of ``prepare_frames`` for frames stored as ``dtype``."""
    raw_t, acc_t = _RAW_TYPES[np.dtype(dtype)]
    opts = (f"-DRAW_T={raw_t}", f"-DACC_T={acc_t}")
    return opts + ("-DPACKED1",) if packed else opts


class _Detector(OpenCLProcessing):
    """Device buffers and the ``prepare_frames`` kernel of one detector's chunk, on ``rt``'s
    queue (shared: its work is ordered with the product's). Declared buffers: ``raw`` (the
    chunk as stored), ``x`` (the prepared frames ``[k_max, ld]`` float32, pixels padded to
    :data:`TILE`), ``shift`` and ``extra`` (per pixel, float32)."""

    def __init__(self, rt: Runtime, layout: DetectorLayout, dtype: np.dtype, max_frames: int,
                 k_max: int) -> None:
        super().__init__(rt, queue=rt.queue)
        self.layout = layout
        self.dtype = np.dtype(dtype)
        self.ld = _round_up(layout.n_pix, TILE)
        r = layout.roi
        self.row_elems = (((r.x % 8) + r.w + 7) // 8) if layout.packed else r.w
        self.frame_elems = self.row_elems * r.h
        self.allocate("raw", max_frames * self.frame_elems * self.dtype.itemsize,
                      access="read_only")
        self.allocate("x", 4 * k_max * self.ld)
        self.allocate("shift", 4 * layout.n_pix, access="read_only")
        self.allocate("extra", 4 * N_EXTRA * layout.n_pix, access="read_only")
        self.prepare_kernel = self.kernel(KERNELS, "prepare_frames",
                                          build_options(dtype, layout.packed))
        self.local = self.local_size("prepare_frames", self.prepare_kernel, PREP_LOCAL)

    @property
    def x(self):
        """The prepared frames' buffer (``[k_max, ld]`` float32)."""
        return self.buffers["x"]

    @staticmethod
    def nbytes(layout: DetectorLayout, itemsize: int, max_frames: int, k_max: int) -> int:
        r = layout.roi
        row = (((r.x % 8) + r.w + 7) // 8) if layout.packed else r.w
        return (max_frames * row * r.h * itemsize + 4 * k_max * _round_up(layout.n_pix, TILE)
                + 4 * (1 + N_EXTRA) * layout.n_pix)

    def upload(self, q, chunk: np.ndarray, shift: np.ndarray, extra: np.ndarray, n: int,
               k_pad: int):
        """Copy a chunk of ``n`` storage frames with its per-pixel ``shift`` and ``extra`` rows
        to the device and enqueue ``prepare_frames`` on queue ``q`` (one of this context's)
        over ``k_pad`` rows of :attr:`x`; returns the kernel's event."""
        import pyopencl as cl

        view, bit0 = self.layout.crop(chunk)
        b = self.buffers
        cl.enqueue_copy(q, b["raw"], np.ascontiguousarray(view), is_blocking=True)
        cl.enqueue_copy(q, b["shift"], np.ascontiguousarray(shift, np.float32), is_blocking=True)
        cl.enqueue_copy(q, b["extra"], np.ascontiguousarray(extra, np.float32), is_blocking=True)
        lay = self.layout
        n_, fs, rs, b0, bw, by, bx, n_extra, n_pix, ld = prepare_args(
            lay, n, self.frame_elems, self.row_elems, bit0, self.ld)
        return self.prepare_kernel(
            q, (self.ld, k_pad), (self.local, 1),
            b["raw"], n_, fs, rs, b0, bw, by, bx,
            np.float32(lay.scale), b["shift"], b["extra"], n_extra, n_pix, ld, b["x"],
        )


class OpenCLAccumulator(OpenCLProcessing):
    """Co-moment accumulator on an OpenCL device, on the runtime's queue (shared with its
    detectors and product kernel). Declared buffers: the bands of ``M`` (``band<i>``, listed
    in :attr:`bands` as ``(first row, rows, buffer)``); :meth:`release` frees them and the
    detectors' buffers."""

    name = "opencl"

    def __init__(self, rt: Runtime, layout_a: DetectorLayout, layout_b: DetectorLayout,
                 dtype_a: np.dtype, dtype_b: np.dtype, max_frames: int,
                 band_bytes: int = DEFAULT_BAND_BYTES) -> None:
        super().__init__(rt, queue=rt.queue)
        self.k_max = _round_up(max_frames + N_EXTRA, K_STEP)
        self.a = _Detector(rt, layout_a, dtype_a, max_frames, self.k_max)
        self.b = _Detector(rt, layout_b, dtype_b, max_frames, self.k_max)
        self.p_a, self.p_b = layout_a.n_pix, layout_b.n_pix
        self.band_rows = band_rows(self.a.ld, self.b.ld, band_bytes, rt)
        self.bands: list[tuple[int, int, object]] = []
        zero = self.kernel(KERNELS, "zero_floats")
        local = self.local_size("zero_floats", zero, 64)
        for r0 in range(0, self.a.ld, self.band_rows):
            rows = min(self.band_rows, self.a.ld - r0)
            n = rows * self.b.ld
            buf = self.allocate(f"band{len(self.bands)}", 4 * n)
            self.run("zero_floats", zero, (_round_up(n, local),), (local,), np.uint64(n), buf)
            self.bands.append((r0, rows, buf))
        self.wait()
        self.product = ProductKernel(rt)

    @property
    def product_seconds(self) -> float:
        """Device seconds of the product kernels settled so far (profiled on the runtime's
        queue)."""
        return self.product.kernel_seconds()

    @staticmethod
    def device_bytes(layout_a: DetectorLayout, layout_b: DetectorLayout, itemsize_a: int,
                     itemsize_b: int) -> tuple[int, int, int]:
        """Device bytes: ``(accumulator, fixed chunk buffers, chunk buffers per frame)``."""
        acc = 4 * _round_up(layout_a.n_pix, TILE) * _round_up(layout_b.n_pix, TILE)
        fixed = per_frame = 0
        for lay, size in ((layout_a, itemsize_a), (layout_b, itemsize_b)):
            one = _Detector.nbytes(lay, size, 1, 1)
            two = _Detector.nbytes(lay, size, 2, 2)
            per_frame += two - one
            fixed += one - (two - one) + 4 * (N_EXTRA + K_STEP) * _round_up(lay.n_pix, TILE)
        return acc, fixed, per_frame

    def add(self, chunk_a: np.ndarray, chunk_b: np.ndarray, t: ChunkTerms) -> None:
        """Upload one chunk of storage frames and accumulate its product."""
        k_pad = _round_up(t.n + N_EXTRA, K_STEP)
        with self.device_errors("correlation kernels failed", out_of_memory=False):
            self.a.upload(self.queue, chunk_a, t.shift_a, t.extra_a, t.n, k_pad)
            self.b.upload(self.queue, chunk_b, t.shift_b, t.extra_b, t.n, k_pad)
            for r0, rows, buf in self.bands:
                self.product(k_pad, self.a.x, self.a.ld, r0, rows, self.b.x, self.b.ld, buf)
        self.product.settle(keep=len(self.bands) * 2)

    def comoment(self, *, copy: bool) -> np.ndarray:
        """Read ``M`` [P_A, P_B] back; ``copy=False`` frees each device band once it is read."""
        self.product.settle()
        out = np.empty((self.p_a, self.p_b), dtype=np.float32)
        bands = self.bands
        for idx, (r0, rows, buf) in enumerate(bands):
            n_rows = min(rows, self.p_a - r0)
            if n_rows > 0:
                self.read(out[r0 : r0 + n_rows], buf,
                          buffer_origin=(0, 0), host_origin=(0, 0), region=(4 * self.p_b, n_rows),
                          buffer_pitches=(4 * self.b.ld,), host_pitches=(4 * self.p_b,))
            if not copy:
                self.free(f"band{idx}")
                bands[idx] = (r0, rows, None)
        if not copy:
            self.release()
        return out

    def release(self) -> None:
        """Free the bands of ``M`` and the detectors' buffers (the product times stay)."""
        self.bands = []
        for part in (self.a, self.b, self.product):
            part.close()
        self.close()


class ProductKernel(OpenCLProcessing):
    """``M[band] += XA[:, a_col0 : a_col0 + rows]^T XB``: the tiled local-memory kernel on GPUs
    and other accelerators, the vector kernel on CPU devices (see ``kernels/correlate.cl``).
    Enqueued on ``rt``'s queue; its runs are profiled when that queue profiles
    (:meth:`~cpi_cl.opencl.processing.OpenCLProcessing.kernel_seconds`)."""

    def __init__(self, rt: Runtime, variant: str | None = None) -> None:
        super().__init__(rt, queue=rt.queue, profile=True)
        self.variant = variant or ("vec" if rt.is_cpu else "tiled")
        if self.variant == "tiled":
            self.compiled, self.shape = tiled_product_kernel(self)
        elif self.variant == "vec":
            self.compiled = self.kernel(KERNELS, "accumulate_products_vec",
                                        self.alignment_options())
            lim = self.kernel_limits(self.compiled)
            self.limit = lim["work_group_size"]
            self.record_work_size("accumulate_products_vec", [min(16, self.limit), 1], lim,
                                  note="largest of 16/8/4/2/1 dividing ldm / 16 per call")
        else:
            raise ValueError(f"variant must be 'tiled' or 'vec', got {variant!r}")

    def __call__(self, k_pad: int, xa, lda: int, a_col0: int, rows: int, xb, ldb: int, m):
        """Enqueue on ``rows`` (multiple of 64) rows; ``lda``, ``ldb`` multiples of 64."""
        k, la_, a0, lb_ = product_args(k_pad, lda, a_col0, ldb)
        args = (k, la_, a0, xa, lb_, xb, lb_, m)
        name = self.compiled.function_name
        if self.variant == "tiled":
            return self.run(name, self.compiled, (ldb // 4, rows // 4), self.shape, *args)
        g0 = ldb // 16
        local0 = next(v for v in (16, 8, 4, 2, 1) if g0 % v == 0 and v <= self.limit)
        return self.run(name, self.compiled, (g0, rows // VEC_ROWS), (local0, 1), *args)


def tiled_product_kernel(p: OpenCLProcessing):
    """``(kernel, (LX, LY))``: the tiled product compiled for the largest work-group shape of
    :data:`TILED_SHAPES` that the compiled kernel can run on ``p``'s device (its work-group
    limit, the work-item limits per dimension, local memory); chosen once per runtime."""
    done = p.runtime.work_sizes.get("accumulate_products")
    if done is not None:
        lx, ly = done["local"]
        return p.kernel(KERNELS, "accumulate_products", (f"-DLX={lx}", f"-DLY={ly}")), (lx, ly)
    knl, shape, _ = p.work_group_2d(KERNELS, "accumulate_products", TILED_SHAPES,
                                    lambda lx, ly: (f"-DLX={lx}", f"-DLY={ly}"),
                                    "the tiled correlation product")
    return knl, shape


VEC_ROWS = 8


def work_sizes(rt: Runtime) -> dict:
    """The local sizes the correlation kernels use on ``rt``'s device (``cpi-cl devices --json``;
    ``prepare_frames`` built for uint16 frames)."""
    knl = rt.kernel(KERNELS, "prepare_frames", build_options(np.dtype(np.uint16), False))
    rt.local_size("prepare_frames", knl, PREP_LOCAL)
    product = ProductKernel(rt)
    names = ("prepare_frames", product.compiled.function_name)
    return {k: v for k, v in rt.work_sizes.items() if k in names}


def band_rows(lda: int, ldb: int, band_bytes: int, rt: Runtime) -> int:
    """Rows of ``M`` per device buffer: a multiple of 64 within ``band_bytes`` and the device's
    single-allocation limit."""
    limit = min(int(band_bytes), int(rt.device.max_mem_alloc_size))
    rows = (limit // (4 * ldb)) // TILE * TILE
    if rows < TILE:
        raise ResourceLimitError(
            f"one 64-row band of the correlation ({4 * TILE * ldb / 2**20:.0f} MiB) exceeds the "
            f"device's allocation limit ({limit / 2**20:.0f} MiB)"
        )
    return min(rows, lda)


# ------------------------------------------------------------------------------------------------
# choosing the path
# ------------------------------------------------------------------------------------------------
PATHS = ("auto", "numpy", "opencl", "measure", "popcount")


def _gemm_opencl_seconds(rt: Runtime, pa: int, pb: int, k: int, repeats: int = 2) -> float:
    lda, ldb, k = _round_up(pa, TILE), _round_up(pb, TILE), _round_up(k, K_STEP)
    rng = np.random.default_rng(0)
    with ProductKernel(rt) as product:
        xa = product.upload("xa", rng.standard_normal((k, lda), dtype=np.float32))
        xb = product.upload("xb", rng.standard_normal((k, ldb), dtype=np.float32))
        m = product.allocate("m", 4 * lda * ldb)
        times = []
        for _ in range(repeats + 1):  # the first run also pays for the build: not counted
            product.wait()
            t0 = time.perf_counter()
            product(k, xa, lda, 0, lda, xb, ldb, m)
            product.wait()
            times.append(time.perf_counter() - t0)
    return min(times[1:])


def gemm_numpy_seconds(pa: int, pb: int, k: int, repeats: int = 2) -> float:
    """Best time of the host path's SGEMM ``M[pa, pb] += Xa^T Xb`` with ``k`` frames."""
    from scipy.linalg import blas

    rng = np.random.default_rng(0)
    xa = rng.standard_normal((k, pa), dtype=np.float32)
    xb = rng.standard_normal((k, pb), dtype=np.float32)
    m = np.zeros((pa, pb), dtype=np.float32)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        blas.sgemm(1.0, xb.T, xa.T, beta=1.0, c=m.T, trans_b=1, overwrite_c=1)
        best = min(best, time.perf_counter() - t0)
    return best


def probe(rt: Runtime, dtype_a=np.uint16, dtype_b=np.uint16) -> float:
    """Run the whole OpenCL pipeline once on tiny frames of these dtypes (build, zeroing,
    prepare_frames, product, read-back) and return its relative error against float64, so that
    ``auto`` learns of a kernel that fails on this device before it commits to OpenCL."""
    from cpi_cl.correlation.moments import MomentState
    from cpi_cl.correlation.sources import ArraySource
    from cpi_cl.model.layout import Binning, resolve_layout

    rng = np.random.default_rng(0)
    n = 5
    frames = []
    for dt in (dtype_a, dtype_b):
        x = rng.integers(0, 200, size=(n, 3, 7)).astype(dt)
        frames.append(x)
    la, lb = (resolve_layout(name, ArraySource(f), None, Binning())
              for name, f in zip("ab", frames, strict=True))
    acc = OpenCLAccumulator(rt, la, lb, np.dtype(dtype_a), np.dtype(dtype_b), n)
    try:
        zero_a, zero_b = np.zeros(la.n_pix), np.zeros(lb.n_pix)
        acc.add(frames[0], frames[1], MomentState(la.n_pix, lb.n_pix).chunk_terms(zero_a, zero_b,
                                                                                  n))
        got = acc.comoment(copy=False)
    finally:
        acc.release()
    ref = frames[0].reshape(n, -1).astype(np.float64).T @ frames[1].reshape(n, -1)
    return float(np.linalg.norm(got - ref) / np.linalg.norm(ref))


def calibrate(rt: Runtime, p_a: int, p_b: int, frames: int = 256) -> dict:
    """Time both products on ``min(P, 1024)`` pixels and ``frames`` frames (cached per device
    and size); returns GFLOP/s of each."""
    pa, pb = min(p_a, 1024), min(p_b, 1024)
    key = (rt.device.int_ptr, pa, pb, frames)
    if key not in _CALIBRATION:
        flop = 2.0 * pa * pb * frames
        t_np = gemm_numpy_seconds(pa, pb, frames)
        t_cl = _gemm_opencl_seconds(rt, pa, pb, frames)
        _CALIBRATION[key] = {
            "pixels": [pa, pb],
            "frames": frames,
            "numpy_gflops": float(f"{flop / t_np * 1e-9:.4g}"),
            "opencl_gflops": float(f"{flop / t_cl * 1e-9:.4g}"),
        }
    return dict(_CALIBRATION[key])


def choose_path(requested: str, p_a: int, p_b: int, runtime_factory) -> tuple[str, str, dict,
                                                                               Runtime | None]:
    """``(path, reason, calibration, runtime)``; path is ``"numpy-blas"`` or ``"opencl"``.

    ``requested``: ``numpy`` / ``opencl`` force a path; ``auto`` applies the rule of the module
    docstring; ``measure`` calibrates on any device."""
    if requested not in PATHS:
        raise CPIError(f"unknown compute path {requested!r} (use {', '.join(PATHS)})")
    if requested == "popcount":  # chosen before a float correlator exists (binary.use_popcount)
        raise CPIError("--path popcount (exact 1-bit correlation) runs in one process, in core; "
                       "this run (tiles out of core) uses the float paths: use --path auto")
    if requested == "numpy":
        return "numpy-blas", "requested (--path numpy)", {}, None
    try:
        rt = runtime_factory()
    except DeviceError as exc:
        if requested == "opencl":
            raise
        return "numpy-blas", f"no usable OpenCL device ({exc})", {}, None
    if requested == "opencl":
        return "opencl", f"requested (--path opencl); device {rt.choice}", {}, rt
    if requested == "auto" and rt.is_cpu:
        return ("numpy-blas",
                f"OpenCL device is a CPU ({rt.describe()}): the host BLAS runs on the same cores "
                "and is much faster there (rule; --path measure to time both)", {}, rt)
    import pyopencl as cl

    try:
        err = probe(rt)
        if not err <= 1e-5:
            raise DeviceError(f"the correlation kernels give a relative error of {err:.1e} on "
                              "a 5-frame probe")
        cal = calibrate(rt, p_a, p_b)
    except (cl.Error, DeviceError) as exc:
        reason = (f"OpenCL failed on {rt.describe()} while choosing the path (probe, "
                  f"calibration), so the host path runs: {type(exc).__name__}: {exc}")
        warnings.warn(reason, RuntimeWarning, stacklevel=2)
        return "numpy-blas", reason, {"opencl_error": f"{type(exc).__name__}: {exc}"}, rt
    faster = "opencl" if cal["opencl_gflops"] > cal["numpy_gflops"] else "numpy-blas"
    reason = (f"measured on {rt.describe()}: OpenCL {cal['opencl_gflops']:.1f} GFLOP/s vs NumPy "
              f"BLAS {cal['numpy_gflops']:.1f} GFLOP/s")
    if faster == "opencl":
        reason += f"; device {rt.choice}"
    return faster, reason, cal, rt
