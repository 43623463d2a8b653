"""The service's worker processes never outlive the server: a shutdown signal to the whole
process group (what a process supervisor sends) leaves no restarted worker behind."""

from __future__ import annotations

import os
import signal
import time

import psutil

from tests.server_fixtures import Server

#: seconds a worker may take to notice that its server is gone
GONE_WITHIN = 30.0


def _workers(srv: Server) -> list[psutil.Process]:
    """The server's worker processes (``python -m cpi_cl.server.worker``)."""
    me = psutil.Process(srv.proc.pid)
    return [p for p in me.children(recursive=True)
            if "cpi_cl.server.worker" in " ".join(p.cmdline())]


def _wait_workers(srv: Server, n: int, timeout: float = 60.0) -> list[psutil.Process]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = _workers(srv)
        if len(found) >= n:
            return found
        time.sleep(0.1)
    raise AssertionError(f"{n} worker(s) not started within {timeout} s:\n{srv.tail()}")


def _gone(procs: list[psutil.Process], timeout: float) -> list[psutil.Process]:
    """The processes of ``procs`` still running after ``timeout`` s (killed, then returned)."""
    _, alive = psutil.wait_procs(procs, timeout=timeout)
    for p in alive:  # never leave an orphan behind, even when the test fails
        p.kill()
    return alive


def test_sigterm_to_the_process_group_leaves_no_worker(tmp_path):
    """Every process of the group gets SIGTERM at once: the workers end first, the supervisor
    must not restart them while the server shuts down."""
    srv = Server(tmp_path / "data", "--no-auth", workers=2,
                 preexec_fn=os.setpgrp).start()  # its own group, as a supervisor starts it
    try:
        workers = _wait_workers(srv, 2)
        os.killpg(srv.proc.pid, signal.SIGTERM)
        srv.proc.wait(60)
        # whatever the server started meanwhile (a restart racing the shutdown) counts too
        leftover = [p for p in psutil.process_iter(["cmdline"])
                    if "cpi_cl.server.worker" in " ".join(p.info["cmdline"] or [])
                    and str(srv.data_dir) in " ".join(p.info["cmdline"] or [])]
        alive = _gone([*workers, *leftover], GONE_WITHIN)
        assert not alive, f"workers outlived their server: {[p.pid for p in alive]}"
    finally:
        srv.kill()
