"""``cpi-cl batch`` on a real cluster: a ``dask scheduler`` and two ``dask worker --nthreads 1``
processes on 127.0.0.1, each worker with its own PoCL context."""

from __future__ import annotations

import json
import signal
import time

import numpy as np

from cpi_cl.distributed.tasks import done_path
from cpi_cl.files.dataset import load_dataset
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.read import read_stack
from tests.distributed_fixtures import (
    MODEL,
    assert_same_stack,
    expected_plan,
    popen_cli,
    run_cli,
    summary_of,
    toml_manifest,
    write_datasets,
)
from tests.helpers import wait_until

DEFAULTS = {"optics": MODEL, "aperture": 50.0, "flip_b": "y"}




def _chunk_keys(client, name: str | None = None) -> list[str]:
    """Chunk tasks now assigned to workers (all, or the worker called ``name``)."""
    info = client.scheduler_info(n_workers=-1)["workers"]
    return [str(k) for addr, keys in client.processing().items() for k in keys
            if str(k).startswith("cpi-chunk") and (name is None or info.get(addr, {})
                                                   .get("name") == name)]



def _expected(path, z, out_name, tmp_path, runtime, **plan_kw):
    """What ``cpi-cl refocus`` would write: refocus_stack in this process, same writer."""
    from cpi_cl.engines.opencl import OpenCLEngine

    want = refocus_stack(load_dataset(path), expected_plan(z, **plan_kw), OpenCLEngine(runtime))
    ref = tmp_path / "expected"
    ref.mkdir(exist_ok=True)
    return read_stack(write_stack(ref / out_name, want, overwrite=True))


