"""Memory: the budget bounds the chunk, a Gamma too large for it is refused, and the resident
set stays bounded while a stack larger than the budget is streamed from disk."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from cpi_cl.correlation import Binning, Correlator, correlate_arrays, resolve_layout
from cpi_cl.correlation.sources import ArraySource
from cpi_cl.errors import CPIError, ResourceLimitError
from cpi_cl.system.memory import RssSampler, current_rss, parse_size, peak_rss
from tests.helpers import write_camera_stack


@pytest.mark.parametrize("text,value", [("2G", 2 << 30), ("512M", 512 << 20), ("1.5g", 3 << 29),
                                        ("64MiB", 64 << 20), ("1000", 1000), (4096, 4096)])
def test_parse_size(text, value):
    assert parse_size(text) == value


@pytest.mark.parametrize("text", ["", "two", "-1G", "0", "1X"])
def test_parse_size_rejects(text):
    with pytest.raises(CPIError):
        parse_size(text)


def layouts(pa_shape, pb_shape):
    sa = ArraySource(np.zeros((1, *pa_shape), np.uint16))
    sb = ArraySource(np.zeros((1, *pb_shape), np.uint16))
    return resolve_layout("a", sa, None, Binning()), resolve_layout("b", sb, None, Binning())


def test_gamma_larger_than_budget_is_refused_before_reading():
    la, lb = layouts((155, 155), (95, 95))  # the CLM size: Gamma is 0.87 GB
    with pytest.raises(ResourceLimitError, match="memory budget"):
        Correlator(la, lb, np.uint16, np.uint16, path="numpy", memory_budget=parse_size("800M"))


def test_chunk_follows_the_budget():
    la, lb = layouts((64, 64), (32, 32))
    base = current_rss()
    small = Correlator(la, lb, np.uint16, np.uint16, path="numpy",
                       memory_budget=base + (100 << 20))
    large = Correlator(la, lb, np.uint16, np.uint16, path="numpy",
                       memory_budget=base + (400 << 20))
    assert 1 <= small.chunk_frames < large.chunk_frames <= 1024
    plan = small.memory_plan()
    assert plan["fixed"] >= 4 * 4096 * 1024
    used = plan["fixed"] + small.chunk_frames * plan["per_frame"]
    assert plan["baseline"] + used <= small.memory_budget
    del small, large
    # room for Gamma and hundreds of frames over what the process holds *now* (its RSS grows
    # with what ran before in the same pytest process), but not for 100000 frames (~4 GB)
    with pytest.raises(ResourceLimitError, match="chunk of 100000"):
        Correlator(la, lb, np.uint16, np.uint16, path="numpy", chunk_frames=100_000,
                   memory_budget=current_rss() + (400 << 20))


def test_opencl_accumulator_counts_on_a_cpu_device(runtime):
    la, lb = layouts((40, 40), (30, 30))
    c = Correlator(la, lb, np.uint16, np.uint16, path="opencl", runtime=runtime,
                   memory_budget=current_rss() + (200 << 20))
    assert c.path == "opencl" and c.runtime.is_cpu
    assert c.memory_plan()["fixed"] >= 4 * 1600 * 960
    c.close()


def test_rss_sampler_sees_an_allocation():
    with RssSampler(interval=0.005) as s:
        before = current_rss()
        x = np.ones(40 << 20, dtype=np.uint8)
        x[::4096] = 2
        import time

        time.sleep(0.05)
    assert s.peak >= before + (30 << 20)
    assert peak_rss() >= s.peak - (1 << 20)
    del x


def test_streaming_a_stack_larger_than_the_budget(rng, tmp_path):
    """400 frames of 512 x 512 uint16 (200 MiB) correlated under a 250 MiB budget for the whole
    process: the mapped pages of finished chunks are dropped, so the file never becomes
    resident."""
    path = tmp_path / "cam.npy"
    write_camera_stack(path, rng)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = tmp_path / "g.h5"
    proc = subprocess.run(
        [sys.executable, "-m", "cpi_cl.cli.main", "correlate", str(path), "--roi-a",
         "0,0,512,256", "--roi-b", "0,256,512,256", "--bin-a", "8", "--bin-b", "16",
         "--path", "numpy", "--memory-budget", "250M", "--json", "-o", str(out)],
        cwd=root, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads(proc.stdout)
    print(f"peak RSS {s['peak_rss'] / 2**20:.0f} MiB, chunk {s['chunk_frames']} frames")
    assert s["peak_rss"] <= parse_size("250M")
    assert s["gamma_shape"] == [32, 64, 16, 32]


def test_budget_is_independent_of_frame_count(rng):
    """More frames do not need more memory: the same chunk size for 100 or 5000 frames."""
    a = rng.integers(0, 100, size=(5000, 4, 4), dtype=np.uint16)
    b = rng.integers(0, 100, size=(5000, 3), dtype=np.uint16)
    b = np.repeat(b[:, None, :], 2, axis=1)
    budget = current_rss() + (100 << 20)
    r1 = correlate_arrays(a[:100], b[:100], path="numpy", memory_budget=budget)
    r2 = correlate_arrays(a, b, path="numpy", memory_budget=budget)
    assert r1.stats["chunk_frames"] == r2.stats["chunk_frames"]
