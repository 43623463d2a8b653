"""Helpers of the Dask tests: a real ``dask scheduler`` and ``dask worker --nthreads 1``
processes on 127.0.0.1 (free ports, each worker its own process group and PoCL context),
manifests of small simulated datasets, and the library's own stacks to compare with."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cpi_cl.files.dataset import save_dataset_npz
from cpi_cl.model.optics import ArbitraryPlanes, Orientation, plan_from_model
from cpi_cl.scenes.demo import demo_dataset
from tests.helpers import free_port

ROOT = Path(__file__).resolve().parent.parent
MODEL = {"model": "arbitrary-planes", "f": 100.0, "za": 210.0, "zb": 190.0}



def dask_command() -> list[str]:
    """The ``dask`` command of this interpreter's environment."""
    exe = Path(sys.executable).parent / "dask"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "dask"]


def opencl_spec() -> str:
    """``PYOPENCL_CTX`` of the first OpenCL device (PoCL here)."""
    from cpi_cl.opencl.runtime import list_devices

    return list_devices()[0].split()[0]


@contextlib.contextmanager
def running_cluster(folder: Path, workers: int = 2, plugin=None):
    """A started :class:`DaskCluster` (with ``plugin`` registered on its workers) for the
    block; stopped after it, and if its start fails."""
    c = DaskCluster(folder, workers=workers)
    try:
        c.start()
        if plugin is not None:
            c.client.register_plugin(plugin)
        yield c
    finally:
        c.stop()


class DaskCluster:
    """A scheduler and ``n`` workers as subprocesses; :meth:`stop` kills them all."""

    def __init__(self, folder: Path, workers: int = 2, worker_args: tuple[str, ...] = ()) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.n = workers
        self.worker_args = worker_args
        self.procs: dict[str, subprocess.Popen] = {}
        self.client = None

    def _spawn(self, name: str, args: list[str], env: dict | None = None) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "ab")
        proc = subprocess.Popen(args, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                env={**os.environ, **(env or {})}, start_new_session=True)
        log.close()
        self.procs[name] = proc
        return proc

    def start(self, timeout: float = 60.0) -> DaskCluster:
        from distributed import Client

        self._spawn("scheduler", [*dask_command(), "scheduler", "--host", "127.0.0.1",
                                  "--port", str(self.port), "--no-dashboard"])
        for k in range(self.n):
            self.add_worker(f"w{k}")
        deadline = time.monotonic() + timeout
        while True:
            with contextlib.suppress(OSError), socket.create_connection(
                    ("127.0.0.1", self.port), timeout=1):
                break
            if time.monotonic() > deadline or self.procs["scheduler"].poll() is not None:
                raise RuntimeError(f"scheduler did not start:\n{self.tail('scheduler')}")
            time.sleep(0.1)
        self.client = Client(self.address, timeout=timeout)
        if self.n:  # none: the caller adds its own (add_worker)
            self.client.wait_for_workers(self.n, timeout=max(1.0, deadline - time.monotonic()))
        return self

    def add_worker(self, name: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        """A ``dask worker`` named ``name``; ``env`` is added to (and wins over) its
        environment, whose ``PYOPENCL_CTX`` is otherwise the first device's."""
        return self._spawn(name, [
            *dask_command(), "worker", self.address, "--nthreads", "1", "--name", name,
            "--host", "127.0.0.1", "--no-dashboard", "--death-timeout", "30",
            "--local-directory", str(self.folder / name), *self.worker_args,
        ], env={"PYOPENCL_CTX": opencl_spec(), **(env or {})})

    def worker_address(self, name: str) -> str:
        for addr, w in self.client.scheduler_info(n_workers=-1)["workers"].items():
            if w.get("name") == name:
                return addr
        raise KeyError(name)

    def kill(self, name: str) -> None:
        """SIGKILL a worker's whole process group (its nanny and the worker process)."""
        proc = self.procs[name]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)

    def tail(self, name: str, n: int = 30) -> str:
        try:
            return "\n".join((self.folder / f"{name}.log").read_text().splitlines()[-n:])
        except OSError:
            return ""

    def stop(self) -> None:
        if self.client is not None:
            with contextlib.suppress(Exception):
                self.client.close(timeout=5)
            self.client = None
        for proc in self.procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for proc in self.procs.values():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def popen_cli(*args: str, log: Path) -> subprocess.Popen:
    with open(log, "wb") as fh:
        return subprocess.Popen([sys.executable, "-m", "cpi_cl.cli.main", *args], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=fh, start_new_session=True)


def summary_of(stdout: str) -> dict:
    """The ``--json`` summary (the last line of stdout)."""
    return json.loads(stdout.strip().splitlines()[-1])


def write_datasets(folder: Path, sizes: list[int]) -> list[Path]:
    """Demo scenes of ``n`` x ``n`` pixels per detector, one ``.npz`` each; each scaled
    differently so that no two datasets are the same."""
    from cpi_cl.files.dataset import Dataset

    paths = []
    for k, n in enumerate(sizes):
        ds = demo_dataset(n)
        ds = Dataset.create(ds.gamma * np.float32(1.0 + 0.25 * k), ds.pitch_a, ds.pitch_b)
        paths.append(save_dataset_npz(folder / f"scan{k}.npz", ds))
    return paths


def toml_manifest(path: Path, jobs: list[dict], defaults: dict | None = None) -> Path:
    """A TOML manifest (written by hand: the standard library reads TOML but writes none)."""

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(float(v))
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        raise TypeError(type(v))

    lines = []
    if defaults:
        lines.append("[defaults]")
        lines += [f"{k} = {value(v)}" for k, v in defaults.items()]
    for job in jobs:
        lines.append("\n[[job]]")
        lines += [f"{k} = {value(v)}" for k, v in job.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def expected_plan(z, aperture: float | None = 50.0, flip_b: str = "y"):
    """The library's plan for the manifest defaults used in the tests."""
    return plan_from_model(ArbitraryPlanes(100.0, 210.0, 190.0), list(z), transform="aperture",
                           aperture_radius=aperture, orientation=Orientation(flip_b=tuple(flip_b)))


def assert_same_stack(got, want, rtol: float = 1e-5) -> None:
    """Same planes (z, coefficients, grids) and images equal to float32 rounding."""
    assert len(got) == len(want), (len(got), len(want))
    for g, w in zip(got.planes, want.planes, strict=True):
        assert g.z == w.z
        assert g.alpha == w.alpha and g.beta == w.beta
        np.testing.assert_array_equal(g.x, w.x)
        if w.y is not None:
            np.testing.assert_array_equal(g.y, w.y)
        assert g.image.shape == w.image.shape
        scale = float(np.abs(w.image).max()) or 1.0
        np.testing.assert_allclose(g.image, w.image, rtol=rtol, atol=rtol * scale)


def register_frames(url: str, path: str = "frames.npy"):
    """Register a frame stack under the server's shared root as a dataset: two 8 x 8 ROIs side
    by side on a 16-pixel-wide sensor, 0.2 mm pitch. Returns the (201) response."""
    import requests

    r = requests.post(f"{url}/datasets", json={
        "path": path, "kind": "frames", "roi_a": [0, 0, 8, 8], "roi_b": [8, 0, 8, 8],
        "pitch": 0.2}, timeout=30)
    assert r.status_code == 201, r.text
    return r
