"""Where the OpenCL C sources are: in the installed package, or ``kernels/`` of a checkout."""

from __future__ import annotations

from pathlib import Path

from cpi_cl.errors import DeviceError


def kernel_dir() -> Path:
    """Folder of the ``.cl`` sources: ``cpi_cl/kernels`` in the installed package (the wheel
    puts them there), or ``kernels/`` at the top of a checkout."""
    package = Path(__file__).resolve().parent.parent
    for candidate in (package / "kernels", package.parent / "kernels"):
        if (candidate / "refocus.cl").is_file():
            return candidate
    raise DeviceError(f"OpenCL kernel sources not found next to {package}")


def kernel_source(name: str) -> str:
    return (kernel_dir() / name).read_text()
