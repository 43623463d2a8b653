"""Behaviours of the service that a user sees and no other test pinned (issue "Reliability
round 3", item 1), each against a real ``cpi-cl serve`` and real clients:

- a refocus job whose z list is descending lists its previews in ascending z, each labelled
  with the z of the plane it shows;
- a chunked request body of many small chunks is counted whole against the body limit (413);
- a live acquisition is refused (413 quota-exceeded) when the reservations of its owner's other
  acquisitions still receiving frames leave no quota, and another user is not affected.

Every wait is bounded and says what it waited for; no assert depends on timing."""

from __future__ import annotations

import contextlib
import io
import json
import select
import socket
import time

import numpy as np
import pytest
import requests
from cpi_cl.server.live.inputs import LiveRequest, layouts_of
from cpi_cl.server.live.manager import charge

from cpi_cl.clients.client import Client
from cpi_cl.volumes.meta import stack_unit
from cpi_cl.volumes.previews import render_plane
from cpi_cl.volumes.stack import load_stack_npz
from tests.server_fixtures import Server, auth, dataset_file, inputs, make_token, service_session
from tests.test_live import OCTET, body, frames, geometry, is_problem

GiB = 1 << 30
JSON_ROUTE = "/processes/refocus/execution"
#: the JSON body limit of the service under test (the default, given explicitly): far above
#: what the HTTP layer hands the application in one message (its 64 KiB high-water mark plus
#: one socket read), so that only counting the chunks together can reach it
LIMIT_KIB = 1024
CHUNK = 1024  #: bytes per chunk of the chunked bodies


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    """One server with a worker (refocus jobs) and the JSON body limit of ``LIMIT_KIB``."""
    with service_session(tmp_path_factory, "behaviours", "alice", "--max-json-kib",
                         str(LIMIT_KIB)) as env:
        yield env


# -- previews of a stack requested in descending z ---------------------------------------------
def _png_pixels(raw: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(raw)) as im:
        return np.asarray(im.convert("RGB"))


def test_previews_of_a_descending_z_request_are_in_ascending_z_and_show_their_plane(svc):
    """z requested as [199, 195, 191]: the results document lists one preview per plane in
    ascending z, and the preview labelled z is the image of the plane at z in ``stack.npz``
    (pixel for pixel the library's rendering of that plane, and not of any other)."""
    srv, tok, base = svc["srv"], svc["tok"], svc["base"]
    z = [199.0, 195.0, 191.0]
    client = Client(srv.url, tok)
    path, _ = dataset_file(base, 16)
    ds = client.upload(path, resume=False)
    body_ = inputs(ds, z)["inputs"]
    job = client.submit(body_.pop("dataset"), **body_)
    st = client.wait(job, progress=False, poll=0.05, timeout=300)
    assert st["status"] == "successful", st
    stack = load_stack_npz(client.download(job, base / f"{job}.npz"))
    assert [p.z for p in stack.planes] == z  # stack.npz: the planes in the order requested
    unit = stack_unit(stack.meta)
    rendered = {p.z: _png_pixels(_png_bytes(render_plane(p, k, unit)))
                for k, p in enumerate(stack.planes)}
    assert len({r.tobytes() for r in rendered.values()}) == len(z)  # the planes tell apart

    doc = client.results(job)
    previews = doc["previews"]
    assert [p["z"] for p in previews] == sorted(z), previews
    names = [p["href"].rsplit("/", 1)[1] for p in previews]
    assert names == [f"preview-{k:04d}.png" for k in range(len(z))], names
    for link in previews:
        r = requests.get(link["href"], headers=auth(tok), timeout=120)
        assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text[:300]
        got = _png_pixels(r.content)
        shows = [zz for zz, img in rendered.items()
                 if img.shape == got.shape and np.array_equal(img, got)]
        assert shows == [link["z"]], (f"{link['href']} is labelled z = {link['z']} but shows "
                                      f"the plane(s) at z = {shows}")


