"""The durable queue with real worker processes: a worker SIGKILLed mid-job, a stale worker
fenced out (frozen without stalling the store), the server killed mid-queue, cancellation
between planes, dismissal."""

from __future__ import annotations

import os
import signal
import sqlite3

import numpy as np
import pytest
import requests

from cpi_cl.clients.client import Client
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.server_fixtures import (
    Server,
    assert_same_stack,
    auth,
    dataset_file,
    expected_plan,
    inputs,
    make_token,
    wait_until,
)

LONG_Z = np.linspace(189.0, 203.0, 120)


def submit(url: str, tok: str, dataset: str, z) -> str:
    r = requests.post(f"{url}/processes/refocus/execution", json=inputs(dataset, z),
                      headers=auth(tok))
    assert r.status_code == 201, r.text
    return r.json()["jobID"]


def status(url: str, tok: str, job: str) -> dict:
    return requests.get(f"{url}/jobs/{job}", headers=auth(tok)).json()


def events(url: str, tok: str, job: str) -> list[dict]:
    return requests.get(f"{url}/jobs/{job}/events", headers=auth(tok)).json()["events"]


def worker_of(url: str, admin: str, job: str) -> dict:
    ws = requests.get(f"{url}/admin/workers", headers=auth(admin)).json()["workers"]
    return next(w for w in ws if w["job"] == job)


def running_past(url: str, tok: str, job: str, pct: int = 0) -> dict:
    """The job's status once it is running at ``pct`` % or more. (The worker computes planes in
    batches and records progress a few times a second, so the figure moves in jumps: a test
    that must act mid-job acts as soon as it is running, 0 %.)"""
    return wait_until(lambda: (s := status(url, tok, job))["status"] == "running"
                      and s["progress"] >= pct and s, timeout=120, what=f"{job} at {pct}%")


def pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    base = tmp_path_factory.mktemp("queue")
    data = base / "data"
    tok, admin = make_token(data, "alice"), make_token(data, "ops", admin=True)
    path, ds = dataset_file(base, 48)  # planes slow enough to act between two of them
    with Server(data, workers=2, lease=1.5) as srv:
        dataset = Client(srv.url, tok).upload(path, resume=False)
        expected = refocus_stack(ds, expected_plan(LONG_Z), "opencl")
        yield {"srv": srv, "url": srv.url, "tok": tok, "admin": admin, "ds": ds,
               "dataset": dataset, "expected": expected, "base": base}


def test_sigkilled_worker_job_is_requeued_and_completes_identically(env, tmp_path):
    url, tok = env["url"], env["tok"]
    job = submit(url, tok, env["dataset"], LONG_Z)
    running_past(url, tok, job)
    victim = worker_of(url, env["admin"], job)
    os.kill(victim["pid"], signal.SIGKILL)
    st = Client(url, tok).wait(job, progress=False, timeout=180)
    assert st["attempt"] >= 2
    kinds = [(e["attempt"], e["kind"]) for e in events(url, tok, job)]
    assert (1, "lease-expired") in kinds and kinds[-1][1] == "successful"
    got = load_stack_npz(Client(url, tok).download(job, tmp_path / "s.npz"))
    assert_same_stack(got, env["expected"])
    # the supervisor replaced the killed worker
    ws = wait_until(lambda: len(w := requests.get(f"{url}/admin/workers", headers=auth(
        env["admin"])).json()["workers"]) == 2 and w, what="two workers again")
    assert victim["pid"] not in [w["pid"] for w in ws]
    assert not list((env["srv"].data_dir / "jobs" / job).glob("attempt-*"))


def _stopped(pid: int) -> bool:
    """True once the kernel reports the process as stopped (state T)."""
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().rsplit(")", 1)[1].split()[0] in ("T", "t")


def _write_lock_free(db_path, timeout: float) -> bool:
    """Whether another process can take the store's write lock within ``timeout`` s."""
    db = sqlite3.connect(db_path, timeout=timeout)
    try:
        db.execute("BEGIN IMMEDIATE")
        db.execute("ROLLBACK")
        return True
    except sqlite3.OperationalError:
        return False
    finally:
        db.close()


def freeze_outside_the_write_lock(pid: int, db_path) -> None:
    """SIGSTOP ``pid`` at a moment it cannot hold the store's write lock: while this test holds
    it. (A process frozen inside a write transaction stalls every SQLite writer; this makes the
    freeze a known point instead of a matter of luck with signal timing.)"""
    db = sqlite3.connect(db_path, timeout=60, isolation_level=None)
    try:
        db.execute("BEGIN IMMEDIATE")  # waits until the worker's current transaction ends
        os.kill(pid, signal.SIGSTOP)
        wait_until(lambda: _stopped(pid), timeout=30, what="the worker to stop")
        db.execute("ROLLBACK")
    finally:
        db.close()


