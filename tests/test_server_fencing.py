"""Fencing and the worker's use of the store's write lock, with the real worker code run in this
process, a real SQLite store and the real OpenCL engine: a stale attempt cannot finish, move its
files over a newer attempt's results or log a second success; progress is written rarely and
never fsynced under the lock, yet a cancel still stops the job at the next plane; a failed
job's message names no absolute server path."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest
from cpi_cl.server.config import Settings
from cpi_cl.server.store import Store, new_id, now
from cpi_cl.server.worker import PROGRESS_BUSY_SECONDS, PROGRESS_SECONDS, Worker

from cpi_cl.files.dataset_files import inspect
from cpi_cl.request.schema import RefocusInputs
from tests.server_fixtures import MODEL, dataset_file

Z = np.linspace(189.0, 203.0, 40)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> dict:
    """A data dir with one registered 8^4 dataset, and one in-process worker (30 s leases)."""
    data = tmp_path_factory.mktemp("fencing") / "data"
    settings = Settings(data_dir=data, lease_seconds=30.0, engine="opencl")
    settings.prepare()
    path, _ = dataset_file(data / "datasets", 8, name="ds1.npz")
    store = Store(settings.db_path)
    dataset = {"id": "ds1", "user": "alice", "kind": "gamma", "filename": "ds1.npz",
               "path": str(path), "source": "upload", "bytes": path.stat().st_size,
               "sha256": None, "info": inspect(path, ".npz", "gamma", {}), "created": now()}
    store.add_dataset(dataset)
    return {"settings": settings, "store": store, "worker": Worker(settings, 0),
            "dataset": dataset}


def submit(store: Store, dataset: str, z=Z) -> str:
    inputs = RefocusInputs(dataset=dataset, optics=MODEL, z=[float(v) for v in z],
                           aperture=50.0, flip_b="y").model_dump()
    job = {"id": new_id(), "user": "alice", "process": "refocus", "dataset": dataset,
           "inputs": json.dumps(inputs), "max_attempts": 3, "idem_key": None,
           "request_hash": "h", "planes_total": len(z)}
    store.create_job(job, max_active=100)
    return job["id"]


def claim(store: Store, worker: str, job_id: str, lease: float = 30.0) -> dict:
    job = store.claim(worker, lease)
    assert job is not None and job["id"] == job_id
    return job


def kinds(store: Store, job_id: str) -> list[tuple[int, str]]:
    return [(e["attempt"], e["kind"]) for e in store.events(job_id)]


def take_over(store: Store, job_id: str, worker: str, data_dir: Path) -> Path:
    """What happens after a worker misses its heartbeats: its lease runs out, the job is
    requeued and claimed by ``worker``, which finishes it with a results folder of its own."""
    store.conn().execute("UPDATE jobs SET lease_expires = ? WHERE id = ?", (now() - 1, job_id))
    assert store.requeue_expired() == [(job_id, "accepted")]
    job = claim(store, worker, job_id)
    assert job["attempt"] == 2
    job_dir = data_dir / "jobs" / job_id
    mine = job_dir / "attempt-2"
    mine.mkdir(parents=True)
    (mine / "owner.txt").write_text(worker)
    results = job_dir / "results"
    assert store.finish(job_id, 2, worker, "successful", results={"by": worker},
                        commit_files=lambda: mine.rename(results))
    return results


def test_a_stale_attempt_cannot_finish(site):
    """Store level: after its lease ran out and the job went to another worker, the first
    attempt's finish (success or failure), heartbeat and release all match nothing, and its
    commit_files is never called."""
    store = site["store"]
    jid = submit(store, "ds1", [190.0])
    claim(store, "stale", jid, lease=-1.0)  # a lease that has already run out
    assert store.requeue_expired() == [(jid, "accepted")]
    claim(store, "fresh", jid)
    moved = []
    assert not store.finish(jid, 1, "stale", "successful", results={"by": "stale"},
                            commit_files=lambda: moved.append("stale"))
    assert not store.finish(jid, 1, "stale", "failed", reason="system-error", message="x")
    assert not store.heartbeat(jid, 1, "stale", 30.0, 1, 1)
    assert not store.holds(jid, 1, "stale")
    assert not store.release(jid, 1, "stale", "shutting down")
    assert moved == []
    row = store.job(jid)
    assert (row["status"], row["attempt"], row["lease_owner"]) == ("running", 2, "fresh")
    assert store.holds(jid, 2, "fresh")
    assert store.finish(jid, 2, "fresh", "successful", results={"by": "fresh"},
                        commit_files=lambda: moved.append("fresh"))
    # once finished, the stale attempt still cannot overwrite it
    assert not store.finish(jid, 1, "stale", "successful", results={"by": "stale"},
                            commit_files=lambda: moved.append("stale"))
    row = store.job(jid)
    assert moved == ["fresh"]
    assert (row["status"], json.loads(row["results"])) == ("successful", {"by": "fresh"})
    assert [k for k in kinds(store, jid) if k[1] in ("successful", "failed")] == \
        [(2, "successful")]


class LateWorker(Worker):
    """The real worker, whose lease runs out after its last plane and before ``finish()``
    (as when it is frozen there): another worker takes the job over and finishes it first."""

    def compute(self, job, progress):
        stack = super().compute(job, progress)
        self.results = take_over(self.store, job["id"], "w-other", self.settings.data_dir)
        return stack


def test_a_worker_whose_lease_ran_out_before_finish_leaves_the_results_alone(site):
    settings, store = site["settings"], site["store"]
    late = LateWorker(settings, 1)
    jid = submit(store, "ds1", Z[:3])
    job = claim(store, late.id, jid)
    late.run(job)
    row = store.job(jid)
    assert (row["status"], row["attempt"], json.loads(row["results"])) == \
        ("successful", 2, {"by": "w-other"})
    # the other worker's files are in place, untouched; the stale attempt's are gone
    assert sorted(p.name for p in late.results.iterdir()) == ["owner.txt"]
    assert not list(late.results.parent.glob("attempt-*"))
    ks = kinds(store, jid)
    assert [k for k in ks if k[1] in ("successful", "failed")] == [(2, "successful")]
    assert (1, "stopped") in ks


class CancelledAt(Worker):
    """The real worker; the job's owner cancels it (the API's ``dismiss``) right after plane
    ``at``, before the worker hears of that plane."""

    at = 3

    def compute(self, job, progress):
        def report(done: int, total: int) -> None:
            if done == self.at:
                self.store.dismiss(job["id"], lambda row: None)
            progress(done, total)

        return super().compute(job, report)


def test_a_cancel_between_progress_writes_stops_the_job_at_that_plane(site):
    """Progress is written at most every PROGRESS_SECONDS, but each plane still checks the
    fence: the attempt stops right after the plane at which the job was cancelled."""
    store = site["store"]
    worker = CancelledAt(site["settings"], 2)
    jid = submit(store, "ds1")
    worker.run(claim(store, worker.id, jid))
    assert store.job(jid)["status"] == "dismissed"
    stops = [e for e in store.events(jid) if e["kind"] == "stopped"]
    assert [(e["attempt"], e["detail"]) for e in stops] == [(1, f"after plane {CancelledAt.at}")]
    assert not (site["settings"].data_dir / "jobs" / jid / "attempt-1").exists()


def test_progress_writes_are_rare_and_never_flushed_under_the_write_lock(site):
    """A busy worker used to hold the write lock for most of its time (one fsynced update per
    plane, so a SIGSTOP mostly froze it inside fdatasync with the lock held). Now: at most one
    progress write per PROGRESS_SECONDS, each without fsync; only finish() is durable."""
    store, worker = site["store"], site["worker"]
    jid = submit(store, "ds1")
    sql: list[str] = []
    conn = worker.store.conn()  # the connection of the thread that computes (this one)
    conn.set_trace_callback(sql.append)
    t0 = time.monotonic()
    try:
        worker.run(claim(store, worker.id, jid))
    finally:
        conn.set_trace_callback(None)
    elapsed = time.monotonic() - t0
    assert store.job(jid)["status"] == "successful"
    begins = [k for k, s in enumerate(sql) if s == "BEGIN IMMEDIATE"]
    *progress_writes, finish = begins
    assert sql[finish + 1].startswith(f"SELECT 1 FROM jobs WHERE id = '{jid}'")  # its fence

    def synchronous_at(k: int) -> str:  # the connection's setting when statement k ran
        return next((s for s in reversed(sql[:k]) if s.startswith("PRAGMA synchronous")),
                    "PRAGMA synchronous=FULL")  # as Store.conn() opens it

    assert synchronous_at(finish) == "PRAGMA synchronous=FULL"
    assert [synchronous_at(k) for k in progress_writes] == \
        ["PRAGMA synchronous=NORMAL"] * len(progress_writes)
    assert 2 <= len(progress_writes) <= 2 + elapsed / PROGRESS_SECONDS  # + the last plane
    assert len(progress_writes) < len(Z)


class LockedOut(Worker):
    """The real worker, while another process holds the store's write lock (as one frozen
    inside a transaction would) from its first plane until its last, or for ``window`` s at
    most (so that a regression fails in bounded time)."""

    window = 30.0

    def compute(self, job, progress):
        other = sqlite3.connect(self.settings.db_path, isolation_level=None)
        self.released_at: int | None = None
        t0 = 0.0

        def report(done: int, total: int) -> None:
            nonlocal t0
            if done == 1:
                other.execute("BEGIN IMMEDIATE")
                t0 = time.monotonic()
            elif self.released_at is None and (
                    done == total or time.monotonic() - t0 > self.window):
                other.execute("ROLLBACK")
                self.released_at, self.locked_seconds = done, time.monotonic() - t0
            progress(done, total)

        try:
            return super().compute(job, report)
        finally:
            other.close()


def test_a_locked_store_does_not_hold_up_the_planes(site):
    """Progress writes that find the store locked give up after PROGRESS_BUSY_SECONDS and are
    tried again only PROGRESS_SECONDS later, not at every plane (which cost the busy timeout
    per plane: 30 s, then 0.5 s): all 200 planes are computed while the lock is held, and the
    attempt's fence is checked by reads meanwhile."""
    store = site["store"]
    worker = LockedOut(site["settings"], 3)
    z = np.linspace(189.0, 203.0, 200)
    jid = submit(store, "ds1", z)
    sql: list[str] = []
    conn = worker.store.conn()
    conn.set_trace_callback(sql.append)
    try:
        worker.run(claim(store, worker.id, jid))
    finally:
        conn.set_trace_callback(None)
    assert store.job(jid)["status"] == "successful"
    assert worker.released_at == len(z), \
        f"only {worker.released_at} planes in {LockedOut.window} s with the store locked"
    tries = sql.count("BEGIN IMMEDIATE") - 2  # less the last plane's write and finish()'s
    # each failed try waits PROGRESS_BUSY_SECONDS, then PROGRESS_SECONDS pass before the next
    assert 1 <= tries <= 1 + worker.locked_seconds / (PROGRESS_SECONDS + PROGRESS_BUSY_SECONDS)
    fence_reads = sum(s.startswith("SELECT 1 AS x FROM jobs WHERE id") for s in sql)
    assert fence_reads >= len(z) - 2 - tries


