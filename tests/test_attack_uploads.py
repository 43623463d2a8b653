"""Hostile uploads against a real ``cpi-cl serve``: writes that tell the truth on a full disk (a
real, small tmpfs as the data dir), quota and free space that concurrent uploads cannot overrun,
strict integer headers, PATCHes to closed uploads, files whose readers blow up, and start-up
recovery that never stops on one bad record."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import shutil
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import requests
from cpi_cl.server.jobs import _check_range
from cpi_cl.server.problems import Problem
from cpi_cl.server.store import Store, disk_full

from tests.server_fixtures import Server, auth, dataset_file, inputs, make_token
from tests.test_server_tus import TUS, assert_problem, create, head, patch

MiB = 1 << 20
QUOTA = MiB  #: the module server's per-user quota (--quota-gib 1/1024)


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def upload_id(loc: str) -> str:
    return loc.rsplit("/", 1)[1]


def upload_whole(url: str, tok: str, data: bytes, filename: str, **kv: str) -> tuple[str, int]:
    """Create an upload and send ``data`` in one PATCH: (upload id, the PATCH's status)."""
    r = create(url, tok, len(data), filename=filename, **kv)
    assert r.status_code == 201, r.text
    loc = r.headers["location"]
    return upload_id(loc), patch(loc, tok, 0, data).status_code


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    base = tmp_path_factory.mktemp("attack-uploads")
    data = base / "data"
    users = ("alice", "racer", "zipper")
    tokens = {u: make_token(data, u) for u in users}
    with Server(data, "--quota-gib", str(QUOTA / (1 << 30)), workers=0) as server:
        yield {"srv": server, "url": server.url, "base": base, **tokens}


# --- strict integers ---------------------------------------------------------------------------
def test_unicode_digits_in_tus_headers_are_400_not_500(srv):
    url, tok = srv["url"], srv["alice"]
    for value in ("²³", "¹", "1²", "³"):  # str.isdigit() is True for each
        r = requests.post(f"{url}/uploads", headers={**TUS, **auth(tok), "Upload-Length": value,
                                                     "Upload-Metadata": ""})
        assert_problem(r, 400, "invalid-header")
    loc = create(url, tok, 100, filename="g.npz").headers["location"]
    for value in ("¹", "0²", "-1", "+1", "0x1", "1 2"):
        assert_problem(patch(loc, tok, 0, b"x", **{"Upload-Offset": value}), 400,
                       "invalid-header")
    assert head(loc, tok).headers["upload-offset"] == "0"
    requests.delete(loc, headers={**TUS, **auth(tok)})


@pytest.mark.parametrize("value", ["bytes=²-", "bytes=0-²", "bytes=-¹", "bytes=¹-²",
                                   "bytes=" + "1" * 5000 + "-", "bytes=-", "bytes=5-2",
                                   "bytes=x-"])
def test_a_range_that_is_not_ascii_digits_is_416(value):
    with pytest.raises(Problem) as exc:
        _check_range(value, 2000)
    assert exc.value.status == 416 and exc.value.headers["Content-Range"] == "bytes */2000"


@pytest.mark.parametrize("value", ["bytes=100-1099", "bytes=-10", "bytes=0-", "bytes=1-2,3-4",
                                   "items=1-2"])
def test_a_good_range_is_left_to_the_file_response(value):
    _check_range(value, 2000)


# --- the offset check and closed uploads ---------------------------------------------------------
def test_an_upload_offset_ahead_of_the_server_is_409(srv):
    url, tok = srv["url"], srv["alice"]
    loc = create(url, tok, 1000, filename="g.npz").headers["location"]
    assert patch(loc, tok, 0, b"a" * 100).status_code == 204
    r = patch(loc, tok, 200, b"b" * 100)  # would be written at 100, where the client did not aim
    assert_problem(r, 409, "offset-mismatch")
    assert r.headers["upload-offset"] == "100"
    assert head(loc, tok).headers["upload-offset"] == "100"
    part = srv["srv"].data_dir / "uploads" / f"{upload_id(loc)}.part"
    assert part.read_bytes() == b"a" * 100
    requests.delete(loc, headers={**TUS, **auth(tok)})


def test_a_patch_to_a_complete_upload_touches_nothing(srv):
    url, tok = srv["url"], srv["alice"]
    path, _ = dataset_file(srv["base"], 12)
    data = path.read_bytes()
    uid, status = upload_whole(url, tok, data, "g.npz")
    assert status == 204
    loc = f"{url}/uploads/{uid}"
    before = requests.get(f"{url}/datasets/{uid}", headers=auth(tok)).json()
    assert before["sha256"] == sha(data)
    # a retried last PATCH (empty, at the end) is answered, nothing else is taken
    r = patch(loc, tok, len(data), b"")
    assert r.status_code == 204 and r.headers["upload-offset"] == str(len(data))
    for offset, body in ((0, data[:100]), (len(data), b"more"), (len(data) - 4, b"tail")):
        r = patch(loc, tok, offset, body)
        assert_problem(r, 409, "upload-complete")
        assert r.headers["upload-offset"] == str(len(data))
    assert not (srv["srv"].data_dir / "uploads" / f"{uid}.part").exists()
    h = head(loc, tok)
    assert h.status_code == 200 and h.headers["upload-offset"] == str(len(data))
    after = requests.get(f"{url}/datasets/{uid}", headers=auth(tok))
    assert after.status_code == 200 and after.json() == before
    stored = srv["srv"].data_dir / "datasets" / uid / "data.npz"
    assert sha(stored.read_bytes()) == sha(data)


# --- quota ---------------------------------------------------------------------------------------
def test_concurrent_uploads_cannot_overrun_the_quota(srv):
    """30 creations of 600 kB at once against a 1 MiB quota: exactly one is accepted."""
    url, tok = srv["url"], srv["racer"]
    n, length = 30, 600_000
    gate = threading.Barrier(n, timeout=60)
    answers: list[requests.Response] = []

    def one() -> None:
        with requests.Session() as s:
            s.get(f"{url}/livez", timeout=30)  # connect before the gate opens
            gate.wait()
            answers.append(s.post(f"{url}/uploads", timeout=60, headers={
                **TUS, **auth(tok), "Upload-Length": str(length),
                "Upload-Metadata": "filename Zy5ucHo="}))  # g.npz

    threads = [threading.Thread(target=one) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(answers) == n
    codes = sorted(r.status_code for r in answers)
    assert codes == [201] + [413] * (n - 1), codes
    for r in answers:
        if r.status_code == 413:
            assert r.json()["type"].endswith("quota-exceeded")
        else:
            requests.delete(r.headers["location"], headers={**TUS, **auth(tok)})


def test_the_quota_counts_the_uncompressed_gamma(srv):
    """A 5 kB compressed .npz holding a 4 MiB Gamma does not fit a 1 MiB quota."""
    url, tok, base = srv["url"], srv["zipper"], srv["base"]
    g = np.zeros((32, 32, 32, 32), np.float32)
    g[::7, ::5, 3, 2] = 1.0
    buf = io.BytesIO()
    np.savez_compressed(buf, gamma=g, pitch_a=np.float64(0.2), pitch_b=np.float64(0.2))
    small = buf.getvalue()
    assert len(small) < QUOTA < g.nbytes
    r = create(url, tok, len(small), filename="zip.npz")
    assert r.status_code == 201
    loc = r.headers["location"]
    assert_problem(patch(loc, tok, 0, small), 413, "quota-exceeded")
    uid = upload_id(loc)
    assert head(loc, tok).status_code == 410
    assert requests.get(f"{url}/datasets/{uid}", headers=auth(tok)).status_code == 404
    data_dir = srv["srv"].data_dir
    assert not (data_dir / "datasets" / uid).exists()
    assert not (data_dir / "uploads" / f"{uid}.part").exists()
    # the rejected upload holds none of the quota: a dataset that fits still does
    path, _ = dataset_file(base, 12, "fits.npz")
    uid, status = upload_whole(url, tok, path.read_bytes(), "fits.npz")
    assert status == 204
    d = requests.get(f"{url}/datasets/{uid}", headers=auth(tok)).json()
    assert d["sha256"] == sha(path.read_bytes())


# --- files whose readers blow up, and start-up recovery -----------------------------------------
def _not_a_tiff(rng: np.random.Generator) -> bytes:
    """A TIFF magic with no first page, then noise: tifffile's series[0] raised IndexError."""
    return b"II*\x00" + b"\x00" * 4 + rng.bytes(3000)


def _h5_with_a_group_named_pitch_a(folder: Path) -> bytes:
    p = folder / "group.h5"
    with h5py.File(p, "w") as f:
        f["gamma"] = np.ones((4, 4, 4, 4), np.float32)
        f.create_group("pitch_a")  # f["pitch_a"][()] raised TypeError
        f.attrs["pitch_b"] = 0.2
    return p.read_bytes()


def _crash_left_pending(data: Path, user: str, filename: str, payload: bytes | None,
                        metadata: str | None = None) -> str:
    """An upload as a crash leaves it: every byte committed, never closed. ``payload`` None:
    its part file is gone too; ``metadata``: the row's metadata column instead of valid JSON."""
    st = Store(data / "store.sqlite")
    uid = os.urandom(16).hex()
    length = len(payload) if payload is not None else 5000
    kind = "frames" if filename.endswith(".tif") else "gamma"
    st.create_upload({"id": uid, "user": user, "filename": filename, "kind": kind,
                      "length": length, "metadata": metadata or json.dumps({
                          "raw": "", "meta": {"filename": filename}, "extra": {}}),
                      "created": time.time(), "expires": time.time() + 3600},
                     quota_bytes=1 << 40, min_free_bytes=0, free_bytes=lambda: 1 << 40)
    assert st.advance_upload(uid, 0, length)
    st.close()
    if payload is not None:
        (data / "uploads" / f"{uid}.part").write_bytes(payload)
    return uid


def test_hostile_files_are_422_and_restarts_stay_clean(tmp_path):
    rng = np.random.default_rng(10)
    data = tmp_path / "data"
    tok = make_token(data, "mallory")
    good, _ = dataset_file(tmp_path, 12)
    with Server(data, workers=0) as server:
        url = server.url
        good_id, status = upload_whole(url, tok, good.read_bytes(), "good.npz")
        assert status == 204
        for filename, payload in (("x.tif", _not_a_tiff(rng)),
                                  ("g.h5", _h5_with_a_group_named_pitch_a(tmp_path))):
            r = create(url, tok, len(payload), filename=filename)
            loc = r.headers["location"]
            assert_problem(patch(loc, tok, 0, payload), 422, "invalid-dataset")
            assert head(loc, tok).status_code == 410
            assert_problem(patch(loc, tok, len(payload), b""), 410, "upload-rejected")
            assert requests.get(f"{url}/datasets/{upload_id(loc)}",
                                headers=auth(tok)).status_code == 404
        server.stop()
        # records a crash could leave behind: they must not keep the next start from finishing
        pending = [_crash_left_pending(data, "mallory", "x.tif", _not_a_tiff(rng)),
                   _crash_left_pending(data, "mallory", "lost.npz", None),
                   _crash_left_pending(data, "mallory", "torn.npz", good.read_bytes(), "{")]
        server.start()  # waits for /readyz 200
        assert requests.get(f"{url}/readyz").status_code == 200
        for uid in pending:
            assert head(f"{url}/uploads/{uid}", tok).status_code == 410
        d = requests.get(f"{url}/datasets/{good_id}", headers=auth(tok))
        assert d.status_code == 200 and d.json()["sha256"] == sha(good.read_bytes())
        stored = data / "datasets" / good_id / "data.npz"
        assert sha(stored.read_bytes()) == sha(good.read_bytes())
        server.restart()  # and once more: nothing is left half-closed
        assert requests.get(f"{url}/datasets/{good_id}", headers=auth(tok)).status_code == 200


# --- a full disk, for real -----------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A 20 MiB tmpfs with room for 1000 files (needs root); unmounted afterwards."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=20m,nr_inodes=1000,mode=0700",
                            "tmpfs", str(mnt)], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a tmpfs to fill ({exc}); the full-disk tests need root")
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs to fill ({r.stderr.strip() or r.returncode}); "
                    "the full-disk tests need root")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True, timeout=30).returncode:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


