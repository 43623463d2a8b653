"""tus 1.0 at /uploads against a real server: protocol answers, every bad upload refused with a
specific 4xx problem, a dropped connection and a server crash resumed, expiry, termination."""

from __future__ import annotations

import base64
import hashlib
import io
import socket
import time

import h5py
import numpy as np
import pytest
import requests

from cpi_cl.clients.client import Client, ServiceError
from tests.server_fixtures import Server, auth, dataset_file, make_token

TUS = {"Tus-Resumable": "1.0.0"}
MiB = 1 << 20


def meta(**kv: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in kv.items())


def create(url: str, tok: str, length: int, **kv: str) -> requests.Response:
    return requests.post(f"{url}/uploads", headers={**TUS, **auth(tok), "Upload-Length":
                                                    str(length), "Upload-Metadata": meta(**kv)})


def patch(loc: str, tok: str, offset: int, data: bytes, **headers: str) -> requests.Response:
    h = {**TUS, **auth(tok), "Upload-Offset": str(offset),
         "Content-Type": "application/offset+octet-stream", **headers}
    return requests.patch(loc, data=data, headers=h)


def head(loc: str, tok: str) -> requests.Response:
    return requests.head(loc, headers={**TUS, **auth(tok)})


def b64sha(data: bytes, alg: str = "sha256") -> str:
    return f"{alg} " + base64.b64encode(hashlib.new(alg, data).digest()).decode()


def assert_problem(r: requests.Response, status: int, kind: str) -> None:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["status"] == status and body["type"].endswith(kind), body
    assert body["detail"]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    base = tmp_path_factory.mktemp("tus")
    data = base / "data"
    tokens = {u: make_token(data, u) for u in ("alice", "bob")}
    # 1 MiB uploads at most, 1.5 MiB per user; no workers: only uploads are tested here
    with Server(data, "--max-upload-gib", str(1 / 1024), "--quota-gib", str(1.5 / 1024),
                "--request-timeout", "1.5", workers=0) as srv:
        path, _ = dataset_file(base, 12)
        yield {"srv": srv, "url": srv.url, "tok": tokens["alice"], "bob": tokens["bob"],
               "base": base, "file": path, "bytes": path.read_bytes()}


def test_options_discovery(env):
    r = requests.options(f"{env['url']}/uploads")
    assert r.status_code == 204
    assert r.headers["tus-version"] == "1.0.0" and r.headers["tus-resumable"] == "1.0.0"
    ext = set(r.headers["tus-extension"].split(","))
    assert {"creation", "termination", "checksum", "expiration"} <= ext
    assert "sha256" in r.headers["tus-checksum-algorithm"].split(",")
    assert int(r.headers["tus-max-size"]) == MiB


def test_chunked_upload_with_checksums_registers_the_dataset(env):
    url, tok, data = env["url"], env["tok"], env["bytes"]
    r = create(url, tok, len(data), filename="g.npz", sha256=hashlib.sha256(data).hexdigest())
    assert r.status_code == 201 and r.headers["tus-resumable"] == "1.0.0"
    assert "upload-expires" in {k.lower() for k in r.headers}
    loc = r.headers["location"]
    offset = 0
    for start in range(0, len(data), 50_000):
        chunk = data[start:start + 50_000]
        p = patch(loc, tok, offset, chunk, **{"Upload-Checksum": b64sha(chunk)})
        assert p.status_code == 204, p.text
        offset = int(p.headers["upload-offset"])
        assert offset == start + len(chunk)
    h = head(loc, tok)
    assert h.status_code == 200 and h.headers["cache-control"] == "no-store"
    assert int(h.headers["upload-offset"]) == int(h.headers["upload-length"]) == len(data)
    d = requests.get(f"{url}/datasets/{loc.rsplit('/', 1)[1]}", headers=auth(tok)).json()
    assert d["shape"] == [12, 12, 12, 12] and d["sha256"] == hashlib.sha256(data).hexdigest()


