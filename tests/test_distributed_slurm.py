"""``cpi-cl batch --slurm``: the job script dask-jobqueue generates from a manifest's ``[slurm]``
table and the ``--slurm-*`` flags, the failure without SLURM, and then a real one-node SLURM
(``tests/slurm_fixtures.py``: munged, slurmctld and slurmd in a loopback-only network namespace)
running batches, losing a worker job to ``scancel``, and refusing three impossible requests."""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import dask
import numpy as np
import pytest

from cpi_cl.cli.batch_cmd import _slurm_options
from cpi_cl.cli.main import build_parser
from cpi_cl.distributed.manifest import read_manifest
from cpi_cl.distributed.slurm import SlurmOptions, job_script, make_cluster
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import load_dataset
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.read import read_stack
from tests.distributed_fixtures import (
    MODEL,
    ROOT,
    assert_same_stack,
    expected_plan,
    opencl_spec,
    summary_of,
    toml_manifest,
    write_datasets,
)
from tests.helpers import wait_until
from tests.slurm_fixtures import SlurmCluster, unavailable

DEFAULTS = {"optics": MODEL, "aperture": 50.0, "flip_b": "y"}


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["batch", "m.toml", "--slurm", *argv])


def _worker_line(script: str) -> str:
    lines = [ln for ln in script.splitlines() if "distributed.cli.dask_worker" in ln]
    assert len(lines) == 1, script
    return lines[0]


def test_slurm_job_script_asks_for_one_gpu_per_single_thread_worker(tmp_path) -> None:
    (tmp_path / "m.toml").write_text("""
[slurm]
queue = "gpu"
account = "cpi-lab"
gres = "gpu:1"
walltime = "02:30:00"
memory = "32GB"
cpus = 8
jobs = 4
prologue = ["module load cuda/12.4", "source /opt/venvs/cpi/bin/activate"]
extra_directives = ["--constraint=a100"]

[[job]]
dataset = "a.npz"
output = "a.exr"
optics = { model = "arbitrary-planes", f = 100.0, za = 210.0, zb = 190.0 }
z = [190.0]
""")
    manifest = read_manifest(tmp_path / "m.toml")
    opts = _slurm_options(_args("--slurm-walltime", "04:00:00", "--slurm-device", "0:1"),
                          manifest.slurm)
    assert opts.jobs == 4 and opts.walltime == "04:00:00"
    cluster = make_cluster(opts)
    try:
        script = cluster.job_script()
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    finally:
        cluster.close()
    print(script)
    lines = script.splitlines()
    for directive in ("#SBATCH -p gpu", "#SBATCH -A cpi-lab", "#SBATCH -t 04:00:00",
                      "#SBATCH --cpus-per-task=8", "#SBATCH --gres=gpu:1",
                      "#SBATCH --constraint=a100", "#SBATCH -J cpi-cl"):
        assert directive in lines, directive
    # 32GB = 32e9 bytes, rounded down to whole MiB (dask-jobqueue would round up to 30G)
    assert "#SBATCH --mem=30517M" in lines
    # the environment comes before the worker, in order
    k_module = lines.index("module load cuda/12.4")
    k_ctx = lines.index("export PYOPENCL_CTX=0:1")
    cmd = _worker_line(script)
    assert k_module < k_ctx < lines.index(cmd)
    assert cmd.startswith(sys.executable)
    assert "tcp://127.0.0.1:" in cmd
    assert "--nthreads 1" in cmd and "--resources GPU=1" in cmd
    assert "--memory-limit" in cmd
    assert "--host 127.0.0.1" in cmd and "--dashboard-address 127.0.0.1:0" in cmd


def test_slurm_defaults_fit_a_cpu_node_and_come_from_the_partition() -> None:
    opts = SlurmOptions.from_dict({})
    assert opts.gres == "" and not opts.wants_gpu and opts.worker_resources == {}
    small = opts.resolved([(2, 3000)])  # sinfo: 2 CPUs, 3000 MiB per node
    assert small.cpus == 2 and small.memory == "3000MiB"
    script = job_script(small)
    assert "#SBATCH --cpus-per-task=2" in script.splitlines()
    assert "#SBATCH --mem=3000M" in script.splitlines()
    assert "--gres" not in script and "--resources" not in script
    big = opts.resolved([(64, 512000), (32, 256000)])  # the smallest node counts
    assert big.cpus == 4 and big.memory == "16384MiB"
    assert opts.resolved([(2, 3000)]).describe() == "1 job(s) of 2 CPU(s), 3000MiB"
    # the manifest's values win over the partition's
    mine = SlurmOptions.from_dict({"cpus": 1, "memory": "1GB"}).resolved([(64, 512000)])
    assert (mine.cpus, mine.memory) == (1, "1GB")
    assert SlurmOptions.from_dict({"gres": "gpu:a100:1"}).worker_resources == {"GPU": 1}


