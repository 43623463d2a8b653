"""The OpenCL engine: float32 sparse contractions on any OpenCL 1.2 device.

:class:`OpenCLEngine` is a processing object (:class:`~cpi_cl.opencl.processing.OpenCLProcessing`):
it owns the device queue (profiling only with ``profile=True``), the buffers that outlive one
operator (Gamma on the device, the stage-1 intermediate H, the stack: reused by the next
operator, so a repeat refocus skips their allocation and first-touch page faults), the work
sizes of the refocus kernels and the operator prepared last. :meth:`OpenCLEngine.prepare`
builds an :class:`~cpi_cl.engines.opencl_operator.OpenCLOperator` (the geometry's weights on
the device, see that module) and :meth:`OpenCLEngine.refocus` applies it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from cpi_cl.engines.budget import MemoryPlan, default_memory_budget
from cpi_cl.engines.csr import DISK_NAMESPACE, INT32_MAX, slab_csr
from cpi_cl.engines.opencl_operator import KERNELS, OpenCLOperator
from cpi_cl.engines.prepared import UPLOAD_PIECE_BYTES, Geometry, geometry_key
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import PlaneLayout, plan_layouts
from cpi_cl.opencl.processing import OpenCLProcessing
from cpi_cl.opencl.runtime import Runtime, default_runtime

__all__ = ["DISK_NAMESPACE", "HASH_IN_THREAD", "HUGE_PAGE_BYTES", "INT32_MAX", "OpenCLEngine",
           "OpenCLOperator", "Profile", "UPLOAD_PIECE_BYTES", "UPLOAD_THREADS", "slab_csr"]

#: Threads copying Gamma into the device layout when there is nothing to hash
UPLOAD_THREADS = 2
#: Hash the upload's pieces in a thread beside the copy (else after each piece's copy)
HASH_IN_THREAD = True
HUGE_PAGE_BYTES = 2 << 20


@dataclass
class Profile:
    """Seconds spent per phase of the last refocus. Device times per kernel (from OpenCL
    events) only when the engine was made with ``profile=True`` (its queue then profiles)."""

    host_weights: float = 0.0
    upload: float = 0.0
    kernels: dict[str, float] = field(default_factory=dict)
    total: float = 0.0
    enabled: bool = False

    def add_kernels(self, events: Iterable[tuple[str, int]]) -> None:
        """Add settled ``(kernel name, ns)`` events to :attr:`kernels` (seconds per name)."""
        for name, ns in events:
            self.kernels[name] = self.kernels.get(name, 0.0) + ns * 1e-9


class OpenCLEngine(OpenCLProcessing):
    """Refocus on an OpenCL device.

    ``h_budget_bytes`` bounds the stage-1 intermediate of one batch of planes;
    ``memory_budget`` (bytes, default :func:`cpi_cl.engines.budget.default_memory_budget`)
    bounds everything the refocus allocates, and decides in-core or slabs; ``slab_rows`` forces
    slabs of that many rows of Gamma along axis 0 (tests, benchmarks); ``profile=True`` times
    every kernel with OpenCL events (its own profiling queue); ``index_base_offset`` is a test
    aid (see ``GAMMA_OFFSET`` in ``kernels/refocus.cl``); ``loop_order`` forces
    ``batch-outer`` or ``slab-outer`` when streaming (default: the one that reads Gamma the
    fewest times, :class:`~cpi_cl.engines.budget.MemoryPlan`); ``huge_pages=True`` asks for
    transparent huge pages under the large buffers on CPU devices (see :meth:`scratch`:
    faster stage 1, slower first fill).

    The operators read these options and :attr:`upload_piece_bytes`, :attr:`upload_threads`
    and :attr:`hash_in_thread` (the in-core upload's tuning, from the module's constants at
    construction). :attr:`profile` holds the phases of the last refocus."""

    name = "opencl"

    def __init__(
        self,
        runtime: Runtime | None = None,
        *,
        h_budget_bytes: int = 256 << 20,
        local_rows: int | None = None,
        vectors: int | None = None,
        stage1: str | None = None,
        memory_budget: int | None = None,
        slab_rows: int | None = None,
        profile: bool = False,
        index_base_offset: int = 0,
        loop_order: str | None = None,
        huge_pages: bool = False,
    ) -> None:
        runtime = runtime or default_runtime()
        self.h_budget_bytes = int(h_budget_bytes)
        self.local_rows = local_rows or (8 if runtime.is_cpu else 32)
        self.vectors = vectors
        # CPU devices: explicit float16 blocks per work-item; GPUs: one column per work-item
        self.stage1 = stage1 or ("blocks" if runtime.is_cpu else "lanes")
        if self.stage1 not in ("blocks", "lanes"):
            raise ValueError(f"stage1 must be 'blocks' or 'lanes', got {self.stage1!r}")
        self.memory_budget = None if memory_budget is None else int(memory_budget)
        self.slab_rows = None if slab_rows is None else max(1, int(slab_rows))
        self.index_base_offset = int(index_base_offset)
        if loop_order not in (None, "batch-outer", "slab-outer"):
            raise ValueError(f"loop_order must be batch-outer or slab-outer, got {loop_order!r}")
        self.loop_order = loop_order
        self.huge_pages = bool(huge_pages)
        if self.index_base_offset % 64:
            raise ValueError("index_base_offset must be a multiple of 64 floats (alignment)")
        self.upload_piece_bytes = int(UPLOAD_PIECE_BYTES)
        self.upload_threads = int(UPLOAD_THREADS)
        self.hash_in_thread = bool(HASH_IN_THREAD)
        # its own queue, profiling only when asked (the runtime's shared queue may profile)
        super().__init__(runtime, profile=profile)
        self.profile = Profile(enabled=self.profiling)
        self._last: tuple[tuple, OpenCLOperator] | None = None

    def device_description(self) -> str:
        return self.describe()

    def device_choice(self) -> str:
        """Why this device (provenance ``device_choice``)."""
        return self.runtime.choice

    # local sizes: wanted sizes per kernel, capped by what the compiled kernel allows on the
    # device (OpenCLProcessing.local_size)
    def gather_local_size(self, kernel) -> int:
        """The 1-D local size of stage 2 (``gather_rows``) for this compiled ``kernel``."""
        return self.local_size("gather_rows", kernel, 8 if self.is_cpu else 64)

    def stage1_local_size(self, name: str, kernel) -> int:
        """The local size along the rows of stage 1 (kernel ``name``) for this compiled
        ``kernel``."""
        return self.local_size(name, kernel, 64 if name == "contract_pairs_lanes"
                               else self.local_rows)

    def work_sizes(self) -> dict:
        """The local sizes this engine uses on its device, per kernel (built with the default
        options; ``cpi-cl devices --json``)."""
        name = "contract_pairs_lanes" if self.stage1 == "lanes" else "contract_pairs"
        self.stage1_local_size(name, self.kernel(KERNELS, name, ("-DNV=1",) if self.stage1 ==
                                                 "lanes" else ()))
        self.gather_local_size(self.kernel(KERNELS, "gather_rows"))
        return {k: v for k, v in self.runtime.work_sizes.items() if k in (name, "gather_rows")}

    def memory_budget_choice(self, memory_budget: int | None = None) -> tuple[int, str]:
        """``(bytes, why)`` of the budget a prepare would use."""
        if memory_budget is not None:
            return int(memory_budget), "given"
        if self.memory_budget is not None:
            return self.memory_budget, "given"
        return default_memory_budget(self.runtime)

    @property
    def last_memory_plan(self) -> MemoryPlan | None:
        """The memory plan of the operator prepared last (None before any)."""
        return None if self._last is None else self._last[1].memory

    # ----------------------------------------------------------------------------------------
    def prepare(self, ds: Dataset, plan: RefocusPlan, layouts: list[PlaneLayout] | None = None,
                *, memory_budget: int | None = None) -> OpenCLOperator:
        """The operator for this geometry (never reads Gamma). The last one is kept and handed
        back for an equal geometry (a value key: shape, detector axes, every plane's grids,
        interpolation, aperture, correction, budget), so a live-imaging loop builds it once."""
        if layouts is None:
            layouts = plan_layouts(ds, plan)
        geom = Geometry(ds)
        key = (*geometry_key(geom, plan, layouts),
               memory_budget if memory_budget is not None else self.memory_budget,
               self.h_budget_bytes, self.slab_rows, self.loop_order)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        # forget the old operator before building the next (its buffers go with it unless its
        # caller still holds it)
        self._last = None
        budget, source = self.memory_budget_choice(memory_budget)
        with self.device_errors():
            op = OpenCLOperator(self, geom, plan, layouts, budget, source)
        self._last = (key, op)
        return op

    def refocus(
        self,
        ds: Dataset,
        plan: RefocusPlan,
        layouts: list[PlaneLayout],
        progress: Callable[[int], None] | None = None,
    ) -> list[np.ndarray]:
        """Refocus every layout; returns float32 images. ``progress(k)`` after plane k."""
        t0 = time.perf_counter()
        self.profile = Profile(enabled=self.profiling)
        op = self.prepare(ds, plan, layouts)
        images = op.apply(ds.gamma, progress)
        self.profile.total = time.perf_counter() - t0
        return images

    # ----------------------------------------------------------------------------------------
    def scratch(self, name: str, nbytes: int, *, access: str = "read_write"):
        """The engine's buffer ``name`` (``gamma``, ``h``, ``out``, ``divisor``...) kept
        between calls and grown on demand: a repeat refocus skips the allocation and the
        first-touch page faults (0.9 GB of gamma at the CLM size). :meth:`release` frees
        them. A new buffer gets huge pages when asked (see :meth:`_advise_huge_pages`)."""
        held = self.buffers.get(name)
        fresh = held is None or int(held.size) < int(nbytes)
        buf = super().scratch(name, nbytes, access=access)
        if fresh:
            self._advise_huge_pages(buf, nbytes)
        return buf

    def _advise_huge_pages(self, buf, nbytes: int) -> None:
        """With ``huge_pages`` on a CPU device (its buffers are host memory): ask the kernel for
        transparent huge pages under a large new buffer before anything touches it
        (``MADV_HUGEPAGE``; THP is often in ``madvise`` mode), so stage 1's scattered reads of
        Gamma miss the TLB less. Opt-in: measured here (4 A/B pairs), stage 1 of the warm CLM
        engine 0.80, 0.99, 0.73, 0.98 s vs 1.07, 1.21, 1.05, 0.95 s (not conclusive), and the
        first fill of the buffer 1.4-2.7 s vs 0.55-1.0 s (the kernel compacts memory to find
        huge pages), so at most for a long-lived engine (service, live imaging). Best effort:
        nothing happens where it is not available."""
        import mmap

        if not (self.huge_pages and self.is_cpu and nbytes >= 8 * HUGE_PAGE_BYTES
                and hasattr(mmap, "MADV_HUGEPAGE")):
            return
        import ctypes

        import pyopencl as cl

        try:
            with self.mapped_for_write(buf, (int(nbytes),), np.uint8) as mapped:
                addr = mapped.ctypes.data
                lo = -(-addr // HUGE_PAGE_BYTES) * HUGE_PAGE_BYTES
                hi = (addr + int(nbytes)) // HUGE_PAGE_BYTES * HUGE_PAGE_BYTES
                if hi > lo:
                    libc = ctypes.CDLL(None, use_errno=True)
                    libc.madvise(ctypes.c_void_p(lo), ctypes.c_size_t(hi - lo),
                                 ctypes.c_int(mmap.MADV_HUGEPAGE))
        except (cl.Error, OSError, AttributeError):
            pass

    def release(self) -> None:
        """Free the engine's buffers and forget the operator kept between calls (the engine
        stays usable)."""
        self.release_buffers()
        self._last = None

    def close(self) -> None:
        """Free the engine's buffers and those of the operator it kept; a second call does
        nothing."""
        if self._last is not None:
            self._last[1].close()
        self._last = None
        super().close()

    def plan_batches(self, rows_per_plane: list[int], n_cols: int,
                     h_bytes: int | None = None) -> list[list[int]]:
        """Group consecutive planes so that each batch's H (``rows_per_plane`` rows of
        ``n_cols`` floats per plane) fits ``h_bytes`` (default ``h_budget_bytes``)."""
        budget = self.h_budget_bytes if h_bytes is None else int(h_bytes)
        limit = max(1, budget // (4 * n_cols))
        batches, current, used = [], [], 0
        for p, r in enumerate(rows_per_plane):
            if current and used + r > limit:
                batches.append(current)
                current, used = [], 0
            current.append(p)
            used += r
        batches.append(current)
        return batches
