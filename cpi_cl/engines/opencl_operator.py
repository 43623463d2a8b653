"""The OpenCL refocus operator: prepared once for a geometry, applied to any Gamma of it.

:class:`OpenCLOperator` is a processing object (:class:`~cpi_cl.opencl.processing.OpenCLProcessing`)
on its engine's queue. Its constructor does everything that depends on the geometry only: the
sparse weights (:mod:`cpi_cl.model.sampling`, float64 on the host, about one entry per detector
pixel pair), uploaded once as float32 CSR (:mod:`cpi_cl.engines.csr`) into its declared buffers,
the batches of planes, the memory plan and the kernels' work sizes. :meth:`OpenCLOperator.apply`
then runs ``kernels/refocus.cl``: stage 1 contracts the y pixel pairs of Gamma for every plane of
a batch in one pass over Gamma, stage 2 contracts the x pairs. The aperture cut is applied to
Gamma once, while it is uploaded; the correction of an unmasked dataset is separable and
computed on the host from the row sums, the aperture-mask correction runs on the device without
storing the mask (see ``MASK_FROM_RANKS`` in the kernel).

Gamma, the stage-1 intermediate H and the stack live in the engine's buffers (they are reused by
the next operator the engine prepares); the operator's own buffers are freed by
:meth:`~cpi_cl.opencl.processing.OpenCLProcessing.close`.
"""

from __future__ import annotations

import hashlib
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

from cpi_cl.engines.csr import (
    INT32_MAX,
    cached_host_operators,
    choose_vector_count,
    concat_csr,
    index_array,
    slab_csr,
)
from cpi_cl.engines.kernel_args import ContractPairsArgs, ContractPairsLanesArgs, GatherRowsArgs
from cpi_cl.engines.partial import Stage1Partial, slab_rows
from cpi_cl.engines.prepared import (
    Geometry,
    SlabOperator,
    SlabReader,
    page_releaser,
    settled_digest,
    slab_bounds,
    touched_slabs,
)
from cpi_cl.errors import ResourceLimitError
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import PlaneLayout, aperture_coordinate_sq, aperture_mask
from cpi_cl.model.sampling import AxisWeights, cached_axis_weights
from cpi_cl.opencl.processing import OpenCLProcessing, round_up

if TYPE_CHECKING:  # pragma: no cover - typing only
    from cpi_cl.engines.opencl import OpenCLEngine

KERNELS = "refocus.cl"
GATHER_ROWS = 8  # rows per stage-2 work-item, the kernel's default


