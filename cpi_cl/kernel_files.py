"""Where the OpenCL C sources are: in the installed package, or ``kernels/`` of a checkout."""

from __future__ import annotations

from pathlib import Path

from cpi_cl.errors import DeviceError


def kernel_dir() -> Path:
    """Folder of the ``.cl`` sources: in the installed package, or ``kernels/`` of a checkout."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "kernels", here.parent / "kernels"):
        if (candidate / "refocus.cl").is_file():
            return candidate
    raise DeviceError(f"OpenCL kernel sources not found next to {here}")


def kernel_source(name: str) -> str:
    return (kernel_dir() / name).read_text()
