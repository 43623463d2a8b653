"""``cpi-cl correlate --dask``: one frame set split in frame ranges (and tiles) over a Dask
cluster, run as the user runs it (a subprocess of the CLI), against the local ``cpi-cl
correlate`` on the same frames and against a float64 NumPy Gamma; refused inputs; and the rule
by which a worker picks the GPU of its allocation.

The cluster is a ``dask scheduler`` and two ``dask worker --nthreads 1`` processes on 127.0.0.1
(tests/distributed_fixtures.py), one per module, plus one ``--dask local`` run that starts its own
``LocalCluster``. Inputs are small (a few hundred frames of about 10 x 10 pixels): the module takes
about 30 s on a loaded 2-core machine.
"""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest

from cpi_cl.correlation.h5file import read_result
from tests.distributed_fixtures import run_cli, running_cluster, summary_of
from tests.helpers import rel_err, wait_until

#: --dask vs the local command, and both vs float64 (float32 Gamma either way)
TOL = 1e-6
#: bound on any one CLI run (a loaded 2-core machine; a run takes a few seconds)
WAIT = 180.0


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A scheduler and two workers; the CLI registers the cpi-cl plugin itself."""
    with running_cluster(tmp_path_factory.mktemp("correlate-cluster")) as c:
        yield c


def chaotic_frames(rng: np.random.Generator, n: int, h: int, w: int) -> np.ndarray:
    """``[n, h, w]`` uint16 counts of a few shared fluctuating modes (pseudo-thermal light:
    exponential mode intensities) plus Poisson noise, so that Gamma is a correlation well above
    its float32 rounding, as in a real acquisition."""
    modes = rng.random((5, h * w))
    rate = 40.0 * rng.exponential(1.0, (n, 5)) @ modes / 5.0
    return rng.poisson(rate).reshape(n, h, w).astype(np.uint16)


def gamma64(ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """Gamma = <I_A I_B> - <I_A><I_B> in float64 (kappa = 1), ``[P_A, P_B]``."""
    a = ia.reshape(ia.shape[0], -1).astype(np.float64)
    b = ib.reshape(ib.shape[0], -1).astype(np.float64)
    return a.T @ b / a.shape[0] - np.outer(a.mean(0), b.mean(0))


def assert_same_dataset(got, want) -> None:
    """Same Gamma (to TOL) and the same diagnostics and provenance as the local command."""
    assert got.gamma.shape == want.gamma.shape
    assert rel_err(np.asarray(got.gamma), np.asarray(want.gamma)) <= TOL
    for k in ("mean_a", "mean_b", "frame_sums_a", "frame_sums_b"):
        np.testing.assert_allclose(getattr(got, k), getattr(want, k), rtol=1e-12, err_msg=k)
    for k in ("pseudo_ghost_a", "pseudo_ghost_b"):
        assert rel_err(getattr(got, k), getattr(want, k)) <= TOL, k
    for k in ("quantity", "kappa", "n_frames", "differential", "pitch_a", "pitch_b",
              "offset_a", "offset_b", "unit", "layout_a", "layout_b", "inputs",
              "compute_path", "g2_undefined"):
        assert getattr(got, k) == getattr(want, k), k
    assert set(got.buckets) == set(want.buckets)
    for k, v in want.buckets.items():
        np.testing.assert_allclose(got.buckets[k], v, rtol=1e-9, err_msg=k)


def test_dask_equals_local_uneven_ranges_and_tiles(cluster, rng, tmp_path) -> None:
    """Two ROIs of one stack (D_B binned 2 x 2), an uneven split of the frames over the two
    workers and, with --tile-size, tiles of D_A rows: the .h5 equals the local command's
    (Gamma, diagnostics, provenance, chunking) and the float64 Gamma; its stats say it ran on
    the scheduler, in how many ranges."""
    n = int(rng.integers(170, 260))
    stack = chaotic_frames(rng, n, 8, 17)
    np.save(tmp_path / "frames.npy", stack)
    per = int(rng.integers(35, 60))
    if n % per == 0:
        per += 1  # the last range shorter than the others
    common = ["correlate", str(tmp_path / "frames.npy"), "--roi-a", "0,0,9,8", "--roi-b",
              "9,0,8,8", "--bin-b", "2", "--pitch-a", "0.2", "--pitch-b", "0.1", "--unit", "mm",
              "--path", "numpy", "--json"]
    local = run_cli(*common, "-o", str(tmp_path / "local.h5"), timeout=WAIT)
    assert local.returncode == 0, local.stderr
    # Gamma (8, 9, 4, 4): 576 bytes per D_A row, so 2K makes tiles of 3, 3 and 2 rows
    dask = run_cli(*common, "-o", str(tmp_path / "dask.h5"), "--dask", cluster.address,
                   "--frames-per-task", str(per), "--tile-size", "2K", timeout=WAIT)
    assert dask.returncode == 0, dask.stderr
    assert "Traceback" not in dask.stderr
    summary = summary_of(dask.stdout)
    ranges = math.ceil(n / per)
    d = summary["dask"]
    assert d["frame_ranges"] == ranges and d["frames_per_range"] == per, d
    assert d["tiles"] == 3 and d["tile_rows"] == [3, 4] and d["workers"] == 2, d
    assert d["tasks"] == 3 * ranges + 3 + 1 and cluster.address in d["cluster"], d
    assert summary["frames_per_s"] > 0 and summary["task_seconds"] > 0
    got, want = read_result(tmp_path / "dask.h5"), read_result(tmp_path / "local.h5")
    assert_same_dataset(got, want)
    assert want.inputs[0]["sha256"] and want.inputs[0]["frames_used"] == n
    ia = stack[:, :, :9]
    ib = stack[:, :, 9:17].astype(np.int64).reshape(n, 4, 2, 4, 2).sum(axis=(2, 4))
    ref = gamma64(ia, ib)
    err_dask = rel_err(np.asarray(got.gamma).reshape(ref.shape), ref)
    err_local = rel_err(np.asarray(want.gamma).reshape(ref.shape), ref)
    print(f"{n} frames in {ranges} ranges of {per} x 3 tiles: --dask vs local "
          f"{rel_err(got.gamma, want.gamma):.2e}, vs float64 {err_dask:.2e} (local "
          f"{err_local:.2e})")
    assert err_dask <= TOL and err_local <= TOL
    with h5py.File(tmp_path / "dask.h5") as f, h5py.File(tmp_path / "local.h5") as g:
        assert f["gamma"].chunks == g["gamma"].chunks  # what a streamed refocus reads
        stats = json.loads(f["diagnostics"].attrs["stats"])
        assert stats["dask"]["frame_ranges"] == ranges
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dask.h5", "frames.npy", "local.h5"]
    # a second run refuses the existing output, as the local command does
    again = run_cli(*common, "-o", str(tmp_path / "dask.h5"), "--dask", cluster.address,
                    timeout=WAIT)
    assert again.returncode == 4 and "exists" in again.stderr, again.stderr


def test_local_cluster_npz_differential(rng, tmp_path) -> None:
    """``--dask local --workers 2`` (its own LocalCluster), two frame files, a differential
    Gamma written as .npz: equal to the local command's .npz and to the float64 definition."""
    from tests.test_correlation_differential import differential_error, frames

    n = int(rng.integers(150, 220))
    a, b = frames(rng, n, (4, 5), (3, 4))
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    common = ["correlate", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--differential",
              "--path", "numpy", "--quiet"]
    local = run_cli(*common, "-o", str(tmp_path / "local.npz"), timeout=WAIT)
    assert local.returncode == 0, local.stderr
    dask = run_cli(*common, "-o", str(tmp_path / "dask.npz"), "--dask", "local", "--workers",
                   "2", "--frames-per-task", str(n // 3 + 1), timeout=WAIT)
    assert dask.returncode == 0, dask.stderr
    assert "on Dask: local cluster (2 workers): 3 frame range(s)" in dask.stdout, dask.stdout
    got, want = read_result(tmp_path / "dask.npz"), read_result(tmp_path / "local.npz")
    assert got.differential and got.buckets
    assert_same_dataset(got, want)
    err = differential_error(got.gamma.reshape(20, 12), a, b)
    print(f"differential over 3 ranges on a local cluster: vs float64 definition {err:.2e}")
    assert err <= TOL
    assert got.stats["dask"]["cluster"] == "local cluster (2 workers)"


def test_refused_frames_exit_2_without_a_traceback(cluster, rng, tmp_path) -> None:
    """A truncated frame file is refused before anything is sent to the cluster; a NaN frame in
    the last range is refused by the worker that reads it, once (no reruns), and comes back as
    the same exit code 2 naming the frames; an unreachable scheduler is exit 2 too. Nothing is
    written and the cluster stays usable."""
    stack = rng.poisson(5.0, (130, 4, 8)).astype(np.float32)
    np.save(tmp_path / "good.npy", stack)
    raw = (tmp_path / "good.npy").read_bytes()
    (tmp_path / "truncated.npy").write_bytes(raw[: len(raw) // 2])
    stack[121, 2, 1] = np.nan
    np.save(tmp_path / "nan.npy", stack)
    rois = ["--roi-a", "0,0,4,4", "--roi-b", "4,0,4,4", "--quiet", "--dask", cluster.address]

    r = run_cli("correlate", str(tmp_path / "truncated.npy"), "-o", str(tmp_path / "t.h5"),
                *rois, timeout=WAIT)
    assert r.returncode == 2 and "truncated" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr

    r = run_cli("correlate", str(tmp_path / "nan.npy"), "-o", str(tmp_path / "n.h5"), *rois,
                "--frames-per-task", "40", timeout=WAIT)
    assert r.returncode == 2, r.stderr
    assert "in frames 120:130 of the stack" in r.stderr and "NaN" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.npy", "nan.npy", "truncated.npy"]
    logs = "".join(cluster.tail(f"w{k}", 200) for k in range(2))
    assert "NaN" not in logs  # answered as a refusal: no failed (and rerun) task

    r = run_cli("correlate", str(tmp_path / "good.npy"), "-o", str(tmp_path / "g.h5"),
                *rois[:-2], "--dask", "tcp://127.0.0.1:9", "--connect-timeout", "2",
                timeout=WAIT)
    assert r.returncode == 2 and "cannot start or reach" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr

    r = run_cli("correlate", str(tmp_path / "good.npy"), "-o", str(tmp_path / "g.h5"), *rois,
                timeout=WAIT)
    assert r.returncode == 0, r.stderr


def test_real_slurm_worker_job_equals_local(rng, tmp_path) -> None:
    """``--slurm``: one worker job on a real one-node SLURM (tests/slurm_fixtures.py; skipped
    when not root or without slurm-wlm and munge), with the batch command's --slurm-* flags and
    no device named: the job exports no PYOPENCL_CTX, its worker (no GPU list on this node)
    takes the ranking's first usable device, the one a local run takes; Gamma equals the local
    command's."""
    import os
    import subprocess
    import sys

    from tests.slurm_fixtures import SlurmCluster, unavailable

    why = unavailable()
    if why:
        pytest.skip(f"real SLURM: {why}")
    stack = chaotic_frames(rng, int(rng.integers(120, 160)), 6, 12)
    np.save(tmp_path / "frames.npy", stack)
    common = ["correlate", str(tmp_path / "frames.npy"), "--roi-a", "0,0,6,6", "--roi-b",
              "6,0,6,6", "--path", "opencl", "--quiet"]
    # no device named anywhere: the local run and the worker both take the ranking's
    local = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", *common, "-o",
                            str(tmp_path / "local.h5")], capture_output=True, text=True,
                           timeout=WAIT, env={**os.environ, "PYOPENCL_CTX": ""})
    assert local.returncode == 0, local.stderr
    for sub in ("logs", "scratch"):
        (tmp_path / sub).mkdir()
    # the job logs and worker scratch of dask-jobqueue's own settings, not the current folder
    env = {"DASK_JOBQUEUE__SLURM__LOG_DIRECTORY": str(tmp_path / "logs"),
           "DASK_JOBQUEUE__SLURM__LOCAL_DIRECTORY": str(tmp_path / "scratch")}
    slurm = SlurmCluster(tmp_path / "slurm")
    slurm.start()
    try:
        r = slurm.run(sys.executable, "-m", "cpi_cl.cli.main", *common, "-o",
                      str(tmp_path / "slurm.h5"), "--slurm", "--slurm-jobs", "1",
                      "--slurm-cpus", "1", "--slurm-memory", "2GB", "--slurm-start-timeout",
                      "120", "--frames-per-task", "50", "--json", timeout=WAIT,
                      env={**env, "PYOPENCL_CTX": ""})
        assert r.returncode == 0, r.stderr[-3000:]
        assert wait_until(lambda: not slurm.squeue(), timeout=60, interval=0.2,
                          what="the worker job to leave the queue")
    finally:
        slurm.stop()
    got, want = read_result(tmp_path / "slurm.h5"), read_result(tmp_path / "local.h5")
    assert_same_dataset(got, want)
    assert got.device == want.device and "ranking" in got.path_reason, got.path_reason
    d = got.stats["dask"]
    assert d["cluster"].startswith("SLURM (1 job(s) of 1 CPU(s), 2GB") and d["workers"] == 1, d
    print(f"SLURM worker job: {d['frame_ranges']} ranges, device {got.device}")


# --- the device of a worker: its allocation --------------------------------------------------
def _device(spec: str, cls: str = "gpu", usable: bool = True, rank: int = 1) -> dict:
    return {"spec": spec, "class": cls, "usable": usable, "rank": rank,
            "name": f"dev {spec}", "platform": "NVIDIA CUDA" if cls == "gpu" else "PoCL"}


#: a node as one OpenCL platform shows it: a CPU runtime, then four GPUs
NODE = [_device("0:0", "cpu", rank=5), *(_device(f"1:{k}", rank=k + 1) for k in range(4))]
#: the same node under a mask that shows the runtime two GPUs
MASKED = [_device("0:0", "cpu", rank=3), _device("1:0", rank=1), _device("1:1", rank=2)]


@pytest.mark.parametrize("entries, env, want", [
    (MASKED, {"CUDA_VISIBLE_DEVICES": "2,3"}, "1:0"),
    (MASKED, {"CUDA_VISIBLE_DEVICES": "2,3", "SLURM_LOCALID": "1"}, "1:1"),
    (MASKED, {"CUDA_VISIBLE_DEVICES": "GPU-aa,GPU-bb", "SLURM_LOCALID": "3"}, "1:1"),
    (NODE, {"SLURM_STEP_GPUS": "2", "SLURM_JOB_GPUS": "0,1,2"}, "1:2"),
    (NODE, {"SLURM_JOB_GPUS": "1-2", "SLURM_LOCALID": "1"}, "1:2"),
    (NODE, {"ROCR_VISIBLE_DEVICES": "0,1,2,3", "SLURM_LOCALID": "6"}, "1:2"),
    (NODE, {}, None),
    (NODE, {"CUDA_VISIBLE_DEVICES": "NoDevFiles"}, None),
    (NODE, {"SLURM_JOB_GPUS": "7"}, None),
    (NODE[:1], {"CUDA_VISIBLE_DEVICES": "0"}, None),
    ([NODE[0], _device("1:0", usable=False, rank=2), _device("1:1", rank=1)],
     {"SLURM_JOB_GPUS": "0"}, None),
], ids=["mask", "mask-localid", "mask-uuids", "step-gpus", "job-gpu-range", "rocr-wraps",
        "no-list", "no-dev-files", "not-on-node", "no-gpu", "allocated-unusable"])
def test_allocated_gpu(entries, env, want) -> None:
    from cpi_cl.distributed.plugin import allocated_gpu

    spec, why = allocated_gpu(entries, env)
    assert spec == want, why
    assert why
    if want is not None:
        assert why.startswith("allocated GPU") and env and next(iter(env)) in why


def test_plugin_follows_the_allocation_after_what_is_named(monkeypatch) -> None:
    """The plugin's argument, then PYOPENCL_CTX, then the device list, then the allocation, then
    the ranking; and SLURM jobs no longer pin every worker to 0:0."""
    from cpi_cl.distributed import plugin as plugin_mod
    from cpi_cl.distributed.slurm import SlurmOptions, job_script
    from cpi_cl.opencl import runtime

    monkeypatch.setattr(runtime, "enumerate_devices", lambda *a, **k: list(NODE))
    for var in (*plugin_mod.GPU_LIST_VARS, "SLURM_LOCALID", "PYOPENCL_CTX"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("SLURM_JOB_GPUS", "3")

    def spec_of(**kw) -> tuple[str | None, str]:
        p = plugin_mod.OpenCLPlugin(**kw)
        p.worker_name = "1"
        return p.device_spec(), p.spec_reason

    spec, why = spec_of()
    assert spec == "1:3" and why.startswith("allocated GPU (SLURM_JOB_GPUS=3"), why
    assert spec_of(devices=["0:0", "1:0"]) == ("1:0", "the plugin's device list, entry 1")
    assert spec_of(device="0:0")[0] == "0:0"
    assert spec_of(engine="host")[0] is None  # no device to pick: nothing is enumerated
    monkeypatch.setenv("PYOPENCL_CTX", "1:1")
    assert spec_of() == ("1:1", "the worker's PYOPENCL_CTX")
    monkeypatch.delenv("PYOPENCL_CTX")
    monkeypatch.setenv("SLURM_JOB_GPUS", "9")
    spec, why = spec_of()
    assert spec is None and why.startswith("the ranking (")

    assert "PYOPENCL_CTX" not in job_script(SlurmOptions.from_dict({}).resolved(None))
    assert "export PYOPENCL_CTX=0:1" in job_script(
        SlurmOptions.from_dict({"device": "0:1"}).resolved(None)).splitlines()