class OpenCLOperator(SlabOperator, OpenCLProcessing):
    """A refocus built once from geometry (:meth:`OpenCLEngine.prepare
    <cpi_cl.engines.opencl.OpenCLEngine.prepare>`), applied to any Gamma of its shape
    (:meth:`apply`), or slab by slab (:meth:`partial`, :meth:`finish`).

    It runs on its engine's queue (profiling when the engine does; the kernel times go to the
    engine's :attr:`~cpi_cl.engines.opencl.OpenCLEngine.profile`). Declared device buffers
    (:attr:`buffers`): ``y_row_ptr``, ``y_index``, ``y_weight`` (stage 1, the whole of axis 0),
    ``x_row_ptr``, ``x_col``, ``x_weight`` (stage 2), ``order<b>`` (the visiting order of batch
    b), per slab ``y<s>_row_ptr``... and ``zero_row_ptr`` when streaming; the mask pass's
    ranks and thresholds live only while it runs. Gamma, H and the stack are the engine's
    buffers (``gamma``, ``h``, ``out``, ``divisor``). :attr:`memory` is the memory plan.
    :meth:`close` (or a ``with`` block) frees the operator's buffers."""

    def __init__(self, engine: OpenCLEngine, geom: Geometry, plan: RefocusPlan,
                 layouts: list[PlaneLayout], budget: int, budget_source: str) -> None:
        super().__init__(engine.runtime, profile=engine.profiling, queue=engine.queue)
        self.engine, self.geom, self.plan = engine, geom, plan
        self.layouts = list(layouts)
        self.shape = geom.shape
        self.four_d = geom.four_d
        self.mask_pass = plan.correction and plan.aperture is not None and geom.four_d
        self._divisors: list[np.ndarray] | None = None
        self._aperture_sq: tuple[np.ndarray, np.ndarray] | None = None
        #: SHA-256 of the Gamma the last ``apply(..., sha256=True)`` read, when it read every
        #: row once in order (else None)
        self.last_sha256: str | None = None
        sizes = [int(np.prod(lay.shape)) for lay in self.layouts]
        offs = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        if offs[-1] > INT32_MAX:
            raise ResourceLimitError("stack output exceeds 2^31 pixels; refocus fewer planes")
        self.out_offsets, self.total = [int(o) for o in offs[:-1]], int(offs[-1])
        t = time.perf_counter()
        try:
            if self.four_d:
                self._prepare_4d(budget, budget_source)
            else:
                self._prepare_2d(budget, budget_source)
        except BaseException:
            self.close()
            raise
        engine.profile.host_weights = time.perf_counter() - t

    # -- geometry ------------------------------------------------------------------------------
    def _weights(self, axis: str) -> list[AxisWeights]:
        da, db = self.geom.axis_a(axis), self.geom.axis_b(axis)
        m = self.plan.interpolation
        return [cached_axis_weights(lay.gx if axis == "x" else lay.gy, da, db, m)
                for lay in self.layouts]

    # -- 4D ------------------------------------------------------------------------------------
    def _prepare_4d(self, budget: int, source: str) -> None:
        eng = self.engine
        nya, nxa, nyb, nxb = self.shape
        self.nv = eng.vectors or (choose_vector_count(nxb) if eng.stage1 == "blocks" else 1)
        self.pitch = pitch = -(-nxb // (16 * self.nv)) * 16 * self.nv
        self.stride_ya = nxa * nyb * pitch
        self.n_cols = n_cols = nxa * pitch
        wy, wx = self._weights("y"), self._weights("x")
        self.wy, self.wx = wy, wx
        rows_per_plane = [lay.gy.n_x for lay in self.layouts]
        nnz_y, nnz_x = sum(op.nnz for op in wy), sum(op.nnz for op in wx)
        n_rows = sum(rows_per_plane)
        # bytes of the operators (device + the host copy while uploading) and of the stack
        # (device out [+ divisor], host copy and the images)
        ops_bytes = 2 * (4 * (n_rows + 1) + 12 * nnz_y + 4 * (sum(lay.gx.n_x for lay in
                                                                   self.layouts) + 1)
                         + 8 * nnz_x + 4 * n_rows)
        out_bytes = 4 * self.total * (3 + (1 if self.mask_pass else 0))
        row_dev = 4 * nxa * nyb * pitch
        row_raw = 4 * nxa * nyb * nxb
        # one slab on the device, the next one and the current one (raw) on the host; a device
        # with its own memory also stages the mapped slab on the host
        per_row = row_dev + 2 * row_raw + (0 if self.is_cpu else row_dev)
        h_limit = eng.h_budget_bytes

        def fixed_for(h_lim: int):
            batches = eng.plan_batches(rows_per_plane, n_cols, h_lim)
            h = 4 * n_cols * max(sum(rows_per_plane[p] for p in b) for b in batches)
            return batches, h, ops_bytes + out_bytes + h

        batches, h, fixed = fixed_for(h_limit)
        in_core_extra = nya * row_dev + min(nya, 8) * row_raw
        if fixed + in_core_extra > budget or eng.slab_rows is not None:
            # streaming: the batch size trades two device-memory streams. Each batch reads
            # every slab (B x Gamma); each slab rewrites the H rows it touches, about all of
            # them (S x H of all planes, read and written). Bigger batches mean fewer batches
            # but less room for slabs; and with several batches (slab-outer) stage 2 reads H
            # once per slab. Take the H cap with the least B * G + 3 * S * H_all (all planes
            # in one batch when that is least)
            room = budget - ops_bytes - out_bytes
            one_plane = 4 * n_cols * max(rows_per_plane)
            h_all = 4 * n_cols * n_rows
            best = None
            for cap in (h_limit, room // 2, int(room * 0.3), room // 6, one_plane):
                cand = fixed_for(max(one_plane, min(cap, h_limit)))
                rows = eng.slab_rows or (budget - cand[2]) // per_row
                if rows < 1:
                    continue
                n_slabs = -(-nya // min(rows, nya))
                cost = len(cand[0]) * nya * row_dev + (
                    2 if len(cand[0]) == 1 else 3) * n_slabs * h_all
                if best is None or cost < best[0]:
                    best = (cost, cand)
            if best is not None:
                batches, h, fixed = best[1]
        plan = self._plan_slabs(budget, source, fixed, per_row, h, row_raw, in_core_extra, wy,
                                batches)
        self.memory = plan
        self.batches = batches
        host = cached_host_operators(wy, wx, (nya, nxa, nyb, nxb), pitch, batches)
        self.csr_y, self.csr_x, order_arrays = host
        self.batch_rows = [sum(rows_per_plane[p] for p in b) for b in batches]
        self.slabs = slab_bounds(nya, plan.slab_rows)
        off = eng.index_base_offset
        slab_elems = plan.slab_rows * self.stride_ya
        self.long_index = slab_elems + off > INT32_MAX
        self.upload("x_row_ptr", self.csr_x.row_ptr)
        self.upload("x_col", self.csr_x.index.astype(np.int32))
        self.upload("x_weight", self.csr_x.weight)
        for k, o in enumerate(order_arrays):
            self.upload(f"order{k}", o)
        if plan.in_core:
            self.upload("y_row_ptr", self.csr_y.row_ptr)
            self.upload("y_index", index_array(self.csr_y.index.astype(np.int64) + off,
                                               self.long_index))
            self.upload("y_weight", self.csr_y.weight)
            self.slab_touch = [[0] for _ in batches]
        else:
            tbl = touched_slabs(wy, batches, plan.slab_rows, len(self.slabs))
            self.slab_touch = [list(np.flatnonzero(tbl(k))) for k in range(len(batches))]
            # per slab: its part of the y operator, and per batch the rows it touches (in the
            # batch's visiting order): stage 1 of a slab computes and writes only those rows
            self.sub_rows: dict[tuple[int, int], int] = {}
            for s in sorted({s for t in self.slab_touch for s in t}):
                a0, a1 = self.slabs[s]
                ptr, idx, w = slab_csr(self.csr_y.row_ptr, self.csr_y.index, self.csr_y.weight,
                                       self.stride_ya, a0, a1)
                self.upload(f"y{s}_row_ptr", ptr)
                self.upload(f"y{s}_index", index_array(idx + off, self.long_index))
                self.upload(f"y{s}_weight", w)
                rows_hit = np.diff(ptr) > 0
                for k, batch in enumerate(batches):
                    if s in self.slab_touch[k]:
                        o = order_arrays[k]
                        sub = o[rows_hit[self.csr_y.row0[batch[0]] + o]]
                        self.upload(f"order{k}_{s}", np.ascontiguousarray(sub, np.int32))
                        self.sub_rows[(k, s)] = int(sub.size)
            # every row empty: stage 1 with it writes zeros (clears the rows it visits)
            self.upload("zero_row_ptr", np.zeros(self.csr_y.row_ptr.size, np.int32))
        self.stage1_name = "contract_pairs_lanes" if eng.stage1 == "lanes" else "contract_pairs"
        self.options = (f"-DNV={self.nv}", *self.alignment_options())
        # work sizes asked from the compiled kernels
        self.stage1_local = eng.stage1_local_size(
            self.stage1_name, self.kernel(KERNELS, self.stage1_name, self._opts()))
        self.gather_local = eng.gather_local_size(self.kernel(KERNELS, "gather_rows"))

    def _opts(self, *, accumulate: bool = False, mask: bool = False) -> tuple[str, ...]:
        opts = self.options
        if mask:
            return (*opts, "-DMASK_FROM_RANKS")
        if self.long_index:
            opts = (*opts, "-DINDEX_T=long")
        if self.engine.index_base_offset:
            opts = (*opts, f"-DGAMMA_OFFSET={self.engine.index_base_offset}L")
        if accumulate:
            opts = (*opts, "-DACCUMULATE")
        return opts

    def _stage1(self, batch_index: int, y_bufs: tuple, data_buf, threshold_buf, h_buf,
                options: tuple[str, ...], slab: int | None = None) -> None:
        """Stage 1 of one batch: every row, or (``slab``) the rows slab ``slab`` touches."""
        name = self.stage1_name
        batch = self.batches[batch_index]
        knl = self.kernel(KERNELS, name, options)
        if slab is None:
            n_rows, order = self.batch_rows[batch_index], self.buffers[f"order{batch_index}"]
        else:
            n_rows = self.sub_rows[(batch_index, slab)]
            order = self.buffers[f"order{batch_index}_{slab}"]
        if n_rows == 0:
            return
        row0 = self.csr_y.row0[batch[0]]
        row_ptr, base, weight = y_bufs
        if name == "contract_pairs_lanes":
            ln, n_cols = self.stage1_local, self.n_cols
            args = ContractPairsLanesArgs(n_rows, row0, self.pitch, self.shape[2] * self.pitch,
                                          n_cols, order, row_ptr, base, weight, data_buf,
                                          threshold_buf, h_buf)
            self.run(name, knl, (round_up(n_cols, ln), n_rows), (ln, 1), *args.positional())
        else:
            lr = self.stage1_local
            gsize = (round_up(n_rows, lr), self.shape[1], self.pitch // (16 * self.nv))
            args = ContractPairsArgs(n_rows, row0, self.pitch, self.shape[2] * self.pitch,
                                     order, row_ptr, base, weight, data_buf, threshold_buf,
                                     h_buf)
            self.run(name, knl, gsize, (lr, 1, 1), *args.positional())

    def _gather(self, planes, h_buf, h_rows, h_stride: int, out_buf, *, col=None,
                accumulate: bool = False, options: tuple[str, ...] = (),
                progress: Callable[[int], None] | None = None) -> None:
        """Stage 2 for ``planes``, plane p reading H rows from ``h_rows[p]``."""
        opts = (*options, "-DACCUMULATE") if accumulate else tuple(options)
        knl = self.kernel(KERNELS, "gather_rows", opts)
        row_ptr, col_buf, weight = col or (self.buffers["x_row_ptr"], self.buffers["x_col"],
                                           self.buffers["x_weight"])
        lx = self.gather_local
        for p in planes:
            lay = self.layouts[p]
            n_x, n_y = lay.gx.n_x, 1 if lay.gy is None else lay.gy.n_x
            args = GatherRowsArgs(n_x, n_y, self.csr_x.row0[p], row_ptr, col_buf, weight, h_buf,
                                  h_rows[p], h_stride, out_buf, self.out_offsets[p])
            self.run("gather_rows", knl, (round_up(n_x, lx), -(-n_y // GATHER_ROWS)), (lx, 1),
                     *args.positional())
            if progress is not None:
                # per plane, so that a cancel raised from progress stops within one plane
                self.wait()
                progress(p + 1)

    def _h_rows(self, batch: list[int]) -> dict[int, int]:
        rows = np.cumsum([0] + [self.layouts[p].gy.n_x for p in batch[:-1]]).tolist()
        return dict(zip(batch, rows, strict=True))

    def _read_out(self, out_buf) -> list[np.ndarray]:
        """The stack's images (float32, each plane's shape) from the device buffer."""
        host = np.empty(self.total, dtype=np.float32)
        self.read(host, out_buf)
        return [host[o : o + int(np.prod(lay.shape))].reshape(lay.shape).copy()
                for lay, o in zip(self.layouts, self.out_offsets, strict=True)]

    def _pack(self, mapped: np.ndarray, raw: np.ndarray, a0: int) -> None:
        """Rows ``a0...`` of Gamma (``raw``) into a mapped ``[rows, xa, yb, pitch]`` slab:
        xb padded with zeros, the aperture cut applied row by row."""
        nxb = self.shape[3]
        mapped[..., nxb:] = 0.0
        ap = self.plan.aperture
        if ap is None:
            mapped[..., :nxb] = raw
            return
        r2 = ap.radius**2
        self._pack_prepare()
        ux, vy = self._aperture_sq
        for i in range(raw.shape[0]):
            keep = vy[a0 + i][None, :, None] <= (r2 - ux)[:, None, :]
            np.multiply(raw[i], keep, out=mapped[i, ..., :nxb])

    def _pack_prepare(self) -> None:
        """What :meth:`_pack` needs of the geometry, computed once (before threads pack)."""
        ap = self.plan.aperture
        if ap is not None and self._aperture_sq is None:  # [xa, xb] and [ya, yb]
            self._aperture_sq = (aperture_coordinate_sq(self.geom, ap, "x"),
                                 aperture_coordinate_sq(self.geom, ap, "y"))

    def _map_slab(self, buf, rows: int):
        """``rows`` rows of Gamma's device layout ``[rows, xa, yb, pitch]`` in ``buf``, mapped
        for writing (a context manager; waits for the kernels enqueued before)."""
        _, nxa, nyb, _ = self.shape
        return self.mapped_for_write(buf, (rows, nxa, nyb, self.pitch), np.float32)

    def _upload_in_core(self, gamma, hasher=None):
        """All of Gamma into the engine's buffer ``gamma`` as ``[ya, xa, yb, pitch]``, through
        a write-invalidate map (zero-copy on CPU devices, one staging copy on GPUs), read in
        pieces of a few rows (one slab of a file-mapped or lazy Gamma resident at a time)."""
        eng = self.engine
        nya, nxa, nyb, nxb = self.shape
        nbytes = 4 * nya * self.stride_ya
        eng.check_allocation(nbytes, "gamma")
        buf = eng.scratch("gamma", nbytes)
        release = page_releaser(gamma)
        # pieces small enough to be still in cache for the hash after the pack; the hash runs
        # in a thread one piece behind (hashlib releases the GIL), a piece's pages are
        # released once both are done with it, at most a few pieces resident
        step = max(1, eng.upload_piece_bytes // (4 * nxa * nyb * nxb))
        threads = eng.upload_threads
        with self._map_slab(buf, nya) as mapped:
            if hasher is None and threads > 1 and nya > step:
                # nothing to hash (or its digest known): pieces copied by several threads
                # (numpy releases the GIL), each one's pages released after it
                self._pack_prepare()

                def one(a0: int) -> None:
                    raw = gamma[a0 : min(a0 + step, nya)]
                    self._pack(mapped[a0 : a0 + raw.shape[0]], raw, a0)
                    release(raw)

                with ThreadPoolExecutor(threads, thread_name_prefix="cpi-cl-pack") as ex:
                    for f in [ex.submit(one, a0) for a0 in range(0, nya, step)]:
                        f.result()
                return buf
            pool = pending = None
            if hasher is not None and eng.hash_in_thread:
                pool, pending = ThreadPoolExecutor(1, thread_name_prefix="cpi-cl-hash"), deque()
            try:
                for a0 in range(0, nya, step):
                    a1 = min(a0 + step, nya)
                    raw = gamma[a0:a1]
                    self._pack(mapped[a0:a1], raw, a0)
                    if pool is None:
                        if hasher is not None:  # the piece is still in cache
                            hasher.update(np.ascontiguousarray(raw, dtype=np.float32))
                        release(raw)
                        continue
                    raw = np.ascontiguousarray(raw, dtype=np.float32)
                    pending.append((pool.submit(hasher.update, raw), raw))
                    while len(pending) > 3:
                        done, piece = pending.popleft()
                        done.result()
                        release(piece)
                while pending:
                    done, piece = pending.popleft()
                    done.result()
                    release(piece)
            finally:
                if pool is not None:
                    pool.shutdown(wait=True)
        return buf

    # -- divisors (geometry only: computed once per operator) ----------------------------------
    def divisors(self) -> list[np.ndarray] | None:
        """The correction's divisor per plane (None without correction): from the axis row
        sums when there is no aperture, else the aperture mask refocused on the device (one
        pass, kept for the operator's life)."""
        if not self.plan.correction:
            return None
        if self._divisors is None:
            with self.device_errors():
                self._divisors = self._compute_divisors()
        return self._divisors

    def _compute_divisors(self) -> list[np.ndarray]:
        if not self.four_d:
            if self.plan.aperture is None:
                return [op.row_sums() for op in self.wx]
            mask = aperture_mask(self.geom, self.plan.aperture).astype(np.float64)
            return [op.apply(mask) for op in self.wx]
        if not self.mask_pass:
            return [np.outer(oy.row_sums(), ox.row_sums())
                    for oy, ox in zip(self.wy, self.wx, strict=True)]
        eng = self.engine
        ap = self.plan.aperture
        r2 = ap.radius**2
        vy = aperture_coordinate_sq(self.geom, ap, "y")
        ux = aperture_coordinate_sq(self.geom, ap, "x")
        levels = np.unique(vy)
        rank = np.searchsorted(levels, vy).astype(np.int32)  # [ya, yb]
        thr = np.zeros((ux.shape[0], self.pitch), np.int32)
        thr[:, : ux.shape[1]] = np.searchsorted(levels, r2 - ux, side="right")
        rank_of_entry = np.concatenate([rank[op.ia, op.ib] for op in self.wy]).astype(np.int32)
        b = self.buffers
        with self.temporary_buffers() as tmp:
            row_ptr = (b["y_row_ptr"] if "y_row_ptr" in b
                       else tmp.upload("y_row_ptr", self.csr_y.row_ptr))
            weight = b["y_weight"] if "y_weight" in b else tmp.upload("y_weight", self.csr_y.weight)
            bufs = (row_ptr, tmp.upload("rank", rank_of_entry), weight)
            thr_buf = tmp.upload("threshold", thr.reshape(-1))
            h_buf = self._h_buffer()
            div_buf = eng.scratch("divisor", 4 * self.total)
            unused = eng.scratch("unused", 4)
            for k, batch in enumerate(self.batches):
                self._stage1(k, bufs, unused, thr_buf, h_buf, self._opts(mask=True))
                self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, div_buf)
            self.wait()
            return self._read_out(div_buf)

    def _h_buffer(self):
        nbytes = 4 * max(self.batch_rows) * self.n_cols
        self.engine.check_allocation(nbytes, "the stage-1 intermediate")
        return self.engine.scratch("h", nbytes)

    def apply(self, gamma, progress: Callable[[int], None] | None = None, *,
              sha256: bool = False) -> list[np.ndarray]:
        """Refocus ``gamma`` (the prepared shape; an ndarray or a lazy array sliced along axis
        0); float32 images, ``progress(k)`` after plane k (an exception raised from it stops
        the run). ``sha256``: also hash Gamma's float32 C-order bytes while reading them (the
        digest of :func:`cpi_cl.system.hashing.array_sha256`), into :attr:`last_sha256`, when
        this pass reads every row once in order (else it is None): a lazy Gamma is then read
        once for both."""
        self._check_gamma(gamma)
        self.last_sha256 = None
        # a digest remembered for this unchanged file (cpi_cl.files.chunked.MappedGamma): no
        # hashing
        known = getattr(gamma, "known_sha256", None) if sha256 else None
        known = known() if callable(known) else None
        hasher = (hashlib.sha256() if sha256 and known is None and self._hashable_reads()
                  else None)
        with self.device_errors():
            if not self.four_d:
                images = self._apply_2d(gamma, progress, hasher)
            elif self.memory.in_core:
                images = self._apply_4d_in_core(gamma, progress, hasher)
            else:
                images = self._apply_4d_slabs(gamma, progress, hasher)
        self.last_sha256 = settled_digest(gamma, hasher, known)
        return images

    def _read_sequence(self) -> list[int]:
        """The slabs one apply reads, in order (a slab used by consecutive steps read once)."""
        if self.memory.in_core:
            return [0]
        if self.memory.loop_order == "batch-outer":
            seq = [s for t in self.slab_touch for s in t]
        else:
            seq = sorted({s for t in self.slab_touch for s in t})
        return [s for i, s in enumerate(seq) if i == 0 or seq[i - 1] != s]

    def _hashable_reads(self) -> bool:
        """Whether one pass reads each slab at most once, in order: then hashing all of
        Gamma costs only the slabs no plane needs."""
        seq = self._read_sequence()
        return all(a < b for a, b in zip(seq, seq[1:], strict=False))

    def _reader(self, gamma, hasher) -> SlabReader:
        order = list(range(len(self.slabs))) if hasher is not None else self._read_sequence()
        return SlabReader(gamma, order, self.slabs, hasher)

    def _apply_4d_in_core(self, gamma, progress, hasher=None) -> list[np.ndarray]:
        eng = self.engine
        self.divisors()  # before the pass over gamma: the mask pass shares H
        t = time.perf_counter()
        g_buf = self._upload_in_core(gamma, hasher)
        out_buf = eng.scratch("out", 4 * self.total)
        eng.profile.upload = time.perf_counter() - t
        h_buf = self._h_buffer()
        unused = eng.scratch("unused", 4)
        bufs = (self.buffers["y_row_ptr"], self.buffers["y_index"], self.buffers["y_weight"])
        # Batches are consecutive planes. Each batch makes one pass over gamma for all its
        # planes; progress is reported per plane after its gather.
        for k, batch in enumerate(self.batches):
            self._stage1(k, bufs, g_buf, unused, h_buf, self._opts())
            self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, out_buf,
                         progress=progress)
        self.wait()
        images = self._read_out(out_buf)
        eng.profile.add_kernels(self.settle())
        return self._correct(images)

    def _slab_bufs(self, s: int) -> tuple:
        b = self.buffers
        return (b[f"y{s}_row_ptr"], b[f"y{s}_index"], b[f"y{s}_weight"])

    def _apply_4d_slabs(self, gamma, progress, hasher=None) -> list[np.ndarray]:
        """Gamma streamed in slabs (see :class:`cpi_cl.engines.budget.MemoryPlan`):
        ``batch-outer``: per batch, every slab it touches adds its stage 1 into H, then stage
        2; ``slab-outer``: per slab, every batch's stage 1 and stage 2, added to the stack."""
        eng = self.engine
        self.divisors()
        h_buf = self._h_buffer()
        out_buf = eng.scratch("out", 4 * self.total)
        slab_bytes = 4 * self.memory.slab_rows * self.stride_ya
        eng.check_allocation(slab_bytes, "a slab of gamma")
        g_buf = eng.scratch("gamma", slab_bytes)
        unused = eng.scratch("unused", 4)
        h_bytes = 4 * max(self.batch_rows) * self.n_cols
        if self.memory.loop_order == "batch-outer":
            sequence = [(k, s) for k, t in enumerate(self.slab_touch) for s in t]
        else:
            sequence = [(k, s) for s in sorted({s for t in self.slab_touch for s in t})
                        for k, t in enumerate(self.slab_touch) if s in t]
        reader = self._reader(gamma, hasher)
        release = page_releaser(gamma)
        t_read = 0.0
        try:
            batch_done = [not t for t in self.slab_touch]
            reported = 0
            if self.memory.loop_order == "slab-outer":
                self.fill(out_buf, np.float32(0), 4 * self.total)
                self.fill(h_buf, np.float32(0), h_bytes)
            current, last_of = None, {}
            for i, (k, _) in enumerate(sequence):
                last_of[k] = i
            for i, (k, s) in enumerate(sequence):
                if s != current:
                    t = time.perf_counter()
                    raw = reader.get(s)
                    t_read += time.perf_counter() - t
                    a0, a1 = self.slabs[s]
                    with self._map_slab(g_buf, a1 - a0) as mapped:  # after the kernels before
                        self._pack(mapped, raw, a0)
                    release(raw)
                    del raw
                    current = s
                batch = self.batches[k]
                if self.memory.loop_order == "batch-outer":
                    if i == 0 or sequence[i - 1][0] != k:
                        self.fill(h_buf, np.float32(0), h_bytes)
                    self._stage1(k, self._slab_bufs(s), g_buf, unused, h_buf,
                                 self._opts(accumulate=True), slab=s)
                    if last_of[k] == i:
                        self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, out_buf)
                        batch_done[k] = True
                else:
                    # H is zero outside the rows this slab touches: write those, add the
                    # images, clear them again
                    y_bufs = self._slab_bufs(s)
                    self._stage1(k, y_bufs, g_buf, unused, h_buf, self._opts(), slab=s)
                    self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, out_buf,
                                 accumulate=True)
                    self._stage1(k, (self.buffers["zero_row_ptr"], *y_bufs[1:]), g_buf, unused,
                                 h_buf, self._opts(), slab=s)
                    if last_of[k] == i:
                        batch_done[k] = True
                reported = self._report(batch_done, reported, progress)
            # batches no slab touches (batch-outer): H zero, stage 2 gives zeros
            for k, t in enumerate(self.slab_touch):
                if not t and self.memory.loop_order == "batch-outer":
                    self.fill(h_buf, np.float32(0), h_bytes)
                    self._gather(self.batches[k], h_buf, self._h_rows(self.batches[k]),
                                 self.n_cols, out_buf)
            reader.drain()
            self._report([True] * len(self.batches), reported, progress)
        finally:
            reader.close()
        self.wait()
        eng.profile.upload = t_read
        images = self._read_out(out_buf)
        eng.profile.add_kernels(self.settle())
        return self._correct(images)

    def _report(self, batch_done: list[bool], reported: int, progress) -> int:
        """Report planes of the finished leading batches (in order); returns planes reported."""
        if progress is None:
            return reported
        k = 0
        while k < len(self.batches) and batch_done[k]:
            k += 1
        upto = self.batches[k - 1][-1] + 1 if k else 0
        if upto > reported:
            self.wait()
            for p in range(reported, upto):
                progress(p + 1)
        return max(reported, upto)

    # -- 2D --------------------------------------------------------------------------------------
    def _prepare_2d(self, budget: int, source: str) -> None:
        eng = self.engine
        nxa, nxb = self.shape
        self.wx = wx = self._weights("x")
        self.wy = []
        self.csr_x = concat_csr(wx, lambda op: op.ia * nxb + op.ib)
        self.batches = [list(range(len(self.layouts)))]
        nnz = sum(op.nnz for op in wx)
        row_raw = 4 * nxb
        fixed = 2 * (4 * (self.total + len(self.layouts)) + 12 * nnz) + 3 * 4 * self.total
        per_row = 3 * row_raw
        self.memory = self._plan_slabs(budget, source, fixed, per_row, 0, row_raw,
                                       2 * nxa * row_raw, wx, self.batches)
        self.slabs = slab_bounds(nxa, self.memory.slab_rows)
        off = 0
        self.long_index = self.memory.slab_rows * nxb > INT32_MAX
        self.options = ()
        self.upload("x_row_ptr", self.csr_x.row_ptr)
        self.upload("x_weight", self.csr_x.weight)
        if self.memory.in_core:
            self.upload("x_col", index_array(self.csr_x.index, self.long_index))
            self.slab_touch = [[0]]
        else:
            tbl = touched_slabs(wx, self.batches, self.memory.slab_rows, len(self.slabs))
            self.slab_touch = [list(np.flatnonzero(tbl(0)))]
            for s in self.slab_touch[0]:
                a0, a1 = self.slabs[s]
                ptr, idx, w = slab_csr(self.csr_x.row_ptr, self.csr_x.index, self.csr_x.weight,
                                       nxb, a0, a1)
                self.upload(f"x{s}_row_ptr", ptr)
                self.upload(f"x{s}_col", index_array(idx + off, self.long_index))
                self.upload(f"x{s}_weight", w)
        self.gather_local = eng.gather_local_size(self.kernel(KERNELS, "gather_rows",
                                                              self._opts_2d()))

    def _opts_2d(self) -> tuple[str, ...]:
        return ("-DINDEX_T=long",) if self.long_index else ()

    def _apply_2d(self, gamma, progress, hasher=None) -> list[np.ndarray]:
        eng = self.engine
        zeros = [0] * len(self.layouts)
        opts = self._opts_2d()
        with self.temporary_buffers() as tmp:
            out_buf = tmp.allocate("out", 4 * self.total)
            if self.memory.in_core:
                t = time.perf_counter()
                whole = np.ascontiguousarray(gamma[0 : self.shape[0]], dtype=np.float32)
                if hasher is not None:
                    hasher.update(whole)
                g_buf = tmp.upload("gamma", self._masked_2d(whole, 0))
                eng.profile.upload = time.perf_counter() - t
                self._gather(range(len(self.layouts)), g_buf, zeros, 0, out_buf, options=opts,
                             progress=progress)
            else:
                self.fill(out_buf, np.float32(0), 4 * self.total)
                reader = self._reader(gamma, hasher)
                b = self.buffers
                try:
                    for s in self.slab_touch[0]:
                        a0, _ = self.slabs[s]
                        g_buf = tmp.upload("gamma", self._masked_2d(reader.get(s), a0))
                        self._gather(range(len(self.layouts)), g_buf, zeros, 0, out_buf,
                                     col=(b[f"x{s}_row_ptr"], b[f"x{s}_col"], b[f"x{s}_weight"]),
                                     accumulate=True, options=opts)
                    reader.drain()
                finally:
                    reader.close()
                self._report([True], 0, progress)
            self.wait()
            images = self._read_out(out_buf)
        eng.profile.add_kernels(self.settle())
        return self._correct(images)

    # -- partials ----------------------------------------------------------------------------------
    def partial(self, gamma_slab: np.ndarray, start: int) -> Stage1Partial:
        """The uncorrected images of rows ``start ... start + len(gamma_slab) - 1`` of Gamma
        along axis 0 alone (float64): add the partials of disjoint slabs covering axis 0, then
        :meth:`finish`."""
        g = np.ascontiguousarray(gamma_slab, dtype=np.float32)
        a0, rows = int(start), slab_rows(self.shape, g.shape, start)
        with self.device_errors():
            images = self._partial_4d(g, a0) if self.four_d else self._partial_2d(g, a0)
        return Stage1Partial([img.astype(np.float64) for img in images], rows)

    def _partial_4d(self, g: np.ndarray, a0: int) -> list[np.ndarray]:
        eng = self.engine
        n = g.shape[0]
        off = eng.index_base_offset
        ptr, idx, w = slab_csr(self.csr_y.row_ptr, self.csr_y.index, self.csr_y.weight,
                               self.stride_ya, a0, a0 + n)
        long_index = n * self.stride_ya + off > INT32_MAX
        saved, self.long_index = self.long_index, long_index
        try:
            with self.temporary_buffers() as tmp:
                bufs = (tmp.upload("row_ptr", ptr),
                        tmp.upload("index", index_array(idx + off, long_index)),
                        tmp.upload("weight", w))
                nbytes = 4 * n * self.stride_ya
                eng.check_allocation(nbytes, "a slab of gamma")
                g_buf = eng.scratch("gamma", nbytes)
                with self._map_slab(g_buf, n) as mapped:
                    self._pack(mapped, g, a0)
                h_buf = self._h_buffer()
                out_buf = eng.scratch("out", 4 * self.total)
                unused = eng.scratch("unused", 4)
                for k, batch in enumerate(self.batches):
                    self._stage1(k, bufs, g_buf, unused, h_buf, self._opts())
                    self._gather(batch, h_buf, self._h_rows(batch), self.n_cols, out_buf)
                self.wait()
        finally:
            self.long_index = saved
        return self._read_out(out_buf)

    def _partial_2d(self, g: np.ndarray, a0: int) -> list[np.ndarray]:
        n, nxb = g.shape
        ptr, idx, w = slab_csr(self.csr_x.row_ptr, self.csr_x.index, self.csr_x.weight, nxb,
                               a0, a0 + n)
        long_index = n * nxb > INT32_MAX
        opts = ("-DINDEX_T=long",) if long_index else ()
        with self.temporary_buffers() as tmp:
            col = (tmp.upload("row_ptr", ptr), tmp.upload("col", index_array(idx, long_index)),
                   tmp.upload("weight", w))
            out_buf = tmp.allocate("out", 4 * self.total)
            g_buf = tmp.upload("gamma", self._masked_2d(g, a0))
            self._gather(range(len(self.layouts)), g_buf, [0] * len(self.layouts), 0, out_buf,
                         col=col, options=opts)
            self.wait()
            return self._read_out(out_buf)