def fill(disk: Path, leave: int = 0) -> Path:
    """Write a filler file until the disk is full, then give back ``leave`` bytes."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        for block in (1 << 20, 1 << 12, 1):
            for _ in range(64 << 20):  # bounded: never more writes than the disk has bytes
                try:
                    if os.write(fd, b"\0" * block) < block:
                        break
                except OSError as exc:
                    assert exc.errno == errno.ENOSPC, exc
                    break
    finally:
        os.close(fd)
    if leave:
        os.truncate(filler, filler.stat().st_size - leave)
    return filler


def test_a_full_disk_is_507_keeps_nothing_and_the_upload_resumes(small_disk, tmp_path):
    data = small_disk  # the mount itself: the server log (in its parent) stays off it
    tok = make_token(data, "filler")
    big, _ = dataset_file(tmp_path, 16, "big.npz")  # off the small disk
    payload = big.read_bytes()
    small, _ = dataset_file(tmp_path, 8, "small.npz")
    with Server(data, "--min-free-gib", "0", workers=0) as server:
        url = server.url
        ds, status = upload_whole(url, tok, small.read_bytes(), "small.npz")
        assert status == 204
        r = create(url, tok, len(payload), filename="big.npz", sha256=sha(payload))
        loc = r.headers["location"]
        part = data / "uploads" / f"{upload_id(loc)}.part"
        first = 100_000
        assert patch(loc, tok, 0, payload[:first]).status_code == 204

        # a few kB free: the write comes up short, then fails
        filler = fill(small_disk, leave=8192)
        r = patch(loc, tok, first, payload[first:first + 100_000])
        assert_problem(r, 507, "insufficient-storage")
        assert r.headers["upload-offset"] == str(first)
        assert head(loc, tok).headers["upload-offset"] == str(first)
        assert part.read_bytes() == payload[:first]  # nothing past the committed offset

        # no byte free: uploads, chunks and the store all answer 507 (or 413), never 500
        fill(small_disk)
        assert_problem(patch(loc, tok, first, payload[first:]), 507, "insufficient-storage")
        assert_problem(create(url, tok, 1000, filename="more.npz"), 413, "insufficient-storage")
        seen = []
        for _ in range(10):
            r = requests.post(f"{url}/processes/refocus/execution", json=inputs(ds, [200.0]),
                              headers=auth(tok))
            seen.append(r.status_code)
            if r.status_code != 201:
                break
        assert 500 not in seen and seen[-1] in (503, 507), seen
        assert r.headers["content-type"] == "application/problem+json"
        assert head(loc, tok).headers["upload-offset"] == str(first)
        # no file can be created either: the upload's part file cannot be, 507
        spares = small_disk / "spares"
        spares.mkdir()
        for k in range(1000):
            try:
                (spares / str(k)).touch()
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
                break
        else:
            pytest.fail("1000 files fit on a tmpfs mounted with nr_inodes=1000")
        assert_problem(create(url, tok, 1000, filename="more.npz"), 507, "insufficient-storage")
        shutil.rmtree(spares)

        # room again: the upload resumes where it stood and the stored file is the one sent
        filler.unlink()
        r = patch(loc, tok, first, payload[first:])
        assert r.status_code == 204, r.text
        d = requests.get(f"{url}/datasets/{upload_id(loc)}", headers=auth(tok)).json()
        stored = data / "datasets" / upload_id(loc) / "data.npz"
        assert d["sha256"] == sha(payload) == sha(stored.read_bytes())
        r = requests.post(f"{url}/processes/refocus/execution", json=inputs(ds, [200.0]),
                          headers=auth(tok))
        assert r.status_code == 201, r.text


def test_free_space_is_reserved_for_uploads_in_progress(small_disk):
    """Three 9.25 MB uploads on a 20 MiB disk: the third does not fit beside the two promised."""
    data = small_disk  # the mount itself: the server log (in its parent) stays off it
    tok = make_token(data, "hog")
    length = 9_250_000
    with Server(data, "--min-free-gib", "0", workers=0) as server:
        url = server.url
        first, second = (create(url, tok, length, filename=f"{k}.npz") for k in "ab")
        assert first.status_code == second.status_code == 201
        # bytes written to an upload leave the disk and its promise alike
        assert patch(second.headers["location"], tok, 0, b"\0" * MiB).status_code == 204
        assert_problem(create(url, tok, length, filename="c.npz"), 413, "insufficient-storage")
        assert requests.delete(first.headers["location"],
                               headers={**TUS, **auth(tok)}).status_code == 204
        with contextlib.closing(create(url, tok, length, filename="c.npz")) as third:
            assert third.status_code == 201


def test_disk_full_tells_a_full_disk_from_other_errors(tmp_path):
    for code in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        assert disk_full(OSError(code, os.strerror(code)))
    assert not disk_full(OSError(errno.ENOENT, "gone"))
    assert not disk_full(ValueError("no"))
    c = sqlite3.connect(tmp_path / "tiny.sqlite")
    c.execute("CREATE TABLE t (b BLOB)")
    c.execute("PRAGMA max_page_count = 3")
    with pytest.raises(sqlite3.OperationalError) as full:
        c.execute("INSERT INTO t VALUES (?)", (b"x" * 100_000,))
    c.close()
    assert disk_full(full.value), full.value
    assert not disk_full(sqlite3.OperationalError("database is locked"))


@pytest.mark.parametrize(("sent", "kept"), [
    ("C:\\Users\\me\\gamma.npz", "gamma.npz"), ("..\\..\\..\\e3.npz", "e3.npz"),
    ("a/../../x.npz", "x.npz"), ("tab\there.npz", "tabhere.npz")])
def test_the_stored_filename_is_a_bare_label(srv, tmp_path, sent, kept):
    """Windows paths, dot-dot segments and control characters never reach the stored name."""
    path, _ = dataset_file(tmp_path, n=4)
    up, status = upload_whole(srv["url"], srv["alice"], path.read_bytes(), sent)
    assert status == 204
    r = requests.get(f"{srv['url']}/datasets/{up}", headers=auth(srv["alice"]), timeout=30)
    assert r.status_code == 200 and r.json()["filename"] == kept
    requests.delete(f"{srv['url']}/datasets/{up}", headers=auth(srv["alice"]), timeout=30)


def test_terminating_an_upload_removes_its_bytes_and_frees_the_quota(srv):
    """tus termination: the part file goes with the upload (a mutant that kept it survived),
    and the bytes it reserved count no longer against the quota."""
    url, tok = srv["url"], make_token(srv["srv"].data_dir, "terminator")  # nothing stored yet
    r = create(url, tok, QUOTA - 1000, filename="big.npz")
    assert r.status_code == 201, r.text
    loc = r.headers["location"]
    part = srv["srv"].data_dir / "uploads" / f"{upload_id(loc)}.part"
    assert patch(loc, tok, 0, b"\0" * 4096).status_code == 204
    assert part.stat().st_size == 4096
    assert create(url, tok, 2000, filename="more.npz").status_code == 413  # reserved
    d = requests.delete(loc, headers={**TUS, **auth(tok)}, timeout=30)
    assert d.status_code == 204
    assert not part.exists()
    assert head(loc, tok).status_code == 404
    again = create(url, tok, 2000, filename="more.npz")
    assert again.status_code == 201, again.text
    requests.delete(again.headers["location"], headers={**TUS, **auth(tok)}, timeout=30)
