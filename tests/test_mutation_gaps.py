"""The gaps that ``make mutants`` (tools/mutants.py) found: each test here kills a one-line mutant
that survived every other test of its file (the mutant is named in the test's comment)."""

from __future__ import annotations

import base64
import hashlib
import math
import socket

import numpy as np
import pytest
import requests
from cpi_cl.server.store import Store, new_id, now

from cpi_cl.errors import GeometryError, ResourceLimitError
from cpi_cl.model.geometry import AxisCoefficients, DetectorAxis, axis_grid
from cpi_cl.model.optics import MAX_PLANES, Aperture, ArbitraryPlanes, plan_from_model
from tests.attack_cases import TUS, metadata
from tests.server_fixtures import Server, auth, make_token


@pytest.mark.parametrize("pitch", [0.0, -0.1, math.inf, math.nan])
def test_a_detector_pitch_must_be_finite_and_positive(pitch):
    # geometry.py: `math.isfinite(self.pitch) and self.pitch > 0` with `or`
    with pytest.raises(GeometryError, match="pitch"):
        DetectorAxis(8, pitch)


def test_only_a_zero_focal_length_is_refused():
    # optics.py: `if self.f == 0` with 1 (a lens of f = 1 is as good as any other)
    with pytest.raises(GeometryError, match="focal length"):
        ArbitraryPlanes(0.0, 210.0, 190.0)
    assert ArbitraryPlanes(1.0, 210.0, 190.0).magnifications() == (1 / 209, 1 / 189)


@pytest.mark.parametrize("f, za, zb", [(math.nan, 210.0, 190.0), (100.0, math.inf, 190.0),
                                       (100.0, 210.0, -math.inf)])
def test_arbitrary_planes_need_finite_lengths(f, za, zb):
    # optics.py: ArbitraryPlanes' `_finite(n, getattr(self, n))` dropped
    with pytest.raises(GeometryError, match="finite"):
        ArbitraryPlanes(f, za, zb)


@pytest.mark.parametrize("za, zb", [(100.0, 190.0), (210.0, 100.0)])
def test_either_plane_at_the_focal_length_is_refused(za, zb):
    # optics.py: `self.za == self.f or self.zb == self.f` with `and` (M = f / (z - f) divides
    # by zero as soon as one of them is)
    with pytest.raises(GeometryError, match="differ from f"):
        ArbitraryPlanes(100.0, za, zb)


def test_an_edge_grid_starts_at_the_lower_bounds():
    # geometry.py: _edge_grid's `centre - span / 2` with `span * 2` (--grid-origin edge)
    da, db = DetectorAxis(8, 0.1), DetectorAxis(8, 0.1)
    g = axis_grid(AxisCoefficients(1.0, 1.0, 1.0, -1.0), da, db, aperture_radius=0.5,
                  origin="edge")
    assert g.x[0] == pytest.approx(-g.fov / 2) and g.t[0] == pytest.approx(-0.5)


@pytest.mark.parametrize("radius", [0.0, -1.0, math.inf])
def test_an_aperture_radius_must_be_finite_and_positive(radius):
    # optics.py: Aperture's `self.radius > 0` with `>=`
    with pytest.raises(GeometryError, match="aperture radius"):
        Aperture(radius=radius, p1_x=0.0, p2_x=1.0)


def test_a_t_grid_too_fine_to_count_is_a_resource_limit():
    # geometry.py: `float(t_span) / float(dt)` with `*` (1e300 * 1e-12 is finite,
    # 1e300 / 1e-12 is not; the count would end in an OverflowError, a 500 in the service)
    da, db = DetectorAxis(8, 1e-12), DetectorAxis(8, 1e-12)
    co = AxisCoefficients(1.0, 1.0, 1.0, -1.0)
    with pytest.raises(ResourceLimitError, match="infinite number of t samples"):
        axis_grid(co, da, db, aperture_radius=1e300)


def test_exactly_max_planes_planes_are_allowed():
    # optics.py: `len(zs) > MAX_PLANES` with `>=`
    model = ArbitraryPlanes(100.0, 210.0, 190.0)
    z = np.linspace(150.0, 250.0, MAX_PLANES)
    assert len(plan_from_model(model, z, transform="shear-a").planes) == MAX_PLANES
    with pytest.raises(GeometryError, match="limit"):
        plan_from_model(model, np.linspace(150.0, 250.0, MAX_PLANES + 1), transform="shear-a")


