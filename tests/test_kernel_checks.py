"""Kernels under oclgrind (out-of-bounds accesses, races, uninitialised reads, API misuse) and
under each PoCL work-group method. Each runs a small workload (refocus.cl: refocus_small,
correlate.cl: correlate_small) in a fresh process."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import pytest

from tests.workloads.correlate_small import CASES as CORRELATION_CASES
from tests.workloads.refocus_small import CASES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OCLGRIND = shutil.which("oclgrind")
# pyopencl queries device parameters newer than Oclgrind's OpenCL 1.2; those answer
# CL_INVALID_VALUE from clGetDeviceInfo and are not kernel errors.
BENIGN = re.compile(
    r"Oclgrind - OpenCL runtime error detected\s+Function: clGetDeviceInfo\s+"
    r"Error:\s+CL_INVALID_VALUE\s+For argument 'param_name'"
)
KERNEL_ERRORS = re.compile(
    r"Invalid (read|write)|out of bounds|data race|uninitiali[sz]ed|"
    r"Kernel: |runtime error",
    re.IGNORECASE,
)


def _workload(
    case: int, env: dict[str, str], wrapper: list[str], *extra: str,
    module: str = "tests.workloads.refocus_small",
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*wrapper, sys.executable, "-m", module, "7", str(case), *extra],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, **env},
        timeout=600,
    )


@pytest.mark.skipif(OCLGRIND is None, reason="oclgrind not installed (make test installs it)")
@pytest.mark.parametrize("stage1", ["blocks", "lanes"])
@pytest.mark.parametrize("case", range(len(CASES)), ids=[f"{s}-r{r}" for s, r in CASES])
def test_kernels_clean_under_oclgrind(case, stage1):
    # One OpenCL refocus per process: a second refocus in the same oclgrind context reports
    # uninitialised reads that PoCL results contradict (see BENCHMARKS.md / issue notes).
    proc = _workload(case, {}, [OCLGRIND, "--data-races", "--uninitialized", "--check-api"],
                     stage1)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "device=Oclgrind" in proc.stdout  # the kernels really ran on oclgrind's device
    report = BENIGN.sub("", proc.stderr)
    assert not KERNEL_ERRORS.search(report), report[:4000]
    assert "rel_err" in proc.stdout


@pytest.mark.skipif(OCLGRIND is None, reason="oclgrind not installed (make test installs it)")
@pytest.mark.parametrize("path", ["cpu", "gpu"])
@pytest.mark.parametrize("case", range(len(CORRELATION_CASES)),
                         ids=[c.__name__ for c in CORRELATION_CASES])
def test_correlation_kernels_clean_under_oclgrind(case, path):
    """correlate.cl: prepare_frames, the zeroing of M and the vector (cpu) or tiled local-memory
    product (gpu, forced), with data-race checks on the tiled kernel's barriers. M is zeroed by
    a kernel, not clEnqueueFillBuffer, whose writes Oclgrind does not track (it then reported
    every read of M as uninitialised)."""
    env = {"CPI_CL_FORCE_GPU_PATH": "1" if path == "gpu" else "0"}
    proc = _workload(case, env, [OCLGRIND, "--data-races", "--uninitialized", "--check-api"],
                     module="tests.workloads.correlate_small")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "device=Oclgrind" in proc.stdout
    report = BENIGN.sub("", proc.stderr)
    assert not KERNEL_ERRORS.search(report), report[:4000]
    assert "rel_err" in proc.stdout


@pytest.mark.parametrize("method", ["loopvec", "workitemloops"])
def test_pocl_work_group_methods(method):
    proc = _workload(
        -1 % len(CASES), {"POCL_WORK_GROUP_METHOD": method, "POCL_KERNEL_CACHE": "0"}, []
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Unknown work group generation method" not in proc.stderr
