"""Exact correlation of 1-bit (binary, e.g. SPAD) frames by AND + popcount (kernels/popcount.cl).

For 0/1 frames ``a_t(p_a)``, ``b_t(p_b)``, ``t < N``, everything Gamma needs is an integer:

    C[p_a, p_b] = sum_t a_t(p_a) b_t(p_b)      (co-occurrence counts, exact, <= N)
    S_A[p_a]    = sum_t a_t(p_a),  S_B[p_b] = sum_t b_t(p_b)      (per-pixel counts)
    Gamma       = <I_A I_B> - kappa <I_A><I_B> = (N C - kappa S_A S_B^T) / N^2

The numerator is formed exactly in int64 and divided once in float64 (a float64 fallback when
``N^2`` nears 2^62), so Gamma is the float64 definition rounded once: no float32 product, no
cancellation. Axis order as the float path: ``gamma[ya, xa, yb, xb]`` for image sensors (frames
``[frame, y, x]``), ``gamma[xa, xb]`` for 1D detectors (frames ``[frame, x]``).

Packing (:func:`pack_frames`): frames along bits. Pixel ``p`` of a block of ``n`` frames becomes
``ceil(n / 64)`` ``uint64`` words, bit ``j`` (value ``2^j``) of word ``w`` = frame ``64 w + j``:
one AND of two words is 64 frame products and one bit count sums them. The frames past ``n`` are
zero bits and add nothing, so blocks of any length (a multiple of 64 wastes no bits) are
counted independently and merged by integer addition: streaming is exact whatever the split.
Packing along pixels (the file format of bit-packed frames, :mod:`cpi_cl.correlation.sources`)
would need a shift per pixel pair; along frames each pair is a plain dot product of bit vectors.

Tiling (the kernels' header has the details):

* CPU devices (``variant="vec"``, PoCL and Intel's CPU runtime): pixel-major words
  ``[pixel][word]``; a work-item owns a ``TA x TB`` = 4 x 4 tile of pixel pairs and walks the
  words eight at a time as ``ulong8`` vectors (one AVX-512 register; two AVX2 registers), so
  ``TA + TB`` loads feed ``TA * TB`` vector ANDs. The bit count is written out as the SWAR
  shift-and-mask sequence, and two levels of Harley-Seal carry-save adders fold four ANDs into
  one word of weight 4 before it is counted, with byte-wide partial sums widened every 31
  steps; nothing leaves registers until the tile is done (no local memory, no barriers: the
  cache is the staging area). The host launches the kernel over bands of columns of ``C`` whose
  words of B fit a core's L2 (512 KiB), so each tile of A rows passes over a cached band
  instead of streaming all of B from L3 (PoCL: 1.24x at 64 x 64 ROIs x 16384 frames and 1.26x
  at 96 x 96 x 4096 in interleaved A/B runs, 1.5x in the benchmark; Intel's CPU runtime ran
  0.54x with them, its launches cost more, so only PoCL gets bands by default). PoCL 3.0
  lowers the builtin ``popcount`` to a nibble table plus a horizontal add per word on 256-bit
  halves: 0.4-0.7x the written-out form there (``benchmarks/bench_popcount.py``).
  Work-groups of one work-item (PoCL runs a work-group per thread; a larger group only adds its
  work-item loop, and 4 x 4 tiles of ``ulong8`` in large groups crashed PoCL's work-group
  stack).
  Each launch's tile setup and final reduction are amortised over the block's words: blocks
  of 16384 frames (256 words per pixel, :data:`DEFAULT_BLOCK_FRAMES`) ran 128 x 128 ROIs at
  5.0 G word-ops/s where blocks of 4096 frames gave 1.7-2.2 G.
* GPUs (``variant="tiled"``): word-major words ``[word][pixel]`` so that consecutive work-items
  load consecutive pixels (coalesced); an ``LX x LY`` work-group stages ``KW`` = 16 words of its
  ``4 LY`` rows and ``4 LX`` columns in local memory per step and every work-item keeps a 4 x 4
  register tile of ``uint`` counts, using the builtin ``popcount`` (one instruction on GPUs).
  Words of 64 frames (``word_bits=64``) or of 32 (``word_bits=32``: the same packing read as
  32-bit halves, for GPUs whose popcount is 32-bit wide).

Exactness bounds: device counts are ``uint32``, exact below 2^32 (4 294 967 296) frames between
two host merges; :class:`CooccurrenceCounter` merges the device counts into ``int64`` before a
block would cross that bound (exact to 2^63 frames). Inside the CPU kernel the byte partial sums
are exact by construction (31 steps x at most 8 per byte).

:class:`BinaryCorrelator` has the interface of :class:`~cpi_cl.correlation.Correlator`
(``chunk_frames``, ``add_chunk``, ``update``, ``result``, ``close``), takes the same layouts
(ROI, binning: the counts are taken at sensor resolution and summed per bin exactly) and returns
the same :class:`~cpi_cl.correlation.CorrelationResult` (``g2-1``, ``kappa``, the differential
Gamma and the diagnostics included), so ``correlate_sources`` can pick it for 1-bit inputs
(:func:`use_popcount`). :func:`correlate_binary` is the array-level function.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cpi_cl.correlation.streaming import ArrayUpdates, check_options, run_stats, runtime_factory
from cpi_cl.errors import CPIError, FramesError, ResourceLimitError
from cpi_cl.opencl.processing import OpenCLProcessing, round_up

KERNELS = "popcount.cl"
WORD_FRAMES = 64
#: frames the device's uint32 counts hold exactly between two host merges
DEVICE_COUNT_LIMIT = 2**32 - 1
#: default frames per block (a multiple of 64 and of the CPU kernel's 4 x 8 words)
DEFAULT_BLOCK_FRAMES = 16384
DEFAULT_BAND_BYTES = 256 << 20
#: CPU kernel: bytes of B's words per launch (columns of C in bands that stay in a core's L2)
DEFAULT_COL_BAND_BYTES = 512 << 10
VARIANTS = ("vec", "tiled")
#: CPU kernel: vector width (words), register tile, carry-save levels
VEC_OPTIONS = {"VW": 8, "TA": 4, "TB": 4, "CSA_LEVELS": 2, "SWAR": 1, "FLUSH": 31}
#: GPU kernel: work-group shapes (LX, LY) best first, register tile, words per local step
TILED_SHAPES = ((16, 16), (16, 8), (8, 8), (8, 4), (4, 4), (2, 2), (1, 1))
TILED_TILE = 4
TILED_KW = 16


# ------------------------------------------------------------------------------------------------
# packing
# ------------------------------------------------------------------------------------------------
def check_binary(frames, name: str = "frames") -> np.ndarray:
    """``frames`` as a uint8 array of 0/1 values (same shape; a view when possible), or
    :class:`~cpi_cl.errors.FramesError`: dtype not bool/integer, or a value other than 0 and 1."""
    a = np.asarray(frames)
    if a.dtype == np.bool_:
        return a.view(np.uint8)
    if a.dtype.kind not in "ui":
        raise FramesError(f"{name}: binary frames must be bool or integer 0/1, got dtype "
                          f"{a.dtype} (convert counts to 0/1 first; floats are not accepted)")
    if a.size:
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi > 1:
            raise FramesError(f"{name}: binary frames hold only 0 and 1, found values in "
                              f"[{lo}, {hi}]")
    return a if a.dtype == np.uint8 else a.astype(np.uint8)


def pack_frames(frames, name: str = "frames") -> np.ndarray:
    """Pack 0/1 frames ``[n, (h,) w]`` (bool or integer) into words ``[P, ceil(n / 64)]``
    uint64, pixel-major (``P = h * w``, row-major), bit ``j`` of word ``w`` = frame ``64 w + j``
    (little-endian bit order); frames past ``n`` are zero bits."""
    a = check_binary(frames, name)
    if a.ndim < 2:
        raise FramesError(f"{name}: frames are [frame, x] or [frame, y, x], got shape {a.shape}")
    n = a.shape[0]
    if n == 0:
        raise FramesError(f"{name}: no frames")
    px = a.reshape(n, -1)
    return pack_pixels(px)


def pack_pixels(px: np.ndarray) -> np.ndarray:
    """:func:`pack_frames` of ``px [n, P]`` uint8 0/1 (not re-checked).

    Bytes of 8 frames by 8 shifted ORs of whole frame rows (contiguous; ``np.packbits`` along
    the frame axis is ~14x slower, a strided walk), then words of 8 bytes by shifted ORs of
    ``[W, P]`` rows, and one uint64 transpose to pixel-major. The word values do not depend on
    the host's byte order."""
    n, p = px.shape
    words = -(-n // WORD_FRAMES)
    x = np.asarray(px, dtype=np.uint8)
    if n % 8:
        x = np.concatenate([x, np.zeros((8 - n % 8, p), dtype=np.uint8)])
    x = x.reshape(-1, 8, p)
    by = x[:, 0].copy()
    for j in range(1, 8):
        by |= x[:, j] << np.uint8(j)
    if by.shape[0] % 8:
        by = np.concatenate([by, np.zeros((8 - by.shape[0] % 8, p), dtype=np.uint8)])
    y = by.reshape(words, 8, p)
    wm = y[:, 0].astype(np.uint64)
    for k in range(1, 8):
        wm |= y[:, k].astype(np.uint64) << np.uint64(8 * k)
    return np.ascontiguousarray(wm.T)


def unpack_words(words: np.ndarray, n: int) -> np.ndarray:
    """Inverse of :func:`pack_pixels`: ``[n, P]`` uint8 0/1 from words ``[P, W]``."""
    w = np.ascontiguousarray(words, dtype=np.uint64).astype("<u8")
    bits = np.unpackbits(w.view(np.uint8), axis=1, bitorder="little", count=n)
    return np.ascontiguousarray(bits.T)


# ------------------------------------------------------------------------------------------------
# device counting
# ------------------------------------------------------------------------------------------------
class CooccurrenceCounter(OpenCLProcessing):
    """Integer counts ``C [P_A, P_B]``, ``S_A [P_A]``, ``S_B [P_B]`` accumulated on an OpenCL
    device from blocks of packed words (:func:`pack_pixels`), merged exactly.

    ``variant``: ``"vec"`` (CPU devices) or ``"tiled"`` (GPUs); default by the device type
    (:attr:`cpi_cl.opencl.runtime.Runtime.is_cpu`). ``word_bits`` 32 or 64 (the tiled kernel;
    the CPU kernel always reads 64-bit words). ``band_bytes``: bytes of ``C`` per device
    buffer (bands of rows of ``C``, also within the device's allocation limit).
    ``vec_options``: overrides of :data:`VEC_OPTIONS` (e.g. ``{"SWAR": 0, "CSA_LEVELS": 0}``:
    the builtin popcount; the benchmark compares them); ``col_band_bytes``: the CPU kernel runs
    over columns of ``C`` in bands whose words of B take at most this many bytes (0: one launch
    over all columns; default :data:`DEFAULT_COL_BAND_BYTES` on PoCL, 0 elsewhere).

    Runs on ``rt``'s queue, profiled when that queue profiles (:attr:`product_seconds`).
    Declared buffers: the bands of ``C`` (``band<i>``, listed in :attr:`bands` as ``(first
    row, rows, buffer)``, uint32), the per-pixel counts ``count_a``, ``count_b`` and the
    uploaded words ``words_a``, ``words_b``; :meth:`release` frees them all."""

    def __init__(self, rt, p_a: int, p_b: int, *, variant: str | None = None,
                 word_bits: int = 64, band_bytes: int = DEFAULT_BAND_BYTES,
                 vec_options: dict | None = None,
                 col_band_bytes: int | None = None) -> None:
        if variant is None:
            variant = "vec" if rt.is_cpu else "tiled"
        if variant not in VARIANTS:
            raise CPIError(f"popcount variant must be one of {VARIANTS}, got {variant!r}")
        if word_bits not in (32, 64):
            raise CPIError(f"word_bits must be 32 or 64, got {word_bits}")
        if variant == "vec" and word_bits != 64:
            raise CPIError("the CPU popcount kernel reads 64-bit words (word_bits=64)")
        super().__init__(rt, queue=rt.queue, profile=True)
        self.variant, self.word_bits = variant, int(word_bits)
        if col_band_bytes is None:  # PoCL: 1.24-1.5x with bands; Intel's runtime: 0.5x
            pocl = "portable computing language" in self.device.platform.name.lower()
            col_band_bytes = DEFAULT_COL_BAND_BYTES if pocl else 0
        self.col_band_bytes = int(col_band_bytes)
        self.p_a, self.p_b = int(p_a), int(p_b)
        if self.p_a < 1 or self.p_b < 1:
            raise CPIError(f"pixel counts must be positive, got {p_a} x {p_b}")
        self.n = 0  # frames counted
        self._since_merge = 0  # frames in the device counts since the last host merge
        self.word_ops = 0  # 64-frame AND + popcount operations (pixel pairs x words)
        self.sum_a = np.zeros(self.p_a, dtype=np.int64)
        self.sum_b = np.zeros(self.p_b, dtype=np.int64)
        self._merged: np.ndarray | None = None  # int64 counts merged off the device
        if variant == "vec":
            vo = {**VEC_OPTIONS, **(vec_options or {})}
            if int(vo["CSA_LEVELS"]) and not int(vo["SWAR"]):
                raise CPIError("carry-save levels need the written-out bit count (SWAR=1)")
            if not 1 <= int(vo["FLUSH"]) <= 31:
                raise CPIError("FLUSH must be 1..31 steps (byte partial sums stay below 256)")
            self.vw = int(vo["VW"])
            self.options = tuple(f"-D{k}={int(v)}" for k, v in vo.items())
            self.cooc_kernel = self.kernel(KERNELS, "cooc_vec", self.options)
            self.ta, self.tb = int(vo["TA"]), int(vo["TB"])
            self.word_multiple = self.vw << int(vo["CSA_LEVELS"])
            self.lda, self.ldb = self.p_a, self.p_b
            row_tile = self.ta
            self.local = (1, 1)
            self.record_work_size("cooc_vec", [1, 1], self.kernel_limits(self.cooc_kernel),
                                  options=list(self.options))
        else:
            self.cooc_kernel, (lx, ly), self.options = _tiled_kernel(self, self.word_bits)
            self.local = (lx, ly)
            self.ta = self.tb = TILED_TILE
            self.word_multiple = TILED_KW  # in words of word_bits
            self.lda = round_up(self.p_a, TILED_TILE * ly)
            self.ldb = round_up(self.p_b, TILED_TILE * lx)
            row_tile = TILED_TILE * ly
        self.counts_kernel = self.kernel(KERNELS, "pixel_counts", self.options)
        self.counts_local = self.local_size("pixel_counts", self.counts_kernel, 64)
        limit = min(int(band_bytes), int(self.device.max_mem_alloc_size))
        rows = (limit // (4 * self.ldb)) // row_tile * row_tile
        if rows < row_tile:
            raise ResourceLimitError(
                f"{row_tile} rows of the co-occurrence counts ({4 * row_tile * self.ldb} bytes) "
                f"exceed the device's allocation limit ({limit} bytes)")
        self.band_rows = min(rows, round_up(self.lda, row_tile))
        self.bands: list[tuple[int, int, object]] = []
        for r0 in range(0, self.lda, self.band_rows):
            n_rows = min(self.band_rows, round_up(self.lda - r0, row_tile))
            buf = self.allocate(f"band{len(self.bands)}", 4 * n_rows * self.ldb)
            self.fill(buf, np.uint32(0), 4 * n_rows * self.ldb)
            self.bands.append((r0, n_rows, buf))
        for key, p in (("a", self.p_a), ("b", self.p_b)):
            self.allocate(f"count_{key}", 4 * p)
        self.wait()

    @property
    def product_seconds(self) -> float:
        """Device seconds of the co-occurrence kernels settled so far."""
        return self.kernel_seconds(self.cooc_kernel.function_name)

    @staticmethod
    def device_bytes(p_a: int, p_b: int) -> int:
        """Device bytes of the counts (``4 P_A P_B`` plus padding to the tiles, approximately)."""
        return 4 * round_up(p_a, 64) * round_up(p_b, 64)

    # --------------------------------------------------------------------------------------------
    def _upload(self, key: str, words: np.ndarray, rows: int) -> tuple[object, int]:
        """Device copy of one detector's words in the kernel's layout: ``(buffer, k)`` with
        ``k`` the padded words per pixel (vec: pixel-major ``[rows][k]`` uint64; tiled:
        word-major ``[k][rows]`` of ``word_bits``-bit words)."""
        w = words.shape[1]
        if self.variant == "vec":
            k = round_up(w, self.word_multiple)
            host = np.zeros((rows, k), dtype=np.uint64)
            host[: words.shape[0], :w] = words
        else:
            src = words.view("<u4") if self.word_bits == 32 else words  # 32-bit halves
            k = round_up(src.shape[1], self.word_multiple)
            host = np.zeros((k, rows), dtype=src.dtype)
            host[: src.shape[1], : words.shape[0]] = src.T
        buf = self.scratch(f"words_{key}", host.nbytes, access="read_only")
        self.write(buf, host)
        return buf, k

    def add(self, words_a: np.ndarray, words_b: np.ndarray, n: int) -> None:
        """Count one block of ``n`` frames: ``words_a [P_A, W]``, ``words_b [P_B, W]`` uint64
        (:func:`pack_pixels`; ``W = ceil(n / 64)``, bits past ``n`` zero)."""
        n = int(n)
        wa, wb = np.asarray(words_a), np.asarray(words_b)
        if wa.dtype != np.uint64 or wb.dtype != np.uint64 or wa.ndim != 2 or wb.ndim != 2:
            raise CPIError(f"packed words must be 2D uint64, got {wa.dtype} {wa.shape} and "
                           f"{wb.dtype} {wb.shape}")
        if wa.shape[0] != self.p_a or wb.shape[0] != self.p_b:
            raise CPIError(f"packed words of {wa.shape[0]} x {wb.shape[0]} pixels, the counter "
                           f"holds {self.p_a} x {self.p_b}")
        if wa.shape[1] != wb.shape[1] or not 0 < n <= WORD_FRAMES * wa.shape[1]:
            raise FramesError(f"blocks of {wa.shape[1]} and {wb.shape[1]} words cannot hold "
                              f"the same {n} frames")
        if n > DEVICE_COUNT_LIMIT:
            raise CPIError(f"a block of {n} frames exceeds the device counts' exact range "
                           f"({DEVICE_COUNT_LIMIT} frames); split it")
        if self._since_merge + n > DEVICE_COUNT_LIMIT:
            self._merge_device()
        name = self.cooc_kernel.function_name
        with self.device_errors("popcount kernels failed", out_of_memory=False):
            ba, ka = self._upload("a", wa, self.lda)
            bb, kb = self._upload("b", wb, self.ldb)
            self._pixel_counts(ba, ka, self.lda, self.p_a, "a", self.sum_a)
            self._pixel_counts(bb, kb, self.ldb, self.p_b, "b", self.sum_b)
            for r0, rows, buf in self.bands:
                if self.variant == "vec":
                    real = min(rows, self.p_a - r0)
                    if real <= 0:
                        continue
                    # columns of B in bands of col_band_bytes words: a band stays in the
                    # core's cache while every tile of A rows passes over it
                    nb = self._col_band(kb)
                    for b0 in range(0, self.p_b, nb):
                        b1 = min(b0 + nb, self.p_b)  # the kernel stops at the band's end
                        gs = (-(-(b1 - b0) // self.tb), -(-real // self.ta))
                        self.run(name, self.cooc_kernel, gs, self.local,
                                 np.int32(ka // self.vw), np.int32(ka), ba, np.int32(r0),
                                 np.int32(real), bb, np.int32(b1), np.int32(b0), buf,
                                 np.int32(self.ldb))
                else:
                    self.run(name, self.cooc_kernel, (self.ldb // self.tb, rows // self.ta),
                             self.local, np.int32(ka), np.int32(self.lda), np.int32(r0), ba,
                             np.int32(self.ldb), bb, buf, np.int32(self.ldb))
        self.n += n
        self._since_merge += n
        self.word_ops += self.p_a * self.p_b * wa.shape[1]
        self.settle(keep=64)

    def _col_band(self, k: int) -> int:
        """Columns of B per launch of the CPU kernel (a multiple of TB; all when 0 bytes)."""
        if self.col_band_bytes <= 0:
            return self.p_b
        cols = max(self.tb, int(self.col_band_bytes) // (8 * k) // self.tb * self.tb)
        return min(cols, round_up(self.p_b, self.tb))

    def _pixel_counts(self, buf, k: int, ld: int, p: int, key: str, out: np.ndarray) -> None:
        """``out += `` the per-pixel counts of one uploaded block (``k`` words per pixel, ``ld``
        pixels per row of the word-major layout)."""
        cnt = self.buffers[f"count_{key}"]
        self.fill(cnt, np.uint32(0), 4 * p)
        sp, sw = (k, 1) if self.variant == "vec" else (1, ld)
        self.run("pixel_counts", self.counts_kernel, (round_up(p, self.counts_local),),
                 (self.counts_local,), buf, np.int32(p), np.int32(k), np.int32(sp),
                 np.int32(sw), cnt)
        host = np.empty(p, dtype=np.uint32)
        self.read(host, cnt)
        out += host

    def _read_device(self) -> np.ndarray:
        """The device counts ``[P_A, P_B]`` uint32 (since the last merge)."""
        self.settle()
        out = np.empty((self.p_a, self.p_b), dtype=np.uint32)
        for r0, rows, buf in self.bands:
            n_rows = min(rows, self.p_a - r0)
            if n_rows <= 0:
                continue
            self.read(out[r0 : r0 + n_rows], buf,
                      buffer_origin=(0, 0), host_origin=(0, 0),
                      region=(4 * self.p_b, n_rows), buffer_pitches=(4 * self.ldb,),
                      host_pitches=(4 * self.p_b,))
        return out

    def _merge_device(self) -> None:
        """Add the device counts into the host's int64 counts and zero them on the device."""
        dev = self._read_device()
        if self._merged is None:
            self._merged = dev.astype(np.int64)
        else:
            self._merged += dev
        for _, rows, buf in self.bands:
            self.fill(buf, np.uint32(0), 4 * rows * self.ldb)
        self.wait()
        self._since_merge = 0

    def counts(self) -> np.ndarray:
        """``C [P_A, P_B]``: uint32 while fewer than 2^32 frames were counted (exact), else
        int64."""
        dev = self._read_device()
        if self._merged is None:
            return dev
        return self._merged + dev

    def release(self) -> None:
        """Free every device buffer (the counts merged on the host and the times stay)."""
        self.bands = []
        self.close()


def _tiled_kernel(p: OpenCLProcessing, word_bits: int):
    """``(kernel, (LX, LY), options)``: the GPU kernel for the largest work-group shape of
    :data:`TILED_SHAPES` the compiled kernel can run on ``p``'s device."""
    wt = "ulong" if word_bits == 64 else "uint"
    return p.work_group_2d(
        KERNELS, "cooc_tiled", TILED_SHAPES,
        lambda lx, ly: (f"-DLX={lx}", f"-DLY={ly}", f"-DTA={TILED_TILE}", f"-DTB={TILED_TILE}",
                        f"-DKW={TILED_KW}", f"-DWORD_T={wt}"),
        "the tiled popcount kernel")


# ------------------------------------------------------------------------------------------------
# Gamma from counts
# ------------------------------------------------------------------------------------------------
def gamma_from_counts(counts: np.ndarray, sum_a: np.ndarray, sum_b: np.ndarray, n: int,
                      kappa: int = 1, *, dtype=np.float32, out: np.ndarray | None = None,
                      divisor: float | None = None, bins: int = 1) -> np.ndarray:
    """``Gamma [P_A, P_B] = (N C - kappa S_A S_B^T) / N^2``: the numerator exact in int64 (while
    ``bins N^2 < 2^62``; float64 beyond), then one float64 division, stored as ``dtype`` (or
    into ``out``). ``divisor`` replaces ``N^2`` (``N / scale``: the centred co-moment ``M`` of
    :mod:`~cpi_cl.correlation.moments`); ``bins``: how many sensor pixel pairs one count sums
    (binned counts). Row blocks of about 1 MiB of int64, each pass over a block while it is in
    cache (4 passes over ``[P_A, P_B]`` int64 temporaries cost 2x more at 8192^2 pairs)."""
    if kappa not in (0, 1):
        raise CPIError(f"kappa must be 0 or 1, got {kappa}")
    n = int(n)
    if n < 1:
        raise FramesError("no frames have been counted")
    sa, sb = np.asarray(sum_a, np.int64), np.asarray(sum_b, np.int64)
    p_a, p_b = counts.shape
    if out is None:
        out = np.empty((p_a, p_b), dtype=dtype)
    rows = max(1, min(p_a, (1 << 17) // max(1, p_b)))
    nn = float(n) * float(n) if divisor is None else float(divisor)
    if float(n) * float(n) * max(1, int(bins)) < 2.0**62:
        num = np.empty((rows, p_b), dtype=np.int64)
        prod = np.empty((rows, p_b), dtype=np.int64)
        for r0 in range(0, p_a, rows):
            r1 = min(r0 + rows, p_a)
            k = r1 - r0
            np.multiply(counts[r0:r1], n, out=num[:k], dtype=np.int64)
            if kappa:
                np.multiply.outer(sa[r0:r1], sb, out=prod[:k])
                num[:k] -= prod[:k]
            np.divide(num[:k], nn, out=out[r0:r1], casting="unsafe")
    else:
        blk = np.empty((rows, p_b), dtype=np.float64)
        for r0 in range(0, p_a, rows):
            r1 = min(r0 + rows, p_a)
            k = r1 - r0
            np.multiply(counts[r0:r1], float(n), out=blk[:k], dtype=np.float64)
            if kappa:
                blk[:k] -= np.multiply.outer(sa[r0:r1].astype(np.float64), sb)
            np.divide(blk[:k], nn, out=out[r0:r1], casting="unsafe")
    return out


def bin_counts(c: np.ndarray, shape_full_a, by_a: int, bx_a: int, shape_full_b, by_b: int,
               bx_b: int) -> np.ndarray:
    """Sum sensor-resolution counts ``[h_a w_a, h_b w_b]`` over bins (int64 ``[P_A', P_B']``)."""
    ha, wa = shape_full_a
    hb, wb = shape_full_b
    c6 = c.reshape(ha // by_a, by_a, wa // bx_a, bx_a, hb * wb).sum(axis=(1, 3), dtype=np.int64)
    c6 = c6.reshape(-1, hb // by_b, by_b, wb // bx_b, bx_b).sum(axis=(2, 4))
    return c6.reshape((ha // by_a) * (wa // bx_a), (hb // by_b) * (wb // bx_b))


def bin_sums(s: np.ndarray, shape_full, by: int, bx: int) -> np.ndarray:
    h, w = shape_full
    return s.reshape(h // by, by, w // bx, bx).sum(axis=(1, 3), dtype=np.int64).reshape(-1)


# ------------------------------------------------------------------------------------------------
# array-level API
# ------------------------------------------------------------------------------------------------
@dataclass
class BinaryCorrelation:
    """Result of :func:`correlate_binary`: ``gamma`` in the float path's axis order, the exact
    ``counts`` ``C [P_A, P_B]`` (pixels row-major; uint32 below 2^32 frames, where they are exact,
    else int64: half the memory of int64 for the common case), per-pixel counts ``sum_a [P_A]``,
    ``sum_b [P_B]`` (int64), ``n_frames``, ``kappa``, and the timing of the device work."""

    gamma: np.ndarray
    counts: np.ndarray
    sum_a: np.ndarray
    sum_b: np.ndarray
    n_frames: int
    kappa: int
    variant: str
    product_seconds: float
    word_ops: int

    def __add__(self, other: BinaryCorrelation) -> BinaryCorrelation:
        """The result of both (disjoint) sets of frames: counts added exactly (int64), Gamma
        recomputed from them (same ``kappa`` and dtype), e.g. to merge partial acquisitions
        or interleaved half-sums."""
        if not isinstance(other, BinaryCorrelation):
            return NotImplemented
        if other.counts.shape != self.counts.shape or other.gamma.shape != self.gamma.shape:
            raise FramesError(f"cannot merge counts of {self.gamma.shape} and "
                              f"{other.gamma.shape}: different detectors")
        if other.kappa != self.kappa:
            raise CPIError("cannot merge results of different kappa")
        c = self.counts.astype(np.int64) + other.counts
        sa, sb = self.sum_a + other.sum_a, self.sum_b + other.sum_b
        n = self.n_frames + other.n_frames
        g = gamma_from_counts(c, sa, sb, n, self.kappa, dtype=self.gamma.dtype)
        return BinaryCorrelation(g.reshape(self.gamma.shape), c, sa, sb, n, self.kappa,
                                 self.variant, self.product_seconds + other.product_seconds,
                                 self.word_ops + other.word_ops)

    @property
    def mean_a(self) -> np.ndarray:
        return self.sum_a / self.n_frames

    @property
    def mean_b(self) -> np.ndarray:
        return self.sum_b / self.n_frames


def _roi_view(a: np.ndarray, roi, name: str) -> np.ndarray:
    if roi is None:
        return a
    if a.ndim == 2:
        if roi.y != 0 or roi.h != 1 or roi.x < 0 or roi.x + roi.w > a.shape[1] or roi.w < 1:
            raise FramesError(f"{name}: ROI {roi.as_list()} outside the {a.shape[1]}-pixel "
                              "detector")
        return a[:, roi.x : roi.x + roi.w]
    if (roi.x < 0 or roi.y < 0 or roi.w < 1 or roi.h < 1 or roi.x + roi.w > a.shape[2]
            or roi.y + roi.h > a.shape[1]):
        raise FramesError(f"{name}: ROI {roi.as_list()} outside the {a.shape[2]}x{a.shape[1]} "
                          "(w x h) sensor")
    return a[:, roi.y : roi.y + roi.h, roi.x : roi.x + roi.w]


def correlate_binary(frames_a, frames_b=None, *, kappa: int = 1, runtime=None, roi_a=None,
                     roi_b=None, block_frames: int = DEFAULT_BLOCK_FRAMES,
                     variant: str | None = None, word_bits: int = 64, dtype=np.float32,
                     packed_width_a: int | None = None, packed_width_b: int | None = None
                     ) -> BinaryCorrelation:
    """Gamma of 0/1 frames ``[N, (h,) w]`` (bool or integer; ``frames_b=None``: ``roi_a`` and
    ``roi_b`` of one stack) by exact popcount counts, streamed in blocks of ``block_frames``.

    ``packed_width_*``: the frames are bit-packed rows (uint8, ``ceil(w / 8)`` bytes, MSB first,
    :mod:`cpi_cl.correlation.sources`) of that many pixels. ``kappa`` 0 or 1. Returns
    ``gamma[ya, xa, yb, xb]`` (``gamma[xa, xb]`` for 1D frames) as ``dtype`` and the counts."""
    if kappa not in (0, 1):
        raise CPIError(f"kappa must be 0 or 1, got {kappa}")
    if int(block_frames) < 1:
        raise CPIError(f"block_frames must be >= 1, got {block_frames}")
    if frames_b is None and (roi_a is None or roi_b is None):
        raise FramesError("one stack for both detectors needs both ROIs (roi_a and roi_b)")
    a = _unpacked(frames_a, packed_width_a, "frames_a")
    b = a if frames_b is None else _unpacked(frames_b, packed_width_b, "frames_b")
    for name, x in (("frames_a", a), ("frames_b", b)):
        if x.ndim not in (2, 3):
            raise FramesError(f"{name}: frames are [frame, x] or [frame, y, x], got shape "
                              f"{x.shape}")
        if x.shape[0] == 0 or 0 in x.shape[1:]:
            raise FramesError(f"{name}: empty stack of shape {x.shape}")
    if a.ndim != b.ndim:
        raise FramesError(f"D_A frames are {a.ndim - 1}D and D_B frames {b.ndim - 1}D: both "
                          "detectors must be 1D or both image sensors")
    if a.shape[0] != b.shape[0]:
        raise FramesError(f"D_A has {a.shape[0]} frames and D_B {b.shape[0]}: the detectors "
                          "must have the same number of frames")
    a, b = _roi_view(a, roi_a, "D_A"), _roi_view(b, roi_b, "D_B")
    a = check_binary(a, "frames_a")
    b = check_binary(b, "frames_b")
    if runtime is None:
        from cpi_cl.opencl.runtime import default_runtime

        runtime = default_runtime()
    n = a.shape[0]
    pa, pb = int(np.prod(a.shape[1:])), int(np.prod(b.shape[1:]))
    counter = CooccurrenceCounter(runtime, pa, pb, variant=variant, word_bits=word_bits)
    try:
        for k0 in range(0, n, int(block_frames)):
            k1 = min(k0 + int(block_frames), n)
            counter.add(pack_pixels(a[k0:k1].reshape(k1 - k0, pa)),
                        pack_pixels(b[k0:k1].reshape(k1 - k0, pb)), k1 - k0)
        c = counter.counts()
        sa, sb = counter.sum_a.copy(), counter.sum_b.copy()
        seconds, word_ops = counter.product_seconds, counter.word_ops
    finally:
        counter.release()
    gamma = gamma_from_counts(c, sa, sb, n, kappa, dtype=dtype)
    return BinaryCorrelation(gamma.reshape((*a.shape[1:], *b.shape[1:])), c, sa, sb, n,
                             int(kappa), counter.variant, seconds, word_ops)


def _unpacked(frames, packed_width: int | None, name: str) -> np.ndarray:
    a = np.asarray(frames)
    if packed_width is None:
        return a
    if a.dtype != np.uint8:
        raise FramesError(f"{name}: bit-packed frames are uint8 bytes, got {a.dtype}")
    if a.ndim not in (2, 3) or a.shape[-1] != -(-int(packed_width) // 8) or packed_width < 1:
        raise FramesError(f"{name}: {packed_width} bit-packed pixels need "
                          f"{-(-int(packed_width) // 8)} bytes per row, got shape {a.shape}")
    return np.unpackbits(a, axis=-1, count=int(packed_width))


# ------------------------------------------------------------------------------------------------
# the Correlator-compatible driver
# ------------------------------------------------------------------------------------------------
def is_one_bit(source) -> bool:
    """Whether a :class:`~cpi_cl.correlation.sources.FrameSource` declares 1-bit frames
    (bit-packed, or stored as bool)."""
    return source.packed_width is not None or np.dtype(source.file_dtype) == np.bool_


def use_popcount(path: str, source_a, source_b=None) -> bool:
    """The compute-path rule for ``correlate_sources``: ``path="popcount"`` asks for this path
    (frames stored as uint8 or 1-bit; every value is checked to be 0 or 1 as it is read),
    ``"auto"`` takes it when every source declares 1-bit frames (bit-packed or bool), any other
    path keeps the float correlation."""
    sources = [source_a] + ([] if source_b is None or source_b is source_a else [source_b])
    if path == "popcount":
        for s in sources:
            if np.dtype(s.dtype) != np.uint8:
                raise FramesError(f"{s.name}: --path popcount needs 1-bit or uint8 0/1 frames, "
                                  f"got {s.file_dtype}")
        return True
    return path == "auto" and all(is_one_bit(s) for s in sources)


class BinaryCorrelator(ArrayUpdates):
    """:class:`~cpi_cl.correlation.Correlator` for 0/1 frames by exact popcount counts.

    Same constructor, ``chunk_frames``, :meth:`update`, :meth:`add_chunk`, :meth:`result` and
    :meth:`close` as the float correlator, so ``feed_frames`` and ``correlate_sources`` drive it
    unchanged. ``path`` is accepted for that signature (the device is the OpenCL one of
    ``runtime``/``device``); ``band_bytes`` bounds each device buffer of the counts;
    ``variant``: ``"vec"``/``"tiled"`` (default by device type). Counts are taken on the ROI at
    sensor resolution; binning sums them per bin exactly at :meth:`result` (``mean`` binning
    scales by ``1 / (by bx)`` per detector)."""

    def __init__(self, layout_a, layout_b, dtype_a=np.uint8, dtype_b=np.uint8, *,
                 kappa: int = 1, quantity: str = "gamma", path: str = "popcount",
                 memory_budget: int | None = None, chunk_frames: int | None = None,
                 device: str | None = None, runtime=None, band_bytes: int = DEFAULT_BAND_BYTES,
                 extra_frame_bytes: int = 0, differential: bool = False,
                 variant: str | None = None) -> None:
        from cpi_cl.correlation.moments import MomentState
        from cpi_cl.system.memory import default_budget

        check_options(layout_a, layout_b, kappa, quantity, differential)
        for who, dt in (("D_A", dtype_a), ("D_B", dtype_b)):
            if np.dtype(dt) != np.uint8:
                raise FramesError(f"{who}: popcount correlation needs 1-bit or uint8 0/1 frames, "
                                  f"got storage dtype {np.dtype(dt)}")
        if chunk_frames is not None and chunk_frames < 1:
            raise CPIError(f"chunk frames must be >= 1, got {chunk_frames}")
        runtime = runtime_factory(runtime, device)()
        self.la, self.lb = layout_a, layout_b
        self.dtype_a = self.dtype_b = np.dtype(np.uint8)
        self.kappa, self.quantity = int(kappa), quantity
        self.differential = bool(differential)
        self.runtime = runtime
        self.path = "opencl-popcount"
        self.path_reason = (f"1-bit frames: exact AND + popcount counts ({path} path)")
        self.calibration: dict = {}
        self.device = runtime.describe()
        self.full_a, self.full_b = self._full(layout_a), self._full(layout_b)
        pa, pb = int(np.prod(self.full_a)), int(np.prod(self.full_b))
        self.memory_budget = int(memory_budget) if memory_budget else default_budget()
        self.chunk_frames = self._plan(pa, pb, chunk_frames, extra_frame_bytes)
        self.counter = CooccurrenceCounter(runtime, pa, pb, variant=variant,
                                           band_bytes=band_bytes)
        self.state = MomentState(layout_a.n_pix, layout_b.n_pix, buckets=self.differential)
        self._sums_a: list[np.ndarray] = []
        self._sums_b: list[np.ndarray] = []
        self.seconds = 0.0
        self._closed = False

    @staticmethod
    def _full(lay) -> tuple[int, int]:
        """(rows, columns) of the ROI at sensor resolution, cropped to whole bins."""
        r = lay.roi
        return (1, r.w) if lay.ndim == 1 else (r.h, r.w)

    def _plan(self, pa: int, pb: int, chunk_frames: int | None, extra: int) -> int:
        from cpi_cl.system.memory import current_rss

        la, lb = self.la, self.lb
        # host: C read back (uint32) + int64 binned copy when binning + Gamma float32 + one
        # float64 row block; per frame: the storage chunk twice, unpacked 0/1 bytes, packed bits
        binned = (la.by * la.bx * lb.by * lb.bx) > 1
        fixed = (4 * pa * pb + (8 * la.n_pix * lb.n_pix if binned else 0)
                 + 4 * la.n_pix * lb.n_pix + 8 * 256 * lb.n_pix * 2)
        if self.runtime.is_cpu:
            fixed += CooccurrenceCounter.device_bytes(pa, pb)
        per_frame = extra + 2 * (pa + pb) + (pa + pb) // 8 + 2 * (pa + pb) // 8
        room = self.memory_budget - current_rss() - fixed - (64 << 20)
        fits = room // per_frame if room > 0 else 0
        if fits < 1:
            raise ResourceLimitError(
                f"popcount correlation needs {fixed / 2**20:.0f} MiB for the counts and Gamma "
                f"of {la.shape} x {lb.shape}, more than the memory budget of "
                f"{self.memory_budget / 2**20:.0f} MiB allows (raise --memory-budget or use "
                "smaller ROIs)")
        if chunk_frames is not None:
            if chunk_frames > fits:
                raise ResourceLimitError(f"a chunk of {chunk_frames} frames does not fit the "
                                         f"memory budget (at most {fits} frames)")
            return int(chunk_frames)
        best = min(fits, DEFAULT_BLOCK_FRAMES)
        return int(best if best < WORD_FRAMES else best // WORD_FRAMES * WORD_FRAMES)

    @property
    def n_frames(self) -> int:
        return self.state.n

    @property
    def product_seconds(self) -> float:
        return self.counter.product_seconds

    def _pixels(self, lay, chunk: np.ndarray, who: str) -> np.ndarray:
        """ROI pixels ``[n, h, w]`` uint8 0/1 (checked unless they come from packed bits)."""
        px = lay.pixels(np.asarray(chunk).view(np.uint8) if chunk.dtype == np.bool_ else chunk)
        if not lay.packed and px.size and int(px.max()) > 1:
            k = self.state.n + int(np.argmax(px.reshape(px.shape[0], -1).max(axis=1) > 1))
            raise FramesError(f"{who}: frame {k} has values other than 0 and 1 (max "
                              f"{int(px.max())}): popcount correlation is for binary frames")
        return px

    def add_chunk(self, chunk_a: np.ndarray, chunk_b: np.ndarray) -> None:
        """Add at most ``chunk_frames`` frames (native storage dtype)."""
        from cpi_cl.correlation.moments import bucket_chunk

        if self._closed:
            raise CPIError("this correlator has been finished; start a new one")
        t0 = time.perf_counter()
        n = chunk_a.shape[0]
        if n > self.chunk_frames:
            raise CPIError(f"chunk of {n} frames exceeds chunk_frames={self.chunk_frames}")
        px_a = self._pixels(self.la, chunk_a, "D_A")
        px_b = self._pixels(self.lb, chunk_b, "D_B")
        ha, wa = self.full_a
        hb, wb = self.full_b
        flat_a = np.ascontiguousarray(px_a[:, :ha, :wa]).reshape(n, -1)
        flat_b = np.ascontiguousarray(px_b[:, :hb, :wb]).reshape(n, -1)
        before_a, before_b = self.counter.sum_a.copy(), self.counter.sum_b.copy()
        self.counter.add(pack_pixels(flat_a), pack_pixels(flat_b), n)
        # the chunk's exact binned pixel sums (device counts) and the per-frame bucket sums
        sum_a = self._binned(self.counter.sum_a - before_a, self.la, self.full_a)
        sum_b = self._binned(self.counter.sum_b - before_b, self.lb, self.full_b)
        fs_a = flat_a.sum(axis=1, dtype=np.int64) * self.la.scale
        fs_b = flat_b.sum(axis=1, dtype=np.int64) * self.lb.scale
        terms = self.state.chunk_terms(sum_a, sum_b, n)
        if self.state.buckets is not None:
            terms.buckets = bucket_chunk(px_a, fs_a, terms.mean_a, self.la, px_b, fs_b,
                                         terms.mean_b, self.lb)
        self.state.commit(terms)
        self._sums_a.append(fs_a)
        self._sums_b.append(fs_b)
        self.seconds += time.perf_counter() - t0

    def _comoment(self, c: np.ndarray, sa: np.ndarray, sb: np.ndarray) -> np.ndarray:
        """The centred co-moment ``M = (C - S_A S_B^T / N) scale_A scale_B`` [P_A, P_B] float32
        of binned counts: exact int64 numerator, one division."""
        la, lb = self.la, self.lb
        n = self.state.n
        return gamma_from_counts(c, sa, sb, n, 1, dtype=np.float32,
                                 divisor=n / (la.scale * lb.scale),
                                 bins=la.by * la.bx * lb.by * lb.bx)

    @property
    def acc(self) -> BinaryCorrelator:
        """The float correlator's accumulator interface (``acc.comoment(copy=True)``,
        ``acc.product_seconds``), for code that merges co-moments (the live service)."""
        return self

    def comoment(self, *, copy: bool = True) -> np.ndarray:
        """``M`` [P_A, P_B] float32 of the frames so far, consistent with :attr:`state` (as the
        float accumulator's ``comoment``; ``copy=False`` also frees the device counts)."""
        if self.state.n == 0:
            raise FramesError("no frames have been correlated (empty stack)")
        c, sa, sb = self.counts()
        if not copy:
            self.close()
        return self._comoment(c, sa, sb)

    @staticmethod
    def _binned(s: np.ndarray, lay, full) -> np.ndarray:
        """Float64 binned pixel sums (``scale`` applied) of sensor-resolution counts."""
        out = bin_sums(s, full, lay.by, lay.bx).astype(np.float64)
        return out * lay.scale if lay.scale != 1.0 else out

    def counts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact binned ``(C [P_A, P_B], S_A [P_A], S_B [P_B])`` (int64; C uint32 when no
        binning and fewer than 2^32 frames)."""
        c = self.counter.counts()
        la, lb = self.la, self.lb
        if la.by * la.bx * lb.by * lb.bx > 1:
            c = bin_counts(c, self.full_a, la.by, la.bx, self.full_b, lb.by, lb.bx)
        return (c, bin_sums(self.counter.sum_a, self.full_a, la.by, la.bx),
                bin_sums(self.counter.sum_b, self.full_b, lb.by, lb.bx))

    def result(self, *, copy: bool = True):
        """The :class:`~cpi_cl.correlation.CorrelationResult` of the frames so far (``copy``
        is accepted for the float correlator's signature; ``copy=False`` also frees the
        device counts)."""
        from cpi_cl.correlation.moments import MomentState, finalize_inplace
        from cpi_cl.correlation.result import FINALIZE_ROWS, bucket_images, correlator_result

        if self.state.n == 0:
            raise FramesError("no frames have been correlated (empty stack)")
        t0 = time.perf_counter()
        la, lb = self.la, self.lb
        buckets = bucket_images(self.state, la, lb) if self.differential else {}
        c, sa, sb = self.counts()
        if not copy:
            self.close()
        n = self.state.n
        m = self._comoment(c, sa, sb)
        exact = MomentState(la.n_pix, lb.n_pix)
        exact.n = n
        exact.mean_a = sa * (la.scale / n)
        exact.mean_b = sb * (lb.scale / n)
        exact.buckets = self.state.buckets
        fin = finalize_inplace(m, exact, self.kappa, self.quantity, FINALIZE_ROWS,
                               differential=self.differential)
        seconds = self.seconds + (time.perf_counter() - t0)
        product_s = self.counter.product_seconds
        word_ops = self.counter.word_ops
        # the float path's figure of merit for the same Gamma (2 P_A P_B N), for the CLI's line
        stats = run_stats(seconds, product_s, la.n_pix * lb.n_pix, n, self.chunk_frames,
                          self.memory_budget, work={
                              "word_ops": word_ops,
                              "word_ops_per_s": (float(f"{word_ops / product_s:.4g}")
                                                 if product_s > 0 else None)})
        stats["popcount_kernel"] = self.counter.variant
        stats["popcount_options"] = list(self.counter.options)
        return correlator_result(self, m.reshape((*la.shape, *lb.shape)), n, exact.mean_a,
                                 exact.mean_b, fin, stats, buckets)

    def close(self) -> None:
        """Free the device buffers."""
        if not self._closed:
            self.counter.release()
        self._closed = True
