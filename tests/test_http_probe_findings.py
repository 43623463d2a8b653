"""What a security probe of the HTTP layer found, each against a real ``cpi-cl serve`` on
127.0.0.1 with raw sockets: a request that declares both ``Content-Length`` and
``Transfer-Encoding`` is refused and its connection closed (a pipelined request behind it is
never answered); requests the HTTP parser refuses are answered with problem documents; 200
event streams of a live acquisition opened and closed leave no stream behind and the process's
memory where it was; a tus PATCH that stalls commits what arrived and says so in its 408.

Every wait is bounded (socket timeouts, deadlines); nothing asserts how long anything took."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import re
import socket
import time
from pathlib import Path

import pytest
import requests

from tests.server_fixtures import Server, auth, dataset_file, make_token, wait_until
from tests.test_live import OCTET, body, frames, geometry

TUS = {"Tus-Resumable": "1.0.0"}
PROBLEM = "application/problem+json"
JSON_ROUTE = "/processes/refocus/execution"
#: how long a raw exchange may wait for the server to answer and close (a bound, not a timing)
EXCHANGE_SECONDS = 30.0
STREAMS = 200
#: memory the HTTP process may keep after the event streams closed (allocator slack, threads)
RSS_SLACK = 64 << 20


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """One server with default limits: a user and an admin (who reads /metrics)."""
    data = tmp_path_factory.mktemp("probe") / "data"
    tokens = {"user": make_token(data, "ana"), "admin": make_token(data, "boss", admin=True)}
    with Server(data, workers=0) as srv:
        yield srv, tokens


# -- raw HTTP ----------------------------------------------------------------------------------
def exchange(port: int, *pieces: bytes, seconds: float = EXCHANGE_SECONDS) -> tuple[bool, bytes]:
    """Send ``pieces`` on a fresh connection and read until the server closes it or
    ``seconds`` pass: (whether it closed, every byte it sent)."""
    got = b""
    deadline = time.monotonic() + seconds
    with socket.create_connection(("127.0.0.1", port), timeout=seconds) as s:
        with contextlib.suppress(OSError):  # the server may close before it read everything
            for p in pieces:
                s.sendall(p)
        while (left := deadline - time.monotonic()) > 0:
            s.settimeout(left)
            try:
                block = s.recv(65536)
            except TimeoutError:
                return False, got
            except OSError:  # reset by the server
                return True, got
            if not block:
                return True, got
            got += block
    return False, got


def responses(raw: bytes) -> list[tuple[int, dict[str, str], bytes]]:
    """The HTTP/1.1 responses in ``raw``, in order: (status, headers lowercased, body)."""
    out = []
    while raw:
        head, sep, rest = raw.partition(b"\r\n\r\n")
        if not sep:
            break
        lines = head.decode("latin-1").split("\r\n")
        m = re.fullmatch(r"HTTP/1\.1 (\d{3}) .*", lines[0])
        assert m, f"not a status line: {lines[0]!r}"
        headers: dict[str, str] = {}
        for line in lines[1:]:
            k, _, v = line.partition(":")
            headers[k.strip().lower()] = v.strip()
        status = int(m.group(1))
        if headers.get("transfer-encoding", "").lower() == "chunked":
            content, raw = dechunk(rest)
            out.append((status, headers, content))
            continue
        n = 0 if 100 <= status < 200 else int(headers.get("content-length", "0"))
        out.append((status, headers, rest[:n]))
        raw = rest[n:]
    return out


def dechunk(raw: bytes) -> tuple[bytes, bytes]:
    """A chunked body at the start of ``raw``: (its content, the bytes after it)."""
    content = b""
    while raw:
        size, _, raw = raw.partition(b"\r\n")
        n = int(size.split(b";")[0], 16)
        if n == 0:
            return content, raw.partition(b"\r\n")[2]
        content, raw = content + raw[:n], raw[n + 2:]
    return content, b""


def only_problem(closed: bool, raw: bytes, status: int, kind: str) -> dict:
    """``raw`` is one problem document of ``status`` and ``kind``, then the server closed."""
    got = responses(raw)
    assert len(got) == 1, [(s, b[:120]) for s, _, b in got] or raw[:300]
    code, headers, body_ = got[0]
    assert code == status, (code, body_[:300])
    assert headers["content-type"].startswith(PROBLEM), headers
    assert headers.get("connection", "").lower() == "close", headers
    assert closed, "the server kept the connection open"
    doc = json.loads(body_)
    assert doc["status"] == status and doc["type"].endswith("/" + kind), doc
    return doc


# -- Content-Length and Transfer-Encoding ---------------------------------------------------------
def test_content_length_with_transfer_encoding_is_refused_and_closed(service):
    """RFC 9112 section 6.1: a request with both framings is refused (400, problem+json) and
    its connection closed; the request pipelined behind it is never answered."""
    srv, tokens = service
    tok = f"Authorization: Bearer {tokens['user']}\r\n"
    pipelined = b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\n"
    heads = {
        "json route, CL first": f"POST {JSON_ROUTE} HTTP/1.1\r\nHost: x\r\n{tok}"
        "Content-Type: application/json\r\nContent-Length: 5\r\n"
        "Transfer-Encoding: chunked\r\n\r\n",
        "json route, TE first": f"POST {JSON_ROUTE} HTTP/1.1\r\nHost: x\r\n{tok}"
        "Transfer-Encoding: chunked\r\nContent-Length: 0\r\n"
        "Content-Type: application/json\r\n\r\n",
        "tus PATCH": f"PATCH /uploads/nosuchupload HTTP/1.1\r\nHost: x\r\n{tok}"
        "Tus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\n"
        "Content-Type: application/offset+octet-stream\r\nContent-Length: 5\r\n"
        "Transfer-Encoding: chunked\r\n\r\n",
        "no token": "POST /datasets HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n"
        "Transfer-Encoding: chunked\r\n\r\n",
    }
    too_large = (f"POST {JSON_ROUTE} HTTP/1.1\r\nHost: x\r\n{tok}Content-Length: {1 << 40}\r\n"
                 "Transfer-Encoding: chunked\r\n\r\n")
    for name, head in heads.items():
        closed, raw = exchange(srv.port, head.encode() + b"0\r\n\r\n" + pipelined)
        doc = only_problem(closed, raw, 400, "ambiguous-framing")
        assert "Content-Length" in doc["detail"], name
    # a length over the limit is refused for that (413), and closed all the same
    closed, raw = exchange(srv.port, too_large.encode() + b"0\r\n\r\n" + pipelined)
    only_problem(closed, raw, 413, "body-too-large")
    # the same pipelined pair with one framing each: both answered on one connection
    ok = (f"POST {JSON_ROUTE} HTTP/1.1\r\nHost: x\r\n{tok}Content-Type: application/json\r\n"
          "Content-Length: 2\r\nConnection: keep-alive\r\n\r\n{}").encode()
    closed, raw = exchange(srv.port, ok + pipelined.replace(b"\r\n\r\n",
                                                             b"\r\nConnection: close\r\n\r\n"))
    assert [s for s, _, _ in responses(raw)] == [422, 200] and closed


# -- requests the parser refuses -----------------------------------------------------------------
#: (name, bytes, status): refused by h11 before the application is called
BROKEN_HEADS = [
    ("request line garbage", b"\x00\x01 hello\r\n\r\n", 400),
    ("space in the target", b"GET /li vez HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("non-ascii target", "GET /lívez HTTP/1.1\r\nHost: x\r\n\r\n".encode(), 400),
    ("header name with a space", b"GET /livez HTTP/1.1\r\nHost: x\r\nBad Name: y\r\n\r\n", 400),
    ("NUL in a header", b"GET /livez HTTP/1.1\r\nHost: x\r\nX-A: a\x00b\r\n\r\n", 400),
    ("no Host", b"GET /livez HTTP/1.1\r\n\r\n", 400),
    ("two Hosts", b"GET /livez HTTP/1.1\r\nHost: x\r\nHost: y\r\n\r\n", 400),
    ("Content-Length twice", b"POST /datasets HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n"
     b"Content-Length: 3\r\n\r\n{}", 400),
    ("negative Content-Length", b"POST /datasets HTTP/1.1\r\nHost: x\r\n"
     b"Content-Length: -1\r\n\r\n", 400),
    ("unicode Content-Length", "POST /datasets HTTP/1.1\r\nHost: x\r\n"
     "Content-Length: ²\r\n\r\n".encode(), 400),
    ("Transfer-Encoding gzip", b"POST /datasets HTTP/1.1\r\nHost: x\r\n"
     b"Transfer-Encoding: gzip\r\n\r\n", 400),
    ("Transfer-Encoding twice", b"POST /datasets HTTP/1.1\r\nHost: x\r\n"
     b"Transfer-Encoding: chunked\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n", 400),
    ("head too large", b"GET /livez HTTP/1.1\r\nHost: x\r\nX-A: " + b"a" * (64 << 10), 431),
]


def test_requests_the_parser_refuses_get_problem_documents(service):
    """Not uvicorn's plain-text "Invalid HTTP request received.": a problem document (400, or
    431 for a head too large; never a 5xx for client input) with the parser's reason, the
    security headers, and the connection closed."""
    srv, _ = service
    for name, raw_request, status in BROKEN_HEADS:
        closed, raw = exchange(srv.port, raw_request)
        doc = only_problem(closed, raw, status, "malformed-request")
        assert "not valid HTTP/1.1" in doc["detail"], (name, doc)
        headers = responses(raw)[0][1]
        assert headers["x-content-type-options"] == "nosniff", name
    assert requests.get(srv.url + "/livez", timeout=30).status_code == 200


def test_a_chunked_body_that_breaks_after_its_head_gets_a_problem_document(service):
    """The head reached the application; its chunked body then breaks. The application can
    no longer answer (the parser has lost the request), the protocol answers for it."""
    srv, tokens = service
    head = (f"POST /datasets HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {tokens['user']}\r\n"
            "Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n").encode()
    for name, broken in (("chunk size not hex", b"zz\r\n"),
                         ("chunk without its CRLF", b"2\r\n{}XX"),
                         ("chunk size of 21 digits", b"1" * 21 + b"\r\n")):
        closed, raw = exchange(srv.port, head, broken)
        doc = only_problem(closed, raw, 400, "malformed-request")
        assert "not valid HTTP/1.1" in doc["detail"], (name, doc)
    assert requests.get(srv.url + "/livez", timeout=30).status_code == 200


# -- event streams -------------------------------------------------------------------------------
def metric(srv: Server, admin: str, name: str) -> float:
    """The value of the unlabelled gauge ``name`` on /metrics."""
    r = requests.get(srv.url + "/metrics", headers=auth(admin), timeout=30)
    assert r.status_code == 200, r.text
    m = re.search(rf"^{name} (\S+)$", r.text, re.M)
    assert m, f"{name} not in /metrics"
    return float(m.group(1))


def rss(pid: int) -> int:
    """Resident memory of ``pid`` now (VmRSS), in bytes."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for {pid}")


