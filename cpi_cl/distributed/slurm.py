"""``cpi-cl batch --slurm``: Dask workers as SLURM jobs through ``dask_jobqueue.SLURMCluster``.

One SLURM job = one Dask worker = one GPU: each job asks for ``--gres`` (default ``gpu:1``),
``cpus`` CPU cores for the host side (weights, hashing, file formats) and ``memory``; its worker
runs one task at a time (``--nthreads 1``) and advertises the resource ``GPU=1``. The OpenCL
device inside the job is ``device`` (exported as ``PYOPENCL_CTX``; default ``0:0``, the first
device of the first platform, which with ``--gres=gpu:1`` is the GPU SLURM gave the job on
NVIDIA's and ROCm's OpenCL platforms, which honour ``CUDA_VISIBLE_DEVICES`` /
``ROCR_VISIBLE_DEVICES``). The scheduler runs inside the ``cpi-cl batch`` process, so that
process must be reachable from the compute nodes (run it on a login node, or set ``interface``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, fields

from cpi_cl.errors import CPIError


@dataclass
class SlurmOptions:
    """The ``[slurm]`` table of a manifest (every key optional; ``cpi-cl batch --slurm-*``
    flags override it)."""

    queue: str | None = None  #: partition (``#SBATCH -p``)
    account: str | None = None  #: ``#SBATCH -A``
    gres: str = "gpu:1"  #: ``#SBATCH --gres``; one GPU per job and worker
    walltime: str = "01:00:00"  #: ``#SBATCH -t``
    memory: str = "16GB"  #: per job (``#SBATCH --mem``) and the worker's memory limit
    cpus: int = 4  #: ``#SBATCH --cpus-per-task``
    jobs: int = 1  #: SLURM jobs (= workers = GPUs) to start
    device: str = "0:0"  #: ``PYOPENCL_CTX`` inside each job ("" leaves it unset)
    job_name: str = "cpi-cl"
    python: str | None = None  #: interpreter on the nodes (default: this one)
    prologue: tuple[str, ...] = ()  #: shell lines before the worker starts (module load ...)
    extra_directives: tuple[str, ...] = ()  #: more ``#SBATCH`` options, e.g. "--constraint=a100"
    log_directory: str | None = None
    local_directory: str | None = None  #: worker scratch on the node (e.g. $TMPDIR)
    interface: str | None = None  #: network interface of scheduler and workers (e.g. ib0)

    @classmethod
    def from_dict(cls, d: dict) -> SlurmOptions:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise CPIError(f"[slurm]: unknown keys {unknown}; known: {sorted(names)}")
        kw = dict(d)
        for k in ("prologue", "extra_directives"):
            if k in kw:
                v = kw[k]
                kw[k] = (v,) if isinstance(v, str) else tuple(str(x) for x in v)
        opts = cls(**kw)
        if int(opts.jobs) < 1 or int(opts.cpus) < 1:
            raise CPIError("[slurm]: jobs and cpus must be >= 1")
        return opts

    def cluster_kwargs(self) -> dict:
        """Keyword arguments of ``dask_jobqueue.SLURMCluster``."""
        prologue = list(self.prologue)
        if self.device:
            prologue.append(f"export PYOPENCL_CTX={self.device}")
        kw = {
            "cores": 1,  # -> dask worker --nthreads 1: one task per GPU at a time
            "processes": 1,  # one worker per job
            "job_cpu": int(self.cpus),
            "memory": self.memory,
            "walltime": self.walltime,
            "job_name": self.job_name,
            "job_extra_directives": [f"--gres={self.gres}", *self.extra_directives]
            if self.gres else list(self.extra_directives),
            "worker_extra_args": ["--resources", "GPU=1"],
            "job_script_prologue": prologue,
            "python": self.python or sys.executable,
        }
        for k in ("queue", "account", "log_directory", "local_directory", "interface"):
            if getattr(self, k) is not None:
                kw[k] = getattr(self, k)
        return kw


def make_cluster(opts: SlurmOptions, *, scale: bool = True, **extra):
    """A ``SLURMCluster`` for ``opts`` (``scale``: submit ``opts.jobs`` jobs now); ``extra``
    keyword arguments go to ``SLURMCluster`` as they are (e.g. ``scheduler_options``)."""
    try:
        from dask_jobqueue import SLURMCluster
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise CPIError(f"--slurm needs dask-jobqueue: {exc}") from exc
    cluster = SLURMCluster(**{**opts.cluster_kwargs(), **extra})
    if scale:
        cluster.scale(jobs=int(opts.jobs))
    return cluster
