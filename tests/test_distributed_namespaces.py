"""``cpi-cl batch`` across two hosts' worth of separation on one machine: a ``dask scheduler``
(and the batch's client) in one network namespace, two ``dask worker`` processes in another,
joined by a veth pair. The workers run in mount namespaces of their own in which the client's data
folder is an empty tmpfs and the same files appear at another path (a bind mount), so a task
given a client path fails; the manifest's ``[batch.worker_paths]`` tells the client where the
workers see the folder. One worker is SIGKILLed while it executes a chunk; the other finishes
the batch, whose outputs must equal, bit for bit, those of a local run of the same manifest.

Needs root, ``ip`` (iproute2) and ``unshare`` (util-linux), and a kernel that lets us make
network and mount namespaces and veth pairs; otherwise skipped with the reason. Every
namespace, link, mount and process it makes is removed in a ``finally`` block, and checked gone.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cpi_cl.distributed.batch import BatchRunner
from cpi_cl.distributed.manifest import plan_batch, read_manifest
from cpi_cl.distributed.paths import WorkerPaths
from cpi_cl.errors import CPIError
from cpi_cl.volumes.read import read_stack
from tests.distributed_fixtures import (
    MODEL,
    ROOT,
    dask_command,
    opencl_spec,
    summary_of,
    toml_manifest,
    write_datasets,
)
from tests.helpers import wait_until

SCHEDULER_IP, WORKER_IP, PREFIX = "10.251.0.1", "10.251.0.2", 24
PORT = 8786  # a fresh network namespace: no port is taken
SCHEDULER = f"tcp://{SCHEDULER_IP}:{PORT}"
NETNS_DIR = Path("/run/netns")
#: generous: the machine may be shared with a CI run
START_TIMEOUT, BATCH_TIMEOUT, STOP_TIMEOUT = 120.0, 180.0, 10.0

# Run in the scheduler's namespace: waits for both workers, records their addresses in
# READY_FILE, then SIGKILLs VICTIM's process group as soon as the worker itself reports a chunk
# task executing (not merely queued on it), and prints what it killed.
WATCHER = r"""
import json, os, signal, sys, time
from pathlib import Path
from distributed import Client

address, victim, pgid, ready_file, limit = sys.argv[1:6]
deadline = time.monotonic() + float(limit)

def executing(dask_worker):
    return sorted(str(ts.key) for ts in dask_worker.state.executing)

with Client(address, timeout=60) as client:
    client.wait_for_workers(2, timeout=max(1.0, deadline - time.monotonic()))
    names = {w["name"]: a for a, w in client.scheduler_info(n_workers=-1)["workers"].items()}
    Path(ready_file).write_text(json.dumps(names))
    while time.monotonic() < deadline:
        keys = client.run(executing, workers=[names[victim]]).get(names[victim], [])
        chunks = [k for k in keys if k.startswith("cpi-chunk")]
        if chunks:
            os.killpg(int(pgid), signal.SIGKILL)
            print(json.dumps({"executing": chunks, "workers": names}), flush=True)
            sys.exit(0)
        time.sleep(0.02)
