"""The HTTP layer under attack, against a real ``cpi-cl serve`` on
127.0.0.1: bodies too large (chunked too), slow heads and bodies, a descriptor flood under a low
RLIMIT_NOFILE, a forged Host, private files, token expiry and revocation, /metrics and /readyz,
the page's security headers, and problem details that never show the server's folders.

Every wait is bounded; "closed within N s" bounds are generous (the deadlines are 1 s)."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import resource
import socket
import stat
import time

import requests

from cpi_cl.clients.client import Client
from tests.server_fixtures import (
    MODEL,
    Server,
    auth,
    cli,
    dataset_file,
    inputs,
    make_token,
    wait_until,
)

TUS = {"Tus-Resumable": "1.0.0"}
JSON_ROUTE = "/processes/refocus/execution"


def _token(data, user: str, *flags: str) -> str:
    """A token from ``cpi-cl token create`` with extra flags (its last output line)."""
    r = cli("token", "create", "--user", user, "--data-dir", str(data), *flags)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


def _closed_within(sock: socket.socket, seconds: float, trickle: bytes | None = None,
                   every: float = 0.2) -> tuple[bool, bytes]:
    """Whether the server closed ``sock`` within ``seconds`` (sending one byte of ``trickle``
    every ``every`` s meanwhile), and what it answered before closing."""
    got = b""
    sock.settimeout(every)
    deadline = time.monotonic() + seconds
    k = 0
    while time.monotonic() < deadline:
        try:
            if trickle is not None:
                sock.sendall(trickle[k % len(trickle):k % len(trickle) + 1])
                k += 1
            data = sock.recv(65536)
        except TimeoutError:
            continue
        except OSError:  # reset by the server
            return True, got
        if not data:
            return True, got
        got += data
    return False, got


def _status(raw: bytes) -> int:
    return int(raw.split(b" ", 2)[1]) if raw.startswith(b"HTTP/1.1 ") else 0


def _chunked_post(url: str, path: str, total: int, token: str | None) -> int:
    """POST ``total`` bytes in 64 KiB chunks (Transfer-Encoding: chunked); the status."""
    s = _connect(url)
    head = (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            "Transfer-Encoding: chunked\r\n"
            + (f"Authorization: Bearer {token}\r\n" if token else "") + "\r\n")
    s.sendall(head.encode())
    with contextlib.suppress(OSError):  # the server may stop reading once it has answered
        for start in range(0, total, 65536):
            chunk = b" " * min(65536, total - start)
            s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
        s.sendall(b"0\r\n\r\n")
    closed, got = _closed_within(s, 30)
    s.close()
    return _status(got)


# -- finding 5: a streaming body limit on every route ------------------------------------------
def test_chunked_bodies_past_the_limit_are_refused_413(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "ana")
    with Server(data, "--max-json-kib", "64", workers=0) as srv:
        for total in (1 << 20, 8 << 20):  # chunked: no Content-Length to refuse up front
            assert _chunked_post(srv.url, JSON_ROUTE, total, tok) == 413
        r = requests.post(srv.url + JSON_ROUTE, headers=auth(tok), data=b" " * (65 << 10))
        assert r.status_code == 413 and r.json()["type"].endswith("body-too-large")
        # under the limit the body reaches the application (which finds it is not JSON)
        assert _chunked_post(srv.url, JSON_ROUTE, 1 << 15, tok) in (400, 422)
        # a tus PATCH is not held to the JSON limit: 200 KiB in one chunked PATCH
        path, _ = dataset_file(tmp_path, 16)
        blob = path.read_bytes()
        assert len(blob) > (64 << 10)
        meta = "filename " + base64.b64encode(b"g.npz").decode()
        r = requests.post(srv.url + "/uploads", headers={
            **TUS, **auth(tok), "Upload-Length": str(len(blob)), "Upload-Metadata": meta})
        assert r.status_code == 201
        r = requests.patch(r.headers["location"], data=iter([blob[:70000], blob[70000:]]),
                           headers={**TUS, **auth(tok), "Upload-Offset": "0",
                                    "Content-Type": "application/offset+octet-stream"})
        assert r.status_code == 204 and int(r.headers["upload-offset"]) == len(blob)


# -- finding 7: slow clients ------------------------------------------------------------------
def test_slow_heads_and_idle_connections_are_closed_after_the_header_deadline(tmp_path):
    with Server(tmp_path / "data", "--no-auth", "--header-timeout", "1", workers=0) as srv:
        idle = _connect(srv.url)  # connects, sends nothing
        slow = _connect(srv.url)  # a head at 5 bytes/s that never ends
        slow.sendall(b"GET /livez HTTP/1.1\r\n")
        assert _closed_within(idle, 30)[0], "an idle connection stayed open"
        assert _closed_within(slow, 30, trickle=b"X-Slow: aaaaaaaa\r\n")[0], \
            "a slow request head stayed open"
        # a prompt client on a kept-alive connection is not affected
        with requests.Session() as s:
            for _ in range(3):
                assert s.get(srv.url + "/livez").status_code == 200


def test_slow_bodies_are_answered_408_and_closed(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "ana")
    with Server(data, "--body-timeout", "1", "--min-body-rate", "1000", workers=0) as srv:
        for framing in ("Content-Length: 1000", "Transfer-Encoding: chunked"):
            s = _connect(srv.url)
            s.sendall(f"POST {JSON_ROUTE} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {tok}\r\n"
                      f"Content-Type: application/json\r\n{framing}\r\n\r\n".encode())
            trickle = b" " if "Length" in framing else b"1\r\n \r\n"
            closed, got = _closed_within(s, 30, trickle=trickle)
            s.close()
            assert closed, f"a slow body ({framing}) held its connection"
            assert _status(got) == 408, got[:200]
        # a slow tus PATCH too; the bytes that did arrive stay, and the upload resumes
        path, _ = dataset_file(tmp_path, 16)
        blob = path.read_bytes()
        meta = "filename " + base64.b64encode(b"g.npz").decode()
        loc = requests.post(srv.url + "/uploads", headers={
            **TUS, **auth(tok), "Upload-Length": str(len(blob)),
            "Upload-Metadata": meta}).headers["location"]
        s = _connect(srv.url)
        s.sendall((f"PATCH {loc.split(srv.url, 1)[1]} HTTP/1.1\r\nHost: x\r\n"
                   f"Authorization: Bearer {tok}\r\nTus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\n"
                   f"Content-Type: application/offset+octet-stream\r\n"
                   f"Content-Length: {len(blob)}\r\n\r\n").encode())
        closed, got = _closed_within(s, 30, trickle=blob[:200])
        s.close()
        assert closed and _status(got) == 408, got[:200]

        def resume() -> requests.Response | None:
            """Once the slow PATCH let go of the upload: the rest from HEAD's offset."""
            h = requests.head(loc, headers={**TUS, **auth(tok)})
            at = int(h.headers["upload-offset"])
            assert at <= 200  # no more than was sent
            r = requests.patch(loc, data=blob[at:], headers={
                **TUS, **auth(tok), "Upload-Offset": str(at),
                "Content-Type": "application/offset+octet-stream"})
            return None if r.status_code in (409, 423) else r

        r = wait_until(resume, timeout=30, interval=0.2, what="the upload to resume")
        assert r.status_code == 204, r.text


