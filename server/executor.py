"""Executors run the workers. Job state, progress and cancellation live in the store, so an
executor only has to keep workers alive: the local pool here, a Dask one later."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Protocol

from . import logs
from .config import SERVER_PID_ENV, Settings

log = logs.get("executor")


class Executor(Protocol):
    """What the server needs from an executor."""

    def start(self) -> None: ...
    def stop(self, timeout: float = 10.0) -> None: ...
    def describe(self) -> list[dict]: ...


def opencl_devices() -> list[str]:
    """``PYOPENCL_CTX`` specs (``platform:device``) of the usable devices that get a worker
    each: every GPU, or, when there is none, the best-ranked device alone (several CPU
    runtimes drive the same cores, and a simulator such as Oclgrind is never chosen unasked);
    [] without any."""
    try:
        from cpi_cl.opencl.runtime import enumerate_devices

        devices = enumerate_devices()
    except Exception:
        return []
    devices = [d for d in devices if d["usable"]]  # the probe's verdict (cpi_cl.opencl.probe)
    gpus = [d["spec"] for d in devices if d["class"] == "gpu"]
    if gpus:
        return gpus
    ranked = sorted((d for d in devices if d["class"] != "simulator"), key=lambda d: d["rank"])
    return [ranked[0]["spec"]] if ranked else []


class LocalPoolExecutor:
    """Worker subprocesses on this machine, one per OpenCL device unless ``count`` is given;
    a supervisor thread restarts any that dies (its job is requeued when its lease expires)."""

    def __init__(self, settings: Settings, count: int | None = None) -> None:
        self.settings = settings
        explicit = os.environ.get("PYOPENCL_CTX")
        self.devices = [explicit] if explicit else opencl_devices()
        self.count = count or settings.workers or max(1, len(self.devices))
        self.procs: dict[int, subprocess.Popen] = {}
        self.restarts = 0
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._supervise, daemon=True)
        self.settings_file = Path(settings.data_dir) / "settings.json"

    def start(self) -> None:
        self.settings_file.write_text(self.settings.to_json())
        for k in range(self.count):
            self._spawn(k)
        self._thread.start()

    def _spawn(self, index: int) -> None:
        env = dict(os.environ)
        env[SERVER_PID_ENV] = str(os.getpid())  # the worker checks it is still there
        if self.devices:
            env["PYOPENCL_CTX"] = self.devices[index % len(self.devices)]
        proc = subprocess.Popen(
            [sys.executable, "-m", "cpi_cl.server.worker", "--settings", str(self.settings_file),
             "--index", str(index)],
            env=env, cwd=str(Path(__file__).resolve().parent.parent),
        )
        with self._lock:
            self.procs[index] = proc
        log.info("worker started", extra={"index": index, "pid": proc.pid,
                                          "device": env.get("PYOPENCL_CTX")})

    def _supervise(self) -> None:
        from .store import Store

        store = Store(self.settings.db_path)
        backoff: dict[int, float] = {}
        while not self._stopping.wait(0.25):
            with self._lock:
                dead = [(k, p) for k, p in self.procs.items() if p.poll() is not None]
            for k, p in dead:
                if self._stopping.is_set():
                    return
                delay = backoff.get(k, 0.0)
                log.warning("worker exited; restarting",
                            extra={"index": k, "pid": p.pid, "returncode": p.returncode,
                                   "delay": delay})
                try:
                    store.forget_process(p.pid)
                except Exception:  # the store is busy: the stale row only misleads /readyz
                    log.exception("could not drop the dead worker's row")
                if self._stopping.wait(delay):
                    return  # the pool is stopping: a worker that a shutdown ended stays down
                backoff[k] = min(max(0.5, delay * 2), 10.0)
                self.restarts += 1
                self._spawn(k)

    def stop(self, timeout: float = 10.0) -> None:
        self._stopping.set()
        # the supervisor first: a restart it was making would otherwise start a worker after
        # the list below was taken, and that worker would run on without its server
        if self._thread.is_alive():
            self._thread.join(timeout)
        with self._lock:
            procs = list(self.procs.values())
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for p in procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def describe(self) -> list[dict]:
        with self._lock:
            return [{"index": k, "pid": p.pid, "alive": p.poll() is None}
                    for k, p in sorted(self.procs.items())]