def open_streams(srv: Server, token: str, lid: str, n: int) -> list[socket.socket]:
    """``n`` event streams of ``lid``, each read up to its first ``state`` event."""
    socks = []
    try:
        for _ in range(n):
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=EXCHANGE_SECONDS)
            socks.append(s)
            s.sendall(f"GET /live/{lid}/events HTTP/1.1\r\nHost: x\r\n"
                      f"Authorization: Bearer {token}\r\n\r\n".encode())
        for s in socks:
            read_until(s, b"event: state")
    except BaseException:
        close_all(socks)
        raise
    return socks


def read_until(s: socket.socket, marker: bytes) -> bytes:
    """Read ``s`` (its socket timeout bounds each read) until the regular expression
    ``marker`` matches what arrived."""
    got = b""
    while not re.search(marker, got):
        block = s.recv(65536)
        assert block, f"the stream closed before {marker!r}: {got[-300:]!r}"
        got += block
    return got


def preview_of(n: int) -> bytes:
    """What an event stream's ``preview`` event of ``n`` frames starts with."""
    return rb'event: preview\nid: \d+\ndata: \{"seq": \d+, "frames": ' + str(n).encode() + rb"\b"


def close_all(socks: list[socket.socket]) -> None:
    for s in socks:
        s.close()


