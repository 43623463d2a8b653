"""The SLURM path as far as a machine without SLURM allows: the job script that dask-jobqueue
generates from a manifest's ``[slurm]`` table and the ``--slurm-*`` flags (no job is submitted)."""

from __future__ import annotations

import argparse
import sys

import pytest

from cpi_cl.cli.batch_cmd import _slurm_options
from cpi_cl.cli.main import build_parser
from cpi_cl.distributed.manifest import read_manifest
from cpi_cl.distributed.slurm import SlurmOptions, make_cluster
from cpi_cl.errors import CPIError


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["batch", "m.toml", "--slurm", *argv])


def test_slurm_job_script_asks_for_one_gpu_per_single_thread_worker(tmp_path) -> None:
    (tmp_path / "m.toml").write_text("""
[slurm]
queue = "gpu"
account = "cpi-lab"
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
    cluster = make_cluster(opts, scale=False, scheduler_options={"host": "127.0.0.1"})
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    print(script)
    lines = script.splitlines()
    for directive in ("#SBATCH -p gpu", "#SBATCH -A cpi-lab", "#SBATCH -t 04:00:00",
                      "#SBATCH --cpus-per-task=8", "#SBATCH --gres=gpu:1",
                      "#SBATCH --constraint=a100", "#SBATCH -J cpi-cl"):
        assert directive in lines, directive
    mem = [ln for ln in lines if ln.startswith("#SBATCH --mem=")]
    assert len(mem) == 1 and mem[0].endswith("G")
    # the environment comes before the worker, in order
    k_module = lines.index("module load cuda/12.4")
    k_ctx = lines.index("export PYOPENCL_CTX=0:1")
    worker = [k for k, ln in enumerate(lines) if "distributed.cli.dask_worker" in ln]
    assert len(worker) == 1 and k_module < k_ctx < worker[0]
    cmd = lines[worker[0]]
    assert cmd.startswith(sys.executable)
    assert "tcp://127.0.0.1:" in cmd
    assert "--nthreads 1" in cmd and "--resources GPU=1" in cmd
    assert "--memory-limit" in cmd


def test_slurm_options_are_checked() -> None:
    with pytest.raises(CPIError, match="unknown keys"):
        SlurmOptions.from_dict({"partition": "gpu"})
    with pytest.raises(CPIError, match=">= 1"):
        SlurmOptions.from_dict({"jobs": 0})
    kw = SlurmOptions.from_dict({"gres": "", "device": ""}).cluster_kwargs()
    assert kw["job_extra_directives"] == [] and kw["job_script_prologue"] == []
    assert kw["cores"] == 1 and kw["processes"] == 1
