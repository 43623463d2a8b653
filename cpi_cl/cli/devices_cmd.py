"""``cpi-cl devices``: list OpenCL devices, the one chosen (``PYOPENCL_CTX`` or the ranking of
:mod:`cpi_cl.opencl.runtime`) and why, and the local work sizes each kernel gets on it.

``--json`` prints one object: ``devices`` (every device, in enumeration order, with its
``spec``, ``class``, ``rank``, ``usable`` and ``probe``: the probe's verdict and why, see
:mod:`cpi_cl.opencl.probe`), ``selected`` (the chosen one plus ``choice`` = why and
``host_path`` = which kernel variants run; null when no device is usable, and ``error`` says
why) and ``work_sizes`` (kernel name -> ``local`` size and the limits it was chosen from: the
kernel's ``work_group_size``, ``preferred_multiple``, ``local_mem_bytes``...).
``work_sizes_error`` says why the table is missing when a kernel failed to build.

Exit code 0 when the selected device builds every kernel, 3 (a device failure, as every
command) when no device is usable or the selected one fails a build.
"""

from __future__ import annotations

import argparse
import json

from cpi_cl.errors import DeviceError
from cpi_cl.opencl.runtime import create_runtime, enumerate_devices


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("devices", help="list OpenCL devices, the one chosen and why")
    p.add_argument("--json", action="store_true",
                   help="one JSON object: devices, selected (with why) and the work-size table")
    p.set_defaults(func=run)


def _public(entry: dict) -> dict:
    return {k: v for k, v in entry.items() if k != "device"}


def report() -> dict:
    """What ``cpi-cl devices --json`` prints (see the module docstring)."""
    from cpi_cl.correlation.opencl_path import work_sizes as correlation_sizes
    from cpi_cl.engines import make_engine

    devices = enumerate_devices()
    out: dict = {"devices": [_public(e) for e in devices]}
    try:
        rt = create_runtime()
    except DeviceError as exc:
        out.update(selected=None, error=str(exc), work_sizes={})
        return out
    selected = next((e for e in devices if e["device"] == rt.device), None)
    out["selected"] = {**(_public(selected) if selected else {"name": rt.device.name.strip()}),
                       "description": rt.describe(), "choice": rt.choice,
                       "host_path": rt.host_path()}
    try:
        sizes = {**make_engine("opencl", rt).work_sizes(), **correlation_sizes(rt)}
        out["work_sizes"] = dict(sorted(sizes.items()))
    except DeviceError as exc:
        out["work_sizes"] = {}
        out["work_sizes_error"] = str(exc)
    return out


def run(args: argparse.Namespace) -> int:
    rep = report()
    failed = rep["selected"] is None or "work_sizes_error" in rep
    if args.json:
        print(json.dumps(rep, indent=2))
        return 3 if failed else 0
    for e in rep["devices"]:
        verdict = "usable" if e["usable"] else "NOT USABLE"
        print(f"{e['spec']}  {e['name']}  [{e['platform']}, {e['version']}]  "
              f"class={e['class']} rank={e['rank']}  {verdict}: {e['probe']}")
    if rep["selected"] is None:
        print(f"selected: none ({rep['error']})")
        print("refocus, the service and live previews run on the host engine "
              "(--engine auto); correlate on the host BLAS path (--path auto)")
        return 3
    sel = rep["selected"]
    print(f"selected: {sel['description']}")
    print(f"why: {sel['choice']}")
    print(f"kernel variants: {sel['host_path']}")
    for name, ws in rep["work_sizes"].items():
        print(f"  {name}: local {ws['local']} (kernel limit {ws['work_group_size']}, "
              f"preferred multiple {ws['preferred_multiple']})")
    if "work_sizes_error" in rep:
        print(f"work sizes: {rep['work_sizes_error']}")
    return 3 if failed else 0
