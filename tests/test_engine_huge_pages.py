"""``OpenCLEngine(huge_pages=True)``: transparent huge pages asked for under the large
device buffers of a CPU device change no result (the same kernels on the same values)."""

from __future__ import annotations

import numpy as np

from cpi_cl.engines.opencl import HUGE_PAGE_BYTES, OpenCLEngine
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import CorrelationLightFieldMicroscope, plan_from_model
from cpi_cl.refocus import refocus_stack


def test_huge_pages_give_the_same_images(rng, runtime):
    gamma = rng.random((32, 32, 36, 120), dtype=np.float32)  # > 16 MiB: advised
    ds = Dataset.create(gamma, 0.013, 0.026, unit="mm")
    plan = plan_from_model(CorrelationLightFieldMicroscope(30.0, 4.2, 0.32),
                           np.linspace(28.0, 30.0, 4), transform="aperture",
                           aperture_radius=0.05)
    plain = refocus_stack(ds, plan, OpenCLEngine(runtime))
    eng = OpenCLEngine(runtime, huge_pages=True)
    assert eng.huge_pages and not OpenCLEngine(runtime).huge_pages
    for _ in range(2):  # the buffers advised on the first call, kept for the second
        huge = refocus_stack(ds, plan, eng)
        for a, b in zip(plain.planes, huge.planes, strict=True):
            np.testing.assert_array_equal(a.image, b.image)
    assert 4 * gamma.size >= 8 * HUGE_PAGE_BYTES
