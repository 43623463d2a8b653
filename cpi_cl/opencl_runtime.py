"""OpenCL context, queue and program handling: one place that knows about platforms.

The device is chosen by ``PYOPENCL_CTX`` when set (pyopencl's syntax, e.g. ``0`` or ``0:1``),
otherwise the first GPU found, otherwise the first device. Programs are compiled once per
(context, kernel file, options) and cached for the life of the process; kernels are retrieved
once per program (``cl.Kernel``), never through ``prg.name`` per call.
"""

from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

from cpi_cl.errors import DeviceError

_LOCK = threading.Lock()
_PROGRAMS: dict[tuple, object] = {}


def kernel_dir() -> Path:
    """Folder of the ``.cl`` sources: in the installed package, or ``kernels/`` of a checkout."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "kernels", here.parent / "kernels"):
        if (candidate / "refocus.cl").is_file():
            return candidate
    raise DeviceError(f"OpenCL kernel sources not found next to {here}")


def kernel_source(name: str) -> str:
    return (kernel_dir() / name).read_text()


@dataclass
class Runtime:
    """A context with one in-order queue (profiling enabled) on one device."""

    context: object
    queue: object
    device: object
    kernels: dict = field(default_factory=dict)

    @property
    def is_cpu(self) -> bool:
        import pyopencl as cl

        return bool(self.device.type & cl.device_type.CPU)

    def describe(self) -> str:
        d = self.device
        return f"{d.name.strip()} ({d.platform.name.strip()}, {d.version.strip()})"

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


_DEFAULT: Runtime | None = None


def create_runtime(device: str | None = None) -> Runtime:
    """A new runtime; ``device`` uses ``PYOPENCL_CTX`` syntax and overrides the environment."""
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
    spec = device if device is not None else os.environ.get("PYOPENCL_CTX")
    try:
        if spec:
            dev = _device_from_spec(platforms, spec)
        else:
            dev = _default_device(platforms)
        ctx = cl.Context([dev])
        queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
    except cl.Error as exc:
        raise DeviceError(f"cannot open OpenCL device ({spec or 'default'}): {exc}") from exc
    return Runtime(ctx, queue, dev)


def default_runtime() -> Runtime:
    """The process-wide runtime (created on first use)."""
    global _DEFAULT
    with _LOCK:
        if _DEFAULT is None:
            _DEFAULT = create_runtime()
        return _DEFAULT


def _default_device(platforms):
    import pyopencl as cl

    devices = []
    for p in platforms:
        try:
            devices.extend(p.get_devices())
        except cl.Error:
            continue
    if not devices:
        raise DeviceError("OpenCL platforms found but no devices")
    gpus = [d for d in devices if d.type & cl.device_type.GPU]
    return (gpus or devices)[0]


def _device_from_spec(platforms, spec: str):
    parts = spec.split(":")
    try:
        p = platforms[int(parts[0])]
        devices = p.get_devices()
        return devices[int(parts[1]) if len(parts) > 1 and parts[1] else 0]
    except (ValueError, IndexError) as exc:
        names = [(i, pl.name) for i, pl in enumerate(platforms)]
        raise DeviceError(f"PYOPENCL_CTX={spec!r} names no device; platforms: {names}") from exc


def list_devices() -> list[str]:
    """``platform:device  name`` lines for every OpenCL device."""
    import pyopencl as cl

    out = []
    for i, p in enumerate(cl.get_platforms()):
        for j, d in enumerate(p.get_devices()):
            out.append(f"{i}:{j}  {d.name.strip()}  [{p.name.strip()}, {d.version.strip()}]")
    return out
