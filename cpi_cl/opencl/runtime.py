"""OpenCL context, queue and program handling: one place that knows about platforms.

Device choice (:func:`create_runtime`, reported by ``cpi-cl devices`` and in every output's
provenance as ``device_choice``):

1. an explicit spec (the ``device`` argument, else ``PYOPENCL_CTX``) in pyopencl's syntax
   ``PLATFORM[:DEVICE]``, each part an index or a case-insensitive substring of the platform's
   name/vendor/version or of the device's name (``0:1``, ``Intel``, ``rusticl``, ``PoCL 3.1``);
   this is the only way a simulator (Oclgrind) is ever chosen next to a real device;
2. otherwise the best *usable* device by a fixed ranking: GPUs first, most compute units then
   most global memory; then CPU runtimes, the fastest by the probe's measurement first (so the
   runtime that serves this CPU best wins whatever its name); then other accelerators;
   simulators (a device that reports itself as both CPU and GPU, as Oclgrind does, or names
   itself an emulator) last, used only when nothing else is present. Ties keep the enumeration
   order.

A device is usable when it builds, runs and computes right a small kernel
(:mod:`cpi_cl.opencl.probe`, cached per machine): a listed device whose compiler fails (the PyPI
PoCL on CPUs newer than its LLVM, such as AMD Zen 5) is skipped, and the choice says so. A
device named explicitly that is not usable is a :class:`~cpi_cl.errors.DeviceError` that names
the devices that work.

The ICD loader (pyopencl's ocl-icd) is shown the CPU runtimes installed in the Python prefix:
before the process's first platform query, unless the user set ``OCL_ICD_VENDORS`` or
``OCL_ICD_FILENAMES``, :func:`prepare_icd_loader` points ``OCL_ICD_VENDORS`` at a private
folder holding the system's registrations (``/etc/OpenCL/vendors``) plus Intel's CPU runtime
from the ``intel-opencl-rt`` wheel (whose own ``.icd`` names a placeholder path).

``CPI_CL_FORCE_GPU_PATH=1`` makes the kernels treat any device as non-CPU (the ``lanes`` refocus
kernel, the tiled correlation product, separate device memory): how the GPU host path is tested
on the CPU implementations of CI.

Programs are compiled once per (context, source text, options) and cached for the life of the
process (a kernel file of ``kernels/``, or OpenCL C given as ``text``); kernels are retrieved
once per program (``cl.Kernel``), never through ``prg.name`` per call. Library code runs
kernels through :class:`cpi_cl.opencl.processing.OpenCLProcessing`, which asks a runtime for
them. Local work sizes come from the kernel's own ``CL_KERNEL_WORK_GROUP_SIZE`` (what the device
can run for that compiled kernel, e.g. 32 on Mesa's llvmpipe, 64-128 for register-heavy kernels
on mobile GPUs), never from constants; each choice is recorded in :attr:`Runtime.work_sizes`.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from cpi_cl.errors import DeviceError
from cpi_cl.opencl.kernel_files import kernel_dir, kernel_source

__all__ = ["Runtime", "create_runtime", "default_runtime", "enumerate_devices", "get_platforms",
           "kernel_dir", "kernel_source", "list_devices", "prepare_icd_loader"]

_LOCK = threading.Lock()
_PROGRAMS: dict[tuple, object] = {}

#: environment switch: treat the device as a GPU (non-CPU) whatever its type
FORCE_GPU_PATH_ENV = "CPI_CL_FORCE_GPU_PATH"

#: ranking classes, best first
CLASSES = ("gpu", "cpu", "accelerator", "simulator")

RANKING_RULE = (
    "usable devices only; GPUs by compute units then memory, then CPU runtimes (fastest by the "
    "probe first), then other accelerators; simulators only when named or alone"
)

#: where the system registers OpenCL implementations (ocl-icd's default vendors folder)
SYSTEM_VENDORS = Path("/etc/OpenCL/vendors")
#: what to install when no device works, by machine
INSTALL_HINT = (
    "install a CPU runtime that knows this CPU: `apt-get install pocl-opencl-icd` (Debian's "
    "PoCL) or `pip install 'cpi-cl[intel]'` (Intel's CPU runtime, x86-64 Linux), or name a "
    "working device with PYOPENCL_CTX (`cpi-cl devices` lists them)"
)


_ICD_PREPARED = False


def _intel_cpu_runtime() -> Path | None:
    """``libintelocl.so`` of the ``intel-opencl-rt`` wheel in this Python's prefix, when its
    companion ``intel-cmplr-lib-rt`` (libimf, libsvml) is there too (without it the platform
    does not appear)."""
    for prefix in dict.fromkeys((sys.prefix, sys.base_prefix)):
        lib = Path(prefix) / "lib"
        if (lib / "libintelocl.so").is_file() and any(lib.glob("libimf.so*")):
            return lib / "libintelocl.so"
    return None


def _private_folder(name: str) -> Path:
    """A folder only this user can write, for ICD files (they name libraries to load)."""
    import stat
    import tempfile

    from cpi_cl.system.diskcache import cache_dir

    base = cache_dir()
    if base is not None:
        folder = base / name
        try:
            folder.mkdir(parents=True, exist_ok=True, mode=0o700)
            st = folder.stat()
            if st.st_uid == os.getuid() and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
                return folder
        except OSError:
            pass
    return Path(tempfile.mkdtemp(prefix=f"cpi-cl-{name}-"))


def prepare_icd_loader() -> str | None:
    """Point the ICD loader at the system's implementations plus the prefix's Intel CPU runtime
    (see the module docstring); once per process, before the first platform query. Returns the
    folder set as ``OCL_ICD_VENDORS``, or None when left alone (set by the user, or nothing to
    add)."""
    global _ICD_PREPARED
    if _ICD_PREPARED:
        return None
    _ICD_PREPARED = True
    if os.environ.get("OCL_ICD_VENDORS") or os.environ.get("OCL_ICD_FILENAMES"):
        return None
    intel = _intel_cpu_runtime()
    if intel is None:
        return None
    files: dict[str, str] = {}
    try:
        for icd in sorted(SYSTEM_VENDORS.glob("*.icd")):
            files[icd.name] = icd.read_text()
    except OSError:
        pass
    files.setdefault("cpi-cl-intel-cpu.icd", f"{intel}\n")
    digest = hashlib.sha256(json.dumps(sorted(files.items())).encode()).hexdigest()[:16]
    folder = _private_folder("opencl-vendors") / digest
    try:
        folder.mkdir(mode=0o700, exist_ok=True)
        for name, text in files.items():
            target = folder / name
            if not target.is_file() or target.read_text() != text:
                tmp = folder / f".{name}.{os.getpid()}"
                tmp.write_text(text)
                os.replace(tmp, target)
    except OSError:
        return None
    os.environ["OCL_ICD_VENDORS"] = str(folder)
    return str(folder)


def get_platforms() -> list:
    """``pyopencl.get_platforms()`` after :func:`prepare_icd_loader`; ``[]`` when there is no
    ICD at all."""
    import pyopencl as cl

    prepare_icd_loader()
    try:
        return cl.get_platforms()
    except cl.Error:
        return []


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

    def program(self, source_name: str, options: tuple[str, ...] = (), *,
                text: str | None = None):
        """Build (once per context, source text and options) and return the program of the
        kernel file ``source_name``, or of the OpenCL C ``text`` (``source_name`` then only
        names it in messages)."""
        import pyopencl as cl

        source = kernel_source(source_name) if text is None else text
        key = (self.context.int_ptr, hashlib.sha256(source.encode()).hexdigest(),
               tuple(options))
        with _LOCK:
            prg = _PROGRAMS.get(key)
            if prg is None:
                try:
                    with warnings.catch_warnings():
                        # Intel's compiler logs remarks on every successful build; a failed
                        # build's log is in the error below
                        warnings.simplefilter("ignore", cl.CompilerWarning)
                        prg = cl.Program(self.context, source).build(options=list(options))
                except cl.Error as exc:
                    raise DeviceError(f"building {source_name} failed: {exc}") from exc
                _PROGRAMS[key] = prg
        return prg

    def kernel(self, source_name: str, name: str, options: tuple[str, ...] = (), *,
               text: str | None = None):
        """The kernel ``name`` of a cached program (one ``cl.Kernel`` object per program);
        ``text`` as for :meth:`program`."""
        import pyopencl as cl

        options = tuple(options)
        key = (source_name, name, options)
        if text is not None:
            key += (hashlib.sha256(text.encode()).hexdigest(),)
        k = self.kernels.get(key)
        if k is None:
            prg = (self.program(source_name, options) if text is None
                   else self.program(source_name, options, text=text))
            k = cl.Kernel(prg, name)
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


def _rank_key(entry: dict, index: int) -> tuple:
    """Sort key of the ranking (module docstring): unusable devices after every usable one;
    CPU runtimes by the probe's rate (the bundled PoCL first when the probe was skipped)."""
    cls = entry["class"]
    cu, mem = entry["compute_units"], entry["global_mem_bytes"]
    gflops = entry.get("probe_gflops")
    if cls == "cpu":
        speed = (0, -gflops) if gflops is not None else (1, 0 if entry["bundled"] else 1)
        return (0 if entry["usable"] else 1, CLASSES.index(cls), *speed, -cu, -mem, index)
    return (0 if entry["usable"] else 1, CLASSES.index(cls), 0, 0, -cu, -mem, index)