def test_event_streams_closed_leave_nothing_behind(service, rng):
    """200 event streams of a live acquisition, woken by a preview, then closed by their
    clients: the server's count of open and of waiting streams returns to 0, and the HTTP
    process's resident memory to within RSS_SLACK of what it was before. The baseline is
    taken after a first preview: that one loads the OpenCL runtime into the process (about
    200 MiB, once, with or without streams)."""
    srv, tokens = service
    h = auth(tokens["user"])
    r = requests.post(srv.url + "/live", json=geometry(), headers=h, timeout=60)
    assert r.status_code == 201, r.text
    lid = r.json()["id"]
    a, b = frames(rng, 64)
    streams = "cpi_cl_live_event_streams"
    waiters = "cpi_cl_live_event_waiters"

    def push(k: int) -> None:
        r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[k:k + 32], b[k:k + 32]),
                          headers={**h, **OCTET, "Live-Frame-Offset": str(k)}, timeout=60)
        assert r.status_code == 200, r.text

    def settled() -> bool:
        return metric(srv, tokens["admin"], streams) == 0 \
            and metric(srv, tokens["admin"], waiters) == 0

    # warm-up: the first preview builds its operator, the thread pool fills
    socks = open_streams(srv, tokens["user"], lid, 20)
    push(0)
    for s in socks:
        read_until(s, preview_of(32))
    close_all(socks)
    wait_until(settled, timeout=60, interval=0.2, what="the warm-up streams to end")
    before = rss(srv.proc.pid)

    socks = open_streams(srv, tokens["user"], lid, STREAMS)
    try:
        assert metric(srv, tokens["admin"], streams) == STREAMS
        wait_until(lambda: metric(srv, tokens["admin"], waiters) == STREAMS, timeout=60,
                   interval=0.2, what="every stream to wait for a change")
        push(32)  # wakes every stream: a state event and a preview each
        for s in socks:
            read_until(s, preview_of(64))
    finally:
        close_all(socks)
    wait_until(settled, timeout=60, interval=0.2, what="the closed streams to end")
    after = wait_until(lambda: (m := rss(srv.proc.pid)) < before + RSS_SLACK and m,
                       timeout=30, interval=0.5,
                       what=f"the server's memory to come back below {before + RSS_SLACK}")
    print(f"HTTP process RSS: {before >> 20} MiB before {STREAMS} event streams, "
          f"{after >> 20} MiB after they closed")
    assert srv.proc.poll() is None


