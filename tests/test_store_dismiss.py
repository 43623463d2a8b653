"""Dismissing a job holds the store's write lock for one rename, not for the deletion of its
files (real SQLite files, the real Store; each interleaving forced by events, never by
timing): meanwhile another connection writes with a busy timeout of 0, a worker's finish is
still fenced out, and a crash on either side of the commit leaves a trash folder that the
next start (the real ``cpi-cl serve``) deletes or puts back."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import requests
from cpi_cl.server.store import TRASH_PREFIX, Store, new_id, trash_job, trash_name

from tests.server_fixtures import ROOT, Server, auth, make_token

WAIT = 120.0  #: generous bound on every wait for another thread (never reached when correct)


class HeldStore(Store):
    """The real Store whose trash deletion waits until the test lets it go (an explicit
    interleaving: the deletion is "in progress" for as long as the test needs)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.deleting = threading.Event()
        self.go = threading.Event()

    def delete_trash(self, trash: Path) -> None:
        self.deleting.set()
        assert self.go.wait(WAIT), "the test never let the deletion go"
        super().delete_trash(trash)


def add_job(store: Store, user: str = "alice") -> str:
    job = {"id": new_id(), "user": user, "process": "refocus", "dataset": None,
           "inputs": json.dumps({}), "max_attempts": 3, "idem_key": None,
           "request_hash": "h", "planes_total": 1}
    store.create_job(job, max_active=100)
    return job["id"]


def results_folder(jobs: Path, job_id: str, files: int = 50) -> Path:
    """A job folder with a results folder of ``files`` files (and a nested one)."""
    folder = jobs / job_id
    (folder / "results" / "planes").mkdir(parents=True)
    for k in range(files):
        (folder / "results" / "planes" / f"z{k:03d}.png").write_bytes(b"x" * 256)
    (folder / "results" / "stack.npz").write_bytes(b"y" * 4096)
    return folder


def successful_job(store: Store, jobs: Path) -> tuple[str, Path]:
    """A job finished by a worker through the real claim/finish path, with its results."""
    jid = add_job(store)
    job = store.claim("w-1", 30.0)
    assert job is not None and job["id"] == jid
    attempt = results_folder(jobs, jid)
    staged = attempt / "attempt-1"
    (attempt / "results").rename(staged)
    assert store.finish(jid, 1, "w-1", "successful", results={"files": {}},
                        commit_files=lambda: staged.rename(attempt / "results"))
    return jid, attempt


def trash_of(jobs: Path) -> list[Path]:
    return sorted(p for p in jobs.iterdir() if p.name.startswith(TRASH_PREFIX))


@pytest.fixture
def site(tmp_path: Path) -> tuple[Path, Path]:
    jobs = tmp_path / "jobs"
    jobs.mkdir()
    return tmp_path / "store.sqlite", jobs


def test_other_writers_go_on_while_a_dismissed_jobs_files_are_deleted(site):
    """Today's fault: ``cleanup`` (the rmtree of a results folder of GBs) ran inside the write
    transaction, so a write with busy_timeout=0 meanwhile failed with "database is locked"."""
    db, jobs = site
    store = HeldStore(db)
    jid, folder = successful_job(store, jobs)
    out: dict = {}
    t = threading.Thread(target=lambda: out.setdefault("job", store.dismiss(jid, folder)),
                         daemon=True)
    t.start()
    try:
        assert store.deleting.wait(WAIT), "dismiss never reached its deletion"
        other = Store(db)  # another connection, as a worker process or another request has
        # the dismissal is committed already, and its files are out of the job's place
        assert other.job(jid)["status"] == "dismissed"
        assert not folder.exists()
        [trash] = trash_of(jobs)
        assert trash_job(trash.name) == jid and (trash / "results" / "stack.npz").exists()
        # writers of every kind get the lock at once (busy timeout 0: no waiting at all)
        with other.tx(busy_seconds=0) as c:
            c.execute("INSERT INTO workers (id, pid, device, started, heartbeat, state) "
                      "VALUES ('w-2', 1, NULL, 0, 0, 'idle')")
        other.conn().execute("PRAGMA busy_timeout=0")
        other.add_event(jid, 1, "probe")
        other.register_worker("w-3", 2, None)
        assert add_job(other, "bob")
    finally:
        store.go.set()
        t.join(WAIT)
    assert not t.is_alive()
    assert out["job"]["status"] == "dismissed" and out["job"]["results"] is None
    assert trash_of(jobs) == [] and not folder.exists()  # nothing left behind
    assert "probe" in [e["kind"] for e in store.events(jid)]


def test_a_cancelled_jobs_worker_cannot_commit_while_its_files_are_deleted(site):
    """A running job dismissed: its worker's finish (which renames its attempt into place
    under the lock) is fenced out, before and after the commit; its heartbeat says so."""
    db, jobs = site
    store = HeldStore(db)
    jid = add_job(store)
    assert store.claim("w-1", 30.0)["id"] == jid
    attempt = jobs / jid / "attempt-1"
    attempt.mkdir(parents=True)
    (attempt / "part.npz").write_bytes(b"z" * 1024)
    t = threading.Thread(target=store.dismiss, args=(jid, jobs / jid), daemon=True)
    t.start()
    worker = Store(db)
    committed = []
    try:
        assert store.deleting.wait(WAIT)
        assert not worker.heartbeat(jid, 1, "w-1", 30.0, busy_seconds=0)
        assert not worker.finish(jid, 1, "w-1", "successful", results={},
                                 commit_files=lambda: committed.append(True))
    finally:
        store.go.set()
        t.join(WAIT)
    assert committed == []
    row = store.job(jid)
    assert (row["status"], row["reason"]) == ("dismissed", "cancelled")
    assert not (jobs / jid).exists() and trash_of(jobs) == []


