"""Device specs, the host fallback of ``path="auto"`` when OpenCL fails, and work sizes taken
from the device."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from cpi_cl.correlation import correlate_arrays
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.errors import DeviceError
from cpi_cl.opencl.runtime import Runtime, create_runtime, enumerate_devices
from tests.helpers import rel_err
from tests.test_correlation_numerics import cpi_frames, flat, reference
from tests.test_engines import random_dataset, random_plan


def test_specs_by_index_and_by_name(runtime):
    devices = enumerate_devices()
    first = next(e for e in devices if e["usable"])  # a named unusable device is refused
    i, j = first["spec"].split(":")
    specs = [first["spec"], f"{i}:{first['name'][:8]}"] + ([i] if j == "0" else [])
    word = first["platform"].split()[0]
    if sum(word.lower() in e["platform"].lower() for e in devices if e["spec"].endswith(":0")
           ) == 1 and j == "0":  # a platform named by a word no other platform has
        specs += [word.lower(), f"{word.upper()}:0"]
    for spec in specs:
        rt = create_runtime(spec)
        assert rt.device == first["device"], spec
        assert rt.choice == f"requested as {spec!r} (PYOPENCL_CTX syntax)"
    for bad in ("9", "0:9", "no such platform", "0:no such device"):
        with pytest.raises(DeviceError, match="names no device"):
            create_runtime(bad)


class _BrokenCompiler(Runtime):
    """The real device, with a compiler that rejects every program (as a broken driver does):
    each build hands the device's compiler a source it cannot compile, through the same error
    path as Runtime.program (some compilers ignore unknown options, so the source is broken)."""

    def program(self, source_name, options=()):
        import pyopencl as cl

        try:
            return cl.Program(self.context, "__kernel void broken(__global float *x) {").build()
        except cl.Error as exc:
            raise DeviceError(f"building {source_name} failed: {exc}") from exc


def test_auto_falls_back_to_the_host_when_opencl_fails(rng, runtime):
    rt = _BrokenCompiler(runtime.context, runtime.queue, runtime.device, choice=runtime.choice,
                         force_gpu_path=True)  # non-CPU: auto calibrates, which builds
    a, b = cpi_frames(rng, 80, (4, 6), (5, 3))
    with pytest.warns(RuntimeWarning, match="OpenCL failed .* host path runs"):
        res = correlate_arrays(a, b, path="auto", runtime=rt)
    assert res.compute_path == "numpy-blas"
    assert "OpenCL failed" in res.path_reason and "building correlate.cl" in res.path_reason
    assert "opencl_error" in res.calibration
    assert rel_err(flat(res), reference(a, b)) <= 1e-4
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DeviceError, match="building correlate.cl"):  # asked for: no fallback
            correlate_arrays(a, b, path="opencl", runtime=rt)


def test_local_sizes_stay_within_the_kernel_limit(runtime):
    from cpi_cl.correlation.opencl_path import TILED_SHAPES

    knl = runtime.kernel("refocus.cl", "gather_rows")
    limit = runtime.kernel_limits(knl)["work_group_size"]
    assert runtime.local_size("gather_rows", knl, 64) == min(64, 1 << (limit.bit_length() - 1))
    assert runtime.local_size("gather_rows", knl, 48) == 32  # a power of two, never above want
    assert runtime.work_sizes["gather_rows"]["work_group_size"] == limit
    for lx, ly in TILED_SHAPES:  # every tile divides the 64-padding of M
        assert 64 % (4 * lx) == 0 and 64 % (4 * ly) == 0
    assert np.prod(TILED_SHAPES[0]) == 256


def test_provenance_names_the_device_and_why(rng, runtime):
    from cpi_cl.refocus import refocus_stack

    ds = random_dataset(rng, True)
    stack = refocus_stack(ds, random_plan(rng, ds, n_planes=1), OpenCLEngine(runtime))
    assert stack.meta["device"] == runtime.describe()
    assert stack.meta["device_choice"] == runtime.choice
    assert runtime.choice.startswith(("ranking: ", "requested as "))
    a, b = cpi_frames(rng, 40, (3, 4), (2, 5))
    res = correlate_arrays(a, b, path="opencl", runtime=runtime)
    assert res.device == runtime.describe() and runtime.choice in res.path_reason


def test_auto_on_a_working_non_cpu_device_measures_without_warning(rng, runtime):
    rt = Runtime(runtime.context, runtime.queue, runtime.device, choice=runtime.choice,
                 force_gpu_path=True)
    a, b = cpi_frames(rng, 60, (4, 6), (5, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        res = correlate_arrays(a, b, path="auto", runtime=rt)
    assert res.path_reason.startswith("measured on "), res.path_reason
    assert {"opencl_gflops", "numpy_gflops"} <= set(res.calibration)
    assert rel_err(flat(res), reference(a, b)) <= 1e-4