# -- a tus PATCH that stalls -----------------------------------------------------------------------
def stalled_patch(srv: Server, token: str, blob: bytes, sent: int,
                  checksum: bool = False) -> tuple[str, tuple[int, dict[str, str], bytes]]:
    """Create an upload of ``blob``, PATCH it declaring every byte but send only the first
    ``sent``, then stall until the server answers and closes: (upload path, the answer)."""
    meta = "filename " + base64.b64encode(b"g.npz").decode()
    r = requests.post(srv.url + "/uploads", headers={
        **TUS, **auth(token), "Upload-Length": str(len(blob)), "Upload-Metadata": meta},
        timeout=30)
    assert r.status_code == 201, r.text
    path = r.headers["location"].removeprefix(srv.url)
    extra = ""
    if checksum:
        digest = base64.b64encode(hashlib.sha256(blob).digest()).decode()
        extra = f"Upload-Checksum: sha256 {digest}\r\n"
    head = (f"PATCH {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n"
            "Tus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\n"
            f"Content-Type: application/offset+octet-stream\r\n{extra}"
            f"Content-Length: {len(blob)}\r\n\r\n").encode()
    closed, raw = exchange(srv.port, head + blob[:sent])
    got = responses(raw)
    assert closed and len(got) == 1, raw[:400]
    return path, got[0]


