"""``cpi-cl demo --live``: a simulated chaotic-light acquisition of the demo's
two-object scene through an embedded service; the previews' signal-to-noise ratio at the scene's
planes rises as blocks arrive and the saved Gamma refocuses like any dataset."""

from __future__ import annotations

import json

import numpy as np

from cpi_cl.files.dataset import load_dataset
from cpi_cl.scenes.demo import SCENE_Z, demo_dataset
from tests.server_fixtures import cli


def test_demo_live_sharpens_and_saves_the_acquired_gamma(tmp_path):
    r = cli("demo", "--live", "--json", "--size", "16", "--blocks", "4", "--block", "96",
            "--out", str(tmp_path), timeout=600)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["frames"] == 4 * 96
    assert [p["frames"] for p in summary["previews"]] == [96, 192, 288, 384]
    z = [189.0 + k for k in range(15)]
    for scene_z in SCENE_Z:  # the plane of each object gains SNR from the first to the last
        k = z.index(scene_z)
        first, last = summary["previews"][0]["snr"][k], summary["previews"][-1]["snr"][k]
        assert last > first, (scene_z, first, last)
    ds = load_dataset(summary["saved"])
    assert ds.gamma.shape == demo_dataset(16).gamma.shape and ds.unit == "mm"
    assert np.isfinite(ds.gamma).all()
