"""Kernel variants a CI CPU does not pick by itself: the vload16/vstore16 variant of the
float16-pointer kernels (``UNALIGNED_BUFFERS``, for devices that align buffers to less than
64 bytes) against the float64 references, and the GPU-path kernels' register budget."""

from __future__ import annotations

import re

import numpy as np

from cpi_cl.correlation import correlate_arrays
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.opencl.runtime import Runtime, kernel_source
from cpi_cl.refocus import refocus_stack
from tests.helpers import rel_err
from tests.test_correlation_numerics import cpi_frames, flat, reference
from tests.test_engines import random_dataset, random_plan


class _SmallAlignment(Runtime):
    """The real device, compiled as for one whose buffers are aligned to less than 64 bytes."""

    def alignment_options(self):
        return ("-DUNALIGNED_BUFFERS",)


def _unaligned(runtime) -> _SmallAlignment:
    return _SmallAlignment(runtime.context, runtime.queue, runtime.device, choice=runtime.choice,
                           force_gpu_path=False)


def test_unaligned_variants_match_the_references(rng, runtime):
    rt = _unaligned(runtime)
    a, b = cpi_frames(rng, 70, (5, 7), (9, 4))
    res = correlate_arrays(a, b, path="opencl", runtime=rt, chunk_frames=30)
    assert any("-DUNALIGNED_BUFFERS" in key[2] for key in rt.kernels), list(rt.kernels)
    assert rel_err(flat(res), reference(a, b)) <= 1e-4
    for _ in range(3):
        ds = random_dataset(rng, True)
        plan = random_plan(rng, ds)
        ref = refocus_stack(ds, plan, "reference")
        out = refocus_stack(ds, plan, OpenCLEngine(rt, stage1="blocks"))
        for r, o in zip(ref.planes, out.planes, strict=True):
            assert rel_err(o.image, r.image) <= 1e-5
    assert any(k[1] == "contract_pairs" and "-DUNALIGNED_BUFFERS" in k[2] for k in rt.kernels)


def _body(source: str, name: str) -> str:
    start = source.index(f"void {name}(")
    depth, i = 0, source.index("{", start)
    for j in range(i, len(source)):
        depth += {"{": 1, "}": -1}.get(source[j], 0)
        if depth == 0:
            return source[i : j + 1]
    raise AssertionError(f"unbalanced braces in {name}")


def test_gpu_kernels_hold_no_wide_vector_accumulators():
    """The kernels of the GPU path keep a few scalars per work-item (a private float16 array
    would spill to memory on a GPU): no 8- or 16-wide vectors, private arrays of <= 16 floats."""
    for file, name in (("refocus.cl", "contract_pairs_lanes"), ("refocus.cl", "gather_rows"),
                       ("correlate.cl", "accumulate_products"), ("correlate.cl", "zero_floats"),
                       ("correlate.cl", "prepare_frames")):
        body = _body(kernel_source(file), name)
        assert not re.search(r"\b(float|int|uint)(8|16)\b", body), (file, name)
        private = "\n".join(ln for ln in body.splitlines() if "__local" not in ln)
        sizes = {"RT": 4, "GATHER_ROWS": 8}  # the kernels' defaults
        for dims in re.findall(r"\bfloat \w+((?:\[\w+\])+)", private):
            n = int(np.prod([int(d) if d.isdigit() else sizes[d]
                             for d in re.findall(r"\[(\w+)\]", dims)]))
            assert n <= 16, (file, name, dims)


def test_unaligned_accumulating_variants_match_the_reference(rng, runtime):
    """The vload16/vstore16 variant of stage 1's ACCUMULATE store (Gamma streamed in slabs)."""
    rt = _unaligned(runtime)
    for h_budget in (256 << 20, 1):  # batch-outer (H summed over slabs) and slab-outer
        ds = random_dataset(rng, True)
        for _ in range(50):  # enough ya rows for several slabs of 2 (else nothing accumulates)
            if ds.gamma.shape[0] >= 6:
                break
            ds = random_dataset(rng, True)
        plan = random_plan(rng, ds, n_planes=3)
        ref = refocus_stack(ds, plan, "reference")
        out = refocus_stack(ds, plan, OpenCLEngine(rt, stage1="blocks", slab_rows=2,
                                                   h_budget_bytes=h_budget))
        for r, o in zip(ref.planes, out.planes, strict=True):
            assert rel_err(o.image, r.image) <= 1e-5
    assert any(k[1] == "contract_pairs" and "-DUNALIGNED_BUFFERS" in k[2]
               and "-DACCUMULATE" in k[2] for k in rt.kernels)
