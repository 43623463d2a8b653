"""Helpers of the service tests: a real ``cpi-cl serve`` in a subprocess on a free loopback
port, tokens made by the real ``cpi-cl token create``, small simulated datasets."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import requests

from cpi_cl.files.dataset import Dataset, save_dataset_npz
from cpi_cl.model.optics import ArbitraryPlanes, Orientation, plan_from_model
from cpi_cl.scenes.demo import demo_dataset
from tests.helpers import free_port, wait_until  # noqa: F401 (used by the server tests)

ROOT = Path(__file__).resolve().parent.parent
MODEL = {"model": "arbitrary-planes", "f": 100.0, "za": 210.0, "zb": 190.0}



def cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def make_token(data_dir: Path, user: str, admin: bool = False) -> str:
    """A token from ``cpi-cl token create`` (its last output line)."""
    r = cli("token", "create", "--user", user, "--data-dir", str(data_dir),
            *(["--admin"] if admin else []))
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


class Server:
    """``cpi-cl serve`` in a subprocess; ``restart()`` keeps the data dir and port."""

    def __init__(self, data_dir: Path, *args: str, workers: int = 1,
                 lease: float = 2.0, ready: str = "/readyz", preexec_fn=None) -> None:
        self.ready = ready
        self.preexec_fn = preexec_fn  #: run in the child before exec (e.g. lower a limit)
        self.data_dir = Path(data_dir)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.args = ["--workers", str(workers), "--lease-seconds", str(lease), *args]
        self.proc: subprocess.Popen | None = None
        self.log = self.data_dir.parent / f"server-{self.port}.log"
        self._log_file = None
        self.starts = 0

    def start(self, timeout: float = 60.0) -> Server:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.starts += 1
        if self._log_file is not None:
            self._log_file.close()
        log = self._log_file = open(self.log, "a")  # closed by stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cpi_cl.cli.main", "serve", "--data-dir", str(self.data_dir),
             "--host", "127.0.0.1", "--port", str(self.port), *self.args],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"}, preexec_fn=self.preexec_fn)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}):\n{self.tail()}")
            with contextlib.suppress(requests.RequestException):
                if requests.get(self.url + self.ready, timeout=2).status_code == 200:
                    return self
            time.sleep(0.1)
        raise RuntimeError(f"server not ready after {timeout} s:\n{self.tail()}")

    def tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log.read_text().splitlines()[-n:])
        except OSError:
            return ""

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> None:
        try:
            self._stop(sig, timeout)
        finally:
            if self._log_file is not None and (self.proc is None or self.proc.poll() is not None):
                self._log_file.close()
                self._log_file = None

    def _stop(self, sig: int, timeout: float) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def kill(self) -> None:
        self.stop(signal.SIGKILL)

    def restart(self) -> Server:
        self.stop()
        return self.start()

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()



@contextlib.contextmanager
def service_session(tmp_path_factory, name: str, user: str, *args: str, workers: int = 1,
                    others: tuple[str, ...] = ()):
    """A module's server: a fresh data folder named ``name``, tokens for ``user`` and the
    ``others`` and ``cpi-cl serve *args``; yields ``{"srv", "tok", "tokens", "base"}`` (``tok``:
    ``user``'s; ``tokens``: by user) and stops the server after."""
    base = tmp_path_factory.mktemp(name)
    data = base / "data"
    tokens = {u: make_token(data, u) for u in (user, *others)}
    with Server(data, *args, workers=workers) as srv:
        yield {"srv": srv, "tok": tokens[user], "tokens": tokens, "base": base}


def auth(token: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"} if token else {}


def dataset_file(folder: Path, n: int = 16, name: str = "gamma.npz") -> tuple[Path, Dataset]:
    """The demo scene at ``n`` x ``n`` pixels per detector, as a dataset ``.npz``."""
    ds = demo_dataset(n)
    path = save_dataset_npz(folder / name, ds)
    return path, ds


def noise_dataset(folder: Path, rng: np.random.Generator, n: int = 8,
                  name: str = "noise.npz") -> tuple[Path, Dataset]:
    """Random positive Gamma (each user's data different from every other's)."""
    g = rng.random((n, n, n, n), dtype=np.float32) + 0.1
    ds = Dataset.create(g, 0.2, 0.2)
    return save_dataset_npz(folder / name, ds), ds


def expected_plan(z, aperture: float | None = 50.0, flip_b: str = "y"):
    """The library's plan for the inputs the tests submit (built without the service)."""
    return plan_from_model(ArbitraryPlanes(100.0, 210.0, 190.0), list(z), transform="aperture",
                           aperture_radius=aperture,
                           orientation=Orientation(flip_b=tuple(flip_b)))


def inputs(dataset: str, z, aperture: float | None = 50.0, flip_b: str = "y", **extra) -> dict:
    d = {"dataset": dataset, "optics": MODEL, "z": [float(v) for v in z], "flip_b": flip_b,
         **extra}
    if aperture is not None:
        d["aperture"] = aperture
    return {"inputs": d}


def assert_same_stack(got, expected) -> None:
    """Every plane equal to the library's (same engine, same device: bit-identical)."""
    assert len(got.planes) == len(expected.planes)
    for a, b in zip(got.planes, expected.planes, strict=True):
        assert a.z == b.z
        np.testing.assert_array_equal(np.asarray(a.image), np.asarray(b.image))
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-12)


def refocus_shared(url: str, path: str, z, tmp_path: Path,
                   timeout: float = 300) -> tuple[dict, Path]:
    """Register ``path`` (under the server's shared root), refocus it at ``z`` with the tests'
    inputs, wait (bounded) for the job to end; returns its status document and, when it
    succeeded, its ``stack.npz`` downloaded to ``tmp_path``."""
    import requests

    r = requests.post(f"{url}/datasets", json={"path": path}, timeout=30)
    assert r.status_code == 201, r.text
    r = requests.post(f"{url}/processes/refocus/execution", json=inputs(r.json()["id"], z),
                      timeout=30)
    assert r.status_code == 201, r.text
    jid = r.json()["jobID"]

    def finished():
        st = requests.get(f"{url}/jobs/{jid}", timeout=30).json()
        return st if st["status"] in ("successful", "failed", "dismissed") else None

    st = wait_until(finished, timeout=timeout, interval=0.1, what="the job to finish")
    out = tmp_path / f"{jid}.npz"
    if st["status"] == "successful":
        r = requests.get(f"{url}/jobs/{jid}/results/stack.npz", timeout=60)
        assert r.status_code == 200, r.text
        out.write_bytes(r.content)
    return st, out
