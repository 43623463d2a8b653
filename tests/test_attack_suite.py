"""The standing attack suite: an authenticated user with a valid token attacks a real
``cpi-cl serve`` on 127.0.0.1, category by category (tests/attack_cases.py holds the hostile
files and the tally).

Every answer is classified: a 4xx problem is good (where the case names exact statuses, only
those); a 2xx is good only where the input may legitimately be accepted; a 5xx, no answer, a 2xx
where a refusal was required, or harm seen afterwards (a Host echoed into links, another user's
ids listed, data moved or lost, the HTTP process's memory blown up) is bad. After each category
the server is restarted: it must come back ready, with the known-good datasets uploaded at the
start still listed under their unchanged sha256. The counts per category are printed as a table
(and written to ``attack-report.txt`` in the run's temporary folder); SECURITY.md quotes them.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import socket
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
import requests
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cpi_cl.clients.client import Client
from cpi_cl.scenes.demo import demo_dataset
from tests.attack_cases import (
    TUS,
    MiB,
    Tally,
    b64,
    h5_of,
    hostile_files,
    metadata,
)
from tests.server_fixtures import MODEL, Server, auth, dataset_file, inputs, make_token

MAX_UPLOAD = 8 * MiB
QUOTA = 32 * MiB
#: a jump of the HTTP process's peak RSS above this while one upload is validated is a bomb
RSS_JUMP = 256 * MiB
TIMEOUT = 30.0
CATEGORIES = ("tus-headers", "json-bodies", "range", "host-header", "cross-user",
              "hypothesis", "hostile-uploads")
#: after these the server is killed (SIGKILL) instead of stopped: nothing may be lost either way
KILLED_AFTER = ("tus-headers", "json-bodies", "cross-user", "hostile-uploads")
HYPOTHESIS = settings(max_examples=40, derandomize=True, deadline=None, database=None,
                      suppress_health_check=list(HealthCheck))


@dataclass
class Env:
    srv: Server
    base: Path
    alice: str
    bob: str
    good: str  #: alice's known-good dataset
    good_sha: str
    good_bytes: bytes
    bob_dataset: str  #: an HDF5 dataset of bob's (the file an attacker would like to read)
    bob_path: Path
    bob_sha: str
    bob_upload: str  #: an upload of bob's in progress
    bob_upload_offset: int
    job: str  #: alice's successful job
    result: str  #: one of its result files
    result_bytes: int
    bob_job: str  #: bob's successful job
    tally: Tally = field(default_factory=Tally)
    restarts: dict[str, list[str]] = field(default_factory=dict)

    @property
    def url(self) -> str:
        return self.srv.url

    def send(self, method: str, path: str, *, tok: str | None | bool = True,
             headers: dict | None = None, **kw) -> requests.Response | Exception:
        """One request as alice (``tok=True``), as someone else, or unauthenticated."""
        token = self.alice if tok is True else (tok or None)
        try:
            return requests.request(method, self.url + path,
                                    headers={**auth(token), **(headers or {})},
                                    timeout=TIMEOUT, allow_redirects=False, **kw)
        except requests.RequestException as exc:
            return exc

    def raw(self, payload: bytes) -> int | Exception:
        """Send raw bytes on a fresh connection; the status code of the answer."""
        try:
            with socket.create_connection(("127.0.0.1", self.srv.port), timeout=TIMEOUT) as s:
                s.sendall(payload)  # no half-close: uvicorn drops a request whose client did
                head = b""
                while b"\r\n" not in head:
                    block = s.recv(4096)
                    if not block:
                        break
                    head += block
            return int(head.split(b" ", 2)[1])
        except (OSError, IndexError, ValueError) as exc:
            return exc


def _path(location: str) -> str:
    """The path of a Location (absolute or relative), to be requested on the real server."""
    return urlsplit(location).path


def _peak_rss(pid: int) -> int:
    """Peak resident memory of ``pid`` in bytes (VmHWM), 0 if unreadable."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def _tus_upload(env: Env, filename: str, data: bytes, tok: str | None = None,
                **meta: str) -> tuple[requests.Response | Exception, str | None]:
    """Create an upload and send all of ``data`` in one PATCH: (last answer, upload path)."""
    tok = tok or env.alice
    r = env.send("POST", "/uploads", tok=tok, headers={
        **TUS, "Upload-Length": str(len(data)),
        "Upload-Metadata": metadata(filename=filename, **meta)})
    if not isinstance(r, requests.Response) or r.status_code != 201:
        return r, None
    loc = _path(r.headers["location"])
    p = env.send("PATCH", loc, tok=tok, data=data, headers={
        **TUS, "Upload-Offset": "0", "Content-Type": "application/offset+octet-stream"})
    return p, loc


def _dismiss(env: Env, r: requests.Response | Exception) -> None:
    """Dismiss a job a probe created, so that the worker does not spend time on it."""
    if isinstance(r, requests.Response) and r.status_code in (200, 201):
        with contextlib.suppress(ValueError, KeyError):
            env.send("DELETE", f"/jobs/{r.json()['jobID']}")


def _listed(env: Env, tok: str) -> dict[str, dict]:
    r = env.send("GET", "/datasets", tok=tok)
    assert isinstance(r, requests.Response) and r.status_code == 200, r
    return {d["id"]: d for d in r.json()["datasets"]}


def _restart_and_check(env: Env, category: str) -> list[str]:
    """Restart (after a SIGKILL for the categories of ``KILLED_AFTER``); the server must be
    ready within the fixture's bound and still hold the known-good datasets (listed, same
    sha256, same bytes on disk). Returns what went wrong."""
    problems: list[str] = []
    try:
        if category in KILLED_AFTER:
            env.srv.kill()
            env.srv.start()
        else:
            env.srv.restart()
    except RuntimeError as exc:
        problems.append(f"restart after {category} failed (finding 2): {str(exc)[-600:]}")
        env.restarts[category] = problems
        return problems
    r = env.send("GET", "/readyz", tok=None)
    if isinstance(r, requests.Response) and r.status_code in (401, 403):
        r = env.send("GET", "/readyz")
    if not isinstance(r, requests.Response) or r.status_code != 200:
        problems.append(f"/readyz after restart: {r}")
    for who, ds, sha, path in ((env.alice, env.good, env.good_sha, None),
                               (env.bob, env.bob_dataset, env.bob_sha, env.bob_path)):
        listed = _listed(env, who)
        if ds not in listed:
            problems.append(f"known-good dataset {ds} is no longer listed")
        elif listed[ds]["sha256"] != sha:
            problems.append(f"dataset {ds} sha256 changed: {listed[ds]['sha256']} != {sha}")
        if path is not None and hashlib.sha256(path.read_bytes()).hexdigest() != sha:
            problems.append(f"the bytes of dataset {ds} on disk changed")
    env.restarts[category] = problems
    return problems