def test_the_reaper_requeues_an_expired_lease_and_progress_and_counts_say_so(tmp_path):
    # store.py: requeue_expired_if_any's lock-free look `is None` with `is not None` (the
    # reaper's entry point: it then requeued nothing that had expired)
    store = Store(tmp_path / "store.sqlite")
    store.add_dataset({"id": "ds", "user": "alice", "kind": "gamma", "filename": "g.npz",
                       "path": str(tmp_path / "g.npz"), "source": "upload", "bytes": 1,
                       "sha256": None, "info": {"kind": "gamma"}, "created": now()})
    job = {"id": new_id(), "user": "alice", "process": "refocus", "dataset": "ds",
           "inputs": "{}", "max_attempts": 3, "idem_key": None, "request_hash": "h",
           "planes_total": 1}
    store.create_job(job, max_active=10)
    assert store.claim("w1", 30.0)["id"] == job["id"]
    assert store.requeue_expired_if_any() == []  # the lease holds
    store.conn().execute("UPDATE jobs SET lease_expires = ? WHERE id = ?", (now() - 1, job["id"]))
    assert store.requeue_expired_if_any() == [(job["id"], "accepted")]
    assert store.job(job["id"])["status"] == "accepted"
    # store.py: heartbeat's progress `int(100 * done / total)` with `* total`
    claimed = store.claim("w2", 30.0)
    assert store.heartbeat(job["id"], claimed["attempt"], "w2", 30.0, done=3, total=4)
    assert store.job(job["id"])["progress"] == 75
    store.release(job["id"], claimed["attempt"], "w2", "test")
    # store.py: tokens(user)'s `if user is None` with `is not None` (token list --user)
    store.add_token("alice", "t1", "h1", False)
    store.add_token("bob", "t2", "h2", False)
    assert [t["id"] for t in store.tokens()] == ["t1", "t2"]
    assert [t["id"] for t in store.tokens("bob")] == ["t2"]
    # store.py: remove_worker's DELETE dropped (a stopped worker stayed listed)
    store.register_worker("w3", 1234, "cpu")
    store.remove_worker("w3")
    assert "w3" not in [w["id"] for w in store.workers()]
    # store.py: job_counts' `dict.fromkeys(JOB_STATUSES, 0)` with 1 (the /metrics gauges)
    assert store.job_counts() == {"accepted": 1, "running": 0, "successful": 0, "failed": 0,
                                  "dismissed": 0}


def test_an_idempotency_key_returns_the_first_job(tmp_path):
    # store.py: create_job's idempotency look-up without `.fetchone()` (a cursor is never None)
    store = Store(tmp_path / "store.sqlite")
    store.add_dataset({"id": "ds", "user": "alice", "kind": "gamma", "filename": "g.npz",
                       "path": str(tmp_path / "g.npz"), "source": "upload", "bytes": 1,
                       "sha256": None, "info": {"kind": "gamma"}, "created": now()})

    def job(key: str | None) -> dict:
        return {"id": new_id(), "user": "alice", "process": "refocus", "dataset": "ds",
                "inputs": "{}", "max_attempts": 3, "idem_key": key, "request_hash": "h",
                "planes_total": 1}

    first, created = store.create_job(job("k1"), max_active=10)
    assert created and first["idem_key"] == "k1"
    again, created = store.create_job(job("k1"), max_active=10)
    assert not created and again["id"] == first["id"]
    other, created = store.create_job(job("k2"), max_active=10)
    assert created and other["id"] != first["id"]


