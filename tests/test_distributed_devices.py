"""Frame correlation on a Dask worker runs on the device the worker's plugin assigned, not on
the process's default device (the frame-range task once opened the ranked default whatever the
plugin said).

Two real ``dask worker`` processes, named 0 and 1, share a private ``OCL_ICD_VENDORS`` folder
holding a second OpenCL implementation (Intel's CPU runtime of the ``intel`` extra, else
Debian's PoCL), as tests/test_opencl_matrix.py sets them up; the plugin's ``devices`` list pins
worker 0 to the best-ranked usable device and worker 1 to the other usable one, and no
``PYOPENCL_CTX`` is set, so the default device would be the best-ranked one on both. Each
correlation's diagnostics (the partial's ``device`` and ``path_reason``) must name its worker's
device and spec.

Where only one device is usable (one implementation installed, or the bundled PoCL unable to
build on this CPU, as on AMD Zen 5) both workers get it; the spec is still decisive: a runtime
opened from the plugin's spec records ``requested as '<spec>'`` as its choice, the ranked
default records the ranking instead.
"""

from __future__ import annotations

import os

import numpy as np

from cpi_cl.correlation.partial import read_partial_header
from cpi_cl.distributed.plugin import OpenCLPlugin, describe_worker
from cpi_cl.distributed.tasks import FrameChunkSpec, correlate_frame_chunk, partial_name
from tests.distributed_fixtures import DaskCluster
from tests.test_opencl_matrix import IMPLEMENTATIONS, devices_json


def _worker_env(tmp_path) -> tuple[dict[str, str], str | None]:
    """The workers' environment (private ICD folder, no PYOPENCL_CTX) and the name of the
    second implementation written into it (None when none is installed)."""
    vendors = tmp_path / "vendors"
    vendors.mkdir()
    second = None
    for impl in ("intel-cpu", "debian-pocl"):
        lib = IMPLEMENTATIONS[impl][0]()
        if lib is not None:
            (vendors / f"{impl}.icd").write_text(lib + "\n")
            second = impl
            break
    return {"OCL_ICD_VENDORS": str(vendors), "PYOPENCL_CTX": "",
            "CPI_CL_FORCE_GPU_PATH": ""}, second


def test_frame_correlation_runs_on_the_device_the_plugin_assigned(tmp_path, rng):
    env, second = _worker_env(tmp_path)
    report = devices_json({**os.environ, **env})
    devices = report["devices"]
    usable = sorted((d for d in devices if d["usable"]), key=lambda d: d["rank"])
    assert usable, devices
    others = usable[1:]
    if not others:
        print(f"one usable OpenCL device only ({second or 'no second implementation installed'}"
              f"; {[(d['name'], d['probe']) for d in devices]}); both workers get it and the "
              "recorded spec decides")
    pinned = [usable[0], others[0] if others else usable[0]]

    shared = tmp_path / "shared"
    shared.mkdir()
    frames = rng.poisson(5.0, (80, 8, 16)).astype(np.uint16)
    np.save(shared / "frames.npy", frames)
    info = {"format": ".npy", "shape": list(frames.shape), "dtype": str(frames.dtype),
            "roi_a": [0, 0, 8, 8], "roi_b": [8, 0, 8, 8], "pitch": [0.2]}

    cluster = DaskCluster(tmp_path / "cluster", workers=0)
    try:
        cluster.start()
        for name in ("0", "1"):
            cluster.add_worker(name, env)
        cluster.client.wait_for_workers(2, timeout=120)
        cluster.client.register_plugin(OpenCLPlugin(devices=[d["spec"] for d in pinned]))
        described = cluster.client.run(describe_worker)
        by_name = {str(d["worker"]): d for d in described.values()}  # names "0" arrive as 0
        address = {str(d["worker"]): addr for addr, d in described.items()}
        for name, want in zip(("0", "1"), pinned, strict=True):
            assert by_name[name]["spec"] == want["spec"], by_name
            assert by_name[name]["error"] is None, by_name
        results = {}
        for k, name in enumerate(("0", "1")):
            spec = FrameChunkSpec(str(shared / "frames.npy"), info, {}, 0, len(frames),
                                  str(shared / f"w{name}-{partial_name(0, len(frames))}"),
                                  (str(shared),), path="opencl")
            fut = cluster.client.submit(correlate_frame_chunk, spec, pure=False,
                                        workers=[address[name]],
                                        allow_other_workers=False, key=f"corr-{k}")
            results[name] = fut.result(timeout=300)
    finally:
        cluster.stop()

    for name, want in zip(("0", "1"), pinned, strict=True):
        got = results[name]
        assert got["worker"] is not None
        assert got["device"].startswith(want["name"]), (name, got["device"], want)
        reason = read_partial_header(got["partial"])["meta"]["path_reason"]
        assert f"requested as {want['spec']!r}" in reason, (name, reason, want)
    if others:  # two implementations: the two correlations ran on different devices
        assert results["0"]["device"] != results["1"]["device"], results
