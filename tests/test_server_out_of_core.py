"""The local service refocuses a chunked HDF5 Gamma larger than ``serve --memory-budget`` slab by
slab: the worker opens it lazily, the engine streams it, and the stack equals the
library's in-core refocus of the same file."""

from __future__ import annotations

import json

import h5py

from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.files.dataset import load_dataset
from cpi_cl.refocus import refocus_stack
from cpi_cl.scenes.demo import demo_dataset
from cpi_cl.volumes.stack import load_stack_npz
from tests.distributed_fixtures import assert_same_stack
from tests.server_fixtures import Server, expected_plan, refocus_shared


def _memory_plans(log: str) -> list[dict]:
    plans = []
    for line in log.splitlines():
        if "refocus memory plan" in line:
            plans.append(json.loads(line))
    return plans


def test_service_streams_a_chunked_gamma_over_its_memory_budget(tmp_path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    ds = demo_dataset(32)  # Gamma 4 MiB, chunked one ya row per chunk
    with h5py.File(shared / "scan.h5", "w") as f:
        f.create_dataset("gamma", data=ds.gamma, chunks=(1, *ds.gamma.shape[1:]))
        for k in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
            f.attrs[k] = getattr(ds, k)
    z = [189.0 + 1.75 * k for k in range(9)]
    with Server(tmp_path / "data", "--no-auth", "--shared-root", str(shared), "--memory-budget",
                "3M", workers=1) as srv:
        st, got = refocus_shared(srv.url, "scan.h5", z, tmp_path)
        assert st["status"] == "successful", (st, srv.tail())
        plans = _memory_plans(srv.tail(400))
    assert plans and not plans[-1]["in_core"] and plans[-1]["slabs"] > 1, plans
    assert plans[-1]["budget"] == 3 << 20 and plans[-1]["gamma_lazy"], plans
    want = refocus_stack(load_dataset(shared / "scan.h5"), expected_plan(z), OpenCLEngine())
    assert_same_stack(load_stack_npz(got), want)