sys.exit(f"{victim} executed no chunk within {limit} s")
"""

# Run by ``sh`` in a worker's own mount namespace: the data folder at the workers' path, the
# client's path hidden under an empty tmpfs, then the worker itself (exec: same pid).
HIDE_AND_RUN = ('mount --bind "$1" "$2" && mount -t tmpfs -o size=1m cpi-cl-hidden "$1" '
                '&& shift 2 && exec "$@"')


def _run(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout)


def _skip_unless_namespaces() -> None:
    """Skip (the reason printed) where this machine cannot give us namespaces."""
    reason = None
    if not sys.platform.startswith("linux"):
        reason = "network and mount namespaces are Linux only"
    elif os.geteuid() != 0:
        reason = "needs root to make network and mount namespaces"
    elif shutil.which("ip") is None or shutil.which("unshare") is None:
        reason = "needs 'ip' (iproute2) and 'unshare' (util-linux) on PATH"
    else:
        try:
            probe = _run("unshare", "--net", "--mount", "--propagation", "private", "true")
        except (OSError, subprocess.TimeoutExpired) as exc:
            probe = None
            reason = f"unshare failed: {exc}"
        if probe is not None and probe.returncode != 0:
            reason = f"unshare --net --mount refused: {probe.stderr.strip()}"
    if reason:
        print(f"skipped: {reason}")
        pytest.skip(reason)


class TwoHosts:
    """Two network namespaces joined by a veth pair, and the processes started in them;
    :meth:`close` removes all of it and returns what it could not remove."""

    def __init__(self, logs: Path) -> None:
        tag = f"{os.getpid() % 100000}{secrets.token_hex(2)}"  # link names: 15 characters max
        self.scheduler_ns, self.worker_ns = f"cpi-cl-{tag}-s", f"cpi-cl-{tag}-w"
        self.links = (f"cpi{tag}s", f"cpi{tag}w")
        self.logs = logs
        self.procs: dict[str, subprocess.Popen] = {}
        self.made: list[str] = []
        # `ip netns add` makes /run/netns a mount point (and the folder) the first time
        self.netns_dir = (NETNS_DIR.exists(), _mount_point(NETNS_DIR))

    def create(self) -> None:
        """The namespaces, the veth pair (made inside them: nothing appears on the host's
        network) and the addresses; CalledProcessError naming the refused step."""
        s, w = self.scheduler_ns, self.worker_ns
        a, b = self.links
        for ns in (s, w):
            self._ip("netns", "add", ns)
            self.made.append(ns)
        self._ip("link", "add", a, "netns", s, "type", "veth", "peer", "name", b, "netns", w)
        for ns, link, ip in ((s, a, SCHEDULER_IP), (w, b, WORKER_IP)):
            self._ip("-n", ns, "addr", "add", f"{ip}/{PREFIX}", "dev", link)
            self._ip("-n", ns, "link", "set", link, "up")
            self._ip("-n", ns, "link", "set", "lo", "up")

    @staticmethod
    def _ip(*args: str) -> None:
        r = _run("ip", *args)
        if r.returncode != 0:
            raise subprocess.CalledProcessError(r.returncode, ["ip", *args], r.stdout, r.stderr)

    def spawn(self, name: str, ns: str | None, args: list[str]) -> subprocess.Popen:
        """``args`` in namespace ``ns`` (None: this process's), in a process group of its own;
        stdout to ``logs/NAME.out``, stderr to ``logs/NAME.log``."""
        cmd = args if ns is None else ["ip", "netns", "exec", ns, *args]
        with open(self.logs / f"{name}.out", "wb") as out, \
                open(self.logs / f"{name}.log", "wb") as log:
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=log,
                                    start_new_session=True)
        self.procs[name] = proc
        return proc

    def finish(self, name: str, timeout: float) -> tuple[int, str]:
        """``(exit status, stdout)`` of process ``name`` once it exits. The process is not
        reaped: its id, and so its group's, stays ours until :meth:`close`."""
        proc = self.procs[name]
        deadline = time.monotonic() + timeout
        while True:
            info = os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            if info is not None:
                code = info.si_status if info.si_code == os.CLD_EXITED else -info.si_status
                return code, (self.logs / f"{name}.out").read_text(errors="replace")
            if time.monotonic() > deadline:
                raise AssertionError(f"{name} still running after {timeout} s\n{self.tails()}")
            time.sleep(0.05)

    def worker(self, name: str, data: Path, view: Path) -> subprocess.Popen:
        """A ``dask worker`` in the workers' namespace, seeing ``data`` only at ``view``."""
        local = self.logs.parent / f"{name}-local"
        local.mkdir(exist_ok=True)
        return self.spawn(name, self.worker_ns, [
            "unshare", "--mount", "--propagation", "private", "--", "sh", "-c", HIDE_AND_RUN,
            "sh", str(data), str(view), *dask_command(), "worker", SCHEDULER,
            "--nthreads", "1", "--name", name, "--host", WORKER_IP, "--no-dashboard",
            "--death-timeout", "30", "--local-directory", str(local)])

    def tail(self, name: str, n: int = 40) -> str:
        with contextlib.suppress(OSError):
            lines = (self.logs / f"{name}.log").read_text(errors="replace").splitlines()
            return f"--- {name} ---\n" + "\n".join(lines[-n:])
        return ""

    def tails(self) -> str:
        return "\n".join(self.tail(n) for n in self.procs)

    def close(self, mounts: tuple[Path, ...] = ()) -> list[str]:
        """Stop every process group (SIGTERM, SIGKILL after a grace), delete the namespaces
        (their veth ends go with them), and check that no process, namespace, link or mount
        at ``mounts`` is left: returns what is."""
        for proc in self.procs.values():
            _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT
        for name in self.procs:
            with contextlib.suppress(AssertionError, ChildProcessError):
                self.finish(name, max(0.1, deadline - time.monotonic()))
        for proc in self.procs.values():  # also what a leader left in its group
            _signal_group(proc, signal.SIGKILL)
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(STOP_TIMEOUT)
        left = [f"process {n} (pid {p.pid})" for n, p in self.procs.items() if p.poll() is None]
        for ns in self.made:
            with contextlib.suppress(OSError, subprocess.TimeoutExpired):
                _run("ip", "netns", "del", ns)
        with contextlib.suppress(OSError, subprocess.TimeoutExpired):
            listed = _run("ip", "netns", "list").stdout.split()
            left += [f"namespace {ns}" for ns in self.made if ns in listed]
        existed, mounted = self.netns_dir
        if self.made and not mounted and _mount_point(NETNS_DIR) and not any(NETNS_DIR.iterdir()):
            # refused (busy) while a namespace is mounted in it: one that another test has
            # made since is kept
            with contextlib.suppress(OSError, subprocess.TimeoutExpired):
                _run("umount", str(NETNS_DIR))
        if self.made and not existed:
            with contextlib.suppress(OSError):
                NETNS_DIR.rmdir()
        for link in self.links:  # made inside the namespaces; never expected on the host
            with contextlib.suppress(OSError, subprocess.TimeoutExpired):
                if _run("ip", "link", "show", link).returncode == 0:
                    _run("ip", "link", "del", link)
                    left.append(f"link {link}")
        # a mount namespace lives as long as one of its processes: the workers' mounts go
        # when the kernel drops their namespaces
        try:
            wait_until(lambda: not _mounted_anywhere(mounts), STOP_TIMEOUT, 0.1, "mounts")
        except AssertionError:
            left += [f"mount at {m}" for m in _mounted_anywhere(mounts)]
        return left


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """Signal ``proc``'s process group, only while ``proc`` is not reaped (until then no other
    process can have been given its id)."""
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)