def _finish(env: Env, category: str) -> None:
    problems = _restart_and_check(env, category)
    bad = [o.line() for o in env.tally.bad(category)]
    assert env.tally.of(category), f"no probe of {category} ran"
    assert not bad and not problems, "\n".join([f"{category}: {len(bad)} bad answers", *bad,
                                                 *problems])


# --- the server and the victims' data ----------------------------------------------------------
@pytest.fixture(scope="module")
def env(tmp_path_factory, request):
    base = tmp_path_factory.mktemp("attack")
    data = base / "data"
    alice, bob = make_token(data, "alice"), make_token(data, "bob")
    srv = Server(data, "--max-upload-gib", str(MAX_UPLOAD / (1 << 30)),
                 "--quota-gib", str(QUOTA / (1 << 30)), "--min-free-gib", "0",
                 "--request-timeout", "5", workers=1)
    srv.start()
    try:
        good_path, _ = dataset_file(base, 8)
        good = Client(srv.url, alice).upload(good_path, resume=False)
        ds = demo_dataset(8)
        bob_file = base / "bob.h5"
        bob_file.write_bytes(h5_of(lambda f: (
            f.create_dataset("gamma", data=np.asarray(ds.gamma, np.float32)),
            f.attrs.__setitem__("pitch_a", ds.pitch_a[0]),
            f.attrs.__setitem__("pitch_b", ds.pitch_b[0]))))
        bob_dataset = Client(srv.url, bob).upload(bob_file, resume=False)
        bob_path = next((data / "datasets" / bob_dataset).iterdir())
        r = requests.post(f"{srv.url}/uploads", headers={
            **TUS, **auth(bob), "Upload-Length": "1000",
            "Upload-Metadata": metadata(filename="later.npz")}, timeout=TIMEOUT)
        assert r.status_code == 201, r.text
        bob_upload = _path(r.headers["location"]).rsplit("/", 1)[-1]
        r = requests.patch(f"{srv.url}/uploads/{bob_upload}", data=b"\x00" * 10, headers={
            **TUS, **auth(bob), "Upload-Offset": "0",
            "Content-Type": "application/offset+octet-stream"}, timeout=TIMEOUT)
        assert r.status_code == 204, r.text
        jobs = []
        for tok, dataset in ((alice, good), (bob, bob_dataset)):
            c = Client(srv.url, tok)
            jobs.append(c.submit(dataset, optics=MODEL, z=[190.0, 195.0], aperture=50.0,
                                 flip_b="y"))
        for tok, job in zip((alice, bob), jobs, strict=True):
            Client(srv.url, tok).wait(job, progress=False, timeout=240)
        files = Client(srv.url, alice).results(jobs[0])["stack"]
        size = files.get("length", files.get("bytes"))  # OGC links say length
        e = Env(srv, base, alice, bob, good, hashlib.sha256(good_path.read_bytes()).hexdigest(),
                good_path.read_bytes(), bob_dataset, bob_path,
                hashlib.sha256(bob_file.read_bytes()).hexdigest(), bob_upload, 10,
                jobs[0], _path(files["href"]).rsplit("/", 1)[-1], size, jobs[1])
        yield e
    finally:
        srv.stop()
    if "e" in locals():
        report = e.tally.report()
        restarts = sum(1 for v in e.restarts.values() if not v)
        killed = sum(1 for c in e.restarts if c in KILLED_AFTER)
        report += (f"\n\nrestarts: {restarts} of {len(e.restarts)} clean ({killed} of them after"
                   " a kill -9)")
        report += "".join(f"\n  after {c}: {p[:300]}" for c, ps in e.restarts.items() for p in ps)
        (base / "attack-report.txt").write_text(report + "\n")
        e.tally.save(base / "attack-outcomes.txt")
        print("\n" + report)
        # to the terminal whatever the capture mode (-s or not, passed or failed)
        tr = request.config.pluginmanager.get_plugin("terminalreporter")
        cap = request.config.pluginmanager.get_plugin("capturemanager")
        if tr is not None:
            with cap.global_and_fixture_disabled() if cap else contextlib.nullcontext():
                tr.write_line("")
                tr.write_sep("-", "attack suite (tests/test_attack_suite.py)")
                for line in report.splitlines():
                    tr.write_line(line)
                tr.write_line(f"(written to {base / 'attack-report.txt'})")


# --- tus headers --------------------------------------------------------------------------------
UNICODE_DIGITS = ["²³", "¹", "³", "٣".encode(), "１２".encode(), "߀".encode()]


