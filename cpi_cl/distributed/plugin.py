"""The worker plugin: one OpenCL runtime and engine per Dask worker, shared by its tasks.

Register it once from any client (``client.register_plugin(OpenCLPlugin())``); every worker that
is or later joins the cluster opens its device in :meth:`OpenCLPlugin.setup`. The device is, in
this order:

1. the plugin's ``device`` argument (``cpi-cl batch --device``);
2. the worker's ``PYOPENCL_CTX``;
3. ``devices[worker name % len(devices)]`` (``devices=[...]``, for a ``LocalCluster`` on a
   multi-GPU machine);
4. the GPU the worker was allocated (:func:`allocated_gpu`), when its environment lists GPUs:
   the first of :data:`GPU_LIST_VARS` that is set (``CUDA_VISIBLE_DEVICES``, ...,
   ``SLURM_STEP_GPUS``, ``SLURM_JOB_GPUS``), entry ``SLURM_LOCALID mod len(list)`` of it (the
   first without ``SLURM_LOCALID``), found among the OpenCL GPUs of the platform of the
   best-ranked usable GPU;
5. the runtime's ranked default, the first usable device (``cpi-cl devices``).

:meth:`OpenCLPlugin.describe` says which rule chose (``spec_reason``), and a device chosen by
the allocation says so in its ``device_choice``. Tasks on one worker take turns on its device
(a lock), so ``--nthreads 1`` is not required for correctness, only recommended.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

from cpi_cl.errors import DeviceError
from cpi_cl.files.dataset import Dataset, load_dataset

PLUGIN_NAME = "cpi-cl-opencl"
log = logging.getLogger("cpi_cl.distributed")
#: the runtimes' own masks: a runtime that honours one shows only the GPUs it lists, in order
GPU_MASK_VARS = ("CUDA_VISIBLE_DEVICES", "ROCR_VISIBLE_DEVICES", "HIP_VISIBLE_DEVICES",
                 "GPU_DEVICE_ORDINAL")
#: variables that list a worker's GPUs, most specific first: the masks, then SLURM's lists of
#: the node's GPU indices given to the job step or the job
GPU_LIST_VARS = (*GPU_MASK_VARS, "SLURM_STEP_GPUS", "SLURM_JOB_GPUS")


def _gpu_list(text: str) -> list[str]:
    """The GPUs of a list variable: ``"0,2"``, ``"GPU-5d1c...,GPU-..."``, SLURM's ranges
    ``"0-3,6"``; ``NoDevFiles`` / ``-1`` / ``none`` (no GPU given): empty."""
    out: list[str] = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        if item.lower() in ("nodevfiles", "-1", "none", "void"):
            return []
        m = re.fullmatch(r"(\d+)-(\d+)", item)
        if m and int(m[1]) <= int(m[2]) <= int(m[1]) + 4096:
            out.extend(str(k) for k in range(int(m[1]), int(m[2]) + 1))
        else:
            out.append(item)
    return out


def allocated_gpu(entries: Sequence[dict], env: Mapping[str, str]) -> tuple[str | None, str]:
    """The OpenCL device of the GPU a worker was allocated: ``(spec, why)``, or ``(None,
    why)`` when ``env`` lists no GPU or none of the listed ones is a usable OpenCL GPU (the
    ranking then chooses, as in one process).

    ``entries``: :func:`cpi_cl.opencl.runtime.enumerate_devices` (``spec`` ``"P:D"``,
    ``class``, ``usable``, ``rank``, ``name``, ``platform``). The list is the first of
    :data:`GPU_LIST_VARS` set in ``env``; the worker takes its entry ``k = SLURM_LOCALID mod
    len(list)`` (``k = 0`` without ``SLURM_LOCALID``: one worker per job). The GPUs are those
    of the platform of the best-ranked usable GPU, in device order: when the platform shows
    as many GPUs as the list names, it honours the mask (CUDA, ROCm) and the worker takes
    its ``k``-th GPU; otherwise an integer entry is the index of a GPU of the node (SLURM's
    lists, or a runtime that ignores the mask) and the worker takes the GPU at that index."""
    var = next((v for v in GPU_LIST_VARS if env.get(v, "").strip()), None)
    if var is None:
        return None, "no GPU list in the environment (" + ", ".join(GPU_LIST_VARS) + ")"
    listed = _gpu_list(env[var])
    given = f"{var}={env[var]}"
    if not listed:
        return None, f"{given} gives no GPU"
    local = env.get("SLURM_LOCALID", "").strip()
    k = int(local) % len(listed) if local.isdigit() else 0
    if local.isdigit():
        given += f", SLURM_LOCALID={local}"
    usable = [e for e in entries if e["class"] == "gpu" and e["usable"]]
    if not usable:
        return None, f"{given}, but no OpenCL GPU is usable here"

    def platform(e: dict) -> int:
        return int(str(e["spec"]).split(":")[0])

    def index(e: dict) -> int:
        return int(str(e["spec"]).split(":")[1])

    best = platform(min(usable, key=lambda e: e["rank"]))
    gpus = sorted((e for e in entries if e["class"] == "gpu" and platform(e) == best),
                  key=index)
    want = listed[k]
    if len(gpus) == len(listed):
        chosen, how = gpus[k], f"GPU {k} of the {len(gpus)} the platform shows (the mask)"
    elif want.isdigit() and int(want) < len(gpus):
        chosen, how = gpus[int(want)], f"GPU {want} of the node's {len(gpus)}"
    else:
        return None, (f"{given}: GPU {want!r} is not among the {len(gpus)} GPU(s) of "
                      f"platform {best} ({gpus[0]['platform']})")
    if not chosen["usable"]:
        return None, f"{given}: the allocated GPU {chosen['spec']} ({chosen['name']}) is not usable"
    return str(chosen["spec"]), f"allocated GPU ({given}: {how}, {chosen['name']})"


class OpenCLPlugin(WorkerPlugin):
    """Holds the worker's runtime, engine and the dataset it read last.

    ``h_budget_bytes`` is the OpenCL engine's stage-1 budget (planes per pass over gamma); the
    engine reports progress, and so checks for cancellation, after every plane in any case.
    """

    idempotent = True  # a second client registering it keeps the open device
    name = PLUGIN_NAME

    def __init__(self, device: str | None = None, devices: Sequence[str] = (),
                 engine: str = "auto", h_budget_bytes: int = 256 << 20) -> None:
        self.device = device
        self.devices = tuple(devices)
        self.engine_name = engine
        self.h_budget_bytes = int(h_budget_bytes)

    # -- worker life -------------------------------------------------------------------------
    def setup(self, worker=None) -> None:
        self.worker_name = None if worker is None else worker.name
        self.lock = threading.Lock()
        self._cache_lock = threading.Lock()
        self._cache: tuple[tuple, Dataset] | None = None
        self.engine = None
        self.error: str | None = None
        self.spec_reason = ""
        self.spec = self.device_spec()
        try:
            self.engine = self._open()
        except Exception as exc:  # no device: tasks report it, the worker stays up
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("cpi-cl: no OpenCL engine on worker %s: %s", self.worker_name, self.error)

    def teardown(self, worker=None) -> None:
        self.engine = None
        self._cache = None

    def device_spec(self) -> str | None:
        """The ``PYOPENCL_CTX``-style device this worker uses (None: the runtime's default),
        by the rules of the module docstring; ``spec_reason`` says which rule chose."""
        if self.device:
            self.spec_reason = "the plugin's device argument"
            return self.device
        if os.environ.get("PYOPENCL_CTX"):
            self.spec_reason = "the worker's PYOPENCL_CTX"
            return os.environ["PYOPENCL_CTX"]
        if self.devices:
            try:
                index = int(self.worker_name)
            except (TypeError, ValueError):
                index = abs(hash(str(self.worker_name)))
            self.spec_reason = f"the plugin's device list, entry {index % len(self.devices)}"
            return self.devices[index % len(self.devices)]
        spec, why = None, "no device named"
        if self.engine_name not in ("reference", "host") and any(
                os.environ.get(v, "").strip() for v in GPU_LIST_VARS):
            try:
                from cpi_cl.opencl.runtime import enumerate_devices

                spec, why = allocated_gpu(enumerate_devices(), os.environ)
            except Exception as exc:  # no platform: the runtime's default says why
                spec, why = None, f"no OpenCL device list ({type(exc).__name__}: {exc})"
        self.spec_reason = why if spec is not None else f"the ranking ({why})"
        return spec

    def _open(self):
        from cpi_cl.engines import make_engine

        if self.engine_name in ("reference", "host"):
            return make_engine(self.engine_name)
        if self.engine_name == "auto":
            # a worker without a usable device refocuses on its host (the engine's
            # device_choice says why), as one process would
            try:
                runtime = self._runtime()
            except DeviceError as exc:
                if self.spec:  # a device the user named: its failure, not another engine
                    raise
                from cpi_cl.engines import host_fallback

                return host_fallback(exc)
            return make_engine("auto", runtime, h_budget_bytes=self.h_budget_bytes)
        return make_engine("opencl", self._runtime(), h_budget_bytes=self.h_budget_bytes)

    def _runtime(self):
        from cpi_cl.opencl.runtime import create_runtime

        runtime = create_runtime(self.spec)
        if self.spec_reason.startswith("allocated GPU"):
            runtime.choice = f"{self.spec_reason}; {runtime.choice}"
        return runtime

    # -- what tasks use ----------------------------------------------------------------------
    def get_engine(self):
        """The worker's engine; DeviceError when the device could not be opened."""
        if self.engine is None:
            raise DeviceError(f"worker {self.worker_name} has no OpenCL engine: {self.error}")
        return self.engine

    def runtime(self):
        """The worker's OpenCL runtime (its engine's: the device this plugin assigned), for
        tasks that run OpenCL work of their own (frame correlation); None with the reference
        engine (the correlation then picks its device as in one process). DeviceError when the
        device could not be opened, as for refocusing: never another device instead."""
        if self.engine_name == "reference":
            return None
        return getattr(self.get_engine(), "rt", None)  # None: the host engine (no device)

    def dataset(self, path: str | os.PathLike, info: dict | None = None) -> Dataset:
        """The dataset at ``path``, read once while it is unchanged (chunks of one dataset on
        one worker read it once). ``info`` (a service dataset description) selects the
        service's loader, which also reads bare ``.npy`` Gamma."""
        p = Path(path)
        st = p.stat()
        key = (str(p), st.st_mtime_ns, st.st_size, json.dumps(info, sort_keys=True))
        with self._cache_lock:
            if self._cache is not None and self._cache[0] == key:
                return self._cache[1]
            self._cache = None  # drop the old one before reading the next
            if info is None:
                ds = load_dataset(p)
            else:
                from cpi_cl.files.dataset_files import load_gamma

                ds = load_gamma(p, info)
            self._cache = (key, ds)
            return ds

    def describe(self) -> dict:
        """Worker name, device spec and description (or the error)."""
        desc = None
        if self.engine is not None:
            desc = self.engine.device_description()
        return {"worker": self.worker_name, "spec": self.spec,
                "spec_reason": self.spec_reason, "device": desc, "error": self.error,
                "pid": os.getpid()}


_FALLBACK: OpenCLPlugin | None = None
_FALLBACK_LOCK = threading.Lock()


def current_plugin() -> OpenCLPlugin:
    """The plugin of the worker running this task; a process-wide one when none was registered
    (or outside a worker), so that tasks also work on a cluster set up by someone else."""
    global _FALLBACK
    try:
        from distributed import get_worker

        worker = get_worker()
    except ValueError:
        worker = None
    if worker is not None:
        plugin = worker.plugins.get(PLUGIN_NAME)
        if plugin is not None:
            return plugin
    with _FALLBACK_LOCK:
        if _FALLBACK is None:
            plugin = OpenCLPlugin()
            plugin.setup(worker)
            _FALLBACK = plugin
        return _FALLBACK


def describe_worker(dask_worker=None) -> dict:
    """:meth:`OpenCLPlugin.describe` of this worker (for ``client.run``, which passes
    ``dask_worker``); ``{"device": None, "error": ...}`` when the plugin is not registered."""
    if dask_worker is not None:
        plugin = dask_worker.plugins.get(PLUGIN_NAME)
        if plugin is None:
            return {"worker": dask_worker.name, "device": None, "pid": os.getpid(),
                    "error": "the cpi-cl plugin is not registered on this worker"}
        return plugin.describe()
    return current_plugin().describe()
