"""OpenCL context, queue and program handling: one place that knows about platforms.

Device choice (:func:`create_runtime`, reported by ``cpi-cl devices`` and in every output's
provenance as ``device_choice``):

1. an explicit spec (the ``device`` argument, else ``PYOPENCL_CTX``) in pyopencl's syntax
   ``PLATFORM[:DEVICE]``, each part an index or a case-insensitive substring of the platform's
   name/vendor/version or of the device's name (``0:1``, ``Intel``, ``rusticl``, ``PoCL 3.1``);
   this is the only way a simulator (Oclgrind) is ever chosen next to a real device;
2. otherwise the best device by a fixed ranking: GPUs first, most compute units then most global
   memory; then CPU runtimes, the PoCL bundled with the package (``pocl-binary-distribution``,
   the one CI tests) first, then most compute units; then other accelerators; simulators (a
   device that reports itself as both CPU and GPU, as Oclgrind does, or names itself an
   emulator) last, used only when nothing else is present. Ties keep the enumeration order.

``CPI_CL_FORCE_GPU_PATH=1`` makes the kernels treat any device as non-CPU (the ``lanes`` refocus
kernel, the tiled correlation product, separate device memory): how the GPU host path is tested
on the CPU implementations of CI.

Programs are compiled once per (context, kernel file, options) and cached for the life of the
process; kernels are retrieved once per program (``cl.Kernel``), never through ``prg.name`` per
call. Local work sizes come from the kernel's own ``CL_KERNEL_WORK_GROUP_SIZE`` (what the device
can run for that compiled kernel, e.g. 32 on Mesa's llvmpipe, 64-128 for register-heavy kernels
on mobile GPUs), never from constants; each choice is recorded in :attr:`Runtime.work_sizes`.
"""

from __future__ import annotations

import hashlib
import os
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path

from cpi_cl.errors import DeviceError

_LOCK = threading.Lock()
_PROGRAMS: dict[tuple, object] = {}

#: environment switch: treat the device as a GPU (non-CPU) whatever its type
FORCE_GPU_PATH_ENV = "CPI_CL_FORCE_GPU_PATH"

#: ranking classes, best first
CLASSES = ("gpu", "cpu", "accelerator", "simulator")

RANKING_RULE = (
    "GPUs by compute units then memory, then CPU runtimes (the bundled PoCL first, then by "
    "compute units), then other accelerators; simulators only when named or alone"
)


