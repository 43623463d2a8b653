"""Live acquisitions over time, against a real ``cpi-cl serve`` on 127.0.0.1:
previews every ``preview_seconds`` (not only every ``preview_every`` frames), expired and finished
acquisitions reaped after ``retention_seconds`` (their files removed, a finished one's dataset
kept), ``GET /live`` listing only the caller's acquisitions. Waits are bounded and generous;
nothing asserts how fast anything was."""

from __future__ import annotations

import numpy as np
import pytest
import requests

from cpi_cl.clients.live_client import LiveSession
from tests.helpers import wait_until
from tests.server_fixtures import auth, service_session
from tests.test_live import frames, geometry


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with service_session(tmp_path_factory, "live-ret", "alice", workers=0,
                         others=("bob",)) as s:
        yield s["srv"], s["tokens"]


def test_preview_every_seconds(service, rng):
    """preview_every far above the frames pushed: the previews come from preview_seconds."""
    srv, tokens = service
    a, b = frames(rng, 30)
    with LiveSession(srv.url, tokens["alice"], geometry(preview_every=10**6,
                                                        preview_seconds=0.3)) as s:
        assert s.info["preview_seconds"] == 0.3
        s.push(a[:10], b[:10])
        p = s.wait_preview(10, timeout=120)
        assert p["frames"] == 10
        s.push(a[10:], b[10:])  # no frame threshold is crossed: the timer previews again
        p2 = s.wait_preview(30, timeout=120)
        assert p2["frames"] == 30 and p2["seq"] > p["seq"]


def test_retention_reaps_and_list_is_per_user(service, rng):
    srv, tokens = service
    h, hb = auth(tokens["alice"]), auth(tokens["bob"])
    a, b = frames(rng, 12)

    def create(**extra) -> LiveSession:
        s = LiveSession(srv.url, tokens["alice"], geometry(**extra)).open()
        s.push(a, b)
        return s

    kept = create()  # default retention (7 days): stays listed
    expiring = create(expire_seconds=0.5, retention_seconds=0)
    finished = create(retention_seconds=0.5)
    finished.finish()
    bobs = LiveSession(srv.url, tokens["bob"], geometry()).open()
    folder = srv.data_dir / "live"
    assert (folder / expiring.id).is_dir() and (folder / finished.id).is_dir()

    def gone(s: LiveSession) -> bool:
        return requests.get(f"{srv.url}/live/{s.id}", headers=h, timeout=60).status_code == 404

    wait_until(lambda: gone(expiring) and gone(finished), timeout=120,
               what="expired and finished acquisitions reaped after their retention")
    assert not (folder / expiring.id).exists() and not (folder / finished.id).exists()
    # the finished acquisition's dataset stays
    d = requests.get(f"{srv.url}/datasets/{finished.id}", headers=h, timeout=60)
    assert d.status_code == 200 and d.json()["kind"] == "gamma"
    ids = [x["id"] for x in requests.get(f"{srv.url}/live", headers=h, timeout=60)
           .json()["live"]]
    assert kept.id in ids and expiring.id not in ids and finished.id not in ids
    assert bobs.id not in ids
    doc = requests.get(f"{srv.url}/live", headers=hb, timeout=60).json()
    assert [x["id"] for x in doc["live"]] == [bobs.id]
    k = requests.get(f"{srv.url}/live/{kept.id}", headers=h, timeout=60).json()
    assert k["state"] == "receiving" and k["removed_at"] is None
    assert np.isclose(k["retention_seconds"], 7 * 86400)
    for s in (kept, expiring, finished, bobs):
        s.close()
