"""A device that cannot build is never chosen, and every command still gives the right
result.

The failure of the PyPI PoCL on CPUs newer than its LLVM (AMD Zen 5: ``unknown target CPU
'generic'``) is made on any machine: PoCL refuses an invalid option in
``POCL_EXTRA_BUILD_FLAGS`` on every build, the bundled and Debian's PoCL alike. With a private,
empty ``OCL_ICD_VENDORS`` folder the bundled PoCL is the only device (pyopencl's loader always
adds it), so no OpenCL device works at all; with the default folder, Intel's CPU runtime of the
``intel`` extra is there too (cpi_cl.opencl.runtime.prepare_icd_loader) and takes over.
Every command runs as a subprocess, as a user runs it, with a bounded time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpi_cl.files.dataset import load_dataset, save_dataset_npz
from cpi_cl.refocus import refocus_stack
from cpi_cl.scenes.demo import demo_dataset, demo_plan
from cpi_cl.volumes.stack import load_stack_npz
from tests.helpers import rel_err

ROOT = Path(__file__).resolve().parent.parent
BROKEN = "-cpi-cl-test-invalid-build-option"
FIG1_FLAGS = ["--optics", "arbitrary-planes", "--f", "100", "--za", "210", "--zb", "190"]


def _flat(stack) -> np.ndarray:
    """Every plane's pixels, one after the other (planes may differ in size)."""
    return np.concatenate([np.ravel(p.image) for p in stack.planes])


