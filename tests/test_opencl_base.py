"""The OpenCL base of every kernel user (:class:`cpi_cl.opencl.processing.OpenCLProcessing`):
programs built once per source and options, work sizes within what the device and the
compiled kernel allow, declared buffers freed on close, profiling opt-in, and a small kernel
run through it against NumPy float64."""

from __future__ import annotations

import numpy as np
import pytest

from cpi_cl.errors import CPIError, DeviceError
from cpi_cl.opencl.processing import DeviceBuffers, OpenCLProcessing, round_up

#: y = a * x + y over n floats; LX/LY only name a build (they change nothing in the code)
SOURCE = """
__kernel void axpy(const int n, const float a, __global const float *x, __global float *y)
{
    const int i = get_global_id(0);
    if (i < n)
        y[i] = a * x[i] + y[i];
}
"""


@pytest.fixture
def rt(runtime):
    """The session's device and context with tables of its own (kernels, work sizes), so that
    the test kernels leave the session runtime's ``work_sizes`` as they were."""
    from cpi_cl.opencl.runtime import Runtime

    return Runtime(runtime.context, runtime.queue, runtime.device, choice=runtime.choice,
                   force_gpu_path=runtime.force_gpu_path)


def source(rng) -> str:
    """:data:`SOURCE` with a comment of its own: a text no earlier test has built."""
    return f"/* {int(rng.integers(2**62))} */\n{SOURCE}"


