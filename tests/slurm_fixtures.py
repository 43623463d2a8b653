"""A real one-node SLURM cluster for the tests, inside a loopback-only network namespace.

:class:`SlurmCluster` makes the namespace (``unshare -n``: only ``lo``, brought up, plus a second
loopback address 127.0.0.2, without which SLURM's address lookup fails), then starts ``munged``
(as the munge user), ``slurmctld`` and ``slurmd`` in the foreground inside it with ``nsenter``,
each by its own PID, with the configuration, state, sockets and logs in temporary folders.
:meth:`SlurmCluster.run` and :meth:`SlurmCluster.popen` run commands in the namespace (the
``cpi-cl batch --slurm`` under test, ``squeue``, ``ss``), so every packet stays on loopback.
:meth:`SlurmCluster.stop` cancels the jobs, stops each daemon by PID and kills whatever is still
left in the namespace (job steps), also by PID; every wait is bounded.

Needs root and the Debian packages ``slurm-wlm`` and ``munge`` (``make test`` installs them as
root, see ``.ci/system-deps.sh``); :func:`unavailable` says why a machine cannot run it.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOOLS = ("unshare", "nsenter", "ip", "ss", "munged", "slurmctld", "slurmd", "sbatch", "squeue",
         "scancel", "sinfo")
NODE = "cpinode"
CPUS = 2  #: CPUs of the SLURM node (the test machine has 2; config_overrides makes it so)
#: the daemons live in /usr/sbin, which a non-login PATH may lack
PATH = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"])


def unavailable() -> str | None:
    """Why this machine cannot run the SLURM fixture (None when it can)."""
    if os.geteuid() != 0:
        return "not root (the SLURM fixture starts slurmd and makes a network namespace)"
    missing = [t for t in TOOLS if shutil.which(t, path=PATH) is None]
    if missing:
        return (f"missing {' '.join(missing)} (Debian packages slurm-wlm and munge; "
                "make test installs them as root)")
    try:
        pwd.getpwnam("munge")
    except KeyError:
        return "no munge user (Debian package munge)"
    r = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        return f"cannot make a network namespace (unshare -n): {r.stderr.strip()}"
    return None


def _mem_total_mib() -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(line.split()[1]) // 1024
    raise RuntimeError("no MemTotal in /proc/meminfo")


def slurm_conf(folder: Path, munge_socket: Path, real_memory_mib: int) -> str:
    """The one-node ``slurm.conf`` (state, spool, logs and PID files under ``folder``)."""
    host = socket.gethostname()
    return f"""\