def _status_of_stalled_patch(srv: Server, tok: str, path: str, offset: int, body: bytes,
                             extra: str = "") -> int:
    """Send a chunked PATCH whose body stops (without its last chunk) after ``body``; the status
    of the answer (the server answers at once or after its --request-timeout)."""
    head = (f"PATCH {path} HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n"
            f"Authorization: Bearer {tok}\r\nTus-Resumable: 1.0.0\r\n"
            f"Upload-Offset: {offset}\r\nContent-Type: application/offset+octet-stream\r\n"
            f"{extra}Transfer-Encoding: chunked\r\n\r\n").encode()
    with socket.create_connection(("127.0.0.1", srv.port), timeout=60) as sock:
        sock.sendall(head + f"{len(body):x}\r\n".encode() + body + b"\r\n")
        answer = b""
        while b"\r\n" not in answer:
            block = sock.recv(4096)
            if not block:
                break
            answer += block
    return int(answer.split(b" ", 2)[1])


def test_a_chunked_patch_past_upload_length_keeps_nothing(tmp_path):
    # tus.py: `start + written + len(buf) + len(chunk) > length` without `+ len(chunk)`: a body
    # without Content-Length whose piece overflows is caught only at its end (Starlette's last,
    # empty piece); one that stalls there instead was written past Upload-Length
    data = tmp_path / "data"
    tok = make_token(data, "alice")
    with Server(data, "--request-timeout", "1", workers=0) as srv:
        r = requests.post(f"{srv.url}/uploads", timeout=30, headers={
            **TUS, **auth(tok), "Upload-Length": "64",
            "Upload-Metadata": metadata(filename="g.npz")})
        assert r.status_code == 201, r.text
        loc = srv.url + "/uploads/" + r.headers["location"].rstrip("/").rsplit("/", 1)[-1]

        def patch(offset: int, body) -> requests.Response:
            return requests.patch(loc, data=body, timeout=30, headers={
                **TUS, **auth(tok), "Upload-Offset": str(offset),
                "Content-Type": "application/offset+octet-stream"})

        def offset() -> int:
            h = requests.head(loc, headers={**TUS, **auth(tok)}, timeout=30)
            return int(h.headers["upload-offset"])

        # tus.py: HEAD's _require_tus() dropped
        assert requests.head(loc, headers=auth(tok), timeout=30).status_code == 412
        assert patch(0, bytes(32)).status_code == 204
        for pieces in ([bytes(20), bytes(20)], [bytes(40)], [bytes(16), bytes(16), b"x"]):
            r = patch(32, iter(pieces))
            assert r.status_code == 400, (pieces, r.status_code, r.text)
            assert offset() == 32
        path = "/uploads/" + loc.rsplit("/", 1)[-1]
        assert _status_of_stalled_patch(srv, tok, path, 32, bytes(40)) == 400
        assert offset() == 32
        # tus.py: `408 if timed_out else 400` for a checksummed chunk cut short, with 409
        digest = base64.b64encode(hashlib.sha256(bytes(8)).digest()).decode()
        assert _status_of_stalled_patch(srv, tok, path, 32, bytes(4),
                                        f"Upload-Checksum: sha256 {digest}\r\n") == 408
        assert offset() == 32
        assert patch(32, iter([bytes(16), bytes(15)])).status_code == 204  # up to the end: fine
        assert offset() == 63


def test_explicit_coefficients_with_an_aperture_cut_need_p():
    """An aperture cut needs the second row of B's p1, p2 whatever the transform: explicit
    coefficients with ``aperture_radius`` and no ``p`` are refused, not planned without it."""
    from cpi_cl.errors import GeometryError
    from cpi_cl.model.optics import plan_from_coefficients

    with pytest.raises(GeometryError, match="p1, p2"):
        plan_from_coefficients([0.4], [0.6], transform="shear-a", aperture_radius=5.0)
    plan_from_coefficients([0.4], [0.6], transform="shear-a", aperture_radius=5.0, p=(0.1, 0.2))


def test_upload_metadata_values_must_be_strict_base64():
    """tus says each Upload-Metadata value is base64: characters outside its alphabet are a
    400, never skipped over into another value."""
    from cpi_cl.server.problems import Problem
    from cpi_cl.server.tus import parse_metadata

    assert parse_metadata("filename Z2FtbWEubnB6") == {"filename": "gamma.npz"}
    for bad in ("filename Z2Ft$bWEubnB6", "filename Z2FtbWE*ubnB6"):
        with pytest.raises(Problem) as exc:
            parse_metadata(bad)
        assert exc.value.status == 400 and exc.value.kind == "invalid-metadata"