def test_a_failed_commit_leaves_no_transaction_open(site, tmp_path):
    """A COMMIT that fails (here a deferred foreign key; a full disk does the same) must not
    leave the connection inside BEGIN IMMEDIATE, holding the write lock for good."""
    store = Store(tmp_path / "s.sqlite")
    with pytest.raises(sqlite3.IntegrityError), store.tx() as c:
        c.execute("PRAGMA defer_foreign_keys=ON")
        c.execute("INSERT INTO tokens (id, user, secret_hash, created) "
                  "VALUES ('t', 'nobody', 'h', 0)")
    assert not store.conn().in_transaction
    other = sqlite3.connect(tmp_path / "s.sqlite", timeout=5)
    try:
        other.execute("BEGIN IMMEDIATE")
        other.execute("ROLLBACK")
    finally:
        other.close()
    store.add_event("j", 1, "still-writable")
    assert store.events("j")[0]["kind"] == "still-writable"


def _assert_no_server_path(message: str, data_dir: Path) -> None:
    for root in {str(data_dir), str(data_dir.resolve())}:
        assert root not in message, message
    assert str(data_dir.parent) not in message, message


def test_a_failed_job_names_no_server_path(site):
    """The worker's failure messages (the dataset's file gone; the results folder not
    writable) name the dataset by its id and job files relative to the data dir."""
    settings, store, worker = site["settings"], site["store"], site["worker"]
    data = settings.data_dir
    path, _ = dataset_file(data / "datasets", 8, name="gone.npz")
    row = {**site["dataset"], "id": "gone", "path": str(path)}
    store.add_dataset(row)
    path.unlink()
    jid = submit(store, "gone", [190.0])
    worker.run(claim(store, worker.id, jid))
    job = store.job(jid)
    assert job["status"] == "failed"
    _assert_no_server_path(job["message"], data)
    assert "gone" in job["message"]  # the dataset's id (or its file's bare name)

    jid = submit(store, "ds1", [190.0])
    (data / "jobs" / jid).write_text("a file where the job's folder goes")
    worker.run(claim(store, worker.id, jid))
    job = store.job(jid)
    assert (job["status"], job["reason"]) == ("failed", "system-error")
    _assert_no_server_path(job["message"], data)
    assert f"jobs/{jid}" in job["message"]
