"""``cpi-cl batch --slurm``: Dask workers as SLURM jobs through ``dask_jobqueue.SLURMCluster``.

One SLURM job = one Dask worker: each job asks for ``cpus`` CPU cores for the host side
(weights, hashing, file formats) and ``memory`` (also the worker's memory limit), and only
with ``gres`` (e.g. ``gpu:1``) for generic resources; its worker runs one task at a time
(``--nthreads 1``) and advertises the resource ``GPU=1`` only when ``gres`` asks for a GPU.
Unset ``cpus`` and ``memory`` come from the partition (at most :data:`DEFAULT_CPUS` cores and
:data:`DEFAULT_MEMORY`, no more than its smallest node has). The OpenCL device inside the job is
``device`` when given (exported as ``PYOPENCL_CTX``); by default none is exported and the worker
plugin follows the job's allocation (:func:`cpi_cl.distributed.plugin.allocated_gpu`): the GPU
that ``CUDA_VISIBLE_DEVICES`` / ``ROCR_VISIBLE_DEVICES`` / ``SLURM_STEP_GPUS`` /
``SLURM_JOB_GPUS`` names (entry ``SLURM_LOCALID`` of the list), and without a GPU list the
ranking's first usable device, as in one process.

Network: the scheduler runs inside the ``cpi-cl batch`` process and, like the workers, listens on
127.0.0.1 unless told otherwise (``interface`` for both, or ``scheduler_host`` /
``scheduler_interface`` and ``worker_host``): on a real cluster set one so that the compute nodes
reach it. Dashboards are off unless ``dashboard`` / ``worker_dashboard`` give an address; the
HTTP endpoints Dask always opens (health, metrics) then listen on the node's own address.

Failing fast: :func:`preflight` checks ``sbatch``, ``squeue`` and the partition before anything
starts; :func:`submit_jobs` turns an ``sbatch`` refusal into a :class:`CPIError` with its text;
:func:`wait_for_workers` gives up after ``start_timeout`` seconds naming the jobs still queued
and why (``squeue``'s reason), and the caller cancels them (:func:`cancel_jobs`).
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, fields, replace

from cpi_cl.errors import CPIError
from cpi_cl.extras import require

DEFAULT_CPUS = 4  #: cores per job when neither the manifest nor a flag sets them
DEFAULT_MEMORY = "16GiB"  #: memory per job when unset (less when the partition's nodes have less)
#: defaults of a dry run without SLURM at hand (no partition to ask)
FALLBACK_CPUS, FALLBACK_MEMORY = 1, "4GiB"
SLURM_TIMEOUT = 60.0  #: seconds for one sinfo / squeue / scancel call
#: squeue reasons of a job that will not start as the cluster is configured
NEVER_REASONS = {
    "PartitionConfig": "asks for more than the partition's nodes have (cpus, memory, gres)",
    "BadConstraints": "its constraints match no node",
    "ReqNodeNotAvail": "the nodes it needs are down or drained",
    "PartitionNodeLimit": "asks for more nodes than the partition allows",
    "PartitionTimeLimit": "its walltime exceeds the partition's limit",
    "PartitionDown": "the partition is down",
    "InvalidAccount": "the account is not valid",
    "InvalidQOS": "the QOS is not valid",
}
WORKER_IP_VAR = "CPI_CL_WORKER_IP"


@dataclass
class SlurmOptions:
    """The ``[slurm]`` table of a manifest (every key optional; ``cpi-cl batch --slurm-*``
    flags override it). Memory sizes are Dask strings (``"16GB"`` = 16e9 bytes, ``"16GiB"``)."""

    queue: str | None = None  #: partition (``#SBATCH -p``; default: SLURM's default partition)
    account: str | None = None  #: ``#SBATCH -A``
    gres: str = ""  #: ``#SBATCH --gres`` per job, e.g. ``gpu:1`` ("" asks for none)
    walltime: str = "01:00:00"  #: ``#SBATCH -t``
    memory: str | None = None  #: per job (``--mem``) and the worker's limit (None: partition)
    cpus: int | None = None  #: ``#SBATCH --cpus-per-task`` (None: from the partition)
    jobs: int = 1  #: SLURM jobs (= workers) to start
    #: ``PYOPENCL_CTX`` inside each job; "" (default) exports none: the worker takes the GPU
    #: of its allocation, else the ranked best device (:mod:`cpi_cl.distributed.plugin`)
    device: str = ""
    job_name: str = "cpi-cl"
    python: str | None = None  #: interpreter on the nodes (default: dask config, else this one)
    prologue: tuple[str, ...] = ()  #: shell lines before the worker starts (module load ...)
    extra_directives: tuple[str, ...] = ()  #: more ``#SBATCH`` options, e.g. "--constraint=a100"
    log_directory: str | None = None
    local_directory: str | None = None  #: worker scratch on the node (e.g. $TMPDIR)
    interface: str | None = None  #: network interface of scheduler and workers (e.g. ib0)
    scheduler_interface: str | None = None  #: the scheduler's interface (overrides interface)
    scheduler_host: str | None = None  #: address the scheduler listens on (default 127.0.0.1)
    worker_host: str | None = None  #: address workers listen on (default 127.0.0.1)
    dashboard: str = ""  #: scheduler dashboard ``HOST:PORT`` ("" = none)
    worker_dashboard: str = ""  #: each worker's dashboard ``HOST:PORT`` ("" = none)
    start_timeout: float = 600.0  #: seconds to wait for the first worker to connect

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
        if int(opts.jobs) < 1 or (opts.cpus is not None and int(opts.cpus) < 1):
            raise CPIError("[slurm]: jobs and cpus must be >= 1")
        if not float(opts.start_timeout) > 0:
            raise CPIError("[slurm]: start_timeout must be > 0 seconds")
        if opts.memory is not None:
            _memory_bytes(opts.memory)
        if opts.scheduler_host and opts.scheduler_interface:
            raise CPIError("[slurm]: give scheduler_host or scheduler_interface, not both")
        if opts.worker_host and opts.interface:
            raise CPIError("[slurm]: give worker_host or interface, not both (interface sets "
                           "the workers' too; scheduler_host / scheduler_interface set the "
                           "scheduler's alone)")
        return opts

    @property
    def wants_gpu(self) -> bool:
        """Whether ``gres`` asks for a GPU (then each worker advertises ``GPU=1``)."""
        return any(part.strip().split(":")[0] == "gpu" for part in self.gres.split(",")
                   if part.strip())

    @property
    def worker_resources(self) -> dict[str, int]:
        """The Dask resources every worker advertises."""
        return {"GPU": 1} if self.wants_gpu else {}

    def resolved(self, nodes: list[tuple[int, int]] | None) -> SlurmOptions:
        """``cpus`` and ``memory`` filled in: from ``nodes`` (``(cpus, memory MiB)`` of the
        partition's nodes, :func:`partition_nodes`), else the dry-run fallbacks."""
        cpus, memory = self.cpus, self.memory
        if nodes:
            min_cpus = min(c for c, _ in nodes)
            min_mib = min(m for _, m in nodes)
            if cpus is None:
                cpus = max(1, min(DEFAULT_CPUS, min_cpus))
            if memory is None:
                default_mib = _memory_bytes(DEFAULT_MEMORY) // 2**20
                memory = f"{max(1, min(default_mib, min_mib))}MiB"
        return replace(self, cpus=FALLBACK_CPUS if cpus is None else int(cpus),
                       memory=memory or FALLBACK_MEMORY)

    def scheduler_options(self) -> dict:
        """``scheduler_options`` of ``SLURMCluster``: where the scheduler and its dashboard
        listen."""
        so: dict = {}
        if self.scheduler_host:
            so["host"] = self.scheduler_host
        elif self.scheduler_interface:
            so["interface"] = self.scheduler_interface
        elif not self.interface:
            so["host"] = "127.0.0.1"
        if self.dashboard:
            so.update(dashboard=True, dashboard_address=self.dashboard)
        else:
            # None: Dask's HTTP endpoints (health, metrics) on the scheduler's own address;
            # dask-jobqueue's default ":8787" would listen on every interface
            so.update(dashboard=False, dashboard_address=None)
        return so

    def worker_args(self) -> tuple[list[str], list[str]]:
        """``(dask worker arguments, prologue lines)`` for the network and the resources."""
        import dask

        args: list[str] = []
        prologue: list[str] = []
        host = self.worker_host or (None if self.interface else "127.0.0.1")
        if host:
            args += ["--host", host]
        if self.worker_dashboard:
            args += ["--dashboard", "--dashboard-address", self.worker_dashboard]
        else:
            # the worker's HTTP server always starts; dask worker's default ":0" means every
            # interface, so name the worker's own address (the interface's, found on the node)
            if host:
                at = host
            else:
                at = f"${{{WORKER_IP_VAR}}}"
                prologue.append(
                    f"export {WORKER_IP_VAR}=$({shlex.quote(self.python_on_nodes())} -c "
                    f"\"from distributed.utils import get_ip_interface; "
                    f"print(get_ip_interface('{self.interface}'))\")")
            args += ["--no-dashboard", "--dashboard-address", f"{at}:0"]
        if self.wants_gpu:
            args += ["--resources", "GPU=1"]
        # the user's dask config comes last, so that its options win
        args += [str(a) for a in dask.config.get("jobqueue.slurm.worker-extra-args", []) or []]
        return args, prologue

    def python_on_nodes(self) -> str:
        import dask

        return self.python or dask.config.get("jobqueue.slurm.python", None) or sys.executable

    def cluster_kwargs(self) -> dict:
        """Keyword arguments of ``dask_jobqueue.SLURMCluster`` (and of ``SLURMJob``, less
        ``scheduler_options``); ``cpus`` and ``memory`` must be resolved (:meth:`resolved`)."""
        import dask

        opts = self if self.cpus is not None and self.memory else self.resolved(None)
        worker_args, net_prologue = opts.worker_args()
        # the network lines run python: after the user's lines, which may activate it
        prologue = [*(dask.config.get("jobqueue.slurm.job-script-prologue", []) or []),
                    *opts.prologue, *net_prologue]
        if opts.device:
            prologue.append(f"export PYOPENCL_CTX={opts.device}")
        directives = [*(dask.config.get("jobqueue.slurm.job-extra-directives", []) or []),
                      *([f"--gres={opts.gres}"] if opts.gres else []), *opts.extra_directives]
        mem = _memory_bytes(opts.memory)
        kw = {
            "cores": 1,  # -> dask worker --nthreads 1: one task per device at a time
            "processes": 1,  # one worker per job
            "job_cpu": int(opts.cpus),
            "memory": f"{mem}B",
            # --mem in whole MiB, rounded down: dask-jobqueue's own rounds up to whole GiB,
            # which can ask for more than a node has
            "job_mem": f"{max(1, mem // 2**20)}M",
            "walltime": opts.walltime,
            "job_name": opts.job_name,
            "job_extra_directives": directives,
            "worker_extra_args": worker_args,
            "job_script_prologue": prologue,
            "python": opts.python_on_nodes(),
        }
        for k in ("queue", "account", "log_directory", "local_directory", "interface"):
            if getattr(opts, k) is not None:
                kw[k] = getattr(opts, k)
        return kw

    def describe(self) -> str:
        """One line for the batch summary: jobs and what each asks for."""
        ask = f"{self.cpus} CPU(s), {self.memory}" + (f", gres {self.gres}" if self.gres else "")
        return f"{self.jobs} job(s) of {ask}"


def _memory_bytes(text: str) -> int:
    from dask.utils import parse_bytes

    try:
        n = int(parse_bytes(str(text)))
    except (ValueError, TypeError) as exc:
        raise CPIError(f"[slurm]: memory {text!r} is not a size like 16GB: {exc}") from None
    if n < 2**20:
        raise CPIError(f"[slurm]: memory {text!r} is less than 1 MiB")
    return n


def _slurm_call(cmd: list[str], timeout: float = SLURM_TIMEOUT) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise CPIError(f"{cmd[0]} did not answer within {timeout:g} s (is slurmctld "
                       "reachable?)") from None
    except OSError as exc:
        raise CPIError(f"cannot run {cmd[0]}: {exc}") from None


def preflight(queue: str | None) -> list[tuple[int, int]]:
    """Check that SLURM's commands are here and the controller answers; return the
    ``(cpus, memory MiB)`` of the partition's nodes (``queue``, else the default partition)."""
    missing = [t for t in ("sbatch", "squeue", "scancel", "sinfo") if shutil.which(t) is None]
    if missing:
        raise CPIError(f"--slurm needs SLURM's commands on PATH; not found: {', '.join(missing)} "
                       "(run cpi-cl batch on a login node of the cluster, or use --dask / "
                       "the local cluster)")
    return partition_nodes(queue)


def partition_nodes(queue: str | None) -> list[tuple[int, int]]:
    """``(cpus, memory MiB)`` per node group of a partition, from ``sinfo``."""
    cmd = ["sinfo", "-h", "-o", "%c|%m|%P"] + (["-p", queue] if queue else [])
    r = _slurm_call(cmd)
    if r.returncode != 0:
        raise CPIError(f"sinfo failed: {(r.stderr or r.stdout).strip()}")
    nodes = []
    for line in r.stdout.splitlines():
        parts = line.strip().split("|")
        if len(parts) != 3:
            continue
        if not queue and not parts[2].endswith("*"):
            continue  # sinfo marks the default partition with '*'
        try:
            nodes.append((int(parts[0].rstrip("+")), int(parts[1].rstrip("+"))))
        except ValueError:
            continue
    if not nodes:
        raise CPIError(f"SLURM partition {queue!r} has no nodes (or does not exist)" if queue
                       else "SLURM has no default partition; set queue / --slurm-queue")
    return nodes


def make_cluster(opts: SlurmOptions, **extra):
    """A ``SLURMCluster`` for ``opts`` with no job submitted yet (:func:`submit_jobs`);
    ``extra`` keyword arguments go to ``SLURMCluster`` as they are."""
    require("cluster", ("dask_jobqueue",))
    from dask_jobqueue import SLURMCluster

    return SLURMCluster(**{**opts.cluster_kwargs(),
                           "scheduler_options": opts.scheduler_options(), **extra})


def job_script(opts: SlurmOptions, scheduler: str = "tcp://127.0.0.1:<port>") -> str:
    """The job script of one worker, without starting a scheduler (``--slurm-dry-run``)."""
    require("cluster", ("dask_jobqueue",))
    from dask_jobqueue.slurm import SLURMJob

    if opts.scheduler_host:
        scheduler = f"tcp://{opts.scheduler_host}:<port>"
    elif opts.scheduler_interface or opts.interface:
        scheduler = f"tcp://<address of {opts.scheduler_interface or opts.interface}>:<port>"
    return SLURMJob(scheduler, name="dummy-name", **opts.cluster_kwargs()).job_script()


def _sbatch_error(exc: BaseException) -> str:
    text = str(exc)
    if "stderr:" in text:
        text = text.split("stderr:", 1)[1]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return "\n  ".join(lines) or repr(exc)


def submit_jobs(cluster, n: int) -> list[str]:
    """Submit ``n`` worker jobs now and return their SLURM job ids; an ``sbatch`` refusal
    raises :class:`CPIError` with sbatch's own words (``cluster.scale`` would only log it
    from a callback and wait forever)."""
    for _ in range(int(n)):
        cluster.worker_spec.update(cluster.new_worker_spec())
    try:
        cluster.sync(cluster._correct_state)
    except RuntimeError as exc:
        from distributed.core import Status

        # mark the jobs sbatch refused as failed and forget them (closing the cluster asserts
        # that every job it made is closed or failed); those submitted before are cancelled by
        # the cluster's close
        for name, job in list(cluster.workers.items()):
            if not getattr(job, "job_id", None):
                job.status = Status.failed
                cluster.workers.pop(name, None)
                cluster.worker_spec.pop(name, None)
        raise CPIError(f"sbatch refused the worker job:\n  {_sbatch_error(exc)}") from None
    return job_ids(cluster)


def job_ids(cluster) -> list[str]:
    """SLURM job ids of the cluster's submitted jobs."""
    return [str(j.job_id) for j in list(cluster.workers.values())
            if getattr(j, "job_id", None)]


def queue_states(ids: list[str]) -> dict[str, tuple[str, str]]:
    """``{job id: (state, reason)}`` of those of ``ids`` still in the queue."""
    if not ids:
        return {}
    r = _slurm_call(["squeue", "-h", "--me", "-o", "%i|%T|%r"])
    if r.returncode != 0:
        raise CPIError(f"squeue failed: {(r.stderr or r.stdout).strip()}")
    out = {}
    for line in r.stdout.splitlines():
        parts = line.strip().split("|")
        if len(parts) == 3 and parts[0] in ids:
            out[parts[0]] = (parts[1], parts[2])
    return out


def describe_queue(states: dict[str, tuple[str, str]]) -> str:
    """The jobs and why they wait, e.g. ``job 12 PENDING (PartitionConfig: asks for ...)``."""
    out = []
    for jid, (state, reason) in sorted(states.items()):
        why = NEVER_REASONS.get(reason)
        out.append(f"job {jid} {state} ({reason}{': ' + why if why else ''})")
    return "; ".join(out)


def wait_for_workers(client, ids: list[str], timeout: float, poll: float = 2.0) -> None:
    """Return once a worker has connected; :class:`CPIError` after ``timeout`` seconds (naming
    the jobs still queued and why) or as soon as every job left the queue without a worker."""
    deadline = time.monotonic() + float(timeout)
    next_poll = 0.0
    states: dict[str, tuple[str, str]] = {}
    while True:
        if client.scheduler_info(n_workers=-1).get("workers"):
            return
        now = time.monotonic()
        if now >= next_poll:
            states = queue_states(ids)
            if not states and client.scheduler_info(n_workers=-1).get("workers"):
                return
            if not states:
                raise CPIError(f"the worker jobs {', '.join(ids)} ended before any worker "
                               "connected; see their output (slurm-ID.out, or log_directory)")
            next_poll = now + poll
        if now >= deadline:
            running = [j for j, (s, _) in states.items() if s == "RUNNING"]
            hint = ("; the running jobs' workers cannot reach the scheduler at "
                    f"{client.scheduler_info().get('address', '?')} (set interface or "
                    "scheduler_host)"
                    if running else "")
            raise CPIError(f"no worker connected within {timeout:g} s: "
                           f"{describe_queue(states)}{hint}; the jobs are cancelled "
                           "(raise start_timeout / --slurm-start-timeout for a busy queue)")
        time.sleep(min(0.2, max(0.0, deadline - now)))


def cancel_jobs(ids: list[str]) -> None:
    """``scancel`` the jobs (errors ignored: a job may be gone already)."""
    if ids and shutil.which("scancel"):
        try:
            _slurm_call(["scancel", *ids])
        except CPIError:
            pass



class JobWatch:
    """Watches a running batch's worker jobs from a thread: once no worker is connected and
    none of the jobs is in the queue (every one cancelled, failed or past its walltime) on two
    polls in a row, it calls ``on_gone(message)`` once, so that the batch stops instead of
    waiting for workers that will never come."""

    def __init__(self, client, ids: list[str], on_gone, poll: float = 5.0) -> None:
        import threading

        self.client, self.ids, self.on_gone, self.poll = client, list(ids), on_gone, poll
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cpi-cl-slurm-watch",
                                        daemon=True)

    def __enter__(self) -> JobWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=SLURM_TIMEOUT + 10)

    def _gone(self) -> bool:
        return (not self.client.scheduler_info(n_workers=-1).get("workers")
                and not queue_states(self.ids))

    def _run(self) -> None:
        strikes = 0
        while not self._stop.wait(self.poll):
            try:
                strikes = strikes + 1 if self._gone() else 0
            except Exception:  # the batch is closing, or squeue failed once: look again
                strikes = 0
            if strikes >= 2:
                self.on_gone(f"every worker job ({', '.join(self.ids)}) has left the SLURM "
                             "queue and no worker is connected (cancelled, failed, or past "
                             "its walltime)")
                return
