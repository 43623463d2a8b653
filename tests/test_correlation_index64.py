"""64-bit index safety of the correlation past 2**31 elements, without allocating it: every
index into a kernel's buffer is formed in size_t (checked on the kernel source), every int
argument is checked (never a silent wrap), and the host-side sizes, bands and tiles of a
17 GB Gamma (two 256 x 256 sensors) are exact."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cpi_cl.correlation.correlator import memory_needs
from cpi_cl.correlation.opencl_path import (
    DEFAULT_BAND_BYTES,
    INT32_MAX,
    K_STEP,
    TILE,
    OpenCLAccumulator,
    band_rows,
    i32,
    prepare_args,
    product_args,
)
from cpi_cl.correlation.tiled import plan_tiles
from cpi_cl.errors import ResourceLimitError
from cpi_cl.model.layout import DetectorLayout, Roi

KERNELS = Path(__file__).resolve().parents[1] / "kernels" / "correlate.cl"


def layout(h: int, w: int, name: str = "a") -> DetectorLayout:
    return DetectorLayout(name, 2, (h, w), Roi(0, 0, w, h), 1, 1, "sum", (1.0, 1.0))


def _kernels(src: str):
    """``(name, global pointer parameters, body)`` of each __kernel."""
    for m in re.finditer(r"__kernel\b.*?\bvoid\s+(\w+)\s*\(([^)]*)\)\s*\{", src, flags=re.S):
        params = re.findall(r"__global\s+(?:const\s+)?\w+\s*\*\s*(\w+)", m.group(2))
        depth, i = 1, m.end()
        while depth:
            depth += {"{": 1, "}": -1}.get(src[i], 0)
            i += 1
        yield m.group(1), params, src[m.end():i]


def _subscripts(body: str, name: str):
    for m in re.finditer(rf"\b{name}\s*\[", body):
        depth, i = 1, m.end()
        while depth:
            depth += {"[": 1, "]": -1}.get(body[i], 0)
            i += 1
        yield body[m.end():i - 1]
    for m in re.finditer(rf"=\s*{name}\s*\+([^;]*);", body):  # pointer arithmetic on it
        yield m.group(1)


def test_every_product_in_a_buffer_index_is_size_t():
    src = re.sub(r"/\*.*?\*/", "", KERNELS.read_text(), flags=re.S)
    seen = 0
    for kernel, params, body in _kernels(src):
        for p in params:
            for expr in _subscripts(body, p):
                seen += 1
                if "*" in expr:
                    assert "(size_t)" in expr, f"{kernel}: {p}[{expr}] multiplies in int"
    assert seen >= 11  # the check looked at the kernels' indexing


def test_int_arguments_are_checked_not_wrapped():
    assert i32(INT32_MAX, "x") == INT32_MAX
    for bad in (INT32_MAX + 1, 1 << 33, -1):
        with pytest.raises(ResourceLimitError, match="32-bit"):
            i32(bad, "pixels")
    huge = layout(32768, 65536)  # 2**31 pixels on one detector: refused with a clear error
    with pytest.raises(ResourceLimitError, match="frame stride = 2147483648"):
        prepare_args(huge, 16, huge.roi.w * huge.roi.h, huge.roi.w, 0,
                     -(-huge.n_pix // TILE) * TILE)


def test_a_17_gb_gamma_has_exact_sizes_bands_and_tiles(runtime):
    la, lb = layout(256, 256, "a"), layout(256, 256, "b")
    elements = la.n_pix * lb.n_pix
    assert elements == 1 << 32  # past 2**31: 17.2 GB of float32
    acc, fixed, per_frame = OpenCLAccumulator.device_bytes(la, lb, 2, 2)
    assert acc == 4 * elements and fixed > 0 and per_frame > 0
    fixed_host, _ = memory_needs(la, lb, np.uint16, np.uint16, "numpy", None, True)
    assert fixed_host >= 4 * elements
    lda = ldb = la.n_pix  # multiples of TILE already
    rows = band_rows(lda, ldb, DEFAULT_BAND_BYTES, runtime)
    assert rows % TILE == 0 and rows * ldb * 4 <= DEFAULT_BAND_BYTES
    assert rows * ldb <= INT32_MAX  # one band: size_t indices, but also an int-sized count
    k_pad = -(-(1024 + 2) // K_STEP) * K_STEP
    bands = list(range(0, lda, rows))
    assert len(bands) * rows >= lda
    for r0 in bands:  # every band's kernel arguments fit
        assert [int(v) for v in product_args(k_pad, lda, r0, ldb)] == [k_pad, lda, r0, ldb]
    args = prepare_args(la, 1024, la.n_pix, 256, 0, lda)
    assert int(args[8]) == la.n_pix
    # out of core in a 4 GiB budget: tiles of whole D_A rows, ~5 passes over the frames
    plan = plan_tiles(la, lb, np.uint16, np.uint16, path="numpy", runtime=None,
                      memory_budget=4 << 30, n_frames=10000)
    assert plan.rows_b == 256 and plan.tile_bytes < 4 << 30
    assert plan.gamma_bytes == 4 * elements
    assert plan.passes == -(-256 // plan.rows_a) and 5 <= plan.passes <= 6
