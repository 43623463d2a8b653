"""The memory budget of a refocus: its default and the plan (in-core or slabs) chosen in it.

The budget bounds what the engine allocates, on the host and on the device together (on a CPU
OpenCL device both are the same RAM): Gamma in the device layout (all of it, or one slab), the
read-ahead slabs on the host, the stage-1 intermediate H of one batch of planes, the sparse
operators and the output stack. A Gamma the caller already holds in RAM is not counted.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

#: fraction of MemAvailable (host) and of the device's global memory (GPUs) used by default
HOST_FRACTION = 0.5
DEVICE_FRACTION = 0.8
FALLBACK_BUDGET = 2 << 30
#: the stage-1 intermediate of one batch of planes for a process that refocuses once
#: (``cpi-cl refocus``): half the engine's default (256 MiB). Measured on the CLM case
#: (51 planes, 2-core CPU, PoCL): peak RSS 1.39 -> 1.26 GB, whole-process time unchanged
#: within noise (three alternating runs each, issue 13); a kept engine (service worker,
#: benchmarks) keeps the default, where the extra pass over Gamma costs 5-15 % per call
ONE_SHOT_H_BUDGET = 128 << 20


def default_memory_budget(runtime=None) -> tuple[int, str]:
    """``(bytes, why)``: half of the host memory available now (``MemAvailable``; 2 GiB when
    unknown), and for a device with memory of its own (not a CPU device) at most 80 % of its
    global memory."""
    from cpi_cl.system.memory import available_memory

    avail = available_memory()
    host = int(HOST_FRACTION * avail) if avail else FALLBACK_BUDGET
    why = (f"{HOST_FRACTION:.0%} of available host memory ({avail / 2**30:.1f} GiB)" if avail
           else f"{FALLBACK_BUDGET >> 30} GiB (available host memory unknown)")
    if runtime is not None and not runtime.is_cpu:
        dev = int(DEVICE_FRACTION * int(runtime.device.global_mem_size))
        if dev < host:
            return dev, (f"{DEVICE_FRACTION:.0%} of the device's global memory "
                         f"({int(runtime.device.global_mem_size) / 2**30:.1f} GiB)")
    return host, why


@dataclass(frozen=True)
class MemoryPlan:
    """How a prepared refocus uses its budget (bytes; ``cpi-cl refocus -v/--json``).

    ``slab_rows`` rows of Gamma along axis 0 per slab (``n0`` = in-core: one slab);
    ``loop_order`` ``batch-outer`` (for each batch of planes, stream the slabs and accumulate
    stage 1 in H) or ``slab-outer`` (for each slab, every batch: stage 1 then stage 2 added to
    the images); ``gamma_reads``: how many times Gamma's bytes are read in one apply
    (1.0 = once; slabs no plane touches are skipped, so it can be below 1)."""

    budget: int
    budget_source: str
    in_core: bool
    n0: int
    slab_rows: int
    n_slabs: int
    n_batches: int
    loop_order: str
    fixed_bytes: int
    per_row_bytes: int
    h_bytes: int
    gamma_bytes: int
    gamma_bytes_read: int
    peak_bytes: int

    @property
    def gamma_reads(self) -> float:
        return self.gamma_bytes_read / max(1, self.gamma_bytes)

    def as_dict(self) -> dict:
        return {**asdict(self), "gamma_reads": round(self.gamma_reads, 4)}
