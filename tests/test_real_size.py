"""A real microscope's Gamma (0.87 GB) refocuses 50 planes within the memory budget."""

from __future__ import annotations

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_clm_size_50_planes_under_3_gb():
    proc = subprocess.run([sys.executable, "-m", "tests.workloads.clm_memory"], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"CLM size: {r['planes']} planes in {r['seconds']:.2f} s, "
          f"peak RSS {r['peak_rss'] / 2**30:.2f} GiB")
    assert r["planes"] == 50 and r["finite"]
    assert r["peak_rss"] < 3 * 2**30
