"""The OpenCL implementation matrix: the kernels against the float64 references on every OpenCL
implementation installable from the registries (``make test`` installs them: PyPI PoCL always,
Intel's CPU runtime from the ``intel`` extra, Debian's PoCL and Mesa rusticl on llvmpipe from
``.ci/opencl-implementations.sh``), each once with the CPU kernel variants and once with the GPU
variants forced (``CPI_CL_FORCE_GPU_PATH=1``), plus PyPI PoCL with an emulated work-group limit
of 32 (``POCL_MAX_WORK_GROUP_SIZE``, read when the context is created: hence a fresh process per
cell). An implementation that is not installed is skipped with the reason.

Each cell writes the implementation's ICD file (absolute library path) into a private
``OCL_ICD_VENDORS`` folder, so the system-wide ICD list is never involved; pyopencl's loader
always adds the bundled PoCL, so the cell first asks ``cpi-cl devices --json`` (which must rank
the usable devices first, and explain it) for the spec of the implementation under test. An
implementation whose probe says it cannot build here (the PyPI PoCL on CPUs newer than its
LLVM, such as AMD Zen 5) is skipped with the probe's reason; any other implementation must pass
the probe.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib")


def _system_library(stem: str, soname: str) -> str | None:
    for d in LIB_DIRS:
        p = Path(d) / soname
        if p.is_file():
            return str(p)
    found = ctypes.util.find_library(stem)
    return found if found and os.path.isabs(found) else None


def _intel_library() -> str | None:
    """``libintelocl.so`` of the ``intel-opencl-rt`` wheel (installed under the prefix's lib/)."""
    for d in {sys.prefix, sys.base_prefix}:
        p = Path(d) / "lib" / "libintelocl.so"
        if p.is_file():
            return str(p)
    return None


#: name -> (library finder, extra environment, install hint)
IMPLEMENTATIONS = {
    "pypi-pocl": (lambda: "bundled", {}, "pip install pocl-binary-distribution"),
    "intel-cpu": (_intel_library, {}, "pip install -e '.[intel]' (make test does)"),
    "debian-pocl": (lambda: _system_library("pocl", "libpocl.so.2"), {},
                    "apt-get install libpocl2 (.ci/opencl-implementations.sh)"),
    "rusticl-llvmpipe": (lambda: _system_library("RusticlOpenCL", "libRusticlOpenCL.so.1"),
                         {"RUSTICL_ENABLE": "llvmpipe"},
                         "apt-get install mesa-opencl-icd (.ci/opencl-implementations.sh)"),
}

CELLS = [(impl, path, None) for impl in IMPLEMENTATIONS for path in ("cpu", "gpu")]
CELLS += [("pypi-pocl", path, 32) for path in ("cpu", "gpu")] + [("pypi-pocl", "gpu", 128)]


def _env(tmp_path: Path, impl: str, limit: int | None) -> dict[str, str]:
    find, extra, hint = IMPLEMENTATIONS[impl]
    lib = find()
    if lib is None:
        pytest.skip(f"{impl} is not installed ({hint})")
    vendors = tmp_path / "vendors"
    vendors.mkdir()
    if lib != "bundled":
        (vendors / f"{impl}.icd").write_text(lib + "\n")
    env = {k: v for k, v in os.environ.items() if k not in (
        "PYOPENCL_CTX", "OCL_ICD_FILENAMES", "CPI_CL_FORCE_GPU_PATH", "POCL_MAX_WORK_GROUP_SIZE",
        "POCL_WORK_GROUP_METHOD", "RUSTICL_ENABLE")}
    env.update(extra, OCL_ICD_VENDORS=str(vendors))
    if limit is not None:
        env["POCL_MAX_WORK_GROUP_SIZE"] = str(limit)
    return env


def _run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=900)


def devices_json(env: dict[str, str], *, usable: bool = True) -> dict:
    """``cpi-cl devices --json``; ``usable``: a usable device must be selected (exit 0), else
    exit 3 is allowed too (no usable device, ``selected`` null)."""
    proc = _run(["-m", "cpi_cl.cli.main", "devices", "--json"], env)
    assert proc.returncode in ((0,) if usable else (0, 3)), proc.stdout + proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.parametrize("impl,path,limit", CELLS,
                         ids=[f"{i}-{p}" + (f"-limit{n}" if n else "") for i, p, n in CELLS])
