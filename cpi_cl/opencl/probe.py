"""Whether an OpenCL device can build and run kernels, and how fast it is.

A driver can list a device and still fail every program build (the PyPI PoCL on a CPU newer
than its LLVM: ``unknown target CPU 'generic'`` on AMD Zen 5), or build and compute wrong.
Before the ranking of :mod:`cpi_cl.opencl.runtime` trusts a device, :func:`verdicts` builds
``kernels/probe.cl`` on it (stage 1 of the refocus in miniature), runs it, checks the result
against NumPy in float64 and times it: a :class:`Verdict` per device, ``usable`` with the
kernel's rate (``gflops``, best of :data:`REPEATS` runs, wall clock: some drivers' event
profiling returns 0), or not, with the reason.

The probe runs in a child process (``python -m cpi_cl.opencl.probe SPEC...``) under a time
limit, so a driver that crashes or hangs in its compiler takes the child down, not the command
or the service worker that asked; a child that dies is followed by one child per device, to
tell which device did it.

Verdicts are kept in ``opencl-devices.json`` in the cache folder
(:func:`cpi_cl.system.diskcache.cache_dir`), keyed by the platform's version, the device's name,
version and driver version, the probe's source and the environment variables that steer a
driver's compiler (``POCL_*``, ``RUSTICL_*``...): a machine pays the probe once (about 0.2-1 s a
device), not every command. ``CPI_CL_DEVICE_PROBE=0`` skips the probe (every device is taken
as usable, unranked by speed).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: environment switch: ``0`` trusts every device without probing it
PROBE_ENV = "CPI_CL_DEVICE_PROBE"
#: environment variables (by prefix) that change what a driver's compiler does
COMPILER_ENV_PREFIXES = ("POCL_", "RUSTICL_", "CL_CONFIG_")
#: seconds a child may take to probe its devices
TIMEOUT_S = 180.0
REPEATS = 5
CACHE_FILE = "opencl-devices.json"
KERNEL_FILE = "probe.cl"


@dataclass(frozen=True)
class Verdict:
    """What the probe found on one device: ``usable`` (built, ran and computed right) and
    ``reason`` (why not, or what it measured); ``gflops`` is the probe kernel's rate when
    usable (None when the probe was skipped)."""

    usable: bool
    reason: str
    gflops: float | None = None

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> Verdict:
        g = d.get("gflops")
        return cls(bool(d["usable"]), str(d["reason"]), None if g is None else float(g))


def probe_enabled() -> bool:
    return os.environ.get(PROBE_ENV, "1").strip().lower() not in ("0", "off", "no", "false")


def _compiler_environment() -> str:
    items = sorted((k, v) for k, v in os.environ.items()
                   if k.startswith(COMPILER_ENV_PREFIXES))
    return json.dumps(items)


def _source() -> str:
    from cpi_cl.opencl.kernel_files import kernel_source

    return kernel_source(KERNEL_FILE)


def device_key(dev) -> str:
    """The cache key of ``dev``'s verdict (see the module docstring)."""
    p = dev.platform
    parts = [p.name, p.version, dev.name, dev.version, dev.driver_version,
             hashlib.sha256(_source().encode() + Path(__file__).read_bytes()).hexdigest()[:16],
             _compiler_environment()]
    return hashlib.sha256("\0".join(s.strip() for s in parts).encode()).hexdigest()


# ------------------------------------------------------------------------------------------------
# the probe itself (run in the child)
# ------------------------------------------------------------------------------------------------
#: the probe's problems: (R rows, K non-zeros a row, D table rows, C float16 columns); the
#: small one checks the result, the large one (2 R K 16 C = 134 MFLOP: milliseconds on a CPU
#: runtime) is timed, unless the small one was already slow (a simulator, a software GPU)
CHECK_PROBLEM = (128, 16, 256, 8)
TIMED_PROBLEM = (2048, 64, 2048, 32)
SLOW_S = 0.05