class Axpy(OpenCLProcessing):
    """Prepared once for ``n`` floats (kernel, work size, buffers ``x`` and ``y``), called with
    data: ``y + a x`` computed on the device in float32."""

    def __init__(self, runtime, n: int, text: str, *, profile: bool = False) -> None:
        super().__init__(runtime, profile=profile)
        self.n = int(n)
        self.axpy = self.kernel("axpy-test", "axpy", text=text)
        self.local = self.local_size("axpy-test", self.axpy, 64)
        self.allocate("x", 4 * self.n, access="read_only")
        self.allocate("y", 4 * self.n)

    def __call__(self, a: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        b = self.buffers
        self.write(b["x"], x.astype(np.float32))
        self.write(b["y"], y.astype(np.float32))
        self.run("axpy", self.axpy, (round_up(self.n, self.local),), (self.local,),
                 np.int32(self.n), np.float32(a), b["x"], b["y"])
        out = np.empty(self.n, np.float32)
        self.read(out, b["y"])
        return out


def test_a_small_kernel_matches_numpy_float64(rng, rt):
    n = int(rng.integers(1000, 5000))  # rarely a multiple of the local size: the bound check
    a = float(rng.normal())
    x, y = rng.normal(size=n), rng.normal(size=n)
    with Axpy(rt, n, source(rng)) as p:
        got = p(a, x, y)
    want = a * x.astype(np.float32).astype(np.float64) + y.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def test_the_same_source_and_options_build_once(rng, rt, runtime, monkeypatch):
    import pyopencl as cl

    builds = []
    real = cl.Program

    def counting(ctx, text):
        builds.append(text)
        return real(ctx, text)

    monkeypatch.setattr(cl, "Program", counting)
    text = source(rng)
    p, q = OpenCLProcessing(rt), OpenCLProcessing(runtime)
    first = p.program("axpy-test", ("-DLX=1",), text=text)
    assert p.program("axpy-test", ("-DLX=1",), text=text) is first
    # another runtime on the same context, options as a list: the same program
    assert q.program("axpy-test", ["-DLX=1"], text=text) is first
    assert len(builds) == 1
    # kernels by name: one object per program and runtime, whichever object asks
    r = OpenCLProcessing(rt)
    assert p.kernel("axpy-test", "axpy", ("-DLX=1",), text=text) is r.kernel(
        "axpy-test", "axpy", ("-DLX=1",), text=text)
    assert q.kernel("axpy-test", "axpy", ("-DLX=1",), text=text).function_name == "axpy"
    assert len(builds) == 1
    other = p.program("axpy-test", ("-DLX=2",), text=text)  # other options: another build
    assert other is not first and len(builds) == 2
    p.program("axpy-test", (), text=text + "\n")  # other text: another build
    assert len(builds) == 3
    for obj in (p, q, r):
        obj.close()


def test_work_sizes_stay_within_the_device_and_the_kernel(rng, rt):
    p = OpenCLProcessing(rt)
    text = source(rng)
    knl = p.kernel("axpy-test", "axpy", text=text)
    lim = p.kernel_limits(knl)
    dev = rt.device
    assert 1 <= lim["work_group_size"] <= int(dev.max_work_group_size)
    assert lim["max_work_item_sizes"] == [int(v) for v in dev.max_work_item_sizes]
    for want in (1, 3, 48, 64, 1 << 20):
        size = p.local_size(f"axpy-{want}", knl, want)
        assert size & (size - 1) == 0  # a power of two
        assert size <= min(want, lim["work_group_size"], lim["max_work_item_sizes"][0])
        assert rt.work_sizes[f"axpy-{want}"]["local"] == [size, 1]
    shapes = ((1 << 14, 1 << 14), (16, 16), (8, 4), (1, 1))
    knl2, (lx, ly), opts = p.work_group_2d("axpy-test", "axpy", shapes,
                                           lambda lx, ly: (f"-DLX={lx}", f"-DLY={ly}"),
                                           "the test kernel", text=text)
    lim2 = p.kernel_limits(knl2)
    assert (lx, ly) != shapes[0] and opts == (f"-DLX={lx}", f"-DLY={ly}")
    assert lx * ly <= min(lim2["work_group_size"], int(dev.max_work_group_size))
    assert lx <= lim2["max_work_item_sizes"][0] and ly <= lim2["max_work_item_sizes"][1]
    assert rt.work_sizes["axpy"]["local"] == [lx, ly]
    with pytest.raises(DeviceError, match="no work-group shape of the test kernel"):
        p.work_group_2d("axpy-test", "axpy", shapes[:1], lambda lx, ly: (), "the test kernel",
                        text=text)
    p.close()


def test_buffers_are_released_on_close_and_a_second_close_is_harmless(rng, rt):
    import pyopencl as cl

    p = Axpy(rt, 100, source(rng))
    held = dict(p.buffers)
    assert sorted(held) == ["x", "y"] and p.buffers.nbytes == 800
    again = p.scratch("y", 400)  # large enough: the same buffer
    assert again is held["y"]
    grown = p.scratch("y", 4000)  # too small: a new one, the old freed
    assert grown is not held["y"] and p.buffers["y"] is grown
    with pytest.raises(cl.LogicError):
        held["y"].release()  # already released by the scratch
    p.free("x")
    assert list(p.buffers) == ["y"]
    with pytest.raises(cl.LogicError):
        held["x"].release()
    p.upload("z", np.arange(10, dtype=np.float32))
    kept = dict(p.buffers)
    p.close()
    assert p.closed and len(p.buffers) == 0 and p.buffers.nbytes == 0
    for buf in kept.values():
        with pytest.raises(cl.LogicError):
            buf.release()  # every declared buffer went with the object
    p.close()  # a second close does nothing
    assert p.closed
    with pytest.raises(CPIError, match="closed"):
        p.allocate("y", 4)
    with DeviceBuffers(rt.context) as tmp:  # a set for one pass
        one = tmp.upload("empty", np.zeros(0, np.int32))  # empty: one element
        assert int(one.size) == 4
    assert len(tmp) == 0
    with pytest.raises(cl.LogicError):
        one.release()
    with pytest.raises(CPIError, match="buffer access"):
        tmp.allocate("bad", 4, access="read_mostly")


def test_profiling_is_off_by_default_and_on_when_asked(rng, rt):
    import pyopencl as cl

    n = 1 << 18
    text = source(rng)
    x, y = rng.normal(size=n), rng.normal(size=n)
    prof = cl.command_queue_properties.PROFILING_ENABLE
    with Axpy(rt, n, text) as quiet, Axpy(rt, n, text, profile=True) as timed:
        assert not quiet.profiling and not int(quiet.queue.properties) & prof
        assert timed.profiling and int(timed.queue.properties) & prof
        np.testing.assert_array_equal(quiet(2.0, x, y), timed(2.0, x, y))
        timed(3.0, x, y)
        assert quiet.settle() == [] and list(quiet.events) == []
        assert quiet.kernel_seconds() == 0.0
        settled = timed.settle()
        assert [name for name, _ in settled] == ["axpy", "axpy"]
        assert all(isinstance(ns, int) and ns > 0 for _, ns in settled)
        assert list(timed.events) == settled and timed.settle() == []
        assert timed.kernel_seconds("axpy") == pytest.approx(sum(ns for _, ns in settled) * 1e-9)
        assert timed.kernel_seconds() == timed.kernel_seconds("axpy") > 0
        timed.clear_profile()
        assert list(timed.events) == [] and timed.kernel_seconds() == 0.0
    # a shared queue: its own properties decide (the rt's queue profiles)
    shared = OpenCLProcessing(rt, queue=rt.queue, profile=True)
    assert shared.queue is rt.queue
    assert shared.profiling == bool(int(rt.queue.properties) & prof)
    shared.close()


def test_opencl_errors_become_the_packages_errors(rt):
    import pyopencl as cl

    from cpi_cl.errors import ResourceLimitError

    p = OpenCLProcessing(rt)
    with pytest.raises(DeviceError, match=r"^the test failed on .*: .*boom"):
        with p.device_errors("the test failed"):
            raise cl.LogicError("boom")
    with pytest.raises(ResourceLimitError, match="ran out of memory"):
        with p.device_errors():
            raise cl.MemoryError("no room")
    with pytest.raises(DeviceError):
        with p.device_errors(out_of_memory=False):
            raise cl.MemoryError("no room")
    with pytest.raises(ValueError, match="other"):
        with p.device_errors():
            raise ValueError("other")
    limit = int(rt.device.max_mem_alloc_size)
    p.check_allocation(limit, "fits")
    with pytest.raises(ResourceLimitError, match="too big needs"):
        p.check_allocation(limit + 1, "too big")
    p.close()


def test_the_refocus_engine_and_operator_free_their_buffers(rng, rt):
    """The engine's buffers (Gamma, H, the stack) and its operators' (the weights) are declared
    on the base: the engine frees its own and those of the operator it keeps, an operator it no
    longer keeps is its holder's to close."""
    from cpi_cl.engines.opencl import OpenCLEngine
    from tests.test_engines import random_dataset, random_plan

    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=2)
    with OpenCLEngine(rt) as eng:
        op = eng.prepare(ds, plan)
        first = op.apply(ds.gamma)
        assert {"gamma", "h", "out"} <= set(eng.buffers) and "x_row_ptr" in op.buffers
        assert op.queue is eng.queue and not op.profiling
        eng.release()  # the engine's buffers only: made again on the next apply
        assert len(eng.buffers) == 0 and "x_row_ptr" in op.buffers
        for a, b in zip(op.apply(ds.gamma), first, strict=True):
            np.testing.assert_array_equal(a, b)
        kept = eng.prepare(ds, plan)  # the release forgot op: a new one, kept by the engine
        assert kept is not op and eng.prepare(ds, plan) is kept
    assert eng.closed and kept.closed and len(eng.buffers) == 0 and len(kept.buffers) == 0
    assert not op.closed  # not the engine's any more: its holder closes it
    op.close()
    assert len(op.buffers) == 0
    eng.close()
    op.close()