def enumerate_devices(platforms=None, *, probe: bool = True) -> list[dict]:
    """Every device as a dict (``spec``, ``name``, ``platform``, ``version``, ``class``,
    ``compute_units``, ``global_mem_bytes``, ``max_work_group_size``, ``bundled``,
    ``usable`` and ``probe`` (the probe's verdict: why usable or not), ``probe_gflops`` (its
    measured rate, None if not measured), ``rank`` (1 = best by the ranking; unusable devices
    rank after every usable one), ``device`` = the pyopencl object), in enumeration order.
    Platforms that report no device are skipped. ``probe=False``: no probe (every device
    listed as usable, unmeasured)."""
    import pyopencl as cl

    if platforms is None:
        platforms = get_platforms()  # no ICD at all: no devices (create_runtime says how)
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
                "driver_version": d.driver_version.strip(),
                "type": " | ".join(n for n in ("CPU", "GPU", "ACCELERATOR", "CUSTOM")
                                   if int(d.type) & getattr(cl.device_type, n)),
                "class": device_class(d),
                "compute_units": int(d.max_compute_units),
                "global_mem_bytes": int(d.global_mem_size),
                "max_work_group_size": int(d.max_work_group_size),
                "bundled": is_bundled_pocl(d),
                "device": d,
            })
    if probe:
        from cpi_cl.opencl.probe import verdicts

        found = verdicts(out)
    for e in out:
        v = found[e["spec"]] if probe else None
        e["usable"] = True if v is None else v.usable
        e["probe"] = "not probed" if v is None else v.reason
        e["probe_gflops"] = None if v is None else v.gflops
    order = sorted(range(len(out)), key=lambda k: _rank_key(out[k], k))
    for rank, k in enumerate(order, start=1):
        out[k]["rank"] = rank
    return out


