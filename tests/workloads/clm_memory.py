"""The real microscope's size in a fresh process: Gamma (155, 155, 95, 95) float32 (0.87 GB),
50 CLM planes z = 28..30 mm. Prints one JSON line: seconds, planes, peak resident memory."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import CorrelationLightFieldMicroscope, plan_from_model
from cpi_cl.refocus import refocus_stack


def peak_rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def main() -> None:
    gamma = np.random.default_rng(0).random((155, 155, 95, 95), dtype=np.float32)
    ds = Dataset.create(gamma, 0.0130, 0.0260)  # 6.5 um pixels binned x2 and x4, in mm
    plan = plan_from_model(CorrelationLightFieldMicroscope(f=30.0, ma=4.2, mb=0.32),
                           np.linspace(28.0, 30.0, 50), transform="aperture")
    t0 = time.perf_counter()
    stack = refocus_stack(ds, plan, "opencl")
    seconds = time.perf_counter() - t0
    finite = all(bool(np.isfinite(p.image).all()) for p in stack.planes)
    print(json.dumps({"seconds": seconds, "planes": len(stack), "finite": finite,
                      "peak_rss": peak_rss_bytes(), "gamma_bytes": gamma.nbytes}))


if __name__ == "__main__":
    main()