def _problem(shape: tuple[int, int, int, int], seed: int = 20261225
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows, nnz, table, cols = shape
    rng = np.random.default_rng(seed)
    index = rng.integers(0, table, size=rows * nnz).astype(np.int32)
    weight = rng.random(rows * nnz, dtype=np.float32)
    data = rng.uniform(-1, 1, size=(table, 16 * cols)).astype(np.float32)
    return index, weight, data


def _expected(shape, index: np.ndarray, weight: np.ndarray, data: np.ndarray) -> np.ndarray:
    rows, nnz = shape[:2]
    idx, w = index.reshape(rows, nnz), weight.reshape(rows, nnz).astype(np.float64)
    out = np.zeros((rows, data.shape[1]))
    d64 = data.astype(np.float64)
    for k in range(nnz):
        out += w[:, k, None] * d64[idx[:, k]]
    return out


def _first_line(exc: BaseException) -> str:
    """The informative lines of a driver's error (pyopencl repeats its headline)."""
    lines = [part.strip() for ln in str(exc).splitlines() for part in ln.split(" - ")
             if part.strip()]
    useful = [ln for ln in lines if "error" in ln.lower() and "clBuildProgram" not in ln]
    text = "; ".join(dict.fromkeys(useful or lines[:1]))
    return (text[:300] + "...") if len(text) > 300 else text or type(exc).__name__


def _run(ctx, queue, knl, shape, repeats: int) -> tuple[float, float]:
    """``(best seconds, relative error)`` of the probe kernel on problem ``shape``."""
    import pyopencl as cl

    rows, nnz, _, cols = shape
    index, weight, data = _problem(shape)
    mf = cl.mem_flags
    bufs = [cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)
            for a in (index, weight, data)]
    out = cl.Buffer(ctx, mf.WRITE_ONLY, size=rows * data.shape[1] * 4)
    knl.set_args(np.int32(nnz), np.int32(cols), *bufs, out)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        cl.enqueue_nd_range_kernel(queue, knl, (rows, cols), None)
        queue.finish()
        best = min(best, time.perf_counter() - t0)
    host = np.empty((rows, data.shape[1]), np.float32)
    cl.enqueue_copy(queue, host, out)
    queue.finish()
    want = _expected(shape, index, weight, data)
    err = float(np.max(np.abs(host - want)) / max(float(np.max(np.abs(want))), 1e-30))
    return best, err


def _gflops(shape, seconds: float) -> float:
    rows, nnz, _, cols = shape
    return 2.0 * rows * nnz * 16 * cols / max(seconds, 1e-9) / 1e9


def probe_device(dev) -> Verdict:
    """Build, run, check and time ``kernels/probe.cl`` on ``dev`` (in this process)."""
    import pyopencl as cl

    try:
        ctx = cl.Context([dev])
        queue = cl.CommandQueue(ctx)
    except cl.Error as exc:
        return Verdict(False, f"cannot open a context: {_first_line(exc)}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", cl.CompilerWarning)
            prg = cl.Program(ctx, _source()).build()
        knl = cl.Kernel(prg, "probe_contract")
    except cl.Error as exc:
        return Verdict(False, f"cannot build kernels: {_first_line(exc)}")
    try:
        seconds, err = _run(ctx, queue, knl, CHECK_PROBLEM, 2)  # the first pays a JIT
        shape = CHECK_PROBLEM
        if np.isfinite(err) and err <= 1e-4 and seconds < SLOW_S:
            shape = TIMED_PROBLEM  # the first of the runs pays first touches, lazy compiles
            seconds, err = _run(ctx, queue, knl, shape, REPEATS + 1)
    except cl.Error as exc:
        return Verdict(False, f"cannot run kernels: {_first_line(exc)}")
    if not np.isfinite(err) or err > 1e-4:
        return Verdict(False, f"computes wrong results (relative error {err:.2g} > 1e-4)")
    gflops = _gflops(shape, seconds)
    return Verdict(True, f"builds and runs kernels (probe {gflops:.1f} GFLOP/s)", gflops)


