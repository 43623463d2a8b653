"""The engine as a prepared operator (issue 11) and its 64-bit index arithmetic (issue 14):
the factory and protocol, kernel arguments by name in signature order, an operator reused for
any Gamma of its geometry, profiling opt-in, and offsets past 2^31 without allocating them."""

from __future__ import annotations

import re

import numpy as np
import pytest

from cpi_cl import refocus
from cpi_cl.engines import Engine, PreparedRefocus, make_engine
from cpi_cl.engines.kernel_args import KERNEL_ARGS
from cpi_cl.engines.opencl import INT32_MAX, OpenCLEngine, slab_csr
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import ArbitraryPlanes, plan_from_model
from cpi_cl.model.planes import plan_layouts
from cpi_cl.opencl.runtime import kernel_source
from tests.helpers import rel_err
from tests.test_engines import random_dataset, random_plan


def test_one_factory(runtime):
    assert refocus.make_engine is make_engine
    eng = make_engine("opencl", runtime, h_budget_bytes=1)
    assert isinstance(eng, Engine) and eng.h_budget_bytes == 1 and eng.rt is runtime
    assert isinstance(make_engine("reference"), Engine)
    with pytest.raises(CPIError, match="unknown engine"):
        make_engine("cuda")
    with pytest.raises(CPIError, match="no options"):
        make_engine("reference", vectors=2)


def _signature(name: str) -> list[str]:
    src = kernel_source("refocus.cl")
    head = src[src.index(f"__kernel void {name}(") : ]
    params = head[head.index("(") + 1 : head.index(")")]
    return [re.findall(r"\w+", p)[-1] for p in params.split(",")]


@pytest.mark.parametrize("name", sorted(KERNEL_ARGS))
def test_kernel_argument_classes_follow_the_signatures(name):
    fields = list(KERNEL_ARGS[name].__dataclass_fields__)
    assert fields == _signature(name)


def test_an_operator_serves_any_gamma_of_its_geometry(rng, runtime):
    """Prepared once, applied to new Gamma (as in live imaging): equal to a fresh refocus of
    each; an equal geometry (new objects, same values) hands back the same operator."""
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=True, correction=True)
    eng = OpenCLEngine(runtime)
    op = eng.prepare(ds, plan)
    assert isinstance(op, PreparedRefocus)
    assert eng.prepare(ds, plan, plan_layouts(ds, plan)) is op
    for _ in range(3):
        g = rng.normal(size=ds.gamma.shape).astype(np.float32)
        other = Dataset.create(g, ds.pitch_a, ds.pitch_b, ds.offset_a, ds.offset_b)
        want = make_engine("reference").refocus(other, plan, op.layouts)
        for a, b in zip(op.apply(g), want, strict=True):
            assert rel_err(a, b) <= 1e-5
    assert sorted(k for k in op.buffers if not k.startswith("order")) == [
        "x_col", "x_row_ptr", "x_weight", "y_index", "y_row_ptr", "y_weight"]


def test_profiling_is_opt_in(rng, runtime):
    import pyopencl as cl

    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=2)
    quiet, timed = OpenCLEngine(runtime), OpenCLEngine(runtime, profile=True)
    prof = cl.command_queue_properties.PROFILING_ENABLE
    assert not quiet.queue.properties & prof and timed.queue.properties & prof
    for a, b in zip(quiet.refocus(ds, plan, plan_layouts(ds, plan)),
                    timed.refocus(ds, plan, plan_layouts(ds, plan)), strict=True):
        np.testing.assert_array_equal(a, b)
    assert quiet.profile.kernels == {} and sum(timed.profile.kernels.values()) > 0


@pytest.mark.parametrize("stage1", ["blocks", "lanes"])
def test_gamma_offsets_past_2_to_the_31(rng, runtime, stage1):
    """Every stage-1 offset moved by 3 * 2^31 + 64 floats (int64 on the host, ``long`` in the
    kernel, taken off the gamma pointer again by GAMMA_OFFSET): a truncation to 32 bits
    anywhere in the index path would read elsewhere. In-core, slabs and partials."""
    offset = 3 * 2**31 + 64
    for _ in range(2):
        ds = random_dataset(rng, True)
        plan = random_plan(rng, ds, n_planes=3)
        layouts = plan_layouts(ds, plan)
        want = OpenCLEngine(runtime, stage1=stage1).refocus(ds, plan, layouts)
        for rows in (None, 2):
            eng = OpenCLEngine(runtime, stage1=stage1, index_base_offset=offset, slab_rows=rows)
            op = eng.prepare(ds, plan, layouts)
            assert op.long_index and "-DINDEX_T=long" in op._opts()
            for a, b in zip(op.apply(ds.gamma), want, strict=True):
                assert rel_err(a, b) <= 1e-6
        part = op.finish(op.partial(ds.gamma, 0))
        for a, b in zip(part, want, strict=True):
            assert rel_err(a, b) <= 1e-6


class _Unreadable:
    """A lazy Gamma (contract C1) of a given shape that is never read."""

    is_lazy = True
    dtype = np.dtype(np.float32)

    def __init__(self, shape):
        self.shape = tuple(shape)
        self.ndim = len(shape)
        self.size = int(np.prod(shape, dtype=np.int64))
        self.nbytes = 4 * self.size
        self.chunks = (1, *shape[1:])

    def __getitem__(self, key):
        raise AssertionError("prepare must not read gamma")


def test_host_offsets_of_a_17_gb_gamma(runtime):
    """A (256, 256, 256, 256) Gamma (17 GB, 2^32 elements), prepared in-core under a large
    budget without being allocated or read: int64 offsets equal to Python's exact integers,
    the long-index kernels chosen; and the slab offsets of a streamed plan."""
    shape = (256, 256, 256, 256)
    ds = Dataset.create(_Unreadable(shape), 0.2, 0.2)
    plan = plan_from_model(ArbitraryPlanes(100, 210, 190), [195.0], four_d=True,
                           interpolation="nearest")
    eng = OpenCLEngine(runtime, memory_budget=80 << 30)
    op = eng.prepare(ds, plan)
    assert op.memory.in_core and op.long_index
    nya, nxa, nyb, nxb = shape
    stride = nxa * nyb * op.pitch
    assert stride * nya > INT32_MAX
    wy = op.wy[0]
    want = [int(a) * int(stride) + int(b) * int(op.pitch) for a, b in zip(wy.ia, wy.ib,
                                                                           strict=True)]
    got = op.csr_y.index[: wy.nnz]
    assert got.dtype == np.int64 and got.tolist() == want and max(want) > INT32_MAX
    assert op.buffers["y_index"].size == 8 * op.csr_y.index.size
    # slabs: offsets relative to each slab, the same entries in all
    ptr, idx, w = op.csr_y.row_ptr, op.csr_y.index, op.csr_y.weight
    total = 0
    for a0 in range(0, nya, 100):
        p, i, ww = slab_csr(ptr, idx, w, stride, a0, min(a0 + 100, nya))
        assert i.dtype == np.int64 and (i.size == 0 or (i.min() >= 0 and
                                                        i.max() < 100 * stride))
        total += i.size
        assert p[-1] == i.size
    assert total == idx.size
    streamed = OpenCLEngine(runtime, memory_budget=2 << 30).prepare(ds, plan)
    assert not streamed.memory.in_core and not streamed.long_index
    assert streamed.memory.slab_rows * stride <= INT32_MAX