def _label(entry: dict) -> str:
    return f"{entry['spec']} {entry['name']} [{entry['platform']}, {entry['version']}]"


def _skipped_note(entries: list[dict]) -> str:
    bad = [e for e in entries if not e["usable"]]
    return "".join(f"; skipped {_label(e)}: {e['probe']}" for e in bad)


def no_usable_device_error(entries: list[dict]) -> DeviceError:
    """The DeviceError when no listed device can run kernels: every device and why."""
    if not entries:
        return DeviceError(f"no OpenCL device found; {INSTALL_HINT}")
    listed = "; ".join(f"{_label(e)}: {e['probe']}" for e in entries)
    return DeviceError(f"no OpenCL device can build and run kernels ({listed}); {INSTALL_HINT}")


def _default_device(platforms):
    """``(device, why)`` by the ranking of the module docstring (usable devices only)."""
    entries = enumerate_devices(platforms)
    usable = [e for e in entries if e["usable"]]
    if not usable:
        raise no_usable_device_error(entries)
    best = min(usable, key=lambda e: e["rank"])
    n = len(entries)
    if best["class"] == "simulator":
        why = (f"only a simulator is usable ({best['name']}); ranked 1st of {n} "
               f"({RANKING_RULE})")
    else:
        rate = ("" if best["probe_gflops"] is None
                else f", probe {best['probe_gflops']:.1f} GFLOP/s")
        detail = {
            "gpu": f"GPU with {best['compute_units']} compute units and "
                   f"{best['global_mem_bytes'] / 2**30:.1f} GiB",
            "cpu": ("the bundled PoCL (pocl-binary-distribution), CPU runtime"
                    if best["bundled"] else f"CPU runtime {best['platform']}")
                   + f" with {best['compute_units']} compute units{rate}",
            "accelerator": f"accelerator with {best['compute_units']} compute units",
        }[best["class"]]
        skipped = sum(e["class"] == "simulator" and e["usable"] for e in entries)
        why = (f"{detail}; ranked 1st of {n} device(s) ({RANKING_RULE})"
               + (f"; {skipped} simulator(s) not used" if skipped else ""))
    return best["device"], f"ranking: {why}{_skipped_note(entries)}"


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