ClusterName=cpitest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort=6817
SlurmdPort=6818
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={munge_socket}
StateSaveLocation={folder}/state
SlurmdSpoolDir={folder}/spool
SlurmctldPidFile={folder}/slurmctld.pid
SlurmdPidFile={folder}/slurmd.pid
SlurmctldLogFile={folder}/slurmctld.log
SlurmdLogFile={folder}/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
ReturnToService=2
SlurmdParameters=config_overrides
KillWait=2
InactiveLimit=0
MinJobAge=10
MessageTimeout=20
NodeName={NODE} NodeAddr=127.0.0.1 NodeHostname={host} CPUs={CPUS} RealMemory={real_memory_mib} \
State=UNKNOWN
PartitionName=debug Nodes={NODE} Default=YES MaxTime=INFINITE State=UP
"""


class SlurmCluster:
    """munged + slurmctld + slurmd in a private loopback-only network namespace."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        for sub in ("state", "spool", "logs"):
            (self.folder / sub).mkdir(exist_ok=True)
        # munged refuses key and socket folders that others can write or that it cannot reach
        # (the pytest folder is root's, 0700): its own folder under /tmp, owned by munge.
        self.munge_dir = Path(tempfile.mkdtemp(prefix="cpi-cl-munge-"))
        self.munge_socket = self.munge_dir / "munge.socket"
        self.conf = self.folder / "slurm.conf"
        #: a bit under the machine's memory, in MiB (RealMemory of the node)
        self.real_memory_mib = max(256, int(_mem_total_mib() * 0.9))
        self.holder: subprocess.Popen | None = None
        self.daemons: dict[str, subprocess.Popen] = {}
        self.env = {**os.environ, "PATH": PATH, "SLURM_CONF": str(self.conf)}

    # -- commands in the namespace -------------------------------------------------------------
    def _ns(self, *cmd: str, as_user: tuple[int, int] | None = None) -> list[str]:
        assert self.holder is not None, "namespace not made"
        user = ["-S", str(as_user[0]), "-G", str(as_user[1])] if as_user else []
        return ["nsenter", "-t", str(self.holder.pid), "-n", *user, *cmd]

    def run(self, *cmd: str, timeout: float = 60, check: bool = False,
            env: dict | None = None) -> subprocess.CompletedProcess:
        """Run ``cmd`` in the namespace (``SLURM_CONF`` set), capturing text output."""
        return subprocess.run(self._ns(*cmd), cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout, check=check, env={**self.env, **(env or {})})

    def popen(self, *cmd: str, log: Path, env: dict | None = None) -> subprocess.Popen:
        """Start ``cmd`` in the namespace, its own session; stdout piped, stderr to ``log``."""
        with open(log, "wb") as fh:
            return subprocess.Popen(self._ns(*cmd), cwd=ROOT, stdout=subprocess.PIPE,
                                    stderr=fh, start_new_session=True,
                                    env={**self.env, **(env or {})})

    def cli(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        """``cpi-cl ARGS`` in the namespace."""
        return self.run(sys.executable, "-m", "cpi_cl.cli.main", *args, timeout=timeout)

    def squeue(self) -> list[dict]:
        """Jobs in the queue: ``{"id", "state", "reason", "name"}`` each."""
        r = self.run("squeue", "-h", "-o", "%i|%T|%r|%j", timeout=60)
        if r.returncode != 0:
            raise RuntimeError(f"squeue failed: {r.stderr}")
        rows = [ln.split("|") for ln in r.stdout.splitlines() if ln.strip()]
        return [{"id": a, "state": b, "reason": c, "name": d} for a, b, c, d in rows]

    def listening(self) -> list[str]:
        """Local addresses (``ADDR:PORT``) of the TCP sockets listening in the namespace."""
        r = self.run("ss", "-ltnH", timeout=30, check=True)
        return [ln.split()[3] for ln in r.stdout.splitlines() if ln.strip()]

    # -- life cycle ----------------------------------------------------------------------------
    def start(self, timeout: float = 90.0) -> SlurmCluster:
        deadline = time.monotonic() + timeout
        try:
            self._make_namespace(deadline)
            self._start_munge(deadline)
            self.conf.write_text(slurm_conf(self.folder, self.munge_socket,
                                            self.real_memory_mib))
            self._daemon("slurmctld", "slurmctld", "-D", "-i", "-f", str(self.conf))
            self._daemon("slurmd", "slurmd", "-D", "-f", str(self.conf), "-N", NODE)
            self._wait_idle(deadline)
        except BaseException:
            self.stop()
            raise
        return self

    def _make_namespace(self, deadline: float) -> None:
        self.holder = subprocess.Popen(
            ["unshare", "-n", "sh", "-c",
             "ip link set lo up && ip addr add 127.0.0.2/8 dev lo && echo ready && "
             "exec sleep 100000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            start_new_session=True, env=self.env)
        ready, _, _ = select.select([self.holder.stdout], [], [],
                                    max(1.0, deadline - time.monotonic()))
        line = self.holder.stdout.readline() if ready else b""
        if line.strip() != b"ready":
            raise RuntimeError("network namespace not ready: "
                               + self.holder.stderr.read1(4000).decode(errors="replace"))

    def _start_munge(self, deadline: float) -> None:
        pw = pwd.getpwnam("munge")
        os.chown(self.munge_dir, pw.pw_uid, pw.pw_gid)
        os.chmod(self.munge_dir, 0o755)  # munged: the socket folder must be searchable by all
        key = self.munge_dir / "munge.key"
        key.write_bytes(os.urandom(1024))
        os.chown(key, pw.pw_uid, pw.pw_gid)
        os.chmod(key, 0o600)
        self._daemon("munged", "munged", "-F",
                     f"--socket={self.munge_socket}", f"--key-file={key}",
                     f"--pid-file={self.munge_dir}/munged.pid",
                     f"--log-file={self.munge_dir}/munged.log",
                     f"--seed-file={self.munge_dir}/munged.seed",
                     as_user=(pw.pw_uid, pw.pw_gid))
        while not self.munge_socket.exists():
            self._check_alive("munged")
            if time.monotonic() > deadline:
                raise RuntimeError("munged did not create its socket")
            time.sleep(0.1)

    def _daemon(self, name: str, *cmd: str, as_user: tuple[int, int] | None = None) -> None:
        log = open(self.folder / "logs" / f"{name}.out", "ab")
        # nsenter execs the daemon (no fork for a network namespace): the PID is the daemon's
        self.daemons[name] = subprocess.Popen(self._ns(*cmd, as_user=as_user), stdout=log,
                                              stderr=subprocess.STDOUT,
                                              env=self.env, start_new_session=True)
        log.close()

    def _check_alive(self, name: str) -> None:
        proc = self.daemons[name]
        if proc.poll() is not None:
            raise RuntimeError(f"{name} exited ({proc.returncode}):\n{self.log_tail(name)}")

    def log_tail(self, name: str, n: int = 30) -> str:
        """The last ``n`` lines of a daemon's logs (its own log file and its stdout)."""
        out = []
        for path in (self.folder / f"{name}.log", self.munge_dir / f"{name}.log",
                     self.folder / "logs" / f"{name}.out"):
            with contextlib.suppress(OSError):
                out += path.read_text(errors="replace").splitlines()[-n:]
        return "\n".join(out)

    def _wait_idle(self, deadline: float) -> None:
        last = ""
        while time.monotonic() < deadline:
            for name in ("munged", "slurmctld", "slurmd"):
                self._check_alive(name)
            r = self.run("sinfo", "-h", "-N", "-o", "%t", timeout=30)
            last = (r.stdout + r.stderr).strip()
            if r.returncode == 0 and last == "idle":
                return
            time.sleep(0.2)
        raise RuntimeError(f"the SLURM node did not become idle (sinfo: {last!r}):\n"
                           f"{self.log_tail('slurmctld')}\n{self.log_tail('slurmd')}")

    def cancel_all(self, timeout: float = 30.0) -> bool:
        """``scancel`` every job; True once the queue is empty."""
        if not self.daemons.get("slurmctld") or self.daemons["slurmctld"].poll() is not None:
            return False
        with contextlib.suppress(Exception):
            self.run("scancel", "--full", "-u", "root", timeout=30)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if not self.squeue():
                    return True
            except Exception:
                return False
            time.sleep(0.2)
        return False

    def namespace_pids(self) -> list[int]:
        """PIDs of the processes in the namespace (its net namespace inode), holder included."""
        if self.holder is None:
            return []
        try:
            ns = os.stat(f"/proc/{self.holder.pid}/ns/net").st_ino
        except OSError:
            return []
        pids = []
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                with contextlib.suppress(OSError):
                    if os.stat(f"/proc/{entry}/ns/net").st_ino == ns:
                        pids.append(int(entry))
        return pids

    def stop(self) -> None:
        """Cancel the jobs, stop slurmd, slurmctld and munged by PID (TERM, then KILL), kill
        what is left in the namespace by PID, then the namespace's holder."""
        self.cancel_all()
        for name in ("slurmd", "slurmctld", "munged"):
            proc = self.daemons.get(name)
            if proc is None or proc.poll() is not None:
                continue
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                proc.wait(10)
        if self.holder is not None:
            for pid in self.namespace_pids():
                if pid != self.holder.pid:  # job steps and workers left behind, if any
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ProcessLookupError):
                self.holder.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.holder.wait(10)
        shutil.rmtree(self.munge_dir, ignore_errors=True)

    def stopped(self) -> bool:
        """True when every daemon has exited and nothing is left in the namespace."""
        return (all(p.poll() is not None for p in self.daemons.values())
                and not self.namespace_pids())