def test_slurm_network_defaults_are_loopback_and_user_dask_config_wins() -> None:
    so = SlurmOptions.from_dict({}).scheduler_options()
    assert so == {"host": "127.0.0.1", "dashboard": False, "dashboard_address": None}
    so = SlurmOptions.from_dict({"interface": "ib0", "dashboard": "127.0.0.1:8787"}) \
        .scheduler_options()
    assert "host" not in so and so["dashboard"] and so["dashboard_address"] == "127.0.0.1:8787"
    assert SlurmOptions.from_dict({"scheduler_host": "10.0.0.5"}).scheduler_options()["host"] \
        == "10.0.0.5"
    # interface for the workers: their dashboard address is the interface's, found on the node
    script = job_script(SlurmOptions.from_dict(
        {"interface": "ib0", "prologue": "source /venv/bin/activate"}).resolved(None))
    cmd = _worker_line(script)
    lines = script.splitlines()
    k_ip = [k for k, ln in enumerate(lines) if "get_ip_interface" in ln]
    assert len(k_ip) == 1 and lines.index("source /venv/bin/activate") < k_ip[0]
    assert "--interface ib0" in cmd and "--host" not in cmd
    assert "--dashboard-address ${CPI_CL_WORKER_IP}:0" in cmd
    assert "get_ip_interface('ib0')" in script
    cmd = _worker_line(job_script(SlurmOptions.from_dict(
        {"worker_host": "10.0.0.7", "worker_dashboard": "10.0.0.7:8790"}).resolved(None)))
    assert "--host 10.0.0.7" in cmd and "--dashboard --dashboard-address 10.0.0.7:8790" in cmd
    with dask.config.set({"jobqueue.slurm.worker-extra-args": ["--lifetime", "50m"],
                          "jobqueue.slurm.job-extra-directives": ["--qos=short"]}):
        script = job_script(SlurmOptions.from_dict({}).resolved(None))
    assert _worker_line(script).endswith("--lifetime 50m")
    assert "#SBATCH --qos=short" in script.splitlines()


def test_slurm_options_are_checked() -> None:
    with pytest.raises(CPIError, match="unknown keys"):
        SlurmOptions.from_dict({"partition": "gpu"})
    with pytest.raises(CPIError, match=">= 1"):
        SlurmOptions.from_dict({"jobs": 0})
    with pytest.raises(CPIError, match="not both"):
        SlurmOptions.from_dict({"interface": "ib0", "worker_host": "10.0.0.7"})
    with pytest.raises(CPIError, match="not a size"):
        SlurmOptions.from_dict({"memory": "lots"})
    with pytest.raises(CPIError, match="start_timeout"):
        SlurmOptions.from_dict({"start_timeout": 0})
    kw = SlurmOptions.from_dict({"gres": "", "device": ""}).cluster_kwargs()
    assert kw["job_extra_directives"] == [] and kw["job_script_prologue"] == []
    assert kw["cores"] == 1 and kw["processes"] == 1


def _no_slurm_env() -> dict:
    """This interpreter's environment with a PATH on which no SLURM command is found."""
    return {**os.environ, "PATH": str(Path(sys.executable).parent)}


def test_slurm_without_slurm_installed_exits_2_at_once(tmp_path) -> None:
    paths = write_datasets(tmp_path, [8])
    manifest = toml_manifest(tmp_path / "m.toml", [{"dataset": paths[0].name,
                                                    "output": "a.exr"}], {**DEFAULTS, "z": [190.0]})
    # before: tornado tracebacks about sbatch, then a hang (the timeout would raise here)
    r = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "batch", str(manifest),
                        "--slurm"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env=_no_slurm_env())
    assert r.returncode == 2, r.stderr
    assert "--slurm needs SLURM's commands on PATH" in r.stderr and "sbatch" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "a.exr").exists()
    r = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "batch", str(manifest),
                        "--slurm-dry-run", "--slurm-cpus", "2", "--slurm-memory", "1GiB"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60, env=_no_slurm_env())
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("#!/usr/bin/env bash")
    assert "#SBATCH --cpus-per-task=2" in r.stdout and "#SBATCH --mem=1024M" in r.stdout
    assert "nothing submitted" in r.stderr


def test_slurm_resource_that_no_worker_advertises_is_refused(tmp_path) -> None:
    paths = write_datasets(tmp_path, [8])
    manifest = toml_manifest(tmp_path / "m.toml", [{"dataset": paths[0].name,
                                                    "output": "a.exr"}], {**DEFAULTS, "z": [190.0]})
    r = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "batch", str(manifest),
                        "--slurm-dry-run", "--resource", "GPU", "--slurm-cpus", "1",
                        "--slurm-memory", "1GB"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60, env=_no_slurm_env())
    assert r.returncode == 2 and "advertise none" in r.stderr, r.stderr