def test_dismiss_of_a_job_without_files_and_the_old_hook_form(site):
    """No folder (a job that never ran; a folder already gone): nothing to move. A function
    of the job's row (the form tests and older callers use) may name the folder, or None."""
    db, jobs = site
    store = Store(db)
    a, b = add_job(store), add_job(store)
    assert store.dismiss(a, jobs / a)["status"] == "dismissed"
    assert store.dismiss(b, lambda row: None)["status"] == "dismissed"
    c, folder = successful_job(store, jobs)
    seen = []
    assert store.dismiss(c, lambda row: seen.append(row["status"]) or folder)["results"] is None
    assert seen == ["successful"] and not folder.exists() and trash_of(jobs) == []
    assert store.dismiss("no-such-job", jobs / "no-such-job") is None
    assert trash_of(jobs) == []


def test_trash_names():
    jid = new_id()
    assert trash_job(trash_name(jid)) == jid
    assert trash_name(jid) != trash_name(jid)
    for name in (jid, "results", TRASH_PREFIX, TRASH_PREFIX + jid, TRASH_PREFIX + "-x"):
        assert trash_job(name) is None, name


CRASH_AFTER_COMMIT = """
import os, sys
from pathlib import Path
from cpi_cl.server.store import Store

class Crash(Store):
    def delete_trash(self, trash):
        os._exit(9)  # the process dies after the commit, before any file is deleted

Crash(sys.argv[1]).dismiss(sys.argv[2], Path(sys.argv[3]))
"""


def test_sweep_deletes_a_dismissed_jobs_trash_and_restores_a_rolled_back_one(site):
    """The two crashes: after the commit (a real process killed before its deletion: the job
    is dismissed, its trash remains) and before it (SQLite rolls the transaction back; the
    rename had happened: the job is still successful, its results in the trash)."""
    db, jobs = site
    store = Store(db)
    gone, gone_folder = successful_job(store, jobs)
    r = subprocess.run([sys.executable, "-c", CRASH_AFTER_COMMIT, str(db), gone,
                        str(gone_folder)], cwd=ROOT, capture_output=True, text=True,
                       timeout=WAIT)
    assert r.returncode == 9, r.stderr
    assert store.job(gone)["status"] == "dismissed"
    [left] = trash_of(jobs)
    assert trash_job(left.name) == gone and not gone_folder.exists()

    kept, kept_folder = successful_job(store, jobs)
    rolled_back = jobs / trash_name(kept)
    kept_folder.rename(rolled_back)  # what the rename left when its transaction was lost
    stray = jobs / trash_name(new_id())  # a job the store never knew
    stray.mkdir()
    assert store.sweep_trash(jobs) == {"deleted": 2, "restored": 1}
    assert trash_of(jobs) == []
    assert (kept_folder / "results" / "stack.npz").exists()
    assert store.job(kept)["status"] == "successful"
    assert store.sweep_trash(jobs) == {"deleted": 0, "restored": 0}  # idempotent


def test_sweep_merges_into_a_folder_made_again_meanwhile(site):
    """A worker still writing an attempt may have made the job's folder again after the
    rename: the trash's results move back beside it; the trash's older copies go."""
    db, jobs = site
    store = Store(db)
    jid, folder = successful_job(store, jobs)
    trash = jobs / trash_name(jid)
    folder.rename(trash)
    (trash / "attempt-2").mkdir()
    (trash / "attempt-2" / "old").write_text("older")
    (folder / "attempt-2").mkdir(parents=True)
    (folder / "attempt-2" / "new").write_text("newer")
    assert store.sweep_trash(jobs) == {"deleted": 0, "restored": 1}
    assert (folder / "results" / "stack.npz").exists()
    assert sorted(p.name for p in (folder / "attempt-2").iterdir()) == ["new"]
    assert trash_of(jobs) == []


def test_the_server_sweeps_the_trash_at_start_and_dismiss_leaves_none(tmp_path):
    """The real ``cpi-cl serve``: trash left by crashed dismissals is settled at start; a
    DELETE /jobs/{id} removes the results and leaves no trash."""
    data = tmp_path / "data"
    token = make_token(data, "alice")
    jobs = data / "jobs"
    jobs.mkdir(exist_ok=True)
    store = Store(data / "store.sqlite")
    gone, gone_folder = successful_job(store, jobs)
    store.conn().execute("UPDATE jobs SET status = 'dismissed' WHERE id = ?", (gone,))
    gone_folder.rename(jobs / trash_name(gone))
    kept, kept_folder = successful_job(store, jobs)
    kept_folder.rename(jobs / trash_name(kept))
    store.close()
    with Server(data, workers=0) as srv:
        assert trash_of(jobs) == []
        assert (kept_folder / "results" / "stack.npz").exists() and not gone_folder.exists()
        r = requests.delete(f"{srv.url}/jobs/{kept}", headers=auth(token), timeout=60)
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "dismissed"
        assert not kept_folder.exists() and trash_of(jobs) == []


def test_a_file_or_link_where_the_jobs_folder_goes_is_removed_too(site, tmp_path):
    """Whatever stands at the job's folder goes, and no trash stays: a plain file, or a link
    (removed itself, never what it points to)."""
    db, jobs = site
    store = Store(db)
    a, b = add_job(store), add_job(store)
    (jobs / a).write_text("a file where the job's folder goes")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("not the job's")
    (jobs / b).symlink_to(outside, target_is_directory=True)
    for jid in (a, b):
        assert store.dismiss(jid, jobs / jid)["status"] == "dismissed"
        assert not (jobs / jid).exists() and not (jobs / jid).is_symlink()
    assert trash_of(jobs) == [] and (outside / "keep.txt").exists()