def kernel_dir() -> Path:
    """Folder of the ``.cl`` sources: in the installed package, or ``kernels/`` of a checkout."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "kernels", here.parent / "kernels"):
        if (candidate / "refocus.cl").is_file():
            return candidate
    raise DeviceError(f"OpenCL kernel sources not found next to {here}")


def kernel_source(name: str) -> str:
    return (kernel_dir() / name).read_text()


def _force_gpu_path() -> bool:
    return os.environ.get(FORCE_GPU_PATH_ENV, "").strip().lower() in ("1", "true", "yes", "on")


@dataclass
class Runtime:
    """A context with one in-order queue (profiling unless ``create_runtime(profile=False)``)
    on one device.

    ``choice`` says why this device was chosen; ``force_gpu_path`` (from ``CPI_CL_FORCE_GPU_PATH``
    at creation) makes :attr:`is_cpu` false on any device."""

    context: object
    queue: object
    device: object
    kernels: dict = field(default_factory=dict)
    choice: str = ""
    force_gpu_path: bool = field(default_factory=_force_gpu_path)
    #: kernel name -> the local size chosen and the limits it was chosen from
    work_sizes: dict = field(default_factory=dict)
    _local_cache: dict = field(default_factory=dict, repr=False)

    @property
    def is_cpu(self) -> bool:
        """True when the kernels should take their CPU variants (not when forced to the GPU's)."""
        import pyopencl as cl

        return not self.force_gpu_path and bool(self.device.type & cl.device_type.CPU)

    def describe(self) -> str:
        d = self.device
        return f"{d.name.strip()} ({d.platform.name.strip()}, {d.version.strip()})"

    def host_path(self) -> str:
        """``cpu`` or ``gpu``: which kernel variants run (``gpu (forced)`` under the switch)."""
        if self.force_gpu_path:
            return "gpu (forced by CPI_CL_FORCE_GPU_PATH)"
        return "cpu" if self.is_cpu else "gpu"

    def program(self, source_name: str, options: tuple[str, ...] = ()):
        """Build (once) and return the program for ``source_name`` with ``options``."""
        import pyopencl as cl

        source = kernel_source(source_name)
        key = (self.context.int_ptr, hashlib.sha256(source.encode()).hexdigest(), options)
        with _LOCK:
            prg = _PROGRAMS.get(key)
            if prg is None:
                try:
                    prg = cl.Program(self.context, source).build(options=list(options))
                except cl.Error as exc:
                    raise DeviceError(f"building {source_name} failed: {exc}") from exc
                _PROGRAMS[key] = prg
        return prg

    def kernel(self, source_name: str, name: str, options: tuple[str, ...] = ()):
        """The kernel ``name`` of a cached program (one ``cl.Kernel`` object per program)."""
        import pyopencl as cl

        key = (source_name, name, options)
        k = self.kernels.get(key)
        if k is None:
            k = cl.Kernel(self.program(source_name, options), name)
            self.kernels[key] = k
        return k

    def alignment_options(self) -> tuple[str, ...]:
        """``-DUNALIGNED_BUFFERS`` when the device aligns buffers to less than 64 bytes (512
        bits, ``CL_DEVICE_MEM_BASE_ADDR_ALIGN``): the float16-pointer kernels then use
        vload16/vstore16. Offsets within buffers are multiples of 16 floats by construction."""
        return ("-DUNALIGNED_BUFFERS",) if int(self.device.mem_base_addr_align) < 512 else ()

    def kernel_limits(self, kernel) -> dict:
        """What the device allows for this compiled kernel: ``work_group_size`` (items, also
        within the device's maximum), ``preferred_multiple`` (SIMD/warp width hint),
        ``local_mem_bytes`` (the kernel's static local memory) and the device's
        ``local_mem_size`` and ``max_work_item_sizes``."""
        import pyopencl as cl

        d = self.device
        info = cl.kernel_work_group_info
        wg = int(kernel.get_work_group_info(info.WORK_GROUP_SIZE, d))
        try:
            pm = int(kernel.get_work_group_info(info.PREFERRED_WORK_GROUP_SIZE_MULTIPLE, d))
        except cl.Error:  # OpenCL 1.0 devices
            pm = 1
        try:
            lm = int(kernel.get_work_group_info(info.LOCAL_MEM_SIZE, d))
        except cl.Error:
            lm = 0
        return {
            "work_group_size": min(wg, int(d.max_work_group_size)),
            "preferred_multiple": max(1, pm),
            "local_mem_bytes": lm,
            "local_mem_size": int(d.local_mem_size),
            "max_work_item_sizes": [int(v) for v in d.max_work_item_sizes],
        }

    def local_size(self, name: str, kernel, want: int) -> int:
        """A 1-D local size for ``kernel``: the largest power of two <= ``want`` that the kernel
        can run on this device (global sizes are padded to it; the kernels bounds-check).
        Cached per kernel object (they live as long as the runtime, see :meth:`kernel`)."""
        key = ("local", id(kernel), int(want))
        size = self._local_cache.get(key)
        if size is None:
            lim = self.kernel_limits(kernel)
            cap = max(1, min(int(want), lim["work_group_size"], lim["max_work_item_sizes"][0]))
            size = 1 << (cap.bit_length() - 1)
            self._local_cache[key] = size
            self.record(name, [size, 1], lim, wanted=int(want))
        return size

    def record(self, name: str, local: list[int], limits: dict, **extra) -> None:
        """Note the local size chosen for ``name`` (shown by ``cpi-cl devices --json``)."""
        self.work_sizes[name] = {"local": list(local), **extra, **limits}

    def provenance(self) -> dict:
        """``device`` and ``device_choice`` entries of an output's provenance."""
        return {"device": self.describe(), "device_choice": self.choice}


# ------------------------------------------------------------------------------------------------
# device ranking
# ------------------------------------------------------------------------------------------------
def device_class(dev) -> str:
    """``gpu``, ``cpu``, ``accelerator`` or ``simulator`` (see the module docstring)."""
    import pyopencl as cl

    t = int(dev.type)
    text = f"{dev.name} {dev.platform.name} {dev.vendor}".lower()
    both = (t & cl.device_type.CPU) and (t & cl.device_type.GPU)
    if both or "oclgrind" in text or "emulat" in text or "simulat" in text:
        return "simulator"
    if t & cl.device_type.GPU:
        return "gpu"
    if t & cl.device_type.CPU:
        return "cpu"
    return "accelerator"


def _bundled_pocl_version() -> str | None:
    from importlib import metadata

    try:
        return metadata.version("pocl-binary-distribution")
    except metadata.PackageNotFoundError:
        return None


def is_bundled_pocl(dev) -> bool:
    """Whether ``dev`` is the PoCL of ``pocl-binary-distribution`` (matched by its version)."""
    v = _bundled_pocl_version()
    if v is None:
        return False
    return re.search(rf"PoCL {re.escape(v)}(?![\d.+])", dev.platform.version) is not None


def _rank_key(dev, index: int) -> tuple:
    cls = device_class(dev)
    cu, mem = int(dev.max_compute_units), int(dev.global_mem_size)
    bundled = cls == "cpu" and is_bundled_pocl(dev)
    return (CLASSES.index(cls), 0 if bundled else 1, -cu, -mem, index)


def enumerate_devices(platforms=None) -> list[dict]:
    """Every device as a dict (``spec``, ``name``, ``platform``, ``version``, ``class``,
    ``compute_units``, ``global_mem_bytes``, ``max_work_group_size``, ``bundled``, ``rank``
    (1 = best by the ranking), ``device`` = the pyopencl object), in enumeration order.
    Platforms that report no device are skipped."""
    import pyopencl as cl

    if platforms is None:
        try:
            platforms = cl.get_platforms()
        except cl.Error:  # no ICD at all: no devices (create_runtime says how to get one)
            platforms = []
    out = []
    for i, p in enumerate(platforms):
        try:
            devices = p.get_devices()
        except cl.Error:
            continue
        for j, d in enumerate(devices):
            out.append({
                "spec": f"{i}:{j}",
                "name": d.name.strip(),
                "platform": p.name.strip(),
                "version": p.version.strip(),
                "type": " | ".join(n for n in ("CPU", "GPU", "ACCELERATOR", "CUSTOM")
                                   if int(d.type) & getattr(cl.device_type, n)),
                "class": device_class(d),
                "compute_units": int(d.max_compute_units),
                "global_mem_bytes": int(d.global_mem_size),
                "max_work_group_size": int(d.max_work_group_size),
                "bundled": is_bundled_pocl(d),
                "device": d,
            })
    order = sorted(range(len(out)), key=lambda k: _rank_key(out[k]["device"], k))
    for rank, k in enumerate(order, start=1):
        out[k]["rank"] = rank
    return out


def _default_device(platforms):
    """``(device, why)`` by the ranking of the module docstring."""
    entries = enumerate_devices(platforms)
    if not entries:
        raise DeviceError("OpenCL platforms found but no devices")
    best = min(entries, key=lambda e: e["rank"])
    n = len(entries)
    if best["class"] == "simulator":
        why = (f"only a simulator is present ({best['name']}); ranked 1st of {n} "
               f"({RANKING_RULE})")
    else:
        detail = {
            "gpu": f"GPU with {best['compute_units']} compute units and "
                   f"{best['global_mem_bytes'] / 2**30:.1f} GiB",
            "cpu": ("the bundled PoCL (pocl-binary-distribution), CPU runtime"
                    if best["bundled"] else f"CPU runtime with {best['compute_units']} compute "
                    "units"),
            "accelerator": f"accelerator with {best['compute_units']} compute units",
        }[best["class"]]
        skipped = sum(e["class"] == "simulator" for e in entries)
        why = (f"{detail}; ranked 1st of {n} device(s) ({RANKING_RULE})"
               + (f"; {skipped} simulator(s) not used" if skipped else ""))
    return best["device"], f"ranking: {why}"


def _matches(text: str, part: str) -> bool:
    return part.lower() in text.lower()


def _device_from_spec(platforms, spec: str):
    """The device named by ``PLATFORM[:DEVICE]`` (each an index or a name substring)."""
    import pyopencl as cl

    parts = spec.split(":")
    names = [(i, pl.name, pl.version) for i, pl in enumerate(platforms)]
    pp = parts[0].strip()
    if pp.isdigit():
        cands = [platforms[int(pp)]] if int(pp) < len(platforms) else []
    else:
        cands = [p for p in platforms if _matches(f"{p.name} {p.vendor} {p.version}", pp)]
    dp = parts[1].strip() if len(parts) > 1 else ""
    for p in cands:
        try:
            devices = p.get_devices()
        except cl.Error:
            continue
        if not dp:
            if devices:
                return devices[0]
        elif dp.isdigit():
            if int(dp) < len(devices):
                return devices[int(dp)]
        else:
            for d in devices:
                if _matches(d.name, dp):
                    return d
    raise DeviceError(f"PYOPENCL_CTX={spec!r} names no device; platforms: {names}")


_DEFAULT: Runtime | None = None


def create_runtime(device: str | None = None, *, profile: bool = True) -> Runtime:
    """A new runtime; ``device`` uses ``PYOPENCL_CTX`` syntax and overrides the environment.
    ``profile``: its queue records event times — on by default because the correlation's
    diagnostics report the product kernels' device seconds from them; the refocus engine opens
    its own queue and profiles only when asked (``OpenCLEngine(profile=True)``)."""
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - dependency of the package
        raise DeviceError(f"pyopencl is not importable: {exc}") from exc
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise DeviceError(
            "no OpenCL platform found; install an ICD (pip install pocl-binary-distribution "
            f"gives a CPU one): {exc}"
        ) from exc
    if not platforms:
        raise DeviceError("no OpenCL platform found (pip install pocl-binary-distribution)")
    env = os.environ.get("PYOPENCL_CTX")
    spec = device if device is not None else env
    try:
        if spec:
            dev = _device_from_spec(platforms, spec)
            # the same words whichever way the spec came (argument or environment), so that
            # outputs of workers given the same device have the same provenance
            why = f"requested as {spec!r} (PYOPENCL_CTX syntax)"
        else:
            dev, why = _default_device(platforms)
        ctx = cl.Context([dev])
        props = cl.command_queue_properties.PROFILING_ENABLE if profile else 0
        queue = cl.CommandQueue(ctx, properties=props)
    except cl.Error as exc:
        raise DeviceError(f"cannot open OpenCL device ({spec or 'default'}): {exc}") from exc
    rt = Runtime(ctx, queue, dev, choice=why)
    if rt.force_gpu_path:
        rt.choice += "; GPU kernel variants forced (CPI_CL_FORCE_GPU_PATH)"
    return rt


def default_runtime() -> Runtime:
    """The process-wide runtime (created on first use)."""
    global _DEFAULT
    with _LOCK:
        if _DEFAULT is None:
            _DEFAULT = create_runtime()
        return _DEFAULT


def list_devices() -> list[str]:
    """``platform:device  name`` lines for every OpenCL device (enumeration order)."""
    return [
        f"{e['spec']}  {e['name']}  [{e['platform']}, {e['device'].version.strip()}]"
        for e in enumerate_devices()
    ]