def test_protocol_errors(env):
    url, tok, data = env["url"], env["tok"], env["bytes"]
    r = requests.post(f"{url}/uploads", headers={**auth(tok), "Upload-Length": "10",
                                                 "Upload-Metadata": meta(filename="a.npz")})
    assert_problem(r, 412, "unsupported-tus-version")
    assert r.headers["tus-version"] == "1.0.0"
    r = requests.post(f"{url}/uploads", headers={**TUS, **auth(tok),
                                                 "Upload-Metadata": meta(filename="a.npz")})
    assert_problem(r, 400, "invalid-header")
    assert_problem(create(url, tok, 2 * MiB, filename="big.npz"), 413, "upload-too-large")
    assert_problem(create(url, tok, 100), 400, "invalid-metadata")  # no filename
    assert_problem(create(url, tok, 100, filename="notes.txt"), 400, "invalid-metadata")
    assert_problem(create(url, tok, 100, filename="g.npy"), 400, "invalid-metadata")  # pitches
    for bad in ("0", "-1", "0.2,0", "-0.0"):  # declared pitches that no dataset can have
        r = create(url, tok, 100, filename="g.npy", pitch_a=bad, pitch_b="0.2")
        assert_problem(r, 400, "invalid-metadata")
        assert "pitch_a must be positive" in r.json()["detail"], r.json()
    r = requests.post(f"{url}/uploads", headers={**TUS, **auth(tok), "Upload-Length": "9",
                                                 "Upload-Metadata": "filename %%%"})
    assert_problem(r, 400, "invalid-metadata")

    loc = create(url, tok, len(data), filename="g.npz").headers["location"]
    assert_problem(patch(loc, tok, 0, data[:10], **{"Content-Type": "text/plain"}), 415,
                   "unsupported-media-type")
    assert patch(loc, tok, 0, data[:1000]).status_code == 204
    r = patch(loc, tok, 0, data[:1000])
    assert_problem(r, 409, "offset-mismatch")
    assert r.headers["upload-offset"] == "1000"
    r = patch(loc, tok, 1000, data[1000:2000], **{"Upload-Checksum": b64sha(b"other bytes")})
    assert_problem(r, 460, "checksum-mismatch")
    assert head(loc, tok).headers["upload-offset"] == "1000"  # the bad chunk was not kept
    r = patch(loc, tok, 1000, data[1000:2000], **{"Upload-Checksum": "crc32 AAAA"})
    assert_problem(r, 400, "unsupported-checksum-algorithm")
    r = patch(loc, tok, 1000, data[1000:2000], **{"Upload-Checksum": b64sha(data[1000:2000],
                                                                            "sha1")})
    assert r.status_code == 204 and r.headers["upload-offset"] == "2000"
    assert_problem(patch(loc, tok, 2000, data[2000:] + b"extra"), 400, "exceeds-upload-length")
    assert head(loc, tok).headers["upload-offset"] == "2000"
    # other users and bad tokens
    assert head(loc, env["bob"]).status_code == 404
    assert_problem(patch(loc, env["bob"], 2000, data[2000:]), 404, "no-such-upload")
    assert_problem(patch(loc, None, 2000, data[2000:]), 401, "unauthorized")
    r = patch(loc, "cpi_000000000000_wrong", 2000, data[2000:])
    assert_problem(r, 401, "unauthorized")
    assert "invalid_token" in r.headers["www-authenticate"]
    # termination
    d = requests.delete(loc, headers={**TUS, **auth(tok)})
    assert d.status_code == 204
    assert head(loc, tok).status_code == 404
    assert_problem(patch(loc, tok, 2000, data[2000:]), 404, "no-such-upload")


def _rejected(env, filename: str, payload: bytes, status: int, kind: str, **kv: str) -> None:
    """Upload ``payload`` whole; the last PATCH is refused and nothing is registered."""
    url, tok = env["url"], env["tok"]
    r = create(url, tok, len(payload), filename=filename, **kv)
    assert r.status_code == 201, r.text
    loc = r.headers["location"]
    assert_problem(patch(loc, tok, 0, payload), status, kind)
    uid = loc.rsplit("/", 1)[1]
    assert head(loc, tok).status_code == 410
    assert_problem(requests.get(f"{url}/datasets/{uid}", headers=auth(tok)), 404,
                   "no-such-dataset")
    listed = requests.get(f"{url}/datasets", headers=auth(tok)).json()["datasets"]
    assert uid not in [d["id"] for d in listed]
    data_dir = env["srv"].data_dir
    assert not (data_dir / "datasets" / uid).exists()
    assert not (data_dir / "uploads" / f"{uid}.part").exists()


def test_whole_file_checksum_mismatch_registers_nothing(env):
    _rejected(env, "g.npz", env["bytes"], 460, "checksum-mismatch",
              sha256=hashlib.sha256(b"something else").hexdigest())


def test_headers_that_lie_about_the_size_register_nothing(env):
    buf = io.BytesIO()
    np.save(buf, np.zeros((8, 8, 8, 8), np.float32))
    npy = buf.getvalue()
    lying = npy.replace(b"(8, 8, 8, 8)", b"(9, 8, 8, 8)")
    assert len(lying) == len(npy)
    _rejected(env, "g.npy", lying, 422, "invalid-dataset", pitch_a="0.2", pitch_b="0.2")
    truncated = env["bytes"][: len(env["bytes"]) - 300]  # the zip's directory is cut off
    _rejected(env, "g.npz", truncated, 422, "invalid-dataset")
    h5 = env["base"] / "g.h5"
    with h5py.File(h5, "w") as f:
        f["gamma"] = np.ones((6, 6, 6, 6), np.float32)
        f.attrs["pitch_a"] = 0.2
        f.attrs["pitch_b"] = 0.2
    _rejected(env, "g.h5", h5.read_bytes()[:-2000], 422, "invalid-dataset")
    # a zero pitch is no geometry: refused at creation, before any byte or quota is taken
    r = create(env["url"], env["tok"], 128, filename="g.npy", pitch_a="0.2", pitch_b="0")
    assert_problem(r, 400, "invalid-metadata")


