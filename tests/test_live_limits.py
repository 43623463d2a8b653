"""The live memory limit on a real ``cpi-cl serve``: sized from the machine by default (75 % of
the memory available at start, as a job's memory budget; an acquisition holds about 5 copies of
its float32 Gamma), set by ``--live-memory``; an acquisition that cannot fit is refused with the
figures, and the acquisitions held together stay within it."""

from __future__ import annotations

import io

import numpy as np
import pytest
import requests

from cpi_cl.correlation import correlate_arrays
from cpi_cl.system.memory import default_budget
from tests.helpers import rel_err, wait_until
from tests.server_fixtures import Server, auth, make_token
from tests.test_live import OCTET, body, geometry

# Gamma (128 x 128) x (72 x 72) float32 = 340 MB
BIG = {"shape_a": [128, 128], "shape_b": [72, 72], "pitch_a": 0.2, "pitch_b": 0.2}
BIG_GAMMA = 4 * 128 * 128 * 72 * 72
# the correlation light-field microscope: D_A 155 x 155, D_B 95 x 95, Gamma 0.87 GB
CLM = {"shape_a": [155, 155], "shape_b": [95, 95], "pitch_a": 0.013, "pitch_b": 0.013}
CLM_GAMMA = 4 * 155 * 155 * 95 * 95
COPIES = 5


def test_an_acquisition_at_the_instrument_size_runs_with_the_defaults(tmp_path, rng):
    """With no limit given, an acquisition at the CLM shapes is accepted wherever the machine
    has the memory it needs (here: 24 GB), takes frames while its previews run, and its Gamma
    is `correlate`'s of the same frames."""
    need = COPIES * CLM_GAMMA + 3 * CLM_GAMMA  # the server's, and this test's Gamma copies
    if default_budget() < need * 1.2:  # the server measures again at its start
        pytest.skip(f"this machine has {default_budget()} bytes of default budget; the CLM "
                    f"shapes need about {need}")
    data = tmp_path / "data"
    h = auth(make_token(data, "lab"))
    n = 48
    common = rng.integers(0, 300, (n, 1, 1))
    a = (common + rng.integers(0, 700, (n, *CLM["shape_a"]))).astype(np.uint16)
    b = (common + rng.integers(0, 700, (n, *CLM["shape_b"]))).astype(np.uint16)
    with Server(data, workers=0) as srv:
        r = requests.post(srv.url + "/live", json=geometry(
            **CLM, preview_every=16, noise_block=8), headers=h,
            timeout=120)
        assert r.status_code == 201, r.text
        lid = r.json()["id"]
        assert r.json()["gamma_shape"] == [155, 155, 95, 95]
        for k in range(0, n, 16):  # previews are asked for after each block meanwhile
            r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[k:k + 16],
                              b[k:k + 16]), headers={**h, **OCTET, "Live-Frame-Offset": str(k)},
                              timeout=600)
            assert r.status_code == 200, r.text
        got = np.load(io.BytesIO(requests.get(f"{srv.url}/live/{lid}/gamma.npy", headers=h,
                                              timeout=600).content))
        want = correlate_arrays(a, b, hash_inputs=False).gamma
        assert got.shape == want.shape and rel_err(got, want) <= 1e-6
        del got, want
        doc = wait_until(lambda: (d := requests.get(f"{srv.url}/live/{lid}", headers=h,
                                                    timeout=120).json())["preview"] and d,
                         600, interval=0.5, what="a preview at the CLM shapes")
        assert doc["preview"]["frames"] > 0 and doc["preview_error"] is None
        requests.delete(f"{srv.url}/live/{lid}", headers=h, timeout=120)


def test_live_memory_bounds_one_gamma_and_all_together(tmp_path):
    data = tmp_path / "data"
    h = auth(make_token(data, "lab"))
    one_gib = 1 << 30
    with Server(data, "--live-memory", "1G", workers=0) as srv:
        r = requests.post(srv.url + "/live", json=geometry(**BIG), headers=h, timeout=60)
        assert r.status_code == 413, r.text
        doc = r.json()
        assert doc["type"].endswith("/gamma-too-large")
        assert doc["max_bytes"] == one_gib // COPIES and doc["live_memory_bytes"] == one_gib
        assert str(BIG_GAMMA) in doc["detail"] and "--live-memory" in doc["detail"]
    with Server(data, "--live-memory", "2G", workers=0) as srv:
        first = requests.post(srv.url + "/live", json=geometry(**BIG), headers=h, timeout=60)
        assert first.status_code == 201, first.text
        # a second one fits alone (340 MB < 2 GiB / 5) but not beside the first
        r = requests.post(srv.url + "/live", json=geometry(**BIG), headers=h, timeout=60)
        assert r.status_code == 503, r.text
        doc = r.json()
        assert doc["type"].endswith("/live-memory") and r.headers["Retry-After"] == "60"
        assert doc["held_bytes"] == COPIES * BIG_GAMMA and doc["live_memory_bytes"] == 2 * one_gib
        requests.delete(f"{srv.url}/live/{first.json()['id']}", headers=h, timeout=60)
        r = requests.post(srv.url + "/live", json=geometry(**BIG), headers=h, timeout=60)
        assert r.status_code == 201, r.text
        requests.delete(f"{srv.url}/live/{r.json()['id']}", headers=h, timeout=60)


def test_a_malformed_live_memory_stops_the_server_at_start(tmp_path):
    data = tmp_path / "data"
    make_token(data, "lab")
    with pytest.raises(RuntimeError):
        Server(data, "--live-memory", "lots", workers=0).start(timeout=60)