def test_many_slow_clients_under_a_low_descriptor_limit_leave_livez_answering(tmp_path):
    def low_limit() -> None:  # soft and hard: the server cannot raise it back
        hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
        n = 256 if hard == resource.RLIM_INFINITY else min(256, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))

    with Server(tmp_path / "data", "--no-auth", workers=0, preexec_fn=low_limit) as srv:
        socks = []
        try:
            for _ in range(300):  # more than the server has descriptors
                s = _connect(srv.url)
                s.sendall(b"GET /livez HTTP/1.1\r\nHo")
                socks.append(s)
            r = wait_until(lambda: _livez(srv.url), timeout=30, what="/livez to answer")
            assert r.status_code == 200
            assert srv.proc.poll() is None
        finally:
            for s in socks:
                s.close()
    assert "Too many open files" not in srv.tail(400)


def _livez(url: str) -> requests.Response | None:
    try:
        return requests.get(url + "/livez", timeout=5)
    except requests.RequestException:
        return None


# -- finding 10: links never from Host ---------------------------------------------------------
def test_links_and_location_never_come_from_the_host_header(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "ana")
    path, _ = dataset_file(tmp_path, 8)
    evil = {"Host": "evil.example", "X-Forwarded-Host": "evil.example",
            "X-Forwarded-Proto": "https"}
    with Server(data, workers=0) as srv:
        dataset = Client(srv.url, tok).upload(path, resume=False)
        r = requests.post(srv.url + JSON_ROUTE, headers={**auth(tok), **evil},
                          json=inputs(dataset, [190.0]))
        assert r.status_code == 201
        assert r.headers["location"].startswith(srv.url + "/jobs/")
        meta = "filename " + base64.b64encode(b"g.npz").decode()
        r = requests.post(srv.url + "/uploads", headers={**TUS, **auth(tok), **evil,
                                                         "Upload-Length": "10",
                                                         "Upload-Metadata": meta})
        assert r.headers["location"].startswith(srv.url + "/uploads/")
        for p in ("/processes", "/jobs", "/datasets"):
            assert "evil.example" not in requests.get(srv.url + p, headers={**auth(tok),
                                                                           **evil}).text
    public = "https://cpi.example.org/lab"
    with Server(data, "--public-url", public + "/", workers=0) as srv:
        r = requests.post(srv.url + JSON_ROUTE, headers={**auth(tok), **evil},
                          json=inputs(dataset, [190.0]))
        assert r.headers["location"].startswith(public + "/jobs/")
        assert requests.get(srv.url + "/processes").json()["links"][0]["href"] \
            == public + "/processes"
    with Server(data, "--trusted-proxy", "127.0.0.1", workers=0) as srv:
        r = requests.get(srv.url + "/processes", headers={"X-Forwarded-Host": "cpi.example.org",
                                                          "X-Forwarded-Proto": "https"})
        assert r.json()["links"][0]["href"] == "https://cpi.example.org/processes"
        r = requests.get(srv.url + "/processes", headers={"X-Forwarded-Host": "a b/c",
                                                          "X-Forwarded-Proto": "https"})
        assert r.json()["links"][0]["href"] == srv.url + "/processes"