def test_quota_counts_uploads_in_progress_and_termination_frees_it(env):
    url, tok = env["url"], env["bob"]
    first = create(url, tok, MiB, filename="a.npz")
    assert first.status_code == 201
    assert_problem(create(url, tok, MiB // 2 + 200_000, filename="b.npz"), 413, "quota-exceeded")
    assert requests.delete(first.headers["location"], headers={**TUS, **auth(tok)}).status_code \
        == 204
    assert create(url, tok, MiB // 2 + 200_000, filename="b.npz").status_code == 201


def test_dropped_connection_keeps_the_bytes_received(env):
    url, tok, data = env["url"], env["tok"], env["bytes"]
    loc = create(url, tok, len(data), filename="g.npz").headers["location"]
    path = loc.split(str(env["srv"].port), 1)[1]
    sent = 40_000
    with socket.create_connection(("127.0.0.1", env["srv"].port)) as s:
        s.sendall((f"PATCH {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nTus-Resumable: 1.0.0\r\n"
                   f"Authorization: Bearer {tok}\r\nUpload-Offset: 0\r\n"
                   "Content-Type: application/offset+octet-stream\r\n"
                   f"Content-Length: {len(data)}\r\n\r\n").encode() + data[:sent])
        time.sleep(0.3)
    offset = 0
    for _ in range(50):
        offset = int(head(loc, tok).headers["upload-offset"])
        if offset:
            break
        time.sleep(0.1)
    assert offset == sent
    r = patch(loc, tok, offset, data[offset:])
    assert r.status_code == 204 and int(r.headers["upload-offset"]) == len(data)
    uid = loc.rsplit("/", 1)[1]
    d = requests.get(f"{url}/datasets/{uid}", headers=auth(tok)).json()
    assert d["sha256"] == hashlib.sha256(data).hexdigest()


def test_a_stalled_body_times_out_with_408_and_keeps_its_bytes(env):
    url, tok, data = env["url"], env["tok"], env["bytes"]
    loc = create(url, tok, len(data), filename="g.npz").headers["location"]
    path = loc.split(str(env["srv"].port), 1)[1]
    with socket.create_connection(("127.0.0.1", env["srv"].port), timeout=10) as s:
        s.sendall((f"PATCH {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nTus-Resumable: 1.0.0\r\n"
                   f"Authorization: Bearer {tok}\r\nUpload-Offset: 0\r\n"
                   "Content-Type: application/offset+octet-stream\r\n"
                   f"Content-Length: {len(data)}\r\n\r\n").encode() + data[:5000])
        t0 = time.monotonic()
        answer = s.recv(65536).decode(errors="replace")
        waited = time.monotonic() - t0
    assert answer.startswith("HTTP/1.1 408"), answer[:200]
    assert "application/problem+json" in answer and "upload-offset: 5000" in answer.lower()
    assert 1.2 < waited < 8
    assert head(loc, tok).headers["upload-offset"] == "5000"


def test_upload_resumes_after_a_server_crash(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "carol")
    path, _ = dataset_file(tmp_path, 16)
    store = tmp_path / "urls.json"
    with Server(data, workers=0) as srv:
        uid = Client(srv.url, tok, url_store=store).upload(path, chunk_size=32 << 10,
                                                           stop_at=100_000)
        srv.kill()  # SIGKILL: no shutdown hooks
        srv.start()
        r = head(f"{srv.url}/uploads/{uid}", tok)
        assert 0 < int(r.headers["upload-offset"]) <= 100_000
        assert Client(srv.url, tok, url_store=store).upload(path, chunk_size=32 << 10) == uid
        d = Client(srv.url, tok).dataset(uid)
        assert d["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_expired_uploads_are_gone(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "dave")
    with Server(data, "--upload-expiry-hours", str(1.5 / 3600), workers=0) as srv:
        r = create(srv.url, tok, 1000, filename="g.npz")
        loc = r.headers["location"]
        assert patch(loc, tok, 0, b"x" * 10).status_code == 204
        time.sleep(1.7)
        assert head(loc, tok).status_code == 410
        assert_problem(patch(loc, tok, 10, b"y" * 10), 410, "upload-expired")
        assert not (data / "uploads" / f"{loc.rsplit('/', 1)[1]}.part").exists()


def test_free_disk_check(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "erin")
    admin = make_token(data, "ops", admin=True)  # /readyz names the failed check to admins
    with Server(data, "--min-free-gib", "1000000", workers=0, ready="/livez") as srv:
        assert requests.get(srv.url + "/readyz").json() == {"status": "not ready"}
        assert requests.get(srv.url + "/readyz", headers=auth(admin)).json()["checks"]["disk"][
            "ok"] is False
        assert_problem(create(srv.url, tok, 1000, filename="g.npz"), 413, "insufficient-storage")
        with pytest.raises(ServiceError) as exc:
            Client(srv.url, tok, url_store=tmp_path / "u.json").upload(dataset_file(tmp_path,
                                                                                    8)[0])
        assert exc.value.status == 413
