"""The durable store: users, tokens, uploads, datasets, jobs, events, workers in one SQLite file.

SQLite in WAL mode lets the HTTP server and every worker process read concurrently while one of
them writes. Every read-modify-write runs in ``BEGIN IMMEDIATE`` (the write lock is taken before
the read), so two workers can never claim the same job. A claim gives the worker a *lease*
(``lease_expires``) that its heartbeats extend, and bumps ``attempt``: every later write from the
worker names the attempt it holds and matches no row once the job was requeued, cancelled or
finished, which fences a stale worker out.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

from cpi_cl.errors import ResourceLimitError

SCHEMA = """
CREATE TABLE IF NOT EXISTS users (
    name TEXT PRIMARY KEY, admin INTEGER NOT NULL DEFAULT 0, created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS tokens (
    id TEXT PRIMARY KEY, user TEXT NOT NULL REFERENCES users(name), secret_hash TEXT NOT NULL,
    created REAL NOT NULL, revoked INTEGER NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS uploads (
    id TEXT PRIMARY KEY, user TEXT NOT NULL, filename TEXT NOT NULL, kind TEXT NOT NULL,
    length INTEGER NOT NULL, "offset" INTEGER NOT NULL DEFAULT 0, metadata TEXT NOT NULL,
    created REAL NOT NULL, expires REAL NOT NULL, state TEXT NOT NULL, error TEXT);
CREATE TABLE IF NOT EXISTS datasets (
    id TEXT PRIMARY KEY, user TEXT NOT NULL, kind TEXT NOT NULL, filename TEXT NOT NULL,
    path TEXT NOT NULL, source TEXT NOT NULL, bytes INTEGER NOT NULL, sha256 TEXT,
    info TEXT NOT NULL, created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, user TEXT NOT NULL, process TEXT NOT NULL, dataset TEXT,
    inputs TEXT NOT NULL, status TEXT NOT NULL, reason TEXT, message TEXT,
    progress INTEGER NOT NULL DEFAULT 0, planes_done INTEGER NOT NULL DEFAULT 0,
    planes_total INTEGER, created REAL NOT NULL, started REAL, finished REAL, updated REAL NOT NULL,
    attempt INTEGER NOT NULL DEFAULT 0, lost INTEGER NOT NULL DEFAULT 0,
    max_attempts INTEGER NOT NULL, lease_owner TEXT, lease_expires REAL,
    idem_key TEXT, request_hash TEXT, results TEXT, plan TEXT, UNIQUE (user, idem_key));
CREATE INDEX IF NOT EXISTS jobs_by_status ON jobs (status, created);
CREATE INDEX IF NOT EXISTS jobs_by_user ON jobs (user, created);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT, job TEXT NOT NULL, attempt INTEGER, ts REAL NOT NULL,
    kind TEXT NOT NULL, detail TEXT);
CREATE INDEX IF NOT EXISTS events_by_job ON events (job, id);
CREATE TABLE IF NOT EXISTS workers (
    id TEXT PRIMARY KEY, pid INTEGER NOT NULL, device TEXT, started REAL NOT NULL,
    heartbeat REAL NOT NULL, job TEXT, state TEXT NOT NULL);
"""

BUSY_TIMEOUT_MS = 30000  #: how long a write waits for the lock by default
#: tokens columns added after the first release: name -> declaration (ALTER TABLE ADD COLUMN)
TOKEN_COLUMNS = {"expires": "REAL", "scope": "TEXT NOT NULL DEFAULT 'all'"}
#: jobs columns added after the first release: ``plan``, the job's refocus plan as built once
#: at submission (:func:`cpi_cl.model.optics.plan_to_json`; NULL for jobs queued before it was kept)
JOB_COLUMNS = {"plan": "TEXT"}

#: a dismissed job's folder is renamed to ``<jobs>/.trash-<job id>-<nonce>`` (see Store.dismiss)
TRASH_PREFIX = ".trash-"

ACTIVE = ("accepted", "running")
FINISHED = ("successful", "failed", "dismissed")
JOB_STATUSES = ACTIVE + FINISHED


def now() -> float:
    return time.time()


def new_id() -> str:
    return uuid.uuid4().hex


def job_plan(job: dict, geometry=None):
    """The refocus plan of ``job`` (a jobs row): the one built and stored at submission
    (:func:`cpi_cl.model.optics.plan_from_json` of its ``plan``). A job queued by a server from
    before
    plans were stored has none: its plan is built from its inputs here, once per read
    (``geometry``: the loaded dataset, or ``four_d`` as a bool; a ``reconstruct`` job is 4D)."""
    from cpi_cl.model.optics import plan_from_json

    if job.get("plan"):
        return plan_from_json(job["plan"])
    from cpi_cl.request.requests import PROCESS_REQUESTS

    request = PROCESS_REQUESTS[job["process"]].from_json(json.loads(job["inputs"]))
    return request.to_plan(bool(geometry.four_d) if hasattr(geometry, "four_d") else geometry)


class Store:
    """One SQLite file; a connection per thread (each process opens its own)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._local = threading.local()
        c = self.conn()
        c.execute("PRAGMA journal_mode=WAL")
        c.executescript(SCHEMA)
        self._migrate("tokens", TOKEN_COLUMNS)
        self._migrate("jobs", JOB_COLUMNS)

    # -- connections and transactions ------------------------------------------------------
    def conn(self) -> sqlite3.Connection:
        c = getattr(self._local, "conn", None)
        if c is None:
            c = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None,
                                check_same_thread=False)
            c.row_factory = sqlite3.Row
            c.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
            c.execute("PRAGMA synchronous=FULL")
            c.execute("PRAGMA foreign_keys=ON")
            self._local.conn = c
        return c

    @contextlib.contextmanager
    def tx(self, durable: bool = True,
           busy_seconds: float | None = None) -> Iterator[sqlite3.Connection]:
        """A write transaction: ``BEGIN IMMEDIATE`` takes the write lock before any read.

        ``durable=False`` commits without fsync (``synchronous=NORMAL``: still atomic and safe
        from corruption, and kept through a process crash, but a power loss may roll it back):
        for soft state written often (leases, progress), so that the write lock is never held
        across a disk flush. A failed ``COMMIT`` (a deferred constraint, a full disk) leaves
        SQLite inside the transaction; it is rolled back here so that the connection never
        keeps the write lock after ``tx`` returns or raises. ``busy_seconds`` replaces the
        30 s wait for the lock, for writes that may as well be skipped when the store is busy."""
        c = self.conn()
        if not durable:
            c.execute("PRAGMA synchronous=NORMAL")  # only takes effect outside a transaction
        if busy_seconds is not None:
            c.execute(f"PRAGMA busy_timeout={int(busy_seconds * 1000)}")
        try:
            c.execute("BEGIN IMMEDIATE")
            try:
                yield c
                c.execute("COMMIT")
            finally:
                if c.in_transaction:
                    c.execute("ROLLBACK")
        finally:
            if not durable:
                c.execute("PRAGMA synchronous=FULL")
            if busy_seconds is not None:
                c.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")

    def one(self, sql: str, args: tuple = ()) -> dict | None:
        row = self.conn().execute(sql, args).fetchone()
        return None if row is None else dict(row)

    def all(self, sql: str, args: tuple = ()) -> list[dict]:
        return [dict(r) for r in self.conn().execute(sql, args).fetchall()]

    def ping(self) -> bool:
        return self.conn().execute("SELECT 1").fetchone()[0] == 1

    def close(self) -> None:
        c = getattr(self._local, "conn", None)
        if c is not None:
            c.close()
            self._local.conn = None

    # -- users and tokens --------------------------------------------------------------------
    def ensure_user(self, c: sqlite3.Connection, name: str, admin: bool = False) -> None:
        c.execute("INSERT INTO users (name, admin, created) VALUES (?, ?, ?) "
                  "ON CONFLICT(name) DO UPDATE SET admin = max(admin, excluded.admin)",
                  (name, int(admin), now()))

    def _migrate(self, table: str, wanted: dict[str, str]) -> None:
        """Add the ``table`` columns newer versions need to a store made before them
        (idempotent; the check runs under the write lock, so concurrent openers add each column
        once). ``table`` and ``wanted`` are this module's constants, never user input."""
        def columns(c: sqlite3.Connection) -> set[str]:
            return {r["name"] for r in c.execute(f"PRAGMA table_info({table})")}

        if columns(self.conn()) >= wanted.keys():
            return  # the usual case: no write lock taken
        with self.tx() as c:
            have = columns(c)
            for column, decl in wanted.items():
                if column not in have:
                    c.execute(f"ALTER TABLE {table} ADD COLUMN {column} {decl}")

    def add_token(self, user: str, token_id: str, secret_hash: str, admin: bool, *,
                  expires: float | None = None, scope: str = "all") -> None:
        """Store a token; ``expires`` is a Unix time (None: never); ``scope`` 'all' or
        'metrics' (reads /metrics only)."""
        with self.tx() as c:
            self.ensure_user(c, user, admin and scope == "all")
            c.execute("INSERT INTO tokens (id, user, secret_hash, created, expires, scope) "
                      "VALUES (?, ?, ?, ?, ?, ?)",
                      (token_id, user, secret_hash, now(), expires, scope))

    def token(self, token_id: str) -> dict | None:
        return self.one("SELECT t.id, t.user, t.secret_hash, t.revoked, t.expires, t.scope, "
                        "u.admin FROM tokens t JOIN users u ON u.name = t.user WHERE t.id = ?",
                        (token_id,))

    def tokens(self, user: str | None = None) -> list[dict]:
        """Every token (never its hash), oldest first; only ``user``'s when given."""
        sql = ("SELECT t.id, t.user, t.created, t.expires, t.revoked, t.scope, u.admin "
               "FROM tokens t JOIN users u ON u.name = t.user")
        if user is None:
            return self.all(sql + " ORDER BY t.created, t.id")
        return self.all(sql + " WHERE t.user = ? ORDER BY t.created, t.id", (user,))

    def revoke_tokens(self, *, token_id: str | None = None, user: str | None = None) -> int:
        """Revoke one token by id, or every token of ``user``; returns how many were not
        revoked yet."""
        with self.tx() as c:
            if token_id is not None:
                cur = c.execute("UPDATE tokens SET revoked = 1 WHERE id = ? AND revoked = 0",
                                (token_id,))
            else:
                cur = c.execute("UPDATE tokens SET revoked = 1 WHERE user = ? AND revoked = 0",
                                (user,))
            return cur.rowcount

    # -- uploads -----------------------------------------------------------------------------
    #: bytes a dataset counts against its owner's quota: the file, or its uncompressed Gamma
    #: when that is larger (a compressed ``.npz`` or HDF5 file expands to it in a worker)
    _CHARGE = "max(bytes, coalesce(json_extract(info, '$.data_bytes'), 0))"

    def create_upload(self, row: dict, *, quota_bytes: int, min_free_bytes: int,
                      free_bytes: Callable[[], int], promised_bytes: int = 0) -> None:
        """Accept an upload of ``row["length"]`` bytes, or raise :class:`UploadRefused`.

        The user's quota and the disk's free space are checked under the same write lock that
        inserts the row, so that concurrent uploads cannot all pass one check. ``free_bytes()``
        (the data folder's free bytes, measured under the lock) is reduced by the bytes every
        upload in progress has yet to write: those are promised already. ``promised_bytes``:
        what the user's live acquisitions still receiving frames will register (their quota
        is reserved when they are created)."""
        length = row["length"]
        with self.tx() as c:
            reserved = c.execute('SELECT coalesce(sum(length - "offset"), 0) FROM uploads '
                                 "WHERE state = 'uploading'").fetchone()[0]
            free = free_bytes() - reserved
            if free - length < min_free_bytes:
                raise UploadRefused(
                    "insufficient-storage",
                    f"the server has {max(free, 0)} bytes free (after {reserved} promised to "
                    f"uploads in progress) and keeps {min_free_bytes} in reserve; {length} "
                    "bytes do not fit")
            used = self._over_quota(c, row["user"], length + promised_bytes, quota_bytes)
            if used is not None:
                live = (f" (and {promised_bytes} are reserved by live acquisitions)"
                        if promised_bytes else "")
                raise UploadRefused(
                    "quota-exceeded", f"user {row['user']} uses {used} of {quota_bytes} bytes"
                    f"{live}; {length} more would exceed the quota")
            self.ensure_user(c, row["user"])
            c.execute("INSERT INTO uploads (id, user, filename, kind, length, metadata, created, "
                      "expires, state) VALUES (:id, :user, :filename, :kind, :length, :metadata, "
                      ":created, :expires, 'uploading')", row)

    def upload(self, upload_id: str) -> dict | None:
        return self.one("SELECT * FROM uploads WHERE id = ?", (upload_id,))

    def advance_upload(self, upload_id: str, old: int, new: int) -> bool:
        """Move the committed offset from ``old`` to ``new``; False if it was not ``old``."""
        with self.tx() as c:
            cur = c.execute('UPDATE uploads SET "offset" = ? WHERE id = ? AND "offset" = ? '
                            "AND state = 'uploading'", (new, upload_id, old))
            return cur.rowcount == 1

    def end_upload(self, upload_id: str, state: str, error: str | None = None) -> None:
        """Close an upload that registers nothing (rejected, expired or terminated)."""
        with self.tx() as c:
            c.execute("UPDATE uploads SET state = ?, error = ? WHERE id = ?",
                      (state, error, upload_id))

    def register_upload(self, dataset: dict, quota_bytes: int, promised_bytes: int = 0) -> str:
        """Close upload ``dataset["id"]`` as complete and insert its dataset row, in one
        transaction: ``"registered"``; ``"over-quota"`` (the upload is rejected instead) when
        the dataset's charge (its file or uncompressed Gamma, whichever is larger) does not fit
        the owner's quota beside ``promised_bytes`` (reserved by the owner's live
        acquisitions); ``"gone"`` when the upload was closed meanwhile (nothing written)."""
        with self.tx() as c:
            up = c.execute("SELECT length FROM uploads WHERE id = ? AND state = 'uploading'",
                           (dataset["id"],)).fetchone()
            if up is None:
                return "gone"
            charge = dataset_charge(dataset)
            used = self._over_quota(c, dataset["user"], charge + promised_bytes, quota_bytes,
                                    less=up["length"])  # less this upload
            if used is not None:
                c.execute("UPDATE uploads SET state = 'rejected', error = ? WHERE id = ?",
                          (f"the dataset counts {charge} bytes (uncompressed); with the "
                           f"{used} bytes its owner uses that exceeds the quota of "
                           f"{quota_bytes}", dataset["id"]))
                return "over-quota"
            c.execute("UPDATE uploads SET state = 'complete', error = NULL WHERE id = ?",
                      (dataset["id"],))
            self._insert_dataset(c, dataset)
            return "registered"

    def expired_uploads(self, t: float) -> list[dict]:
        return self.all("SELECT * FROM uploads WHERE state = 'uploading' AND expires < ?", (t,))

    def pending_complete_uploads(self) -> list[dict]:
        """Uploads whose bytes all arrived but which were never closed (crash in between)."""
        return self.all("SELECT * FROM uploads WHERE state = 'uploading' AND \"offset\" = length")

    def user_bytes(self, user: str) -> int:
        """Bytes counted against ``user``'s quota: uploaded datasets (see ``_CHARGE``) and the
        full length of uploads in progress."""
        return self._user_bytes(self.conn(), user)

    def _over_quota(self, c: sqlite3.Connection, user: str, charge: int, quota_bytes: int,
                    less: int = 0) -> int | None:
        """The quota check, read in transaction ``c``: None when ``charge`` more bytes fit
        ``user``'s ``quota_bytes``, else the bytes the user uses (less ``less``: an upload in
        progress that the new dataset replaces)."""
        used = self._user_bytes(c, user) - less
        return used if used + charge > quota_bytes else None

    def _user_bytes(self, c: sqlite3.Connection, user: str) -> int:
        row = c.execute(
            f"SELECT (SELECT coalesce(sum({self._CHARGE}), 0) FROM datasets WHERE user = ? AND "
            "source = 'upload') + (SELECT coalesce(sum(length), 0) FROM uploads WHERE user = ? "
            "AND state = 'uploading')", (user, user)).fetchone()
        return int(row[0])

    # -- datasets ----------------------------------------------------------------------------
    @staticmethod
    def _insert_dataset(c: sqlite3.Connection, d: dict) -> None:
        c.execute("INSERT INTO datasets (id, user, kind, filename, path, source, bytes, sha256, "
                  "info, created) VALUES (:id, :user, :kind, :filename, :path, :source, :bytes, "
                  ":sha256, :info, :created)", {**d, "info": json.dumps(d["info"])})

    def add_dataset(self, d: dict, quota_bytes: int | None = None) -> None:
        """Insert dataset row ``d``. With ``quota_bytes``, only when its charge (its file or
        uncompressed Gamma, whichever is larger: :func:`dataset_charge`) fits its owner's quota,
        checked in the transaction that inserts it, as :meth:`register_upload` does: concurrent
        uploads and registrations cannot all pass one check. Raises :class:`OverQuota` (nothing
        written) when it does not fit."""
        with self.tx() as c:
            if quota_bytes is not None:
                charge = dataset_charge(d)
                used = self._over_quota(c, d["user"], charge, quota_bytes)
                if used is not None:
                    raise OverQuota(d["user"], used, charge, quota_bytes)
            self.ensure_user(c, d["user"])
            self._insert_dataset(c, d)

    def dataset(self, dataset_id: str) -> dict | None:
        d = self.one("SELECT * FROM datasets WHERE id = ?", (dataset_id,))
        if d is not None:
            d["info"] = json.loads(d["info"])
        return d

    def datasets(self, user: str | None, limit: int = 100) -> list[dict]:
        if user is None:
            rows = self.all("SELECT * FROM datasets ORDER BY created DESC LIMIT ?", (limit,))
        else:
            rows = self.all("SELECT * FROM datasets WHERE user = ? ORDER BY created DESC LIMIT ?",
                            (user, limit))
        for d in rows:
            d["info"] = json.loads(d["info"])
        return rows

    def delete_dataset(self, dataset_id: str) -> str:
        """Remove a dataset row: 'deleted', or 'busy' while an active job uses it."""
        with self.tx() as c:
            busy = c.execute("SELECT 1 FROM jobs WHERE dataset = ? AND status IN "
                             "('accepted', 'running') LIMIT 1", (dataset_id,)).fetchone()
            if busy:
                return "busy"
            c.execute("DELETE FROM datasets WHERE id = ?", (dataset_id,))
            return "deleted"

    # -- jobs: the API side ------------------------------------------------------------------
    def create_job(self, job: dict, max_active: int) -> tuple[dict, bool]:
        """Insert a job; ``(job, created)``. With an idempotency key already used by the same
        user, the existing job is returned (``created`` False). Raises ``QuotaExceeded``."""
        with self.tx() as c:
            if job.get("idem_key"):
                old = c.execute("SELECT * FROM jobs WHERE user = ? AND idem_key = ?",
                                (job["user"], job["idem_key"])).fetchone()
                if old is not None:
                    return dict(old), False
            active = c.execute("SELECT count(*) FROM jobs WHERE user = ? AND status IN "
                               "('accepted', 'running')", (job["user"],)).fetchone()[0]
            if active >= max_active:
                raise QuotaExceeded(active)
            self.ensure_user(c, job["user"])
            t = now()
            row = {"status": "accepted", "created": t, "updated": t, "progress": 0, "plan": None,
                   **job}
            c.execute("INSERT INTO jobs (id, user, process, dataset, inputs, status, created, "
                      "updated, max_attempts, idem_key, request_hash, planes_total, plan) VALUES "
                      "(:id, :user, :process, :dataset, :inputs, :status, :created, :updated, "
                      ":max_attempts, :idem_key, :request_hash, :planes_total, :plan)", row)
            self._event(c, job["id"], 0, "accepted", None)
        return self.job(job["id"]), True

    def job(self, job_id: str) -> dict | None:
        return self.one("SELECT * FROM jobs WHERE id = ?", (job_id,))

    def jobs(self, user: str | None, status: list[str] | None = None,
             process: list[str] | None = None, limit: int = 100,
             offset: int = 0) -> list[dict]:
        """Jobs newest first; ``offset`` skips that many (the job list's pages)."""
        where, args = [], []
        if user is not None:
            where.append("user = ?")
            args.append(user)
        if status:
            where.append(f"status IN ({','.join('?' * len(status))})")
            args.extend(status)
        if process:
            where.append(f"process IN ({','.join('?' * len(process))})")
            args.extend(process)
        sql = "SELECT * FROM jobs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        return self.all(sql + " ORDER BY created DESC, rowid DESC LIMIT ? OFFSET ?",
                        (*args, limit, offset))

    def dismiss(self, job_id: str,
                folder: Path | Callable[[dict], Path | None] | None = None) -> dict | None:
        """Cancel an active job or remove a finished one: status ``dismissed``.

        ``folder`` is the job's folder (or a function of the job's row that returns it; None:
        the job has no files). Inside the transaction it is only *renamed* to a trash name
        beside it (:func:`trash_name`; same folder, so the rename is atomic): a worker can't
        commit results into it meanwhile (its ``finish`` waits for the lock, then finds the job
        dismissed), yet the write lock is held for one rename, never for the deletion of a
        results folder of many GB. The trash is deleted (:meth:`delete_trash`) after the
        commit, with no lock held. A crash before the commit leaves the job as it was and its
        files in the trash; a crash after it, a dismissed job's trash: :meth:`sweep_trash`, at
        the next start, puts the first back and deletes the second, so nothing is lost and
        nothing is left behind. A failed commit puts the folder back at once."""
        trash = where = None
        try:
            with self.tx() as c:
                job = c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
                if job is None:
                    return None
                job = dict(job)
                t = now()
                if job["status"] in ACTIVE:
                    c.execute("UPDATE jobs SET status = 'dismissed', reason = 'cancelled', "
                              "message = 'cancelled by the user', finished = ?, updated = ?, "
                              "lease_owner = NULL, lease_expires = NULL WHERE id = ?",
                              (t, t, job_id))
                    self._event(c, job_id, job["attempt"], "cancelled", f"was {job['status']}")
                elif job["status"] != "dismissed":
                    c.execute("UPDATE jobs SET status = 'dismissed', results = NULL, "
                              "updated = ?, message = 'results removed by the user' "
                              "WHERE id = ?", (t, job_id))
                    self._event(c, job_id, job["attempt"], "removed", f"was {job['status']}")
                where = folder(job) if callable(folder) else folder
                if where is not None:
                    trash = _to_trash(Path(where), job_id)
        except BaseException:
            if trash is not None:  # rolled back: the job keeps its files
                left = _restore(trash, Path(where))
                if left is not None:
                    self.delete_trash(left)
            raise
        if trash is not None:
            self.delete_trash(trash)
        return self.job(job_id)

    def delete_trash(self, trash: Path) -> None:
        """Delete a dismissed job's trash (no lock held: it may take long): a folder and all it
        holds, or a file or link that stood where the job's folder goes."""
        if trash.is_symlink() or not trash.is_dir():
            trash.unlink(missing_ok=True)
        else:
            shutil.rmtree(trash, ignore_errors=True)

    def sweep_trash(self, jobs_dir: str | Path) -> dict[str, int]:
        """Settle the trash folders a crash inside :meth:`dismiss` left in ``jobs_dir``: a
        dismissed (or unknown) job's is deleted, any other job's (its dismissal was rolled
        back) is put back as its folder. Run at the server's start; safe beside a dismissal
        in progress (each decision is taken under the write lock, which a dismissal holds from
        its rename to its commit). Returns ``{"deleted": n, "restored": m}``."""
        jobs_dir = Path(jobs_dir)
        counts = {"deleted": 0, "restored": 0}
        try:
            entries = sorted(p for p in jobs_dir.iterdir() if p.name.startswith(TRASH_PREFIX))
        except FileNotFoundError:
            return counts
        for trash in entries:
            job_id = trash_job(trash.name)
            left: Path | None = trash
            with self.tx() as c:
                row = None if job_id is None else c.execute(
                    "SELECT status FROM jobs WHERE id = ?", (job_id,)).fetchone()
                keep = row is not None and row["status"] != "dismissed"
                if keep:
                    left = _restore(trash, jobs_dir / job_id)  # renames only, under the lock
            if left is not None:
                self.delete_trash(left)
            counts["restored" if keep else "deleted"] += 1
        return counts

    # -- jobs: the worker side ---------------------------------------------------------------
    def claim(self, worker: str, lease: float) -> dict | None:
        """Take the oldest accepted job: running, leased to ``worker``, attempt + 1."""
        with self.tx() as c:
            row = c.execute("SELECT id FROM jobs WHERE status = 'accepted' "
                            "ORDER BY created, rowid LIMIT 1").fetchone()
            if row is None:
                return None
            t = now()
            c.execute("UPDATE jobs SET status = 'running', attempt = attempt + 1, "
                      "lease_owner = ?, lease_expires = ?, started = coalesce(started, ?), "
                      "updated = ?, message = 'running' WHERE id = ?",
                      (worker, t + lease, t, t, row["id"]))
            job = dict(c.execute("SELECT * FROM jobs WHERE id = ?", (row["id"],)).fetchone())
            self._event(c, job["id"], job["attempt"], "claimed", worker)
            c.execute("UPDATE workers SET job = ?, state = 'busy', heartbeat = ? WHERE id = ?",
                      (job["id"], t, worker))
            return job

    def claim_if_any(self, worker: str, lease: float) -> dict | None:
        """:meth:`claim` after a lock-free look, so idle workers don't contend for the lock."""
        if self.one("SELECT 1 AS x FROM jobs WHERE status = 'accepted' LIMIT 1") is None:
            return None
        return self.claim(worker, lease)

    def requeue_expired_if_any(self) -> list[tuple[str, str]]:
        if self.one("SELECT 1 AS x FROM jobs WHERE status = 'running' AND lease_expires < ? "
                    "LIMIT 1", (now(),)) is None:
            return []
        return self.requeue_expired()

    _FENCE = "id = ? AND attempt = ? AND lease_owner = ? AND status = 'running'"

    def holds(self, job_id: str, attempt: int, worker: str) -> bool:
        """Whether this attempt still owns the job: a read, which never waits for (nor takes)
        the write lock, so that a worker can check for cancellation after every plane."""
        return self.one(f"SELECT 1 AS x FROM jobs WHERE {self._FENCE}",
                        (job_id, attempt, worker)) is not None

    def heartbeat(self, job_id: str, attempt: int, worker: str, lease: float,
                  done: int | None = None, total: int | None = None,
                  busy_seconds: float | None = None) -> bool:
        """Extend the lease (and record progress); False when this attempt was fenced out.

        Not fsynced (a lease or progress figure rolled back by a power loss only makes a job
        run again): a worker writes these often and must not hold the write lock across a disk
        flush, where a SIGSTOP would freeze it with the lock held."""
        t = now()
        with self.tx(durable=False, busy_seconds=busy_seconds) as c:
            if done is None:
                cur = c.execute(f"UPDATE jobs SET lease_expires = ? WHERE {self._FENCE}",
                                (t + lease, job_id, attempt, worker))
            else:
                pct = int(100 * done / total) if total else 0
                cur = c.execute(
                    "UPDATE jobs SET lease_expires = ?, updated = ?, planes_done = ?, "
                    "planes_total = ?, progress = ?, message = ? WHERE " + self._FENCE,
                    (t + lease, t, done, total, min(pct, 99), f"plane {done} of {total}",
                     job_id, attempt, worker))
            c.execute("UPDATE workers SET heartbeat = ? WHERE id = ?", (t, worker))
            return cur.rowcount == 1

    def finish(self, job_id: str, attempt: int, worker: str, status: str, *,
               reason: str | None = None, message: str | None = None,
               results: dict | None = None, commit_files: Callable[[], None] | None = None,
               ) -> bool:
        """End this attempt (``successful`` or ``failed``); False, with nothing written and
        ``commit_files`` not called, when the attempt was fenced out (requeued, cancelled or
        finished). ``commit_files()`` (the rename of the attempt's outputs into place) runs under
        the write lock after the fence check, so that a stale attempt can never move its files
        over a newer attempt's; it must be quick (renames, no copying or deleting)."""
        with self.tx() as c:
            ok = c.execute(f"SELECT 1 FROM jobs WHERE {self._FENCE}",
                           (job_id, attempt, worker)).fetchone()
            if not ok:
                return False
            if commit_files is not None:
                commit_files()
            t = now()
            c.execute("UPDATE jobs SET status = ?, reason = ?, message = ?, results = ?, "
                      "finished = ?, updated = ?, progress = CASE WHEN ? = 'successful' THEN 100 "
                      "ELSE progress END, lease_owner = NULL, lease_expires = NULL WHERE id = ?",
                      (status, reason, message, None if results is None else json.dumps(results),
                       t, t, status, job_id))
            self._event(c, job_id, attempt, status, message)
            c.execute("UPDATE workers SET job = NULL, state = 'idle' WHERE id = ?", (worker,))
            return True

    def release(self, job_id: str, attempt: int, worker: str, why: str) -> bool:
        """Give a job back to the queue without counting a lost attempt (worker shutdown)."""
        with self.tx() as c:
            cur = c.execute(f"UPDATE jobs SET status = 'accepted', lease_owner = NULL, "
                            f"lease_expires = NULL, message = ?, updated = ? WHERE {self._FENCE}",
                            (f"requeued: {why}", now(), job_id, attempt, worker))
            if cur.rowcount:
                self._event(c, job_id, attempt, "released", why)
            return cur.rowcount == 1

    def requeue_expired(self) -> list[tuple[str, str]]:
        """Requeue running jobs whose lease expired, or fail them past ``max_attempts`` lost
        attempts. Returns ``(job_id, new_status)`` pairs."""
        changed = []
        t = now()
        with self.tx() as c:
            rows = c.execute("SELECT * FROM jobs WHERE status = 'running' AND lease_expires < ?",
                             (t,)).fetchall()
            for r in rows:
                lost = r["lost"] + 1
                if lost >= r["max_attempts"]:
                    msg = (f"worker lost {lost} times (last: {r['lease_owner']}); "
                           f"giving up after {r['max_attempts']} attempts")
                    c.execute("UPDATE jobs SET status = 'failed', reason = 'system-error', "
                              "message = ?, lost = ?, finished = ?, updated = ?, "
                              "lease_owner = NULL, lease_expires = NULL WHERE id = ?",
                              (msg, lost, t, t, r["id"]))
                    changed.append((r["id"], "failed"))
                else:
                    msg = f"requeued: lease of {r['lease_owner']} expired (attempt {r['attempt']})"
                    c.execute("UPDATE jobs SET status = 'accepted', message = ?, lost = ?, "
                              "updated = ?, lease_owner = NULL, lease_expires = NULL "
                              "WHERE id = ?", (msg, lost, t, r["id"]))
                    changed.append((r["id"], "accepted"))
                self._event(c, r["id"], r["attempt"], "lease-expired", msg)
        return changed

    # -- events ------------------------------------------------------------------------------
    @staticmethod
    def _event(c: sqlite3.Connection, job: str, attempt: int, kind: str, detail) -> None:
        c.execute("INSERT INTO events (job, attempt, ts, kind, detail) VALUES (?, ?, ?, ?, ?)",
                  (job, attempt, now(), kind, None if detail is None else str(detail)))

    def add_event(self, job: str, attempt: int, kind: str, detail=None) -> None:
        with self.tx() as c:
            self._event(c, job, attempt, kind, detail)

    def events(self, job: str) -> list[dict]:
        return self.all("SELECT attempt, ts, kind, detail FROM events WHERE job = ? ORDER BY id",
                        (job,))

    # -- workers -----------------------------------------------------------------------------
    def register_worker(self, worker: str, pid: int, device: str | None) -> None:
        t = now()
        with self.tx() as c:
            c.execute("INSERT OR REPLACE INTO workers (id, pid, device, started, heartbeat, "
                      "state) VALUES (?, ?, ?, ?, ?, 'idle')", (worker, pid, device, t, t))

    def worker_alive(self, worker: str) -> None:
        with self.tx(durable=False) as c:  # soft state, written every second: no fsync
            c.execute("UPDATE workers SET heartbeat = ? WHERE id = ?", (now(), worker))

    def remove_worker(self, worker: str) -> None:
        with self.tx() as c:
            c.execute("DELETE FROM workers WHERE id = ?", (worker,))

    def forget_process(self, pid: int) -> None:
        """Drop the rows of a dead worker process (its jobs wait for their leases to expire)."""
        with self.tx() as c:
            c.execute("DELETE FROM workers WHERE pid = ?", (pid,))

    def workers(self) -> list[dict]:
        return self.all("SELECT * FROM workers ORDER BY id")

    # -- metrics -----------------------------------------------------------------------------
    def job_counts(self) -> dict[str, int]:
        rows = self.all("SELECT status, count(*) AS n FROM jobs GROUP BY status")
        counts = dict.fromkeys(JOB_STATUSES, 0)
        counts.update({r["status"]: r["n"] for r in rows})
        return counts

    def durations(self) -> list[float]:
        rows = self.all("SELECT finished - started AS d FROM jobs WHERE status = 'successful' "
                        "AND started IS NOT NULL AND finished IS NOT NULL")
        return [r["d"] for r in rows]