def resumes_at(srv: Server, token: str, path: str, blob: bytes, offset: int) -> None:
    """HEAD says ``offset``, and one PATCH of the rest from there completes the upload."""
    h = requests.head(srv.url + path, headers={**TUS, **auth(token)}, timeout=30)
    assert h.status_code == 200 and int(h.headers["upload-offset"]) == offset, h.headers
    r = requests.patch(srv.url + path, data=blob[offset:], timeout=120, headers={
        **TUS, **auth(token), "Upload-Offset": str(offset),
        "Content-Type": "application/offset+octet-stream"})
    assert r.status_code == 204, r.text
    assert int(r.headers["upload-offset"]) == len(blob)


@pytest.mark.parametrize("flags", [
    # after --body-timeout the body is behind --min-body-rate: the guard cuts it
    ("--body-timeout", "1", "--min-body-rate", "4096"),
    # no piece for --request-timeout: the guard's wait and the upload's own wait race
    ("--request-timeout", "1"),
], ids=["body-rate", "request-timeout"])
def test_a_stalled_patch_commits_what_arrived_and_says_its_offset(tmp_path, flags):
    """The 408 of a stalled PATCH comes after the bytes that arrived were committed, with
    their ``Upload-Offset``, and closes the connection; HEAD agrees, and a PATCH at that
    offset goes on at once (no 409, no 423)."""
    data = tmp_path / "data"
    tok = make_token(data, "ana")
    path, _ = dataset_file(tmp_path, 16)
    blob = path.read_bytes()
    sent = 5000
    assert len(blob) > 2 * sent
    with Server(data, *flags, workers=0) as srv:
        upload, (status, headers, raw) = stalled_patch(srv, tok, blob, sent)
        assert status == 408 and headers["content-type"].startswith(PROBLEM), raw[:300]
        assert headers.get("connection", "").lower() == "close", headers
        assert headers["tus-resumable"] == "1.0.0"
        assert int(headers["upload-offset"]) == sent, headers
        assert f"{sent} bytes were kept" in json.loads(raw)["detail"]
        resumes_at(srv, tok, upload, blob, sent)
        # with Upload-Checksum a chunk cut short keeps nothing: the offset stays at 0
        upload, (status, headers, raw) = stalled_patch(srv, tok, blob, sent, checksum=True)
        assert status == 408 and json.loads(raw)["type"].endswith("/incomplete-body"), raw
        assert headers.get("connection", "").lower() == "close", headers
        assert int(headers["upload-offset"]) == 0, headers
        resumes_at(srv, tok, upload, blob, 0)
        assert srv.proc.poll() is None


def test_the_guards_cut_leaves_other_bodies_answered_by_the_guard(tmp_path):
    """A JSON body that stalls is still answered 408 by the guard itself (the route would
    only see a disconnect), and its connection closed."""
    data = tmp_path / "data"
    tok = make_token(data, "ana")
    with Server(data, "--body-timeout", "1", "--min-body-rate", "4096", workers=0) as srv:
        head = (f"POST {JSON_ROUTE} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {tok}\r\n"
                "Content-Type: application/json\r\nContent-Length: 100000\r\n\r\n").encode()
        closed, raw = exchange(srv.port, head + b" " * 5000)
        doc = only_problem(closed, raw, 408, "request-timeout")
        assert "stalled" in doc["detail"]
        assert requests.get(srv.url + "/livez", timeout=30).status_code == 200
