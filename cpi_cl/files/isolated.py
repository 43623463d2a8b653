"""Untrusted dataset files inspected in a short-lived child process under resource limits.

HDF5, TIFF and Zarr files are parsed by C libraries (libhdf5, the codecs of numcodecs) with
long histories of memory-safety bugs on crafted input. :func:`inspect_isolated` runs the first
open of such a file (:func:`cpi_cl.files.dataset_files.inspect`: the structure walk and the
header checks) in a child process with an address-space limit, a CPU-time limit, a wall-clock
deadline, no right to write files (``RLIMIT_FSIZE`` 0), and a network namespace of its own
where the kernel allows one (as root); the child dies with its parent. Only a file that passes
is ever opened by the server's process or a worker. A child that crashes, runs out of memory or
time is an :class:`UnsafeFileError` (a :class:`~cpi_cl.errors.DatasetError`: the caller
answers it as it answers any refused file), never a crash of the caller.

The child is ``python -m cpi_cl.files.isolated``: the request as JSON on stdin, the answer as
JSON on stdout. ``$CPI_CL_VALIDATOR_FAULT`` (``abort``, ``spin``, ``hang`` or ``allocate``)
makes the child fail that way before it parses anything: a stand-in for a crafted file, so
that tests can show each failure is contained.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import resource
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cpi_cl.errors import DatasetError
from cpi_cl.system.processes import stop_with_parent

#: the formats whose parsers are C libraries: inspected out of process
ISOLATED_FORMATS = (".h5", ".hdf5", ".tif", ".tiff", ".zip", ".zarr")
FAULT_ENV = "CPI_CL_VALIDATOR_FAULT"
_CLONE_NEWNET = 0x40000000
#: exit status of a child that ran out of memory (a MemoryError inside the limit)
_OUT_OF_MEMORY = 3


@dataclass(frozen=True)
class ValidatorLimits:
    """What one inspection child may use: ``memory_bytes`` of address space, ``cpu_seconds``
    of CPU time, ``wall_seconds`` of elapsed time."""

    memory_bytes: int = 2 << 30
    cpu_seconds: int = 60
    wall_seconds: float = 120.0


class UnsafeFileError(DatasetError):
    """The file could not be parsed safely: its parser crashed, or ran out of memory or time."""


def inspect_isolated(path: Path, ext: str, kind: str, extra: dict, *,
                     max_data_bytes: int | None = None,
                     limits: ValidatorLimits = ValidatorLimits()) -> dict:
    """:func:`~cpi_cl.files.dataset_files.inspect` of ``path``, in a child process under
    ``limits`` for the :data:`ISOLATED_FORMATS` (in this process for the others, whose headers
    are read by this package's own Python code). Raises DatasetError for a refused file and
    :class:`UnsafeFileError` when the child did not finish."""
    from cpi_cl.files.dataset_files import inspect

    if ext not in ISOLATED_FORMATS:
        return inspect(path, ext, kind, extra, max_data_bytes=max_data_bytes)
    request = json.dumps({"path": str(path), "ext": ext, "kind": kind, "extra": extra,
                          "max_data_bytes": max_data_bytes})
    env = {k: v for k, v in os.environ.items()
           if k in ("PATH", "LANG", "LC_ALL", "PYTHONPATH", "HOME", FAULT_ENV)}
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", HDF5_USE_FILE_LOCKING="FALSE")
    t0 = time.monotonic()
    try:
        done = subprocess.run([sys.executable, "-m", "cpi_cl.files.isolated"], input=request,
                              capture_output=True, text=True, env=env,
                              timeout=limits.wall_seconds, preexec_fn=_confine(limits))
    except subprocess.TimeoutExpired:
        raise UnsafeFileError(f"the {ext} file could not be parsed safely: its parser ran past "
                              f"{limits.wall_seconds:g} s") from None
    seconds = time.monotonic() - t0
    if done.returncode == 0:
        answer = _answer(done.stdout)
        if "info" in answer:
            return answer["info"]
        if "error" in answer:
            raise DatasetError(answer["error"])
        raise UnsafeFileError(f"the {ext} file could not be parsed safely: its parser gave "
                              "no answer")
    if done.returncode == _OUT_OF_MEMORY:
        why = f"its parser needed more than {limits.memory_bytes} bytes of memory"
    elif done.returncode == -signal.SIGXCPU or (
            done.returncode == -signal.SIGKILL and seconds >= limits.cpu_seconds):
        why = f"its parser ran past {limits.cpu_seconds} s of CPU time"
    elif done.returncode < 0:
        why = f"its parser crashed ({signal.Signals(-done.returncode).name})"
    else:
        why = f"its parser failed (exit status {done.returncode})"
    raise UnsafeFileError(f"the {ext} file could not be parsed safely: {why}")


def _answer(stdout: str) -> dict:
    """The child's JSON answer (its last line), or {} when there is none."""
    try:
        answer = json.loads(stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {}
    return answer if isinstance(answer, dict) else {}


def _confine(limits: ValidatorLimits):
    parent = os.getpid()

    def preexec() -> None:
        if not stop_with_parent(parent):
            os._exit(1)
        resource.setrlimit(resource.RLIMIT_AS, (limits.memory_bytes, limits.memory_bytes))
        resource.setrlimit(resource.RLIMIT_CPU, (limits.cpu_seconds, limits.cpu_seconds + 1))
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        with contextlib.suppress(OSError, AttributeError):
            # a network namespace of its own: no interface but a down loopback (root only)
            ctypes.CDLL(None, use_errno=True).unshare(_CLONE_NEWNET)

    return preexec


def _fault(kind: str) -> None:
    """The failure a crafted file could cause, on request (tests)."""
    if kind == "abort":
        os.abort()
    if kind == "spin":
        while True:
            pass
    if kind == "hang":
        while True:
            time.sleep(1.0)
    if kind == "allocate":
        hoard = []
        while True:
            hoard.append(bytearray(64 << 20))


def main() -> int:
    fault = os.environ.get(FAULT_ENV)
    if fault:
        try:
            _fault(fault)
        except MemoryError:
            return _OUT_OF_MEMORY
    try:
        from cpi_cl.files.dataset_files import inspect

        req = json.loads(sys.stdin.read())
        info = inspect(Path(req["path"]), req["ext"], req["kind"], req["extra"],
                       max_data_bytes=req["max_data_bytes"])
        answer = {"info": info}
    except MemoryError:
        return _OUT_OF_MEMORY
    except DatasetError as exc:
        answer = {"error": str(exc)}
    sys.stdout.write(json.dumps(answer) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