# -- finding 10: private files -------------------------------------------------------------------
def test_the_data_dir_and_everything_in_it_are_private(tmp_path):
    data = tmp_path / "data"
    old = os.umask(0o022)  # the usual login umask, inherited by the CLI and the server
    try:
        data.mkdir(mode=0o755)
        os.chmod(data, 0o755)
        tok = make_token(data, "ana")
        path, _ = dataset_file(tmp_path, 8)
        with Server(data, workers=1) as srv:
            c = Client(srv.url, tok)
            job = c.submit(c.upload(path, resume=False), optics=MODEL, z=[190.0, 195.0])
            assert c.wait(job, progress=False, timeout=240)["status"] == "successful"
    finally:
        os.umask(old)
    loose = []
    for root, dirs, files in os.walk(data):
        for name in [*dirs, *files]:
            p = os.path.join(root, name)
            mode = stat.S_IMODE(os.lstat(p).st_mode)
            if mode & 0o077:
                loose.append(f"{os.path.relpath(p, data)} {oct(mode)}")
    assert stat.S_IMODE(os.stat(data).st_mode) == 0o700
    assert not loose, loose
    assert {f.name for f in data.iterdir()} >= {"store.sqlite", "datasets", "jobs"}


# -- finding 10: token expiry, listing, revocation -----------------------------------------------
def test_tokens_expire_and_are_listed_and_revoked_through_the_cli(tmp_path):
    data = tmp_path / "data"
    short = _token(data, "ana", "--expires-in", "3s")
    ana = make_token(data, "ana")
    ana2 = make_token(data, "ana")
    ben = make_token(data, "ben")
    ids = {t: t.split("_")[1] for t in (short, ana, ana2, ben)}
    with Server(data, workers=0) as srv:
        def status(tok: str) -> int:
            return requests.get(srv.url + "/jobs", headers=auth(tok)).status_code

        assert status(ana) == 200 and status(ben) == 200
        wait_until(lambda: status(short) == 401, timeout=30, what="the 3 s token to expire")
        r = cli("token", "revoke", ids[ana], "--data-dir", str(data))
        assert r.returncode == 0, r.stderr
        assert status(ana) == 401 and status(ana2) == 200
        listed = cli("token", "list", "--data-dir", str(data)).stdout
        state = {line.split()[0]: line.split()[-1] for line in listed.splitlines()[1:]}
        assert state == {ids[short]: "expired", ids[ana]: "revoked", ids[ana2]: "active",
                         ids[ben]: "active"}
        r = cli("token", "revoke", "--user", "ana", "--data-dir", str(data))
        assert r.returncode == 0 and "revoked 2 token" in r.stdout  # ana2 and the expired one
        assert status(ana2) == 401 and status(ben) == 200
        r = cli("token", "revoke", "nosuchtoken", "--data-dir", str(data))
        assert r.returncode == 2 and "no token" in r.stderr
        assert r.stderr.count("\n") == 1  # a message, not a traceback
        r = cli("token", "create", "--user", "x", "--expires-in", "0s", "--data-dir", str(data))
        assert r.returncode == 2
        assert "ben" in cli("token", "list", "--user", "ben", "--data-dir", str(data)).stdout
        assert "ana" not in cli("token", "list", "--user", "ben", "--data-dir",
                                str(data)).stdout


