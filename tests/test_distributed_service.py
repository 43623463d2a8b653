"""``cpi-cl serve --dask``: the service's jobs on a real Dask cluster (a ``dask scheduler`` and
two ``dask worker --nthreads 1`` on 127.0.0.1) give the stack the local executor gives; progress
comes from finished chunks; cancelling a job stops its tasks."""

from __future__ import annotations

import time

import numpy as np
import pytest
import requests

from cpi_cl.distributed.plugin import describe_worker
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.files.dataset import load_dataset
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.distributed_fixtures import (
    assert_same_stack,
    register_frames,
    write_datasets,
)
from tests.server_fixtures import Server, expected_plan, inputs, wait_until

Z = [189.0 + 1.75 * k for k in range(9)]  # regular: the service also writes OME cubes




def _register(url: str, path: str) -> str:
    r = requests.post(f"{url}/datasets", json={"path": path}, timeout=30)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _run_job(url: str, body: dict, timeout: float = 90) -> dict:
    r = requests.post(f"{url}/processes/refocus/execution", json=body, timeout=30)
    assert r.status_code == 201, r.text
    jid = r.json()["jobID"]
    seen = []

    def finished():
        st = requests.get(f"{url}/jobs/{jid}", timeout=30).json()
        seen.append(st)
        return st if st["status"] in ("successful", "failed", "dismissed") else None

    st = wait_until(finished, timeout=timeout, interval=0.05, what="the job to finish")
    return {"id": jid, "status": st, "seen": seen}


def _stack(url: str, jid: str, tmp_path, name: str):
    r = requests.get(f"{url}/jobs/{jid}/results/stack.npz", timeout=60)
    assert r.status_code == 200, r.text
    (tmp_path / name).write_bytes(r.content)
    return load_stack_npz(tmp_path / name)


def test_service_job_on_dask_equals_the_local_executor(tmp_path, cluster, runtime) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    (path,) = write_datasets(shared, [16])
    with Server(tmp_path / "dask-data", "--no-auth", "--shared-root", str(shared),
                "--dask", cluster.address, "--dask-chunk-planes", "2") as srv:
        ready = requests.get(f"{srv.url}/readyz", timeout=30).json()
        assert ready["checks"]["device"]["workers"] == 2, ready
        devices = ready["checks"]["device"]["devices"]
        assert len(devices) == 2 and all("(dask tcp://127.0.0.1:" in d for d in devices), ready
        # the service registered the plugin: one open OpenCL engine per worker
        described = cluster.client.run(describe_worker)
        assert len(described) == 2 and all(d["device"] and d["error"] is None
                                           for d in described.values()), described
        job = _run_job(srv.url, inputs(_register(srv.url, "scan0.npz"), Z))
        assert job["status"]["status"] == "successful", (job["status"], srv.tail())
        assert job["status"]["planes"] == {"done": len(Z), "total": len(Z)}
        dones = [s["planes"]["done"] for s in job["seen"] if "planes" in s]
        assert dones == sorted(dones), "progress never goes back"
        events = requests.get(f"{srv.url}/jobs/{job['id']}/events", timeout=30).json()["events"]
        claimed = [e for e in events if e["kind"] == "claimed"]
        assert claimed and claimed[0]["detail"].startswith("dask-")
        on_dask = _stack(srv.url, job["id"], tmp_path, "dask.npz")
    with Server(tmp_path / "local-data", "--no-auth", "--shared-root", str(shared),
                workers=1) as srv:
        job = _run_job(srv.url, inputs(_register(srv.url, "scan0.npz"), Z))
        assert job["status"]["status"] == "successful", (job["status"], srv.tail())
        local = _stack(srv.url, job["id"], tmp_path, "local.npz")
    assert_same_stack(on_dask, local, rtol=0)  # same engine settings: the same float32s
    assert on_dask.meta == local.meta
    want = refocus_stack(load_dataset(path), expected_plan(Z), OpenCLEngine(runtime))
    assert_same_stack(on_dask, want)