def _mount_point(path: Path) -> bool:
    """Whether ``path`` is a mount point in this process's mount namespace."""
    with contextlib.suppress(OSError):
        lines = Path("/proc/self/mountinfo").read_text().splitlines()
        return any(line.split(" ", 5)[4] == str(path) for line in lines)
    return False


def _mounted_anywhere(paths: tuple[Path, ...]) -> list[Path]:
    """Those of ``paths`` that are a mount point in any process's mount namespace."""
    wanted = {str(p): p for p in paths}
    found: set[str] = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            for line in (proc / "mountinfo").read_text().splitlines():
                point = line.split(" ", 5)[4]
                if point in wanted:
                    found.add(point)
    return [wanted[p] for p in sorted(found)]


def _assert_identical(got_path: Path, want_path: Path) -> None:
    """The same planes, bit for bit (images, z, coefficients and grids), and the same file."""
    got, want = read_stack(got_path), read_stack(want_path)
    assert len(got) == len(want), (len(got), len(want))
    for g, w in zip(got.planes, want.planes, strict=True):
        assert (g.z, g.alpha, g.beta) == (w.z, w.alpha, w.beta)
        for a, b in ((g.image, w.image), (g.x, w.x), (g.y, w.y)):
            if b is None:
                assert a is None
                continue
            a, b = np.asarray(a), np.asarray(b)
            assert a.dtype == b.dtype and a.shape == b.shape
            assert a.tobytes() == b.tobytes(), f"{got_path.name}: plane z={w.z} differs"
    assert got_path.read_bytes() == want_path.read_bytes(), f"{got_path.name}: file differs"