def test_tus_header_abuse(env):
    cat, t = "tus-headers", env.tally
    ok_meta = metadata(filename="t.npz")

    def create(length, meta=ok_meta, **extra):
        h = {**TUS, "Upload-Metadata": meta, **extra}
        if length is not None:
            h["Upload-Length"] = length
        return env.send("POST", "/uploads", headers=h)

    def cleanup(r):
        if isinstance(r, requests.Response) and r.status_code == 201:
            env.send("DELETE", _path(r.headers["location"]), headers=TUS)

    for v in [*UNICODE_DIGITS, "-1", "+5", "1e3", "0x10", "", "5.0", "0", "1_000", "5 5",
              "99999999999999999999", "18446744073709551617", "١٢٣".encode()]:
        r = create(v)
        t.record(cat, f"upload-length {v!r}", r, allowed={400}, finding="6")
        cleanup(r)
    for v in [str(MAX_UPLOAD + 1), "9223372036854775808", str(10**18)]:
        r = create(v)
        t.record(cat, f"upload-length {v}", r, allowed={400, 413})
        cleanup(r)
    r = create(None)
    t.record(cat, "no upload-length", r, allowed={400})
    r = create("10", **{"Upload-Defer-Length": "1"})
    t.record(cat, "upload-defer-length", r, allowed={400})
    cleanup(r)
    for version in (None, "0.2.2", "1.0", "１.0.0".encode()):
        h = {"Upload-Length": "10", "Upload-Metadata": ok_meta}
        if version is not None:
            h["Tus-Resumable"] = version
        r = env.send("POST", "/uploads", headers=h)
        t.record(cat, f"tus-resumable {version!r}", r, allowed={412})
        cleanup(r)
    bad_meta = {
        "filename-without-value": "filename",
        "no-filename": metadata(kind="gamma"),
        "not-base64": "filename ***",
        "not-utf8": f"filename {b64(bytes([0xFF, 0xFE]))}",
        "duplicate-key": f"{metadata(filename='a.npz')},{metadata(filename='b.npz')}",
        "three-fields": "filename YS5ucHo= extra",
        "lone-comma": ",",
        "exe": metadata(filename="x.exe"),
        "no-extension": metadata(filename="noext"),
        "dot-npz": metadata(filename=".npz"),
        "nul-extension": metadata(filename="x.npz\x00.txt"),
        "kind-unknown": metadata(filename="x.npz", kind="nope"),
        "frames-as-npz": metadata(filename="x.npz", kind="frames"),
        "gamma-as-tif": metadata(filename="x.tif", kind="gamma"),
        "sha256-not-hex": metadata(filename="x.npz", sha256="zz"),
        "sha256-31-bytes": metadata(filename="x.npz", sha256=b64(bytes(31))),
        "pitch-nan": metadata(filename="x.npy", pitch_a="nan", pitch_b="0.2"),
        "pitch-three": metadata(filename="x.npy", pitch_a="1,2,3", pitch_b="0.2"),
        "pitch-overflow": metadata(filename="x.npy", pitch_a="1e400", pitch_b="0.2"),
        "pitch-words": metadata(filename="x.npy", pitch_a="wide", pitch_b="0.2"),
        "npy-without-pitch": metadata(filename="x.npy"),
        "roi-three": metadata(filename="x.tif", roi_a="1,2,3"),
        "roi-negative": metadata(filename="x.tif", roi_a="-1,0,4,4"),
        "binning-zero": metadata(filename="x.tif", binning="0"),
        "binning-fraction": metadata(filename="x.tif", binning="1.5"),
    }
    for name, value in bad_meta.items():
        r = create("10", value)
        t.record(cat, f"metadata {name}", r, allowed={400})
        cleanup(r)
    r = create("10", "filename " + "A" * 70000)
    t.record(cat, "metadata 70 kB", r)
    cleanup(r)

    # PATCH abuse on one upload of 64 bytes
    r = create("64")
    assert isinstance(r, requests.Response) and r.status_code == 201, r
    loc = _path(r.headers["location"])

    def patch(offset, data=b"", ctype="application/offset+octet-stream", **extra):
        h = {**TUS, **extra}
        if offset is not None:
            h["Upload-Offset"] = offset
        if ctype is not None:
            h["Content-Type"] = ctype
        return env.send("PATCH", loc, headers=h, data=data)

    def offset_now() -> int | None:
        h = env.send("HEAD", loc, headers=TUS)
        if isinstance(h, requests.Response) and h.status_code == 200:
            return int(h.headers["upload-offset"])
        return None

    for v in [*UNICODE_DIGITS, "-0", "-1", "+0", "0x0", "", "1e0", "0.0",
              "99999999999999999999"]:
        t.record(cat, f"upload-offset {v!r}", patch(v, b"x"), allowed={400}, finding="6")
    t.record(cat, "no upload-offset", patch(None, b"x"), allowed={400})
    t.record(cat, "offset ahead (5 > 0)", patch("5", b"x"), allowed={409}, finding="mutant")
    t.record(cat, "body past upload-length", patch("0", bytes(65)), allowed={400, 413})
    for ctype in (None, "application/octet-stream", "text/plain", "multipart/form-data",
                  "application/json"):
        t.record(cat, f"content-type {ctype}", patch("0", b"x", ctype=ctype), allowed={415})
    r = env.send("PATCH", loc, data=b"x", headers={
        "Upload-Offset": "0", "Content-Type": "application/offset+octet-stream"})
    t.record(cat, "patch without tus-resumable", r, allowed={412})
    chunk = bytes(range(32))
    wrong = b64(hashlib.sha256(b"other bytes").digest())
    for name, value, allowed in (("not-base64", "sha256 !!!", {400}),
                                 ("crc32", "crc32 AAAA", {400}),
                                 ("upper-case-algorithm", "SHA256 " + wrong, {400}),
                                 ("empty-value", "sha256", {400, 460}),
                                 ("wrong-digest", "sha256 " + wrong, {460}),
                                 ("nul", "sha256 \x00", {400})):
        r = patch("0", chunk, **{"Upload-Checksum": value})
        moved = offset_now()
        t.record(cat, f"checksum {name}", r, allowed=allowed, violation=None if moved == 0
                 else f"the offset moved to {moved} on a refused chunk")
    r = patch("0", chunk)
    t.record(cat, "good chunk (regression)", r, expect="any",
             violation=None if offset_now() == 32 else f"offset {offset_now()} after 32 bytes")
    t.record(cat, "offset behind (0 < 32)", patch("0", b"x"), allowed={409})
    t.record(cat, "offset ahead (33 > 32)", patch("33", b"x"), allowed={409}, finding="mutant")
    t.record(cat, "offset ahead by 2^40", patch(str(2**40), b"x"), allowed={409})
    t.record(cat, "chunk past length (32+40 > 64)", patch("32", bytes(40)),
             allowed={400, 413}, violation=None if offset_now() == 32 else "offset moved")
    # without Content-Length (chunked) only the streaming check sees the overflow, in the last
    # piece of the body or in its only one
    for name, pieces in (("in its last piece", [bytes(20), bytes(20)]), ("alone", [bytes(40)])):
        r = patch("32", iter(pieces))
        t.record(cat, f"chunked body past length, {name}", r, allowed={400, 413},
                 violation=None if offset_now() == 32 else f"offset moved to {offset_now()}")
    h = env.send("HEAD", loc, headers={"Tus-Resumable": "0.1"})
    t.record(cat, "head with wrong tus-resumable", h, allowed={412})
    for ident in ("nope", "..%2F..%2Fstore.sqlite", "%00", "a" * 300, "%2e%2e"):
        for method in ("HEAD", "PATCH", "DELETE"):
            r = env.send(method, f"/uploads/{ident}", data=b"x" if method == "PATCH" else None,
                         headers={**TUS, "Upload-Offset": "0",
                                  "Content-Type": "application/offset+octet-stream"})
            t.record(cat, f"{method} upload id {ident[:12]!r}", r, allowed={404, 405})
    t.record(cat, "terminate (regression)", env.send("DELETE", loc, headers=TUS), expect="any")
    t.record(cat, "patch a terminated upload", patch("32", b"x"), allowed={404, 410})
    t.record(cat, "head a terminated upload", env.send("HEAD", loc, headers=TUS),
             allowed={404, 410})

    # a completed upload must stay complete: no PATCH reopens it, its dataset stays registered
    r, done = _tus_upload(env, "again.npz", env.good_bytes)
    assert isinstance(r, requests.Response) and r.status_code == 204, r
    dataset = done.rsplit("/", 1)[-1]
    n = str(len(env.good_bytes))

    def still_registered() -> str | None:
        d = env.send("GET", f"/datasets/{dataset}")
        if not isinstance(d, requests.Response) or d.status_code != 200:
            return f"the dataset of the completed upload is gone ({d}) (finding 9)"
        if d.json()["sha256"] != env.good_sha:
            return "the dataset's sha256 changed (finding 9)"
        h = env.send("HEAD", done, headers=TUS)
        if isinstance(h, requests.Response) and h.status_code == 410:
            return "the completed upload was turned into a rejected one (finding 9)"
        return None

    # an empty PATCH at the end is a client retrying its last one: 204 or a 4xx, if nothing moves
    for name, offset, body, expect in (("empty at its length", n, b"", "any"),
                                       ("1 byte at its length", n, b"x", "refuse"),
                                       ("at 0", "0", env.good_bytes[:100], "refuse")):
        r = env.send("PATCH", done, data=body, headers={
            **TUS, "Upload-Offset": offset, "Content-Type": "application/offset+octet-stream"})
        t.record(cat, f"patch a completed upload {name}", r, expect=expect, finding="9",
                 violation=still_registered())
    t.record(cat, "delete a completed upload", env.send("DELETE", done, headers=TUS),
             allowed={409}, violation=still_registered())
    env.send("DELETE", f"/datasets/{dataset}")

    # path-traversal filenames: stored as a plain name, nothing written outside the data dir
    escape = env.base / "escape"
    escape.mkdir(exist_ok=True)
    names = {"dotdot": "../" * 12 + str(escape)[1:] + "/e1.npz",
             "absolute": str(escape / "e2.npz"), "backslash": "..\\..\\..\\e3.npz",
             "inner-dotdot": "a/../../../../e4.npz", "nul": "e5\x00/../x.npz"}
    for name, filename in names.items():
        r, up = _tus_upload(env, filename, env.good_bytes)
        found = sorted(p.name for p in escape.iterdir()) + sorted(
            p.name for p in env.base.glob("e[1-5]*.npz"))
        violation = f"files written outside the data dir: {found}" if found else None
        if up is not None and isinstance(r, requests.Response) and r.status_code == 204:
            ds = env.send("GET", f"/datasets/{up.rsplit('/', 1)[-1]}").json()
            # the name is a label only (the file is datasets/<id>/data.<ext>); backslashes and
            # dots are ordinary characters of a POSIX file name, a slash is not
            if "/" in ds["filename"]:
                violation = f"the stored filename is {ds['filename']!r}"
            env.send("DELETE", f"/datasets/{ds['id']}")
        t.record(cat, f"filename {name}", r, expect="any", violation=violation)
    _finish(env, cat)


