"""The worker plugin: one OpenCL runtime and engine per Dask worker, shared by its tasks.

Register it once from any client (``client.register_plugin(OpenCLPlugin())``); every worker that
is or later joins the cluster opens its device in :meth:`OpenCLPlugin.setup`. The device is the
plugin's ``device`` argument, else the worker's ``PYOPENCL_CTX``, else (``devices=[...]``, for a
``LocalCluster`` on a multi-GPU machine) ``devices[worker name % len(devices)]``, else the
runtime's ranked default (`cpi-cl devices`). Tasks on one worker take turns on its device
(a lock), so ``--nthreads 1`` is not required for correctness, only recommended.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Sequence
from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

from cpi_cl.errors import DeviceError
from cpi_cl.files.dataset import Dataset, load_dataset

PLUGIN_NAME = "cpi-cl-opencl"
log = logging.getLogger("cpi_cl.distributed")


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
        """The ``PYOPENCL_CTX``-style device this worker uses (None: the runtime's default)."""
        if self.device:
            return self.device
        if os.environ.get("PYOPENCL_CTX"):
            return os.environ["PYOPENCL_CTX"]
        if self.devices:
            try:
                index = int(self.worker_name)
            except (TypeError, ValueError):
                index = abs(hash(str(self.worker_name)))
            return self.devices[index % len(self.devices)]
        return None

    def _open(self):
        from cpi_cl.engines import make_engine

        if self.engine_name in ("reference", "host"):
            return make_engine(self.engine_name)
        from cpi_cl.opencl.runtime import create_runtime

        if self.engine_name == "auto":
            # a worker without a usable device refocuses on its host (the engine's
            # device_choice says why), as one process would
            try:
                runtime = create_runtime(self.spec)
            except DeviceError as exc:
                if self.spec:  # a device the user named: its failure, not another engine
                    raise
                from cpi_cl.engines import host_fallback

                return host_fallback(exc)
            return make_engine("auto", runtime, h_budget_bytes=self.h_budget_bytes)
        return make_engine("opencl", create_runtime(self.spec),
                           h_budget_bytes=self.h_budget_bytes)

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
        return {"worker": self.worker_name, "spec": self.spec, "device": desc,
                "error": self.error, "pid": os.getpid()}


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