def test_a_store_from_before_token_expiry_is_migrated(tmp_path):
    """A store whose tokens table has no expires/scope columns keeps its tokens working."""
    import sqlite3

    from cpi_cl.server.store import SCHEMA

    data = tmp_path / "data"
    data.mkdir()
    db = sqlite3.connect(data / "store.sqlite")
    db.executescript(SCHEMA)
    assert "expires" not in {r[1] for r in db.execute("PRAGMA table_info(tokens)")}
    db.close()
    tok = make_token(data, "ana")
    with Server(data, workers=0) as srv:
        assert requests.get(srv.url + "/jobs", headers=auth(tok)).status_code == 200
    assert cli("token", "list", "--data-dir", str(data)).returncode == 0


# -- finding 10: /metrics, /readyz ---------------------------------------------------------------
def test_metrics_need_a_token_and_readyz_says_only_ready(tmp_path):
    data = tmp_path / "data"
    user = make_token(data, "ana")
    admin = make_token(data, "boss", admin=True)
    scraper = _token(data, "prometheus", "--metrics")
    with Server(data, workers=0) as srv:
        m = srv.url + "/metrics"
        assert requests.get(m).status_code == 401
        assert requests.get(m, headers=auth(user)).status_code == 403
        for tok in (admin, scraper):
            r = requests.get(m, headers=auth(tok))
            assert r.status_code == 200 and "cpi_cl" in r.text
        # a metrics token opens nothing else
        assert requests.get(srv.url + "/jobs", headers=auth(scraper)).status_code == 403
        assert requests.get(srv.url + "/readyz").json() == {"status": "ready"}
        assert requests.get(srv.url + "/readyz", headers=auth(user)).json() == {"status": "ready"}
        assert "checks" in requests.get(srv.url + "/readyz", headers=auth(admin)).json()
    with Server(data, "--metrics-public", workers=0) as srv:
        assert requests.get(srv.url + "/metrics").status_code == 200