def test_opencl_matrix(tmp_path, rng, impl, path, limit):
    env = _env(tmp_path, impl, limit)
    report = devices_json(env, usable=False)
    devices = report["devices"]
    bundled = next(d for d in devices if d["bundled"])
    if impl == "pypi-pocl":
        target = bundled
        if not target["usable"]:
            assert report["selected"] is None and "cannot build" in target["probe"], report
            pytest.skip(f"the PyPI PoCL cannot build on this CPU: {target['probe']}")
    else:
        others = [d for d in devices if not d["bundled"]]
        if not others:
            pytest.skip(f"{impl}: the library loads but reports no OpenCL device here")
        assert len(others) == 1, others
        target = others[0]
        assert target["usable"], f"{impl} fails the device probe: {target['probe']}"
    # the ranking: the best usable device, said so; an unusable one is never selected
    selected = report["selected"]
    assert selected is not None and selected["usable"] and selected["rank"] == 1, report
    assert "ranking" in selected["choice"]
    assert all(d["rank"] > selected["rank"] for d in devices if not d["usable"]), devices
    table = report["work_sizes"]
    assert {"prepare_frames", "gather_rows", "contract_pairs"} <= set(table), table
    if limit is not None:  # what the device allows, in the table
        assert all(v["work_group_size"] <= limit for v in table.values()), table
        assert all(int(np.prod(v["local"])) <= limit for v in table.values()), table
    env["PYOPENCL_CTX"] = target["spec"]
    if path == "gpu":
        env["CPI_CL_FORCE_GPU_PATH"] = "1"
    proc = _run(["-m", "tests.workloads.opencl_matrix", str(int(rng.integers(2**31)))], env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("MATRIX ")]
    assert lines, proc.stdout + proc.stderr[-4000:]
    got = json.loads(lines[-1][len("MATRIX "):])
    print(f"{impl} {path} limit={limit}: {got}")
    assert proc.returncode == 0 and not got["failed"], got
    assert got["device"].startswith(target["name"]), (got["device"], target)
    assert got["is_cpu"] == (path == "cpu")
    ws = got["work_sizes"]
    product = "accumulate_products" if path == "gpu" else "accumulate_products_vec"
    stage1 = "contract_pairs_lanes" if path == "gpu" else "contract_pairs"
    assert {product, stage1, "gather_rows", "prepare_frames"} <= set(ws), ws
    if limit is not None:
        assert all(int(np.prod(local)) <= limit for local in ws.values()), ws
        if path == "gpu":  # 16 x 16 cannot run within these limits
            assert ws["accumulate_products"] == {32: [8, 4], 128: [16, 8]}[limit]


def test_devices_ranking_skips_simulators_and_explains(tmp_path):
    """With Oclgrind (which claims to be a CPU, a GPU and an accelerator) and, where installed,
    Debian's PoCL next to the bundled PoCL, the ranking picks the fastest usable CPU runtime
    (by the probe) and says why; naming the simulator in PYOPENCL_CTX picks it."""
    vendors = tmp_path / "vendors"
    vendors.mkdir()
    oclgrind = Path("/usr/lib/oclgrind/liboclgrind-rt-icd.so")
    if not oclgrind.is_file():
        pytest.skip("oclgrind not installed (make test installs it)")
    (vendors / "oclgrind.icd").write_text(f"{oclgrind}\n")
    pocl = _system_library("pocl", "libpocl.so.2")
    if pocl:
        (vendors / "debian-pocl.icd").write_text(pocl + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYOPENCL_CTX", "OCL_ICD_FILENAMES")}
    env["OCL_ICD_VENDORS"] = str(vendors)
    report = devices_json(env)
    classes = {d["name"]: d["class"] for d in report["devices"]}
    assert classes.get("Oclgrind Simulator") == "simulator", classes
    assert len(report["devices"]) == (3 if pocl else 2), report["devices"]
    sel = report["selected"]
    cpus = [d for d in report["devices"] if d["class"] == "cpu" and d["usable"]]
    if not cpus:
        pytest.skip("no CPU runtime can build here (the PyPI PoCL on a CPU newer than its "
                    "LLVM, and no Debian PoCL)")
    assert sel["class"] == "cpu" and sel["rank"] == 1 and sel["usable"], sel
    assert sel["probe_gflops"] == max(d["probe_gflops"] for d in cpus), report["devices"]
    assert "CPU runtime" in sel["choice"] and "1 simulator(s) not used" in sel["choice"]
    text = _run(["-m", "cpi_cl.cli.main", "devices"], env)
    assert text.returncode == 0, text.stderr
    assert "why: ranking:" in text.stdout and "class=simulator" in text.stdout

    # the service's local pool: one worker on the ranked CPU runtime, none on the simulator
    pool = _run(["-c", "from cpi_cl.server.executor import opencl_devices\n"
                       "print(opencl_devices())"], env)
    assert pool.returncode == 0, pool.stderr
    assert pool.stdout.strip() == repr([sel["spec"]]), (pool.stdout, sel)

    env["PYOPENCL_CTX"] = "oclgrind"
    report = devices_json(env)
    assert report["selected"]["name"] == "Oclgrind Simulator"
    assert "requested as 'oclgrind'" in report["selected"]["choice"]