def _manifest(path: Path, client_data: Path | None = None, worker_view: Path | None = None,
              prefix: str = "") -> Path:
    """Two 32 x 32 datasets of 360 planes each, 4 chunks of 90 planes per dataset (each a
    fraction of a second here, long enough to be caught running); outputs named ``prefix``
    + ...; with ``worker_view``, the workers see ``client_data`` there."""
    z = [float(v) for v in np.round(np.linspace(189.0, 203.0, 360), 6)]
    jobs = [{"dataset": "scan0.npz", "output": f"{prefix}scan0.npz.stack.npz"},
            {"dataset": "scan1.npz", "output": f"{prefix}scan1.h5"}]
    toml_manifest(path, jobs, {"optics": MODEL, "aperture": 50.0, "flip_b": "y", "z": z})
    extra = "\n[batch]\nchunk_planes = 90\nretries = 0\n"
    if worker_view is not None:
        extra += (f"\n[batch.worker_paths]\n{json.dumps(str(client_data))} = "
                  f"{json.dumps(str(worker_view))}\n")
    path.write_text(path.read_text() + extra)
    return path


def test_batch_across_namespaces_with_mapped_paths_and_a_killed_worker(tmp_path) -> None:
    _skip_unless_namespaces()
    logs = tmp_path / "logs"
    data, view, local = tmp_path / "data", tmp_path / "view", tmp_path / "local"
    for d in (logs, data, view, local):
        d.mkdir()
    write_datasets(data, [32, 32])
    write_datasets(local, [32, 32])  # the same bytes (the same scenes and scales)
    manifest = _manifest(data / "batch.toml", data, view)
    # the same manifest: its mapping names data/, which local/ is not under
    (local / "batch.toml").write_text(manifest.read_text())
    unmapped = _manifest(data / "unmapped.toml", prefix="unmapped-")
    device = opencl_spec()  # the local run's device and the workers' the same
    cli = [sys.executable, "-m", "cpi_cl.cli.main", "batch"]

    hosts = TwoHosts(logs)
    left: list[str] = []
    try:
        try:
            hosts.create()
        except subprocess.CalledProcessError as exc:
            reason = f"{' '.join(exc.cmd)} refused: {exc.stderr.strip()}"
            print(f"skipped: {reason}")
            pytest.skip(reason)
        # the local run, meanwhile, in this process's own namespaces (on 127.0.0.1)
        hosts.spawn("local", None, [*cli, str(local / "batch.toml"), "--workers", "1",
                                    "--device", device, "--json"])
        hosts.spawn("scheduler", hosts.scheduler_ns, [
            *dask_command(), "scheduler", "--host", SCHEDULER_IP, "--port", str(PORT),
            "--no-dashboard"])
        hosts.worker("w0", data, view)
        victim = hosts.worker("w1", data, view)
        ready = logs / "ready.json"
        watcher = hosts.spawn("watcher", hosts.scheduler_ns, [
            sys.executable, "-c", WATCHER, SCHEDULER, "w1", str(victim.pid), str(ready),
            str(START_TIMEOUT + BATCH_TIMEOUT)])

        def started() -> bool:
            if os.waitid(os.P_PID, watcher.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT):
                raise AssertionError(f"the watcher ended first:\n{hosts.tails()}")
            return ready.is_file()

        wait_until(started, START_TIMEOUT, 0.1, "the scheduler and both workers")
        names = json.loads(ready.read_text())
        assert all(a.startswith(f"tcp://{WORKER_IP}:") for a in names.values()), names

        hosts.spawn("batch", hosts.scheduler_ns, [*cli, str(manifest), "--dask", SCHEDULER,
                                                  "--device", device, "--json"])
        code, seen = hosts.finish("watcher", BATCH_TIMEOUT)
        assert code == 0, hosts.tails()
        killed = json.loads(seen.strip().splitlines()[-1])
        assert hosts.finish("w1", STOP_TIMEOUT)[0] == -signal.SIGKILL

        code, out = hosts.finish("batch", BATCH_TIMEOUT)
        assert code == 0, hosts.tails()
        summary = summary_of(out)
        assert [j["status"] for j in summary["jobs"]] == ["done", "done"], summary
        assert killed["executing"], killed
        # the killed worker's chunk was computed again by the other one, which did the rest
        assert names["w0"] in {w for j in summary["jobs"] for w in j["workers"]}, summary
        assert not (data / ".cpi-cl-chunks").exists(), "the chunk files are removed"

        # without the mapping the workers get the client's paths, which they cannot see
        hosts.spawn("unmapped", hosts.scheduler_ns, [*cli, str(unmapped), "--dask", SCHEDULER,
                                                     "--device", device, "--json"])
        code, out = hosts.finish("unmapped", BATCH_TIMEOUT)
        assert code == 1, hosts.tail("unmapped")
        errors = [j["error"] for j in summary_of(out)["jobs"]]
        assert all(e.startswith("FileNotFoundError") and str(data) in e for e in errors), out

        code, out = hosts.finish("local", BATCH_TIMEOUT)
        assert code == 0, hosts.tail("local")
        assert [j["status"] for j in summary_of(out)["jobs"]] == ["done", "done"], out
        for name in ("scan0.npz.stack.npz", "scan1.h5"):
            _assert_identical(data / name, local / name)
    finally:
        left = hosts.close(mounts=(view, data))
    assert not left, f"left behind: {left}"