def _child_main(specs: list[str]) -> int:
    """``python -m cpi_cl.opencl.probe SPEC...``: one JSON object ``{spec: verdict}``."""
    import pyopencl as cl

    platforms = cl.get_platforms()
    out = {}
    for spec in specs:
        i, j = (int(v) for v in spec.split(":"))
        out[spec] = probe_device(platforms[i].get_devices()[j]).to_json()
    print(json.dumps(out))
    return 0


# ------------------------------------------------------------------------------------------------
# the parent: cached verdicts, children for the rest
# ------------------------------------------------------------------------------------------------
def _cache_path() -> Path | None:
    from cpi_cl.system.diskcache import cache_dir

    folder = cache_dir()
    return None if folder is None else folder / CACHE_FILE


def _load(path: Path | None) -> dict:
    if path is None:
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


@contextlib.contextmanager
def _locked(path: Path | None):
    """Hold an exclusive lock beside the cache file (processes starting together probe once)."""
    if path is None:
        yield
        return
    import fcntl

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(f"{path}.lock", os.O_CREAT | os.O_RDWR, 0o600)
    except OSError:
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _store(path: Path | None, cache: dict) -> None:
    if path is None:
        return
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(cache, indent=1, sort_keys=True))
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)


def _run_child(specs: list[str]) -> dict[str, Verdict]:
    """Verdicts of ``specs`` from one child; every spec gets one (a crash or a hang is the
    verdict of all the child's devices)."""
    try:
        proc = subprocess.run([sys.executable, "-m", "cpi_cl.opencl.probe", *specs],
                              capture_output=True, text=True, timeout=TIMEOUT_S,
                              env=os.environ.copy())
    except subprocess.TimeoutExpired:
        bad = Verdict(False, f"the probe did not finish within {TIMEOUT_S:.0f} s")
        return dict.fromkeys(specs, bad)
    if proc.returncode == 0:
        try:
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
            data = json.loads(lines[-1])
            return {s: Verdict.from_json(data[s]) for s in specs}
        except (IndexError, KeyError, ValueError):
            pass
    how = (f"signal {-proc.returncode}" if proc.returncode < 0
           else f"exit code {proc.returncode}")
    tail = (proc.stderr.strip().splitlines() or [""])[-1][:200]
    bad = Verdict(False, f"the probe crashed ({how}){': ' + tail if tail else ''}")
    return dict.fromkeys(specs, bad)


def verdicts(entries: list[dict]) -> dict[str, Verdict]:
    """``{spec: Verdict}`` for the devices of :func:`cpi_cl.opencl.runtime.enumerate_devices`
    (entries with ``spec`` and ``device``): cached ones read, the others probed in children."""
    if not entries:
        return {}
    if not probe_enabled():
        skipped = Verdict(True, f"not probed ({PROBE_ENV}=0)")
        return {e["spec"]: skipped for e in entries}
    keys = {e["spec"]: device_key(e["device"]) for e in entries}
    path = _cache_path()
    cache = _load(path)
    missing = [s for s, k in keys.items() if k not in cache]
    if missing:
        with _locked(path):
            cache = _load(path)  # another process may have probed them meanwhile
            missing = [s for s, k in keys.items() if k not in cache]
            if missing:
                found = _run_child(missing)
                if len(missing) > 1 and all(v.reason.startswith("the probe ")
                                            for v in found.values()):
                    # the child died: one child per device tells which one did it
                    found = {s: _run_child([s])[s] for s in missing}
                for s, v in found.items():
                    cache[keys[s]] = v.to_json()
                _store(path, cache)
    return {s: Verdict.from_json(cache[k]) if k in cache else _run_child([s])[s]
            for s, k in keys.items()}


if __name__ == "__main__":  # pragma: no cover - run as the probe's child process
    sys.exit(_child_main(sys.argv[1:]))