def _png_bytes(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


# -- a chunked body of many small chunks -----------------------------------------------------
def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


def _read_answer(s: socket.socket, got: bytes, seconds: float = 30.0) -> bytes:
    """What the server answers on ``s`` (read until it closes, the answer's body is complete,
    or ``seconds`` pass)."""
    deadline = time.monotonic() + seconds
    s.settimeout(0.5)
    while time.monotonic() < deadline:
        head, sep, rest = got.partition(b"\r\n\r\n")
        if sep:
            length = [ln.split(b":", 1)[1] for ln in head.split(b"\r\n")
                      if ln.lower().startswith(b"content-length:")]
            if length and len(rest) >= int(length[0]):
                return got
        try:
            data = s.recv(65536)
        except TimeoutError:
            continue
        except OSError:
            return got
        if not data:
            return got
        got += data
    raise AssertionError(f"no complete answer within {seconds} s (got {got[:300]!r})")


def _chunked_post(url: str, token: str, total: int) -> tuple[int, dict | None, int]:
    """POST ``total`` bytes of spaces to the JSON route as ``CHUNK``-byte chunks
    (Transfer-Encoding: chunked, no Content-Length), watching for an early answer between
    chunks; ``(status, JSON body or None, bytes sent)``."""
    s = _connect(url)
    got, sent = b"", 0
    try:
        s.sendall((f"POST {JSON_ROUTE} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                   f"Authorization: Bearer {token}\r\nTransfer-Encoding: chunked\r\n\r\n")
                  .encode())
        chunk = b"%x\r\n%s\r\n" % (CHUNK, b" " * CHUNK)
        with contextlib.suppress(OSError):  # the server may stop reading once it answered
            while sent < total:
                s.sendall(chunk)
                sent += CHUNK
                if sent % (64 * CHUNK) == 0 and select.select([s], [], [], 0)[0]:
                    break  # answered already: stop sending (and read the answer below)
            else:
                s.sendall(b"0\r\n\r\n")
        got = _read_answer(s, got)
    finally:
        s.close()
    assert got.startswith(b"HTTP/1.1 "), got[:300]
    status = int(got.split(b" ", 2)[1])
    payload = got.partition(b"\r\n\r\n")[2]
    try:
        doc = json.loads(payload)
    except ValueError:
        doc = None
    return status, doc, sent


def test_a_chunked_body_of_many_small_chunks_is_counted_whole_against_the_limit(svc):
    """4096 chunks of 1 KiB (4 MiB, four times the 1 MiB limit; no chunk anywhere near it)
    are answered 413 body-too-large, a problem naming the limit; the same chunks adding up to
    less than the limit reach the application (which finds spaces are not JSON)."""
    srv, tok = svc["srv"], svc["tok"]
    limit = LIMIT_KIB << 10
    status, doc, sent = _chunked_post(srv.url, tok, 4 * limit)
    assert status == 413, (status, doc)
    assert doc is not None and doc["type"].endswith("body-too-large"), doc
    assert doc.get("max_bytes") == limit and str(limit) in doc["detail"], doc
    assert sent > limit
    status, doc, sent = _chunked_post(srv.url, tok, limit // 2)
    assert status in (400, 422), (status, doc)
    assert sent == limit // 2


# -- live acquisitions and the reservations of the others --------------------------------------
def test_a_live_acquisition_is_refused_when_the_owners_other_reservations_leave_no_quota(
        tmp_path, rng):
    """Quota for two and a half acquisitions, nothing stored yet: a user's two acquisitions
    receiving frames are created; a third is refused 413 quota-exceeded (its dataset fits the
    quota alone, not beside the other two's reservations); another user with the same quota
    creates one; once the first user discards one of theirs, their new one is created."""
    data = tmp_path / "data"
    alice, bob = auth(make_token(data, "alice")), auth(make_token(data, "bob"))
    reserved = charge(*layouts_of(LiveRequest(**geometry())))  # what one acquisition reserves
    quota = 2 * reserved + reserved // 2
    with Server(data, "--quota-gib", repr(quota / GiB), "--min-free-gib", "0",
                workers=0) as srv:
        mine = []
        for _ in range(2):
            r = requests.post(srv.url + "/live", json=geometry(), headers=alice, timeout=60)
            assert r.status_code == 201, r.text
            mine.append(r.json()["id"])
            a, b = frames(rng, 16)
            r = requests.post(f"{srv.url}/live/{mine[-1]}/frames", data=body(a, b),
                              headers={**alice, **OCTET}, timeout=60)
            assert r.status_code in (200, 202), r.text
        for acq in mine:  # both still receiving frames: their quota is reserved
            r = requests.get(f"{srv.url}/live/{acq}", headers=alice, timeout=60)
            assert r.status_code == 200 and r.json()["state"] == "receiving", r.text

        r = requests.post(srv.url + "/live", json=geometry(), headers=alice, timeout=60)
        doc = is_problem(r, 413, "quota-exceeded")
        assert "promised to live acquisitions" in doc["detail"], doc
        r = requests.get(srv.url + "/live", headers=alice, timeout=60)
        assert r.status_code == 200, r.text
        listed = {a["id"]: a["state"] for a in r.json()["live"]}
        assert listed == {acq: "receiving" for acq in mine}, listed  # nothing half-created

        r = requests.post(srv.url + "/live", json=geometry(), headers=bob, timeout=60)
        assert r.status_code == 201, r.text  # bob's quota is his own

        r = requests.delete(f"{srv.url}/live/{mine[0]}", headers=alice, timeout=60)
        assert r.status_code == 204, r.text
        r = requests.post(srv.url + "/live", json=geometry(), headers=alice, timeout=60)
        assert r.status_code == 201, r.text  # the discarded one's reservation is released