def test_worker_paths_map_paths_and_roots(tmp_path) -> None:
    """The most specific client folder wins, other paths pass unchanged, and the workers'
    roots hold what the client's roots hold; a relative or ``..`` workers' folder is refused."""
    table = {str(tmp_path / "a"): "/mnt/a", str(tmp_path / "a" / "b"): "/x/b", "c": "/c"}
    paths = WorkerPaths.parse(table, tmp_path)
    assert paths.to_worker(tmp_path / "a" / "f.npz") == "/mnt/a/f.npz"
    assert paths.to_worker(tmp_path / "a" / "b" / "g.h5") == "/x/b/g.h5"
    assert paths.to_worker(tmp_path / "c") == "/c"  # relative to the base
    assert paths.to_worker(tmp_path / "ab") == str(tmp_path / "ab")  # not under a/
    assert paths.roots([tmp_path / "a"]) == ("/mnt/a", "/x/b")
    assert set(paths.roots([tmp_path])) == {str(tmp_path), "/mnt/a", "/x/b", "/c"}
    assert not WorkerPaths.parse(None, tmp_path)
    for bad in ({"/a": "relative"}, {"/a": "/x/../y"}, {"/a": 1}, ["/a"]):
        with pytest.raises(CPIError):
            WorkerPaths.parse(bad, tmp_path)


class _Submitted:
    """A stand-in for a Dask client that records what is submitted."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def submit(self, fn, *args, **kwargs):
        self.calls.append((fn.__name__, args))
        return type("Future", (), {"key": kwargs["key"]})()


def test_the_tasks_get_the_workers_paths(tmp_path) -> None:
    """With ``[batch.worker_paths]`` every path and root a task gets is the workers'; the
    client plans (and hashes) at its own paths."""
    data = tmp_path / "data"
    data.mkdir()
    write_datasets(data, [16])
    manifest = toml_manifest(data / "batch.toml", [
        {"dataset": "scan0.npz", "output": "scan0.exr", "z": [190.0, 195.0, 200.0]}],
        {"optics": MODEL, "aperture": 50.0, "flip_b": "y"})
    manifest.write_text(manifest.read_text()
                        + f'\n[batch.worker_paths]\n"." = "/worker{data}"\n')
    (job,) = plan_batch(read_manifest(manifest))
    assert job.dataset == data / "scan0.npz"
    client = _Submitted()
    BatchRunner(client, [job], roots=[data], scratch=data / ".chunks", chunk_planes=2).submit()
    (_, (spec,)), (_, (spec2,)), (name, args) = client.calls
    assert spec.dataset == f"/worker{data}/scan0.npz" and spec2.dataset == spec.dataset
    assert spec.output.startswith(f"/worker{data}/.chunks/") and spec.roots == (f"/worker{data}",)
    assert name == "write_output"
    assert args[1:3] == (f"/worker{data}/scan0.exr", (f"/worker{data}",))
    assert args[4]["dataset"] == str(data / "scan0.npz")  # the sidecar: the client's path
    assert args[5].startswith(f"/worker{data}/.chunks/")
