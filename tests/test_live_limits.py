"""The live Gamma limit (issue 16) on a real ``cpi-cl serve``: 256 MiB by default, raised for
one server by ``$CPI_CL_LIVE_MAX_GAMMA_BYTES`` (so the CLM shapes, Gamma 0.87 GB, can run
live); a malformed value stops the server at start with a clear message."""

from __future__ import annotations

import pytest
import requests

from tests.server_fixtures import Server, auth, make_token
from tests.test_live import geometry

# Gamma (128 x 128) x (72 x 72) float32 = 340 MB: above the default 256 MiB
BIG = {"shape_a": [128, 128], "shape_b": [72, 72], "pitch_a": 0.2, "pitch_b": 0.2}


def test_live_gamma_limit_is_configurable(tmp_path, monkeypatch):
    data = tmp_path / "data"
    h = auth(make_token(data, "lab"))
    monkeypatch.delenv("CPI_CL_LIVE_MAX_GAMMA_BYTES", raising=False)
    with Server(data, workers=0) as srv:
        r = requests.post(srv.url + "/live", json=geometry(**BIG), headers=h, timeout=60)
        assert r.status_code == 413, r.text
        doc = r.json()
        assert doc["type"].endswith("/gamma-too-large") and doc["max_bytes"] == 256 << 20
        assert "CPI_CL_LIVE_MAX_GAMMA_BYTES" in doc["detail"]
    monkeypatch.setenv("CPI_CL_LIVE_MAX_GAMMA_BYTES", str(512 << 20))
    with Server(data, workers=0) as srv:
        r = requests.post(srv.url + "/live", json=geometry(**BIG), headers=h, timeout=60)
        assert r.status_code == 201, r.text
        assert r.json()["gamma_shape"] == [128, 128, 72, 72]
        requests.delete(f"{srv.url}/live/{r.json()['id']}", headers=h, timeout=60)
    monkeypatch.setenv("CPI_CL_LIVE_MAX_GAMMA_BYTES", "lots")
    with pytest.raises(RuntimeError, match="CPI_CL_LIVE_MAX_GAMMA_BYTES"):
        Server(data, workers=0).start(timeout=60)
