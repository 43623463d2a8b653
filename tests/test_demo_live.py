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


def test_demo_live_listens_on_the_port_asked_for_and_paces_its_blocks(tmp_path):
    """``--port`` puts the embedded server there (the page's address is printed before the
    first block), ``--pace`` waits between blocks and ``--hold`` still keeps it up after; a
    port that is taken is refused before anything starts."""
    import socket

    from tests.helpers import free_port

    port = free_port()
    r = cli("demo", "--live", "--size", "8", "--blocks", "2", "--block", "16", "--port",
            str(port), "--pace", "0.2", "--hold", "0.2", "--out", str(tmp_path), timeout=600)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith(f"open http://127.0.0.1:{port}/static/live.html#live=")
    assert "a block every 0.2 s" in lines[0]
    assert any(f"stays up for 0.2 s: http://127.0.0.1:{port}/" in line for line in lines)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        r = cli("demo", "--live", "--json", "--port", str(taken.getsockname()[1]),
                "--out", str(tmp_path), timeout=120)
    assert r.returncode == 2 and "not free" in r.stderr, (r.returncode, r.stderr)
