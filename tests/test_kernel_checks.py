"""Kernels under oclgrind (out-of-bounds accesses, races, uninitialised reads, API misuse) and
under each PoCL work-group method. Each runs the small workload in a fresh process."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import pytest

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
    case: int, env: dict[str, str], wrapper: list[str], *extra: str
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*wrapper, sys.executable, "-m", "tests.workloads.refocus_small", "7", str(case), *extra],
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


@pytest.mark.parametrize("method", ["loopvec", "workitemloops"])
def test_pocl_work_group_methods(method):
    proc = _workload(
        -1 % len(CASES), {"POCL_WORK_GROUP_METHOD": method, "POCL_KERNEL_CACHE": "0"}, []
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Unknown work group generation method" not in proc.stderr