def test_a_stale_worker_is_fenced_out(env, tmp_path):
    """A worker frozen past its lease (SIGSTOP) loses the job to another worker; when it
    wakes up its writes match nothing and it stops; the job completes once, identically."""
    url, tok = env["url"], env["tok"]
    job = submit(url, tok, env["dataset"], LONG_Z)
    running_past(url, tok, job)
    stale = worker_of(url, env["admin"], job)
    db_path = env["srv"].data_dir / "store.sqlite"
    freeze_outside_the_write_lock(stale["pid"], db_path)
    try:
        # frozen between two transactions, the worker must not keep the store from others
        assert _write_lock_free(db_path, timeout=30), "a frozen worker holds the write lock"
        wait_until(lambda: status(url, tok, job)["attempt"] >= 2, timeout=60,
                   what="the job taken over by the other worker")
    finally:
        os.kill(stale["pid"], signal.SIGCONT)
    st = Client(url, tok).wait(job, progress=False, timeout=180)
    assert st["status"] == "successful"
    ev = wait_until(lambda: [e for e in events(url, tok, job)
                             if e["kind"] == "stopped" and e["attempt"] == 1], timeout=30,
                    what="the stale attempt to stop")
    assert ev
    assert [e["kind"] for e in events(url, tok, job)].count("successful") == 1
    got = load_stack_npz(Client(url, tok).download(job, tmp_path / "s.npz"))
    assert_same_stack(got, env["expected"])


def test_cancel_stops_the_job_and_dismissed_results_are_gone(env):
    url, tok = env["url"], env["tok"]
    job = submit(url, tok, env["dataset"], LONG_Z)
    running_past(url, tok, job)
    r = requests.delete(f"{url}/jobs/{job}", headers=auth(tok))
    assert r.status_code == 200
    st = r.json()
    assert st["status"] == "dismissed" and st["reason"] == "cancelled"
    done_at_cancel = st["planes"]["done"]
    stop = wait_until(lambda: [e for e in events(url, tok, job) if e["kind"] == "stopped"],
                      timeout=30, what="the worker to stop")
    stopped_after = int(stop[0]["detail"].rsplit(" ", 1)[1])
    # the store's figure lags the worker by up to PROGRESS_SECONDS of planes; that the worker
    # stops at the very next plane is tested exactly in test_server_fencing
    assert done_at_cancel <= stopped_after < len(LONG_Z)
    res = requests.get(f"{url}/jobs/{job}/results", headers=auth(tok))
    assert res.status_code == 410 and res.json()["type"].endswith("job-dismissed")
    assert not (env["srv"].data_dir / "jobs" / job).exists()
    # a finished job: DELETE removes its results
    small = submit(url, tok, env["dataset"], [190.0, 195.0])
    Client(url, tok).wait(small, progress=False, timeout=120)
    assert requests.get(f"{url}/jobs/{small}/results/stack.npz", headers=auth(tok)).ok
    gone = requests.delete(f"{url}/jobs/{small}", headers=auth(tok)).json()
    assert gone["status"] == "dismissed"
    for path in (f"/jobs/{small}/results", f"/jobs/{small}/results/stack.npz"):
        assert requests.get(url + path, headers=auth(tok)).status_code == 410
    assert not (env["srv"].data_dir / "jobs" / small / "results").exists()


def test_server_killed_mid_queue_every_accepted_job_completes(tmp_path):
    data = tmp_path / "data"
    tok, admin = make_token(data, "bob"), make_token(data, "root", admin=True)
    path, ds = dataset_file(tmp_path, 16)
    zs = [np.linspace(189.0, 203.0, 24) + k * 0.1 for k in range(3)]
    with Server(data, workers=1, lease=1.5) as srv:
        dataset = Client(srv.url, tok).upload(path, resume=False)
        jobs = [submit(srv.url, tok, dataset, z) for z in zs]
        running_past(srv.url, tok, jobs[0], 1)
        worker = worker_of(srv.url, admin, jobs[0])
        srv.kill()  # SIGKILL the server; its workers get SIGTERM from the kernel
        wait_until(lambda: pid_gone(worker["pid"]), timeout=30, what="the orphaned worker")
        srv.start()
        c = Client(srv.url, tok)
        assert c.dataset(dataset)["sha256"]
        for job, z in zip(jobs, zs, strict=True):
            assert c.wait(job, progress=False, timeout=180)["status"] == "successful"
            got = load_stack_npz(c.download(job, tmp_path / f"{job}.npz"))
            assert_same_stack(got, refocus_stack(ds, expected_plan(z), "opencl"))
        assert len(requests.get(f"{srv.url}/jobs", headers=auth(tok)).json()["jobs"]) == 3
