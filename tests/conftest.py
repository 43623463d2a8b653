"""Shared fixtures: a fresh random generator per test (seed printed) and the OpenCL runtime."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

# The engine's on-disk operator cache (cpi_cl/system/diskcache.py): one fresh folder per test
# session,
# inherited by every subprocess the tests start, so a run neither reads entries left by an
# earlier run nor writes into the user's ~/.cache.
os.environ["CPI_CL_CACHE_DIR"] = tempfile.mkdtemp(prefix="cpi-cl-test-cache-")
atexit.register(shutil.rmtree, os.environ["CPI_CL_CACHE_DIR"], ignore_errors=True)


@pytest.fixture
def rng(request) -> np.random.Generator:
    """Fresh random inputs every run; the seed is printed so that a failure can be replayed
    with CPI_TEST_SEED=<seed>."""
    import os

    seed = int(os.environ.get("CPI_TEST_SEED", np.random.SeedSequence().entropy % 2**63))
    print(f"[{request.node.name}] random seed {seed}")
    return np.random.default_rng(seed)


def pytest_report_header(config) -> list[str]:
    """The OpenCL device the suite runs on and why (PYOPENCL_CTX or the ranking); the matrix
    (tests/test_opencl_matrix.py) runs its own subset on every installed implementation.
    Asked in a subprocess: no OpenCL context in pytest's process before a test wants one."""
    import subprocess
    import sys

    code = ("from cpi_cl.opencl.runtime import create_runtime\n"
            "rt = create_runtime()\n"
            "print(f'opencl: {rt.describe()}'); print(f'opencl choice: {rt.choice}')\n"
            "print(f'opencl kernel variants: {rt.host_path()}')\n")
    try:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=120)
    except subprocess.TimeoutExpired:
        return ["opencl: no answer within 120 s"]
    if proc.returncode != 0:
        return [f"opencl: no device ({proc.stderr.strip().splitlines()[-1:]})"]
    return proc.stdout.splitlines()


@pytest.fixture(scope="session")
def runtime():
    """The OpenCL runtime (PoCL here and in CI). Missing OpenCL is a failure, not a skip."""
    from cpi_cl.opencl.runtime import default_runtime

    return default_runtime()


@pytest.fixture
def cluster(tmp_path):
    """A real ``dask scheduler`` and two ``dask worker --nthreads 1`` processes on 127.0.0.1,
    each with its own PoCL context; stopped (killed if need be) after the test."""
    from tests.distributed_fixtures import running_cluster

    with running_cluster(tmp_path / "cluster") as c:
        yield c