# -- a real SLURM ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    """A one-node SLURM in a loopback-only network namespace; every daemon stopped by PID."""
    why = unavailable()
    if why:
        print(f"SKIP real-SLURM tests: {why}")
        pytest.skip(f"real SLURM: {why}")
    cluster = SlurmCluster(tmp_path_factory.mktemp("slurm"))
    cluster.start()
    try:
        yield cluster
    finally:
        cluster.stop()


def _slurm_manifest(folder: Path, entries: list[dict], z: list[float], **slurm) -> Path:
    """A manifest of ``entries`` whose ``[slurm]`` table (``slurm``) sends the job logs to
    ``folder/logs`` and the workers' scratch to ``folder/scratch``."""
    path = toml_manifest(folder / "batch.toml", entries, {**DEFAULTS, "z": z})
    (folder / "logs").mkdir(exist_ok=True)
    table = {"log_directory": str(folder / "logs"), "local_directory": str(folder / "scratch"),
             "device": opencl_spec(), **slurm}
    lines = ["[slurm]"] + [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    path.write_text("\n".join(lines) + "\n\n" + path.read_text())
    return path


def _expected(path, z, out_name, folder, runtime):
    """What ``cpi-cl refocus`` writes: refocus_stack in this process, the same writer."""
    from cpi_cl.engines.opencl import OpenCLEngine

    want = refocus_stack(load_dataset(path), expected_plan(z), OpenCLEngine(runtime))
    ref = folder / "expected"
    ref.mkdir(exist_ok=True)
    return read_stack(write_stack(ref / out_name, want, overwrite=True))


def _chunk_files(folder: Path) -> list[Path]:
    return list((folder / ".cpi-cl-chunks").glob("*/chunk-*.npz"))


def _batch_sockets(cluster: SlurmCluster) -> list[str]:
    """Listening addresses in the namespace, less those of the SLURM daemons themselves."""
    daemons = {p.pid for p in cluster.daemons.values()}
    r = cluster.run("ss", "-ltnpH", timeout=30, check=True)
    out = []
    for line in r.stdout.splitlines():
        pids = {int(x) for x in re.findall(r"pid=(\d+)", line)}
        if line.strip() and not pids & daemons:
            out.append(line.split()[3])
    return out


#: planes of the scancel tests, one chunk each: enough chunks (tens of ms each, mostly Dask
#: round trips) that the batch is still running seconds after its first chunk, whatever the
#: load, when the test cancels a worker job (16 planes could all finish on a quiet machine).
SCANCEL_PLANES = [189.0 + 0.2 * k for k in range(64)]


def test_real_slurm_batch_equals_refocus_on_loopback_and_survives_scancel(
        slurm, tmp_path, runtime) -> None:
    paths = write_datasets(tmp_path, [20, 20])
    z = SCANCEL_PLANES
    jobs = [{"dataset": "scan0.npz", "output": "scan0.exr"},
            {"dataset": "scan1.npz", "output": "scan1.h5"}]
    manifest = _slurm_manifest(tmp_path, jobs, z, jobs=2, cpus=1, memory="2GB",
                               start_timeout=120.0)
    proc = slurm.popen(sys.executable, "-m", "cpi_cl.cli.main", "batch", str(manifest),
                       "--slurm", "--chunk-planes", "1", "--json", "--quiet",
                       log=tmp_path / "batch.log")
    try:
        def both_running():
            assert proc.poll() is None, (tmp_path / "batch.log").read_text()[-3000:]
            q = [j for j in slurm.squeue() if j["name"] == "cpi-cl"]
            return q if len(q) == 2 and all(j["state"] == "RUNNING" for j in q) and \
                _chunk_files(tmp_path) else None

        queue = wait_until(both_running, timeout=120, interval=0.05,
                           what="two running worker jobs and a first chunk")
        sockets = _batch_sockets(slurm)
        victim = queue[1]["id"]
        slurm.run("scancel", victim, timeout=30, check=True)
        mid_batch = proc.poll() is None
        out, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    log = (tmp_path / "batch.log").read_text()
    assert proc.returncode == 0, log[-3000:]
    assert mid_batch, "the batch had already finished when its worker job was cancelled"
    # scheduler, its HTTP endpoint, and per worker a nanny, the worker and its HTTP endpoint
    print("batch sockets:", sockets)
    assert len(sockets) >= 5, sockets
    assert all(s.startswith("127.0.0.1:") for s in sockets), sockets
    summary = summary_of(out.decode())
    assert [j["status"] for j in summary["jobs"]] == ["done", "done"]
    assert "SLURM (2 job(s) of 1 CPU(s), 2GB" in summary["cluster"]
    for path, name in ((paths[0], "scan0.exr"), (paths[1], "scan1.h5")):
        got, want = read_stack(tmp_path / name), _expected(path, z, name, tmp_path, runtime)
        assert_same_stack(got, want)
        worst = max(float(np.abs(g.image - w.image).max()) / float(np.abs(w.image).max())
                    for g, w in zip(got.planes, want.planes, strict=True))
        print(f"{name}: max |SLURM - refocus| / max |refocus| = {worst:.3g}")
    assert wait_until(lambda: not slurm.squeue(), timeout=60, interval=0.2,
                      what="the batch's jobs to leave the queue")
    # a rerun finds everything complete and starts no job
    r = slurm.cli("batch", str(manifest), "--slurm", "--json", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert [j["status"] for j in summary_of(r.stdout)["jobs"]] == ["skipped", "skipped"]
    assert not slurm.squeue()


def test_real_slurm_batch_stops_when_every_worker_job_is_gone(slurm, tmp_path) -> None:
    write_datasets(tmp_path, [20, 20])
    z = SCANCEL_PLANES
    manifest = _slurm_manifest(tmp_path, [{"dataset": "scan0.npz", "output": "scan0.exr"},
                                          {"dataset": "scan1.npz", "output": "scan1.h5"}],
                               z, jobs=1, cpus=1, memory="2GB", start_timeout=120.0)
    proc = slurm.popen(sys.executable, "-m", "cpi_cl.cli.main", "batch", str(manifest),
                       "--slurm", "--chunk-planes", "1", "--json", "--quiet",
                       log=tmp_path / "batch.log")
    try:
        def running():
            assert proc.poll() is None, (tmp_path / "batch.log").read_text()[-3000:]
            q = [j for j in slurm.squeue() if j["name"] == "cpi-cl"]
            return q if q and q[0]["state"] == "RUNNING" and _chunk_files(tmp_path) else None

        queue = wait_until(running, timeout=120, interval=0.05,
                           what="a running worker job and a first chunk")
        slurm.run("scancel", queue[0]["id"], timeout=30, check=True)
        mid_batch = proc.poll() is None
        # before: the batch waited for workers forever (the timeout would raise here)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    log = (tmp_path / "batch.log").read_text()
    assert mid_batch, "the batch had already finished when its worker job was cancelled"
    assert proc.returncode == 1, log[-3000:]
    assert "every worker job" in log and "has left the SLURM queue" in log, log[-3000:]
    statuses = [j["status"] for j in summary_of(out.decode())["jobs"]]
    assert "cancelled" in statuses and set(statuses) <= {"done", "cancelled"}, statuses


@pytest.mark.parametrize("case", ["gres", "memory", "cpus"])
def test_real_slurm_impossible_requests_fail_fast_and_leave_no_job(slurm, tmp_path,
                                                                    case) -> None:
    write_datasets(tmp_path, [8])
    slurm_table = {"gres": {"gres": "gpu:1", "cpus": 1, "memory": "1GB"},
                   "memory": {"cpus": 1, "memory": f"{10 * slurm.real_memory_mib}MiB"},
                   "cpus": {"cpus": 4, "memory": "1GB", "start_timeout": 5.0}}[case]
    manifest = _slurm_manifest(tmp_path, [{"dataset": "scan0.npz", "output": "a.exr"}],
                               [190.0], **slurm_table)
    t0 = time.monotonic()
    # before: each of these hung until SIGTERM (the timeout would raise here)
    r = slurm.cli("batch", str(manifest), "--slurm", timeout=120)
    print(f"{case}: exit {r.returncode} after {time.monotonic() - t0:.1f} s: {r.stderr.strip()}")
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    want = {"gres": "sbatch: error: Invalid generic resource (gres) specification",
            "memory": "Requested node configuration is not available",
            "cpus": "no worker connected within 5 s: job "}[case]
    assert want in r.stderr, r.stderr
    if case == "cpus":
        assert "PENDING (PartitionConfig" in r.stderr, r.stderr
    assert not (tmp_path / "a.exr").exists()
    assert wait_until(lambda: not slurm.squeue(), timeout=60, interval=0.2,
                      what="the cancelled jobs to leave the queue")


def test_real_slurm_daemons_stop_by_pid(slurm) -> None:
    pids = {name: p.pid for name, p in slurm.daemons.items()}
    assert set(pids) == {"munged", "slurmctld", "slurmd"}
    slurm.stop()
    assert all(p.returncode is not None for p in slurm.daemons.values()), pids
    assert slurm.stopped()
    for pid in pids.values():
        assert not Path(f"/proc/{pid}").exists() or \
            "zombie" in Path(f"/proc/{pid}/status").read_text().lower(), pid