def test_batch_completes_equals_refocus_and_rerun_skips(tmp_path, cluster, runtime) -> None:
    data = tmp_path / "data"
    data.mkdir()
    paths = write_datasets(data, [16, 16, 20])
    z = [189.0, 191.0, 193.0, 195.5, 197.0, 199.0, 201.0]
    jobs = [{"dataset": "scan0.npz", "output": "scan0.exr"},
            {"dataset": "scan1.npz", "output": "scan1.npz.stack.npz", "z": [193.0, 199.0]},
            {"dataset": "scan2.npz", "output": "scan2.h5", "aperture": 40.0},
            {"dataset": "scan2.npz", "output": "scan2.ome.tif",
             "z": [190.0, 192.0, 194.0, 196.0]}]
    manifest = toml_manifest(data / "batch.toml", jobs, {**DEFAULTS, "z": z})
    r = run_cli("batch", str(manifest), "--dask", cluster.address, "--chunk-planes", "2",
                "--json", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = summary_of(r.stdout)
    assert [j["status"] for j in summary["jobs"]] == ["done"] * 4
    assert [j["chunks"] for j in summary["jobs"]] == [4, 1, 4, 2]
    used = {w for j in summary["jobs"] for w in j["workers"]}
    assert len(used) == 2, f"both workers should have refocused chunks: {used}"

    cases = [(paths[0], z, "scan0.exr", {}), (paths[1], [193.0, 199.0], "scan1.npz.stack.npz", {}),
             (paths[2], z, "scan2.h5", {"aperture": 40.0}),
             (paths[2], [190.0, 192.0, 194.0, 196.0], "scan2.ome.tif", {})]
    for path, zs, name, kw in cases:
        got = read_stack(data / name)
        assert_same_stack(got, _expected(path, zs, name, tmp_path, runtime, **kw))
        side = json.loads(done_path(data / name).read_text())
        assert side["planes"] == len(zs)
    assert not (data / ".cpi-cl-chunks").exists(), "chunk files are removed once assembled"

    # the rerun verifies the recorded hashes and skips everything (no task submitted)
    mtimes = {n: (data / n).stat().st_mtime_ns for _, _, n, _ in cases}
    r2 = run_cli("batch", str(manifest), "--dask", cluster.address, "--json", timeout=60)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert [j["status"] for j in summary_of(r2.stdout)["jobs"]] == ["skipped"] * 4
    assert {n: (data / n).stat().st_mtime_ns for n in mtimes} == mtimes

    # a changed output, or changed parameters, are not complete any more
    (data / "scan1.npz.stack.npz").write_bytes(b"damaged")
    r3 = run_cli("batch", str(manifest), "--dask", cluster.address, "--json", timeout=60)
    assert r3.returncode == 4 and "not a verified output" in r3.stderr
    r4 = run_cli("batch", str(manifest), "--dask", cluster.address, "--json", "--overwrite",
                 timeout=90)
    assert r4.returncode == 0, r4.stderr[-3000:]
    assert [j["status"] for j in summary_of(r4.stdout)["jobs"]] == \
        ["skipped", "done", "skipped", "skipped"]
    assert_same_stack(read_stack(data / "scan1.npz.stack.npz"),
                      _expected(paths[1], [193.0, 199.0], "scan1.npz.stack.npz", tmp_path,
                                runtime))


def test_worker_killed_mid_batch_loses_no_dataset(tmp_path, cluster, runtime) -> None:
    data = tmp_path / "data"
    data.mkdir()
    paths = write_datasets(data, [32, 32, 32, 32])
    z = list(np.round(np.linspace(189.0, 203.0, 40), 6))
    jobs = [{"dataset": p.name, "output": f"{p.stem}.npz.stack.npz"} for p in paths]
    manifest = toml_manifest(data / "batch.toml", jobs, {**DEFAULTS, "z": z})
    proc = popen_cli("batch", str(manifest), "--dask", cluster.address, "--chunk-planes", "2",
                     "--retries", "0", "--json", log=tmp_path / "batch.log")
    try:
        # kill w1 while it holds chunk tasks (SIGKILL of its whole process group)
        held = wait_until(lambda: _chunk_keys(cluster.client, "w1"), 60, 0.01, "w1 to run a chunk")
        cluster.kill("w1")
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, (tmp_path / "batch.log").read_text()[-3000:]
    summary = summary_of(out.decode())
    assert [j["status"] for j in summary["jobs"]] == ["done"] * 4, summary
    assert held, "w1 held chunks when it was killed"
    survivors = {w for j in summary["jobs"] for w in j["workers"]}
    assert cluster.worker_address("w0") in survivors
    for p in paths:
        assert_same_stack(read_stack(data / f"{p.stem}.npz.stack.npz"),
                          _expected(p, z, "x.npz", tmp_path, runtime))


def test_cancel_stops_running_and_remaining_tasks(tmp_path, cluster) -> None:
    data = tmp_path / "data"
    data.mkdir()
    paths = write_datasets(data, [48, 48])
    jobs = [{"dataset": p.name, "output": f"{p.stem}.exr",
             "z_range": [189.0, 203.0, 14.0 / 599]} for p in paths]  # 600 planes each
    # no aperture cut: its correction is a second device pass that does not report planes
    manifest = toml_manifest(data / "batch.toml", jobs, {"optics": MODEL, "flip_b": "y"})
    proc = popen_cli("batch", str(manifest), "--dask", cluster.address, "--chunk-planes", "150",
                     "--json", log=tmp_path / "batch.log")
    scratch = data / ".cpi-cl-chunks"
    try:
        # once a first chunk is written the workers are refocusing their next ones
        wait_until(lambda: list(scratch.rglob("chunk-*.npz")), 90, 0.05, "a first chunk")
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        # no chunk keeps running: the running ones stop between planes, the rest never start
        wait_until(lambda: not _chunk_keys(cluster.client), 15, 0.01, "the cluster to be idle")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    log = (tmp_path / "batch.log").read_text()
    assert proc.returncode == 130, log[-3000:]
    summary = summary_of(out.decode())
    assert {j["status"] for j in summary["jobs"]} == {"cancelled"}, summary
    assert not any((data / f"{p.stem}.exr").exists() for p in paths)
    # the chunks that were running stop at their next plane and say where (the scheduler
    # forgets cancelled keys at once; the worker threads notice the Event within ~0.1 s)
    found = wait_until(lambda: list(scratch.rglob("*.cancelled.json")), 10, 0.05,
                       "a running chunk to stop between planes")
    markers = [json.loads(m.read_text()) for m in found]
    assert all(0 <= m["after_plane"] < m["of"] == 150 for m in markers), markers
    finished = list(scratch.rglob("chunk-*.npz"))
    assert len(finished) < 8, "cancel must stop the chunks that had not run"
    time.sleep(1.0)  # nothing starts later either
    assert not _chunk_keys(cluster.client)
    assert len(list(scratch.rglob("chunk-*.npz"))) == len(finished)


def test_local_cluster_by_default_with_a_yaml_manifest(tmp_path, runtime) -> None:
    """No --dask: the batch starts (and stops) its own LocalCluster; --dry-run starts none."""
    import yaml

    data = tmp_path / "data"
    data.mkdir()
    (path,) = write_datasets(data, [16])
    z = [190.0, 193.0, 196.0, 199.0, 202.0]
    (data / "batch.yaml").write_text(yaml.safe_dump({
        "defaults": DEFAULTS,
        "jobs": [{"dataset": "scan0.npz", "output": "out/scan0.ome.zarr", "z": z}],
    }))
    (data / "out").mkdir()
    dry = run_cli("batch", str(data / "batch.yaml"), "--dry-run", "--json", timeout=60)
    assert dry.returncode == 0, dry.stderr
    assert [j["status"] for j in summary_of(dry.stdout)["jobs"]] == ["would run"]
    assert not (data / "out" / "scan0.ome.zarr").exists()
    r = run_cli("batch", str(data / "batch.yaml"), "--workers", "1", "--json", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = summary_of(r.stdout)
    assert summary["cluster"].startswith("local cluster (1 worker)")
    assert [j["status"] for j in summary["jobs"]] == ["done"]
    out = data / "out" / "scan0.ome.zarr"
    assert_same_stack(read_stack(out), _expected(path, z, "scan0.ome.zarr", tmp_path, runtime),
                      rtol=1e-4)
    again = run_cli("batch", str(data / "batch.yaml"), "--json", timeout=60)
    assert [j["status"] for j in summary_of(again.stdout)["jobs"]] == ["skipped"]


def test_the_manifest_unit_and_batch_unit_reach_the_outputs(tmp_path, cluster) -> None:
    """A job's ``unit`` (and ``cpi-cl batch --unit`` for the jobs naming none) overrides the
    dataset's length unit in the output, as ``cpi-cl refocus --unit`` does; a job naming another
    unit than ``--unit`` is refused before anything runs."""
    data = tmp_path / "data"
    data.mkdir()
    write_datasets(data, [16])
    z = [191.0, 195.0]
    manifest = toml_manifest(data / "batch.toml", [
        {"dataset": "scan0.npz", "output": "own.npz", "unit": "nm"},
        {"dataset": "scan0.npz", "output": "flag.exr"},
    ], {**DEFAULTS, "z": z})
    r = run_cli("batch", str(manifest), "--dask", cluster.address, "--unit", "µm", "--json",
                timeout=120)
    assert r.returncode == 2 and "contradicts --unit um" in r.stderr, r.stderr[-3000:]
    assert not (data / "own.npz").exists()
    toml_manifest(data / "batch.toml", [
        {"dataset": "scan0.npz", "output": "own.npz", "unit": "nm"},
        {"dataset": "scan0.npz", "output": "flag.exr", "unit": "um"},
    ], {**DEFAULTS, "z": z})
    r = run_cli("batch", str(manifest), "--dask", cluster.address, "--json", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert read_stack(data / "own.npz").meta["unit"] == "nm"
    assert read_stack(data / "flag.exr").meta["unit"] == "um"
    side = json.loads(done_path(data / "own.npz").read_text())
    assert side["parameters"]["unit"] == "nm"
    # --unit for a job that names none; the same unit as the job's own is no contradiction
    manifest = toml_manifest(data / "flag.toml", [
        {"dataset": "scan0.npz", "output": "cli.exr"},
        {"dataset": "scan0.npz", "output": "same.npz", "unit": "um"},
    ], {**DEFAULTS, "z": z})
    r = run_cli("batch", str(manifest), "--dask", cluster.address, "--unit", "micron", "--json",
                timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert read_stack(data / "cli.exr").meta["unit"] == "um"
    assert read_stack(data / "same.npz").meta["unit"] == "um"
