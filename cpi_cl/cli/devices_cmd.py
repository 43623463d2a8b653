"""``cpi-cl devices``: list OpenCL devices and the one ``PYOPENCL_CTX`` selects."""

from __future__ import annotations

import argparse

from cpi_cl.opencl_runtime import create_runtime, list_devices


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("devices", help="list OpenCL platforms and devices")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for line in list_devices():
        print(line)
    print(f"selected: {create_runtime().describe()}")
    return 0