def _env(tmp_path: Path, *, only_bundled: bool) -> dict[str, str]:
    """The environment of a machine whose PoCLs cannot build; ``only_bundled``: no other
    OpenCL implementation either."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYOPENCL_CTX", "OCL_ICD_VENDORS", "OCL_ICD_FILENAMES",
                        "CPI_CL_FORCE_GPU_PATH")}
    env["POCL_EXTRA_BUILD_FLAGS"] = BROKEN
    if only_bundled:
        vendors = tmp_path / "no-vendors"
        vendors.mkdir(exist_ok=True)
        env["OCL_ICD_VENDORS"] = str(vendors)
    return env


def _cli(env: dict[str, str], *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _devices(env: dict[str, str]) -> tuple[int, dict]:
    proc = _cli(env, "devices", "--json")
    return proc.returncode, json.loads(proc.stdout)


def _is_pocl(entry: dict) -> bool:
    return "Portable Computing Language" in entry["platform"]


def test_devices_marks_every_pocl_that_cannot_build(tmp_path):
    rc, report = _devices(_env(tmp_path, only_bundled=True))
    (bundled,) = report["devices"]
    assert bundled["bundled"] and not bundled["usable"], bundled
    assert "cannot build kernels" in bundled["probe"] and "INVALID_BUILD_OPTIONS" in \
        bundled["probe"], bundled
    assert rc == 3 and report["selected"] is None, report  # the device-failure exit code
    assert "no OpenCL device can build and run kernels" in report["error"]
    assert "pocl-opencl-icd" in report["error"]  # what to install

    rc, report = _devices(_env(tmp_path, only_bundled=False))
    pocls = [d for d in report["devices"] if _is_pocl(d)]
    assert pocls and all(not d["usable"] and "cannot build" in d["probe"] for d in pocls)
    others = [d for d in report["devices"] if d["usable"]]
    if not others:
        pytest.skip("no OpenCL implementation other than PoCL is installed (make test installs "
                    "Intel's CPU runtime, the intel extra)")
    sel = report["selected"]
    assert rc == 0 and sel is not None and not _is_pocl(sel) and sel["rank"] == 1, report
    assert "skipped" in sel["choice"] and "INVALID_BUILD_OPTIONS" in sel["choice"]
    assert all(d["rank"] > len(others) for d in pocls)  # ranked after every usable device


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """The demo scene (24^4) and its float64 reference stack at three planes."""
    folder = tmp_path_factory.mktemp("probe-demo")
    ds = demo_dataset(24)
    path = save_dataset_npz(folder / "demo.npz", ds)
    z = [193.0, 195.0, 197.0]
    from cpi_cl.model.optics import ArbitraryPlanes, plan_from_model

    plan = plan_from_model(ArbitraryPlanes(100, 210, 190), z, four_d=True)
    ref = refocus_stack(load_dataset(path), plan, "reference")
    return path, _flat(ref)


def _refocus(env, path: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return _cli(env, "refocus", str(path), "-o", str(out), *FIG1_FLAGS, "--z", "193,195,197",
                "--json", *extra)


def test_refocus_with_no_working_opencl_runs_on_the_host_engine(tmp_path, demo_file):
    path, want = demo_file
    env = _env(tmp_path, only_bundled=True)
    out = tmp_path / "host.npz"
    proc = _refocus(env, path, out)
    assert proc.returncode == 0, proc.stderr
    assert "host engine" in proc.stderr  # the warning, on stderr
    summary = json.loads(proc.stdout)
    assert summary["engine"] == "host", summary
    stack = load_stack_npz(out)
    assert stack.meta["engine"] == "host"
    why = stack.meta["device_choice"]
    assert "no OpenCL device could run the refocus kernels" in why and "cannot build" in why
    assert rel_err(_flat(stack), want) <= 1e-4

    # asked for OpenCL by name: no fallback, the documented exit code, and a way out
    proc = _refocus(env, path, tmp_path / "opencl.npz", "--engine", "opencl")
    assert proc.returncode == 3, proc.stderr
    assert "device error" in proc.stderr and "pocl-opencl-icd" in proc.stderr
    assert not (tmp_path / "opencl.npz").exists()


def test_refocus_skips_a_broken_pocl_for_another_runtime(tmp_path, demo_file):
    path, want = demo_file
    env = _env(tmp_path, only_bundled=False)
    rc, report = _devices(env)
    if report["selected"] is None:
        pytest.skip("no OpenCL implementation other than PoCL is installed")
    out = tmp_path / "other.npz"
    proc = _refocus(env, path, out)
    assert proc.returncode == 0, proc.stderr
    stack = load_stack_npz(out)
    assert stack.meta["engine"] == "opencl"
    assert stack.meta["device"].startswith(report["selected"]["name"])
    assert "skipped" in stack.meta["device_choice"]
    assert "INVALID_BUILD_OPTIONS" in stack.meta["device_choice"]
    assert rel_err(_flat(stack), want) <= 1e-4

    # the broken PoCL named explicitly: a DeviceError that names the devices that work
    env["PYOPENCL_CTX"] = "Portable Computing Language"
    proc = _refocus(env, path, tmp_path / "named.npz")
    assert proc.returncode == 3, proc.stderr
    assert "cannot be used" in proc.stderr and "devices that work" in proc.stderr
    assert report["selected"]["spec"] in proc.stderr


def test_correlate_with_no_working_opencl_gives_the_float64_result(tmp_path, rng):
    from tests.test_correlation_numerics import cpi_frames, flat, reference

    a, b = cpi_frames(rng, 200, (5, 6), (4, 5))
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    env = _env(tmp_path, only_bundled=True)
    out = tmp_path / "g.h5"
    for path in ("auto", "measure"):
        proc = _cli(env, "correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "-o",
                    str(out), "--path", path, "--json", "--overwrite", "--quiet")
        assert proc.returncode == 0, proc.stderr
        summary = json.loads(proc.stdout)
        assert summary["compute_path"] == "numpy-blas", summary
        assert "no usable OpenCL device" in summary["path_reason"], summary
        assert "cannot build" in summary["path_reason"]
        from cpi_cl.correlation.h5file import read_result

        assert rel_err(flat(read_result(out)), reference(a, b)) <= 1e-4
    proc = _cli(env, "correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "-o",
                str(tmp_path / "opencl.h5"), "--path", "opencl", "--quiet")
    assert proc.returncode == 3, proc.stderr


def test_service_job_and_demo_with_no_working_opencl(tmp_path, monkeypatch, demo_file):
    """The service's worker falls back to the host engine (the job succeeds, its stack says
    why), and so does ``cpi-cl demo --service``, which ``make demo`` runs."""
    from cpi_cl.clients.client import Client
    from tests.server_fixtures import Server

    path, want = demo_file
    for k, v in _env(tmp_path, only_bundled=True).items():
        monkeypatch.setenv(k, v)
    for k in ("PYOPENCL_CTX", "OCL_ICD_FILENAMES", "CPI_CL_FORCE_GPU_PATH"):
        monkeypatch.delenv(k, raising=False)
    with Server(tmp_path / "data", "--no-auth") as srv:
        c = Client(srv.url, token="")
        dataset = c.upload(path, resume=False)
        job = c.submit(dataset, optics={"model": "arbitrary-planes", "f": 100.0, "za": 210.0,
                                        "zb": 190.0}, z=[193.0, 195.0, 197.0])
        st = c.wait(job, progress=False, timeout=240)
        assert st["status"] == "successful", st
        stack = load_stack_npz(c.download(job, tmp_path / "job.npz"))
    assert stack.meta["engine"] == "host"
    assert "cannot build" in stack.meta["device_choice"]
    assert rel_err(_flat(stack), want) <= 1e-4

    proc = _cli(dict(os.environ), "demo", "--service", "--size", "16", "--json", "--out",
                str(tmp_path / "demo"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.splitlines()[-1])["status"] == "successful"


def test_live_preview_with_no_working_opencl(tmp_path):
    """A live acquisition's previews come from the host engine: the live demo (an embedded
    service, frames pushed block by block) finishes with a preview of every block."""
    env = _env(tmp_path, only_bundled=True)
    proc = _cli(env, "demo", "--live", "--blocks", "2", "--block", "32", "--json", "--out",
                str(tmp_path / "live"), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.splitlines()[-1])
    assert summary["frames"] == 64 and summary["previews"], summary


def test_demo_with_no_working_opencl_gives_the_reference(tmp_path):
    env = _env(tmp_path, only_bundled=True)
    out = tmp_path / "demo"
    proc = _cli(env, "demo", "--size", "16", "--json", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.splitlines()[-1])
    assert summary["engine"] == "host", summary
    ds = load_dataset(out / "dataset.npz")
    ref = refocus_stack(ds, demo_plan(), "reference")
    got = load_stack_npz(out / "stack.npz")
    assert rel_err(_flat(got),
                   _flat(ref)) <= 1e-4
