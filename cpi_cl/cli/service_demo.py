"""The main job through the service: start an embedded server, submit the demo scene with the
client, show progress, download the EXR, stop. ``cpi-cl demo --service`` calls this."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import requests

from cpi_cl.clients.client import Client
from cpi_cl.errors import CPIError
from cpi_cl.extras import require
from cpi_cl.files.dataset import save_dataset_npz
from cpi_cl.scenes.demo import APERTURE_RADIUS, MODEL, SCENE_Z, demo_dataset
from cpi_cl.system.processes import child_preexec


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _check_port(port: int) -> None:
    """CPIError unless ``port`` is a TCP port this process can listen on (loopback)."""
    if not 1 <= port <= 65535:
        raise CPIError(f"--port must be 1 ... 65535, got {port}")
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise CPIError(f"port {port} on 127.0.0.1 is not free ({exc.strerror}); choose "
                           "another --port") from exc


@contextlib.contextmanager
def embedded_server(data_dir: Path, *, workers: int = 1, timeout: float = 60.0,
                    serve_args: tuple[str, ...] = (), port: int | None = None):
    """A ``cpi-cl serve --no-auth`` (with ``serve_args``) on loopback ``port`` (a free one by
    default) for the duration of the block; yields its URL."""
    if port is None:
        port = _free_port()
    else:
        _check_port(port)
    url = f"http://127.0.0.1:{port}"
    log = open(Path(data_dir) / "server.log", "ab")
    proc = subprocess.Popen(
        [sys.executable, "-m", "cpi_cl.cli.main", "serve", "--no-auth", "--data-dir",
         str(data_dir), "--port", str(port), "--workers", str(workers), *serve_args],
        stdout=log, stderr=subprocess.STDOUT,
        preexec_fn=child_preexec())  # a demo killed on a timeout leaves no server
    try:
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise CPIError(f"the embedded server exited; see {data_dir / 'server.log'}")
            with contextlib.suppress(requests.RequestException):
                if requests.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            if time.monotonic() > deadline:
                raise CPIError(f"the embedded server was not ready in {timeout:g} s")
            time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def run_demo_via_service(out: str | Path = "cpi-cl-demo", size: int = 48, *,
                         progress: bool = True, port: int | None = None) -> dict:
    """Simulate the demo scene, refocus it through an embedded service (on loopback ``port``,
    a free one by default), download the stack (EXR when the server writes it, else
    ``.npz``) into ``out``. Returns a summary dict."""
    require("service")  # the embedded server is `cpi-cl serve`
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dataset_path = save_dataset_npz(out / "dataset.npz", demo_dataset(size))
    z = [189.0 + k for k in range(15)]
    with tempfile.TemporaryDirectory(prefix="cpi-cl-service-") as data_dir, \
            embedded_server(Path(data_dir), port=port) as url:
        t0 = time.perf_counter()
        c = Client(url, token="")
        dataset = c.upload(dataset_path, resume=False)
        job = c.submit(dataset, optics={"model": "arbitrary-planes", "f": MODEL.f,
                                        "za": MODEL.za, "zb": MODEL.zb},
                       z=z, aperture=APERTURE_RADIUS, flip_b="y", transform="aperture")
        status = c.wait(job, progress=progress)
        formats = status["manifest"]["formats"]  # the job's document lists every format
        name = "stack.exr" if "exr" in formats else "stack.npz"
        path = c.download(job, out / name, overwrite=True)
        seconds = time.perf_counter() - t0
    return {"server": url, "dataset": str(dataset_path), "job": job, "status": status["status"],
            "planes": len(z), "scene_z": list(SCENE_Z), "output": str(path),
            "seconds": round(seconds, 3)}