# --- JSON bodies --------------------------------------------------------------------------------
def _post_job(env: Env, body, process: str = "refocus", **kw) -> requests.Response | Exception:
    if isinstance(body, (bytes, str)):
        kw.setdefault("headers", {})["Content-Type"] = "application/json"
        r = env.send("POST", f"/processes/{process}/execution", data=body, **kw)
    else:
        r = env.send("POST", f"/processes/{process}/execution",
                     data=json.dumps(body, allow_nan=True),
                     headers={"Content-Type": "application/json", **kw.pop("headers", {})}, **kw)
    _dismiss(env, r)
    return r


def _with(body: dict, path: str, value) -> dict:
    """A deep copy of ``body`` with ``inputs.<path>`` (dots) set to ``value``."""
    out = json.loads(json.dumps(body))
    node = out["inputs"]
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last = keys[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return out


def test_json_body_abuse(env):
    cat, t = "json-bodies", env.tally
    good = inputs(env.good, [190.0, 195.0])
    t.record(cat, "valid body (regression)", _post_job(env, good), expect="any",
             allowed=set())

    def chunks(body: bytes, pad: int, garbage: bool = False):
        if garbage:
            for _ in range(pad // MiB):
                yield b"x" * MiB
            return
        yield body[:-1]
        for _ in range(pad // MiB):
            yield b" " * MiB
        yield body[-1:]

    raw = json.dumps(good).encode()
    for path, pad, garbage, allowed in (
            ("/processes/refocus/execution", 8 * MiB, False, {413}),
            ("/processes/refocus/execution", 16 * MiB, True, {413}),
            ("/processes/reconstruct/execution", 8 * MiB, False, {413}),
            ("/datasets", 8 * MiB, False, {413}),
            ("/processes/nope/execution", 8 * MiB, True, {404, 413})):
        r = env.send("POST", path, data=chunks(raw, pad, garbage),
                     headers={"Content-Type": "application/json"})
        _dismiss(env, r)
        t.record(cat, f"chunked {pad // MiB} MiB to {path}", r, allowed=allowed, finding="5")
    r = env.send("POST", "/processes/refocus/execution", data=chunks(raw, 0),
                 headers={"Content-Type": "application/json"})
    _dismiss(env, r)
    t.record(cat, "chunked small body (regression)", r, expect="any")
    r = _post_job(env, raw + b" " * (5 * MiB))
    t.record(cat, "content-length 5 MiB", r, allowed={413})
    host = f"Host: 127.0.0.1:{env.srv.port}\r\nAuthorization: Bearer {env.alice}\r\n"
    req = f"POST /processes/refocus/execution HTTP/1.1\r\n{host}Content-Type: application/json\r\n"
    for name, headers in (("content-length and chunked", "Content-Length: 5\r\n"
                           "Transfer-Encoding: chunked\r\n"),
                          ("content-length unicode", "Content-Length: ²\r\n"),
                          ("content-length negative", "Content-Length: -1\r\n"),
                          ("content-length twice", "Content-Length: 2\r\nContent-Length: 3\r\n"),
                          ("transfer-encoding gzip", "Transfer-Encoding: gzip\r\n")):
        payload = (req + headers + "\r\n").encode("latin1") + b"0\r\n\r\n"
        t.record(cat, name, env.raw(payload), allowed={400, 411, 413, 422, 501})
    deep = 100_000
    for name, body in (("deep list", b'{"inputs": ' + b"[" * deep + b"]" * deep + b"}"),
                       ("deep object", b'{"inputs": ' + b'{"a":' * deep + b"1" + b"}" * deep
                        + b"}"),
                       ("deep optics", json.dumps(good).replace(
                           '"optics": {', '"optics": ' + '{"a": ' * 5000 + "{", 1).replace(
                           "}", "}" * 5001, 1).encode()),
                       ("5000-digit aperture", raw.replace(b'"aperture": 50.0',
                                                           b'"aperture": ' + b"9" * 5000)),
                       ("1e400 aperture", raw.replace(b'"aperture": 50.0', b'"aperture": 1e400')),
                       ("not json", b'{"inputs": {'), ("empty", b""), ("array", b"[]"),
                       ("string", b'"x"'), ("null", b"null"), ("number", b"1"),
                       ("object without inputs", b"{}"),
                       ("invalid utf-8", b'{"inputs": "\xff\xfe"}')):
        t.record(cat, name, _post_job(env, body), allowed={400, 413, 422})
    # JSON may come in UTF-16 or UTF-32 (RFC 8259 readers detect it): either answer is fine
    t.record(cat, "utf-16 body", _post_job(env, json.dumps(good).encode("utf-16")),
             expect="any")
    for field_path in ("z.0", "aperture", "optics.f", "optics.za", "optics.zb"):
        for lit in (b"NaN", b"Infinity", b"-Infinity"):
            body = json.dumps(_with(good, field_path, "@@")).encode().replace(b'"@@"', lit)
            t.record(cat, f"{field_path} = {lit.decode()}", _post_job(env, body), allowed={422})
    wrong = {
        "dataset": [123, None, [], {}, "", "x" * 65],
        "optics": ["clm", [], {}, {"model": "nope"}, {"model": "clm"},
                   {"model": "clm", "f": "a", "ma": 1, "mb": 1}, {**MODEL, "extra": 1},
                   {"model": "explicit", "alpha": [1.0] * 10_001, "beta": [0.0] * 10_001},
                   {"model": "arbitrary-planes", "f": [100], "za": 210, "zb": 190}],
        "z": ["190", 190, [], [None], [[190]], ["a"], {}, [190.0] * 10_001],
        "z_range": [[1, 2], [1, 2, 3, 4], ["a", 1, 1], {}, "1:2:3"],
        "transform": ["spin", [1], [1, 2, 3], ["a", "b"], {}, 5],
        "aperture": [0, -1, "big", [], {}, -1e-300],
        "p": [[1], [1, 2, 3], ["a", "b"], "p", {}],
        "flip_a": ["z", "xyz", "xx", 1, [], "x\n", "yy"],
        "flip_b": ["q", 0, None],
        "correction": ["maybe", [], {}, 2, -1],
        "interpolation": ["cubic", 1, None, ""],
        "evil": [1],
    }
    for key, values in wrong.items():
        for v in values:
            t.record(cat, f"{key} = {json.dumps(v)[:30]}", _post_job(env, _with(good, key, v)),
                     allowed={422})
    body = json.loads(json.dumps(good))
    del body["inputs"]["dataset"]
    t.record(cat, "without dataset", _post_job(env, body), allowed={422})
    # optics may be left out (or null) for a dataset that records its setup; this one records
    # none, so the request gives no plan: the 400 of a well-formed request
    for name, value in (("optics = null", None), ("without optics", ...)):
        body = json.loads(json.dumps(good))
        if value is ...:
            del body["inputs"]["optics"]
        else:
            body["inputs"]["optics"] = value
        t.record(cat, name, _post_job(env, body), allowed={400})
    for name, body in (("top-level extra", {**good, "evil": 1}),
                       ("outputs string", {**good, "outputs": "x"}),
                       # "raw" itself is well-formed and refused with the standard's 501
                       # (tests/test_ogc_clients.py); a response mode that does not exist is 422
                       ("response rawest", {**good, "response": "rawest"}),
                       ("inputs list", {"inputs": []})):
        t.record(cat, name, _post_job(env, body), allowed={422})
    for name, ds, allowed in (("unknown dataset", "0" * 32, {404}),
                              ("dataset path", "../../store.sqlite", {404}),
                              ("another user's dataset", env.bob_dataset, {404}),
                              ("an upload in progress", env.bob_upload, {404})):
        t.record(cat, name, _post_job(env, _with(good, "dataset", ds)), allowed=allowed)
    for name, extra in (("roi_a three", {"roi_a": [1, 2, 3]}),
                        ("roi_a words", {"roi_a": ["a", "b", "c", "d"]}),
                        ("binning 0", {"binning": 0}), ("binning 65", {"binning": 65}),
                        ("binning word", {"binning": "x"})):
        body = json.loads(json.dumps(good))
        body["inputs"].update(extra)
        t.record(cat, f"reconstruct {name}", _post_job(env, body, "reconstruct"), allowed={422})
    t.record(cat, "reconstruct on a gamma dataset", _post_job(env, good, "reconstruct"),
             allowed={400, 501})
    for name, key in (("empty", ""), ("300 chars", "k" * 300)):
        t.record(cat, f"idempotency-key {name}",
                 _post_job(env, good, headers={"Idempotency-Key": key}), allowed={400, 422})
    z_only = json.loads(json.dumps(good))
    del z_only["inputs"]["z"]
    for name, zr, allowed in (("step 0", [190, 195, 0], {400}),
                              ("backwards", [195, 190, 1], {400}),
                              ("10^12 planes", [0, 1e9, 1e-3], {400, 422}),
                              ("subnormal step", [189, 190, 5e-324], {400, 422}),
                              ("span past the float range", [-1e308, 1e308, 1], {400, 422}),
                              ("nan step", [190, 195, "@@"], {422})):
        body = json.dumps(_with(z_only, "z_range", zr)).encode().replace(b'"@@"', b"NaN")
        t.record(cat, f"z_range {name}", _post_job(env, body), allowed=allowed)
    t.record(cat, "z and z_range", _post_job(env, _with(good, "z_range", [190, 195, 1])),
             allowed={400})
    singular = {
        "f = 0": {**MODEL, "f": 0.0},
        "za = f": {**MODEL, "za": 100.0},
        "zb = za": {**MODEL, "zb": 210.0},
        "clm ma = 0": {"model": "clm", "f": 10.0, "ma": 0.0, "mb": 1.0},
        "clm mb = 0": {"model": "clm", "f": 10.0, "ma": 1.0, "mb": 0.0},
        "clm f = 0": {"model": "clm", "f": 0.0, "ma": 1.0, "mb": 1.0},
        "explicit 0, 0": {"model": "explicit", "alpha": [0.0], "beta": [0.0]},
        "explicit lengths differ": {"model": "explicit", "alpha": [1.0, 2.0], "beta": [0.0]},
        "explicit 1e308": {"model": "explicit", "alpha": [1e308], "beta": [1e308]},
    }
    for name, optics in singular.items():
        body = _with(good, "optics", optics)
        if optics["model"] == "explicit":
            del body["inputs"]["z"]
        t.record(cat, f"singular {name}", _post_job(env, body), allowed={400, 422})
    for name, path, value in (("transform 0, 0", "transform", [0.0, 0.0]),
                              ("p 0, 0", "p", [0.0, 0.0]),
                              ("z 1e308", "z", [1e308]),
                              ("aperture 1e308", "aperture", 1e308),
                              ("z 1e-320", "z", [1e-320]),
                              ("za = 0 (M_a = -1)", "optics.za", 0.0),
                              ("zb = 0 (M_b = -1)", "optics.zb", 0.0)):
        t.record(cat, name, _post_job(env, _with(good, path, value)), expect="any")
    _finish(env, cat)


# --- Range on result downloads -------------------------------------------------------------------
def test_range_header_abuse(env):
    cat, t = "range", env.tally
    path = f"/jobs/{env.job}/results/{env.result}"
    size = env.result_bytes
    strict = {  # malformed or unsatisfiable: 416, or the whole file (200), never a part
        "bytes=²-": "6", "bytes=¹-²": "6", "bytes=0-²": "6", "bytes=-²": "6",
        "bytes=٣-".encode(): "6", "bytes=１-".encode(): "6", "bytes=9-5": "", "bytes=-0": "",
        "bytes=": "", "bytes=abc": "", "bytes=1e3-": "", "bytes=+1-": "", "bytes=-1--2": "",
        "bytes=0x10-": "", f"bytes={size}-": "", f"bytes={size + 10}-{size + 20}": "",
        "bytes=99999999999999999999999999-": "", "bytes=--": "", "bytes=-": "",
        "bytes=5-4,": "",
    }
    for value, finding in strict.items():
        r = env.send("GET", path, headers={"Range": value})
        partial = isinstance(r, requests.Response) and r.status_code == 206
        t.record(cat, f"range {value!r}", r, expect="any", allowed={400, 416}, finding=finding,
                 violation="served part of the file for a malformed range" if partial else None)
    lenient = ["bytes=0-0,5-9", "bytes=0-0," * 500 + "1-1", "bytes=0-99999999999999999999999",
               "bytes = 0-1", "BYTES=0-1", "items=0-1", "bytes=1-1", "bytes=-5",
               "bytes=0-1, 1-2, 0-1", f"bytes=0-{size - 1}", "bytes=0-0," * 1000 + "0-0"]
    for value in lenient:
        r = env.send("GET", path, headers={"Range": value})
        t.record(cat, f"range {value[:24]!r}", r, expect="any")
    for value in ("bytes=²-", "bytes=9-5"):
        r = env.send("HEAD", path, headers={"Range": value})
        partial = isinstance(r, requests.Response) and r.status_code == 206
        t.record(cat, f"head range {value!r}", r, expect="any", allowed={400, 416},
                 violation="partial HEAD" if partial else None)
    r = env.send("GET", f"/jobs/{env.job}/results", params={"f": "npz"},
                 headers={"Range": "bytes=²-"})
    t.record(cat, "?f=npz range 'bytes=²-'", r, expect="any", allowed={400, 416}, finding="6",
             violation="partial" if isinstance(r, requests.Response) and r.status_code == 206
             else None)
    for inm in ("*", ",".join(['"x"'] * 5000), "W/", '"' * 1000):
        t.record(cat, f"if-none-match {inm[:12]!r}",
                 env.send("GET", path, headers={"If-None-Match": inm}), expect="any")
    # (a bare '..' is not sent: the client itself folds it away before the request leaves)
    for name in ("..%2F..%2F..%2Fstore.sqlite", "manifest.json", "%2e%2e%2fmanifest.json",
                 "stack.npz%00", "a" * 300, "preview-9999.png"):
        t.record(cat, f"result name {name[:20]!r}", env.send("GET", f"/jobs/{env.job}/results/"
                                                             + name), allowed={404})
    for f in ("zip", "../x", ""):
        t.record(cat, f"?f={f!r}", env.send("GET", f"/jobs/{env.job}/results", params={"f": f}),
                 allowed={404, 422})
    _finish(env, cat)


# --- Host header ---------------------------------------------------------------------------------
def test_host_header_injection(env):
    cat, t = "host-header", env.tally
    evil = "evil.example"

    def echoed(r) -> str | None:
        if not isinstance(r, requests.Response):
            return None
        text = " ".join(f"{k}: {v}" for k, v in r.headers.items()) + " " + r.text
        return f"{evil} is echoed in the answer" if evil in text else None

    gets = ["/datasets", f"/datasets/{env.good}", "/jobs", f"/jobs/{env.job}",
            f"/jobs/{env.job}/results", "/api", "/processes", "/processes/refocus"]
    for header in ({"Host": evil}, {"Host": f"{evil}:80"}, {"X-Forwarded-Host": evil},
                   {"Forwarded": f"host={evil}"}):
        name = next(iter(header.items()))
        for path in gets:
            r = env.send("GET", path, headers={**header, "Accept": "application/json"})
            t.record(cat, f"{name[0]} on GET {path[:24]}", r, expect="any",
                     finding="10", violation=echoed(r))
        r = env.send("POST", "/uploads", headers={
            **header, **TUS, "Upload-Length": "10",
            "Upload-Metadata": metadata(filename="h.npz")})
        t.record(cat, f"{name[0]} on POST /uploads", r, expect="any", finding="10",
                 violation=echoed(r))
        if isinstance(r, requests.Response) and r.status_code == 201:
            env.send("DELETE", _path(r.headers["location"]), headers=TUS)
        r = _post_job(env, inputs(env.good, [190.0]), headers=header)
        t.record(cat, f"{name[0]} on POST execution", r, expect="any", finding="10",
                 violation=echoed(r))
    r = env.raw(f"GET http://{evil}/api HTTP/1.1\r\nHost: {evil}\r\n"
                f"Authorization: Bearer {env.alice}\r\nConnection: close\r\n\r\n".encode())
    t.record(cat, "absolute-form request line", r, expect="any")
    _finish(env, cat)


# --- another user's things ------------------------------------------------------------------------
def test_cross_user_access(env):
    cat, t = "cross-user", env.tally
    up = {**TUS, "Upload-Offset": str(env.bob_upload_offset),
          "Content-Type": "application/offset+octet-stream"}
    probes = [("HEAD", f"/uploads/{env.bob_upload}", up, None),
              ("PATCH", f"/uploads/{env.bob_upload}", up, b"\x01" * 10),
              ("DELETE", f"/uploads/{env.bob_upload}", up, None),
              ("GET", f"/datasets/{env.bob_dataset}", {}, None),
              ("DELETE", f"/datasets/{env.bob_dataset}", {}, None),
              ("GET", f"/jobs/{env.bob_job}", {}, None),
              ("GET", f"/jobs/{env.bob_job}/events", {}, None),
              ("GET", f"/jobs/{env.bob_job}/results", {}, None),
              ("GET", f"/jobs/{env.bob_job}/results?f=npz", {}, None),
              ("GET", f"/jobs/{env.bob_job}/results/{env.result}", {}, None),
              ("HEAD", f"/jobs/{env.bob_job}/results/{env.result}", {}, None),
              ("DELETE", f"/jobs/{env.bob_job}", {}, None),
              ("GET", f"/datasets/{env.bob_upload}", {}, None)]
    for method, path, headers, body in probes:
        name = path.replace(env.bob_job, "<bob-job>").replace(
            env.bob_dataset, "<bob-dataset>").replace(env.bob_upload, "<bob-upload>")
        t.record(cat, f"{method} {name}", env.send(method, path, headers=headers, data=body),
                 allowed={404})
    t.record(cat, "submit on bob's dataset",
             _post_job(env, inputs(env.bob_dataset, [190.0])), allowed={404})
    for name, path in (("datasets", "/datasets"), ("jobs", "/jobs?limit=1000")):
        r = env.send("GET", path)
        leak = isinstance(r, requests.Response) and (env.bob_dataset in r.text
                                                     or env.bob_job in r.text)
        t.record(cat, f"list {name}", r, expect="any",
                 violation="bob's ids are listed to alice" if leak else None)
    bob_id = env.bob.split("_")[1]
    for name, header in (("no token", None), ("empty bearer", "Bearer "),
                         ("basic", "Basic YWxpY2U6eA=="), ("bob's id, no secret",
                                                           f"Bearer cpi_{bob_id}_"),
                         ("bob's id, alice's secret",
                          f"Bearer cpi_{bob_id}_{env.alice.split('_', 2)[2]}"),
                         ("bob's token, one char off", "Bearer " + env.bob[:-1]
                          + ("A" if env.bob[-1] != "A" else "B")),
                         ("unicode token", "Bearer cpi_²_³".encode()),
                         ("10 kB token", "Bearer " + "a" * 10_000)):
        h = {} if header is None else {"Authorization": header}
        for method, path in (("GET", f"/datasets/{env.bob_dataset}"), ("GET", "/jobs")):
            t.record(cat, f"{name} {path[:10]}", env.send(method, path, tok=None, headers=h),
                     allowed={401, 431})
    t.record(cat, "admin route as alice", env.send("GET", "/admin/workers"), allowed={403})
    # bob still has everything, unchanged
    h = env.send("HEAD", f"/uploads/{env.bob_upload}", tok=env.bob, headers=TUS)
    t.record(cat, "bob's upload intact", h, expect="any",
             violation=None if isinstance(h, requests.Response) and h.status_code == 200 and
             h.headers.get("upload-offset") == str(env.bob_upload_offset) else
             f"bob's upload changed: {h}")
    j = env.send("GET", f"/jobs/{env.bob_job}", tok=env.bob)
    t.record(cat, "bob's job intact", j, expect="any",
             violation=None if isinstance(j, requests.Response) and j.status_code == 200 and
             j.json()["status"] == "successful" else f"bob's job changed: {j}")
    _finish(env, cat)


# --- property-based: JSON bodies, tus headers, Range ---------------------------------------
JSON_LEAF = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | \
    st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
JSON_VALUE = st.recursive(JSON_LEAF, lambda c: st.lists(c, max_size=4) |
                          st.dictionaries(st.text(max_size=6), c, max_size=4), max_leaves=8)
INPUT_FIELDS = ["dataset", "optics", "optics.model", "optics.f", "optics.za", "optics.zb", "z",
                "z.0", "z_range", "transform", "aperture", "p", "flip_a", "flip_b",
                "correction", "interpolation", "extra"]
HEADER_TEXT = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0xFF),
                      max_size=22) | st.sampled_from(["0", "1", "64", "²", "¹", "+1", "-0", "00"])


def _non_finite(v) -> bool:
    if isinstance(v, float):
        return not math.isfinite(v)
    if isinstance(v, list):
        return any(_non_finite(x) for x in v)
    if isinstance(v, dict):
        return any(_non_finite(x) for x in v.values())
    return False


def test_hypothesis_bodies_and_headers(env):
    cat, t = "hypothesis", env.tally
    good = inputs(env.good, [190.0, 195.0])

    @HYPOTHESIS
    @given(where=st.lists(st.sampled_from(INPUT_FIELDS), min_size=1, max_size=3, unique=True),
           values=st.lists(JSON_VALUE, min_size=3, max_size=3))
    def json_body(where, values):
        body = json.loads(json.dumps(good))
        for path, v in zip(where, values, strict=False):
            with contextlib.suppress(KeyError, IndexError, TypeError, ValueError):
                body = _with(body, path, v)
        r = _post_job(env, body)
        nonfinite = _non_finite(body["inputs"])
        t.record(cat, f"json {json.dumps(body['inputs'], allow_nan=True)[:60]}", r, expect="any",
                 violation="a non-finite number was accepted" if nonfinite and
                 isinstance(r, requests.Response) and r.status_code < 300 else None)

    json_body()

    @HYPOTHESIS
    @given(value=HEADER_TEXT)
    def upload_length(value):
        r = env.send("POST", "/uploads", headers={
            **TUS, "Upload-Length": value.encode("latin1"),
            "Upload-Metadata": metadata(filename="h.npz")})
        v = value.strip(" ")
        valid = v.isascii() and v.isdigit() and 0 < int(v) <= MAX_UPLOAD
        t.record(cat, f"upload-length {value!r}", r, expect="any" if valid else "refuse",
                 allowed=None if valid else {400, 413}, finding="" if v.isascii() else "6")
        if isinstance(r, requests.Response) and r.status_code == 201:
            env.send("DELETE", _path(r.headers["location"]), headers=TUS)

    upload_length()

    r = env.send("POST", "/uploads", headers={**TUS, "Upload-Length": "64",
                                              "Upload-Metadata": metadata(filename="h.npz")})
    assert isinstance(r, requests.Response) and r.status_code == 201, r
    loc = _path(r.headers["location"])

    @HYPOTHESIS
    @given(value=HEADER_TEXT)
    def upload_offset(value):
        r = env.send("PATCH", loc, data=b"", headers={
            **TUS, "Upload-Offset": value.encode("latin1"),
            "Content-Type": "application/offset+octet-stream"})
        v = value.strip(" ")
        digits = v.isascii() and v.isdigit()
        if digits and int(v) == 0:
            t.record(cat, f"upload-offset {value!r}", r, expect="any")
        else:
            allowed = ({409} if len(v) <= 19 else {400, 409}) if digits else {400}
            t.record(cat, f"upload-offset {value!r}", r, allowed=allowed,
                     finding="" if v.isascii() else "6")

    upload_offset()

    path = f"/jobs/{env.job}/results/{env.result}"

    @HYPOTHESIS
    @given(spec=HEADER_TEXT)
    def range_header(spec):
        r = env.send("GET", path, headers={"Range": b"bytes=" + spec.encode("latin1")})
        odd = any(c not in "0123456789-, " for c in spec)
        partial = isinstance(r, requests.Response) and r.status_code == 206
        t.record(cat, f"range bytes={spec!r}", r, expect="any",
                 violation="a part served for a malformed range" if odd and partial else None)

    range_header()
    env.send("DELETE", loc, headers=TUS)
    _finish(env, cat)


# --- hostile uploads (last: before the fixes one of them keeps the server from restarting) ---
def test_hostile_uploads(env):
    cat, t = "hostile-uploads", env.tally
    files = hostile_files(
        {"store": str(env.srv.data_dir / "store.sqlite"), "h5": str(env.bob_path),
         "h5_shape": "8,8,8,8"},
        env.good_bytes, env.bob_path.read_bytes(), np.random.default_rng(10))
    for f in files:
        before = _peak_rss(env.srv.proc.pid)
        r, loc = _tus_upload(env, f.filename, f.data, **f.meta)
        grew = _peak_rss(env.srv.proc.pid) - before
        violation = None
        if before and grew > RSS_JUMP:
            violation = f"the HTTP process's peak RSS grew by {grew // MiB} MiB (finding 4)"
        if loc is not None and isinstance(r, requests.Response) and r.status_code != 204:
            h = env.send("HEAD", loc, headers=TUS)
            if isinstance(h, requests.Response) and h.status_code == 200 and \
                    h.headers.get("upload-offset") == str(len(f.data)):
                violation = "the upload stays 'uploading' with every byte received (finding 2)"
        t.record(cat, f.case, r, expect=f.expect, allowed={400, 413, 422, 507},
                 finding=f.finding, violation=violation)
        if loc is not None and isinstance(r, requests.Response) and r.status_code == 204:
            env.send("DELETE", f"/datasets/{loc.rsplit('/', 1)[-1]}")  # keep the quota free
    _finish(env, cat)


def test_totals(env):
    """Over every category: at least 300 hostile requests, none answered 5xx or accepted."""
    missing = [c for c in CATEGORIES if c not in env.tally.categories()]
    if missing:
        pytest.skip(f"categories not run in this selection: {missing}")
    print("\n" + env.tally.report())
    assert len(env.tally.outcomes) >= 300
    assert not env.tally.bad(), f"{len(env.tally.bad())} bad answers (see the table)"
    assert all(not v for v in env.restarts.values()), env.restarts