def dataset_charge(d: dict) -> int:
    """Bytes dataset row ``d`` counts against its owner's quota (as ``Store._CHARGE`` in SQL):
    its file's ``bytes``, or its uncompressed Gamma (``info["data_bytes"]``) when larger."""
    return max(int(d["bytes"]), int(d["info"].get("data_bytes") or 0))


def trash_name(job_id: str) -> str:
    """A fresh trash name for job ``job_id``'s folder (a sibling of it, hidden)."""
    return f"{TRASH_PREFIX}{job_id}-{new_id()}"


def trash_job(name: str) -> str | None:
    """The job id in trash name ``name``; None when ``name`` is not one."""
    if not name.startswith(TRASH_PREFIX):
        return None
    job_id, sep, nonce = name[len(TRASH_PREFIX):].rpartition("-")
    return job_id if sep and job_id and nonce else None


def _to_trash(folder: Path, job_id: str) -> Path | None:
    """Rename ``folder`` to a fresh trash name beside it: the trash, or None when there was no
    folder. A rename within one folder: atomic, quick whatever the folder holds."""
    trash = folder.parent / trash_name(job_id)
    try:
        os.rename(folder, trash)
    except FileNotFoundError:
        return None
    return trash


def _restore(trash: Path, folder: Path) -> Path | None:
    """Put a trash folder back as ``folder`` (renames only). When ``folder`` was made again
    meanwhile (a worker still writing an attempt), the trash's entries it lacks move into it;
    the trash is then returned, for the caller to delete what is left (older copies) once it
    holds no lock. A trash already gone (put back by someone else) is fine: None."""
    try:
        os.rename(trash, folder)  # also onto an empty folder
        return None
    except FileNotFoundError:
        return None
    except OSError:
        pass
    try:
        children = list(trash.iterdir())
    except FileNotFoundError:
        return None
    for child in children:
        with contextlib.suppress(FileNotFoundError, FileExistsError, IsADirectoryError,
                                 NotADirectoryError):
            if not (folder / child.name).exists():
                os.rename(child, folder / child.name)
    return trash