def test_cancelling_a_dask_job_stops_its_tasks(tmp_path, cluster) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    write_datasets(shared, [48])
    z = list(np.linspace(189.0, 203.0, 600))
    with Server(tmp_path / "data", "--no-auth", "--shared-root", str(shared),
                "--dask", cluster.address, "--dask-chunk-planes", "40") as srv:
        body = inputs(_register(srv.url, "scan0.npz"), z, aperture=None)
        r = requests.post(f"{srv.url}/processes/refocus/execution", json=body, timeout=30)
        assert r.status_code == 201, r.text
        jid = r.json()["jobID"]

        def some_done():
            st = requests.get(f"{srv.url}/jobs/{jid}", timeout=30).json()
            assert st["status"] in ("accepted", "running"), st
            return st.get("planes", {}).get("done", 0) > 0

        wait_until(some_done, timeout=90, interval=0.05, what="the first chunks")
        d = requests.delete(f"{srv.url}/jobs/{jid}", timeout=30)
        assert d.status_code == 200 and d.json()["status"] == "dismissed", d.text

        def mine():
            return [k for keys in cluster.client.processing().values() for k in keys
                    if jid in str(k)]

        wait_until(lambda: not mine(), timeout=15, interval=0.05, what="its tasks to stop")
        events = requests.get(f"{srv.url}/jobs/{jid}/events", timeout=30).json()["events"]
        stopped = wait_until(
            lambda: [e for e in requests.get(f"{srv.url}/jobs/{jid}/events", timeout=30)
                     .json()["events"] if e["kind"] == "stopped"],
            timeout=15, what="the executor to record the stop")
        done = int(stopped[0]["detail"].split()[1])
        assert 0 < done < len(z), stopped
        time.sleep(1.0)
        assert not mine(), "no task of the cancelled job starts later"
        st = requests.get(f"{srv.url}/jobs/{jid}", timeout=30).json()
        assert st["status"] == "dismissed" and st["reason"] == "cancelled"
        assert [e["kind"] for e in events].count("successful") == 0


def test_reconstruct_and_bad_input_on_dask(tmp_path, cluster, rng) -> None:
    """``reconstruct`` correlates in frame-range tasks merged exactly, then refocuses in
    chunks; a dataset whose data is bad fails the job with reason bad-input (not a retry loop,
    not a system error)."""
    from cpi_cl.server.processes import reconstruct_available

    if not reconstruct_available():
        pytest.skip("cpi_cl.correlation is not installed: no reconstruct process")
    from cpi_cl.correlation.correlator import correlate_arrays
    from cpi_cl.files.dataset import Dataset, save_dataset_npz
    from cpi_cl.model.layout import Binning, Roi

    shared = tmp_path / "shared"
    shared.mkdir()
    frames = rng.poisson(5.0, (300, 8, 16)).astype(np.uint16)
    np.save(shared / "frames.npy", frames)
    g = np.ones((6, 6, 6, 6), np.float32)
    g[1, 2, 3, 4] = np.nan  # the header is fine; the data is not
    ok = Dataset.create(np.ones_like(g), 0.2, 0.2)
    save_dataset_npz(shared / "nan.npz", Dataset(g, ok.pitch_a, ok.pitch_b))
    z = [190.0, 196.0, 202.0]
    with Server(tmp_path / "data", "--no-auth", "--shared-root", str(shared),
                "--dask", cluster.address, "--dask-chunk-planes", "1") as srv:
        r = register_frames(srv.url)
        body = inputs(r.json()["id"], z)
        r = requests.post(f"{srv.url}/processes/reconstruct/execution", json=body, timeout=30)
        assert r.status_code == 201, r.text
        jid = r.json()["jobID"]
        st = wait_until(lambda: (s := requests.get(f"{srv.url}/jobs/{jid}", timeout=30).json())
                        ["status"] not in ("accepted", "running") and s, timeout=90,
                        what="reconstruct to finish")
        assert st["status"] == "successful", (st, srv.tail())
        got = _stack(srv.url, jid, tmp_path, "r.npz")

        bad = _run_job(srv.url, inputs(_register(srv.url, "nan.npz"), [195.0], aperture=None))
        assert bad["status"]["status"] == "failed", bad["status"]
        assert bad["status"]["reason"] == "bad-input" and "NaN" in bad["status"]["message"]
    gamma = correlate_arrays(frames, roi_a=Roi(0, 0, 8, 8), roi_b=Roi(8, 0, 8, 8),
                             bin_a=Binning(1, 1), bin_b=Binning(1, 1), pitch_a=0.2,
                             pitch_b=0.2).to_dataset()
    assert_same_stack(got, refocus_stack(gamma, expected_plan(z), "opencl"))