# -- finding 10: the page ----------------------------------------------------------------------
def test_every_answer_carries_the_security_headers(tmp_path):
    with Server(tmp_path / "data", "--no-auth", workers=0) as srv:
        for p in ("/", "/static/app.js", "/livez", "/jobs", "/no/such/page"):
            h = requests.get(srv.url + p).headers
            assert h["x-frame-options"] == "DENY", p
            assert h["x-content-type-options"] == "nosniff", p
            assert h["referrer-policy"] == "no-referrer", p
            csp = h["content-security-policy"]
            assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp, p
        assert "localStorage.setItem(\"cpi-token\"" not in requests.get(
            srv.url + "/static/app.js").text


# -- finding 10: no absolute server paths in errors ----------------------------------------------
def test_problem_details_never_show_the_servers_folders(tmp_path):
    from cpi_cl.server.problems import Problem, hide_path

    root = tmp_path / "srv" / "data"
    hide_path(root, "<data-dir>")
    body = Problem(422, "x", f"cannot read {root}/datasets/abc/g.npz", where=str(root)).body()
    assert str(root) not in str(body) and "<data-dir>/datasets/abc/g.npz" in body["detail"]
    data = tmp_path / "data"
    tok = make_token(data, "ana")
    with Server(data, "--shared-root", str(data), workers=0) as srv:
        answers = []
        for p in ("store.sqlite", str(data / "store.sqlite"), "jobs", str(data / "nope.npz"),
                  "../../etc/passwd"):
            answers.append(requests.post(srv.url + "/datasets", headers=auth(tok),
                                         json={"path": p}))
        meta = "filename " + base64.b64encode(b"g.h5").decode()
        loc = requests.post(srv.url + "/uploads", headers={
            **TUS, **auth(tok), "Upload-Length": "64",
            "Upload-Metadata": meta}).headers["location"]
        answers.append(requests.patch(loc, data=os.urandom(64), headers={
            **TUS, **auth(tok), "Upload-Offset": "0",
            "Content-Type": "application/offset+octet-stream"}))
        for r in answers:
            assert r.status_code < 500, r.text
            assert str(data) not in r.text and os.path.realpath(data) not in r.text, r.text


# -- a tus header given twice ----------------------------------------------------------------------
def test_a_tus_header_given_twice_is_refused(tmp_path):
    """Two ``Upload-Length`` (or ``Upload-Metadata``) lines in one request: a 400 problem,
    not the first value taken."""
    import http.client
    from urllib.parse import urlsplit

    data = tmp_path / "data"
    tok = make_token(data, "ana")
    meta = "filename " + base64.b64encode(b"g.npz").decode()
    with Server(data, workers=0) as srv:
        host = urlsplit(srv.url)

        def create(headers: list[tuple[str, str]]) -> tuple[int, dict]:
            conn = http.client.HTTPConnection(host.hostname, host.port, timeout=30)
            try:
                conn.putrequest("POST", "/uploads")
                for k, v in [*TUS.items(), *auth(tok).items(), ("Content-Length", "0"),
                             *headers]:
                    conn.putheader(k, v)
                conn.endheaders()
                r = conn.getresponse()
                body = r.read()
                return r.status, json.loads(body) if body else {}
            finally:
                conn.close()

        for twice in ([("Upload-Length", "10"), ("Upload-Length", "99999")],
                      [("Upload-Length", "10"), ("Upload-Length", "10")]):
            status, problem = create([*twice, ("Upload-Metadata", meta)])
            assert status == 400 and problem["type"].endswith("invalid-header"), problem
            assert "given 2 times" in problem["detail"]
        status, problem = create([("Upload-Length", "10"), ("Upload-Metadata", meta),
                                  ("Upload-Metadata", "filename " + base64.b64encode(
                                      b"other.h5").decode())])
        assert status == 400 and "upload-metadata is given 2 times" in problem["detail"], problem
        status, _ = create([("Upload-Length", "10"), ("Upload-Metadata", meta)])
        assert status == 201  # the same request with each header once is created