class Refused(ResourceLimitError):
    """A request the store refuses because it does not fit the service's limits; ``kind``
    names the problem the routes answer with, ``detail`` says why."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(detail)
        self.kind = kind
        self.detail = detail


class QuotaExceeded(Refused):
    """The user already has the maximum number of accepted + running jobs."""

    def __init__(self, active: int) -> None:
        super().__init__("too-many-jobs", f"{active} jobs already accepted or running")
        self.active = active


class UploadRefused(Refused):
    """An upload that does not fit (``quota-exceeded``, ``insufficient-storage``)."""


class OverQuota(UploadRefused):
    """A dataset whose ``charge`` bytes do not fit its owner's quota: ``used`` of
    ``quota_bytes`` bytes are taken already (kind ``quota-exceeded``)."""

    def __init__(self, user: str, used: int, charge: int, quota_bytes: int) -> None:
        super().__init__("quota-exceeded", f"the dataset takes {charge} bytes; with the {used} "
                         f"bytes user {user} uses that exceeds the quota of {quota_bytes}")
        self.user, self.used, self.charge, self.quota_bytes = user, used, charge, quota_bytes


#: errno values of a write that found no room: a full disk, a full quota, a file-size limit
NO_SPACE = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` says the disk (or a quota) is full: an OSError with a NO_SPACE errno, or
    SQLite's ``SQLITE_FULL`` ("database or disk is full")."""
    if isinstance(exc, OSError):
        return exc.errno in NO_SPACE
    if isinstance(exc, sqlite3.DatabaseError):
        code = getattr(exc, "sqlite_errorcode", None)
        if code is not None:
            return code & 0xFF == sqlite3.SQLITE_FULL
        return "database or disk is full" in str(exc)
    return False