def _check_requested(platforms, dev, spec: str) -> None:
    """A device named explicitly must pass the probe; else a DeviceError naming the devices
    that do work."""
    entries = enumerate_devices(platforms)
    mine = next((e for e in entries if e["device"] == dev), None)
    if mine is None or mine["usable"]:
        return
    good = [e for e in entries if e["usable"]]
    if good:
        best = min(good, key=lambda e: e["rank"])
        works = "; ".join(_label(e) for e in sorted(good, key=lambda e: e["rank"]))
        way = (f"devices that work: {works} (for example PYOPENCL_CTX={best['spec']!r}, or "
               "unset PYOPENCL_CTX to take the best)")
    else:
        way = INSTALL_HINT
    raise DeviceError(f"the OpenCL device {spec!r} ({_label(mine)}) cannot be used: "
                      f"{mine['probe']}; {way}")


def create_runtime(device: str | None = None, *, profile: bool = True) -> Runtime:
    """A new runtime; ``device`` uses ``PYOPENCL_CTX`` syntax and overrides the environment.
    ``profile``: its queue records event times — on by default because the correlation's
    diagnostics report the product kernels' device seconds from them; the refocus engine opens
    its own queue and profiles only when asked (``OpenCLEngine(profile=True)``).
    DeviceError when the named device, or every device, fails the probe."""
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - dependency of the package
        raise DeviceError(f"pyopencl is not importable: {exc}") from exc
    platforms = get_platforms()
    if not platforms:
        raise DeviceError(f"no OpenCL platform found; {INSTALL_HINT}")
    env = os.environ.get("PYOPENCL_CTX")
    spec = device if device is not None else env
    try:
        if spec:
            dev = _device_from_spec(platforms, spec)
            _check_requested(platforms, dev, spec)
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
    """``platform:device  name`` lines for every usable OpenCL device, best ranked first (the
    devices a command may be given; ``cpi-cl devices`` lists the others too, and why not)."""
    usable = sorted((e for e in enumerate_devices() if e["usable"]), key=lambda e: e["rank"])
    return [f"{e['spec']}  {e['name']}  [{e['platform']}, {e['device'].version.strip()}]"
            for e in usable]
