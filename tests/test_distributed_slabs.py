"""One dataset across a real Dask cluster: Gamma in slabs along axis 0, each
slab read from the shared file by the worker that refocuses it, partials summed by a tree
reduction, stage 2 on one worker. Against the single-process OpenCL engine on fresh random
geometry (2D and 4D, aperture and correction), the tasks' inputs (a path and two row numbers,
never Gamma), cancellation, and a worker killed mid-run.

The cluster is a ``dask scheduler`` and two ``dask worker --nthreads 1`` processes on 127.0.0.1
(tests/distributed_fixtures.py), one per module; each worker has its own PoCL context."""

from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest

from cpi_cl.distributed.plugin import OpenCLPlugin
from cpi_cl.distributed.slabs import (
    SlabJob,
    SlabsCancelled,
    choose_slab_rows,
    describe_dataset,
    refocus_dataset_distributed,
    slab_bounds,
    slab_partial,
    start_refocus_distributed,
    use_slabs,
)
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.planes import plan_layouts
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.read import read_stack
from tests.distributed_fixtures import running_cluster
from tests.helpers import rel_err, wait_until
from tests.test_engines import random_plan

#: distributed vs single process (both float32 on the device; partial sums added in float64)
TOL = 1e-6
#: generous bound on any wait for the cluster (a loaded 2-core machine)
WAIT = 120.0


@pytest.fixture(scope="module")
def slab_cluster(tmp_path_factory):
    """Two workers with the cpi-cl plugin registered (each opens its PoCL device)."""
    with running_cluster(tmp_path_factory.mktemp("slab-cluster"), plugin=OpenCLPlugin()) as c:
        yield c


def _dataset(rng, four_d: bool, big: bool = False) -> Dataset:
    """Random geometry; ``big`` gives a Gamma of at least 20 rows of axis 0."""
    if four_d:
        shape = tuple(int(n) for n in rng.integers(5, 10, size=4))
        if big:
            shape = (int(rng.integers(20, 26)), *shape[1:])
    else:
        shape = tuple(int(n) for n in rng.integers(20 if big else 5, 60, size=2))
    gamma = rng.normal(size=shape).astype(np.float32) + np.float32(rng.uniform(-0.5, 1.0))
    return Dataset.create(gamma, pitch_a=tuple(rng.uniform(0.05, 0.4, size=2)),
                          pitch_b=tuple(rng.uniform(0.05, 0.4, size=2)),
                          offset_a=tuple(rng.normal(0, 0.2, size=2)),
                          offset_b=tuple(rng.normal(0, 0.2, size=2)), unit="um")


def _write_h5(path, ds: Dataset, chunk_rows: int):
    """``ds`` as the HDF5 dataset layout, Gamma chunked along axis 0 (``chunk_rows`` rows)."""
    g = ds.gamma
    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=g, chunks=(min(chunk_rows, g.shape[0]), *g.shape[1:]))
        for k in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
            f.attrs[k] = getattr(ds, k)
        f.attrs["unit"] = ds.unit
    return path


def _compare(stack, want, what: str) -> None:
    assert len(stack) == len(want), what
    for pl, w in zip(stack.planes, want, strict=True):
        assert pl.image.shape == w.shape, what
        assert rel_err(pl.image, w) <= TOL, f"{what}: {rel_err(pl.image, w):.3g}"


@pytest.mark.parametrize("four_d", [True, False], ids=["4d", "2d"])
def test_slabs_equal_single_process(slab_cluster, runtime, rng, tmp_path, four_d) -> None:
    """Slabs of one row, of a random size (uneven last slab) and the default; fan-in 2 and 3;
    aperture and correction on; the stack's grids and provenance as refocus_stack's."""
    ds = _dataset(rng, four_d)
    plan = random_plan(rng, ds, n_planes=4, with_aperture=True, correction=True)
    path = _write_h5(tmp_path / "gamma.h5", ds, int(rng.integers(1, 4)))
    want_stack = refocus_stack(ds, plan, OpenCLEngine(runtime))
    want = [p.image for p in want_stack.planes]
    n0 = ds.gamma.shape[0]
    for rows, fan_in in ((1, 2), (int(rng.integers(2, n0)), 3), (None, 4)):
        seen: list[tuple[int, int]] = []
        stack = refocus_dataset_distributed(slab_cluster.client, path, plan, slab_rows=rows,
                                            fan_in=fan_in, timeout=WAIT,
                                            progress=lambda d, n, s=seen: s.append((d, n)))
        what = f"shape={ds.gamma.shape} rows={rows} fan_in={fan_in}"
        _compare(stack, want, what)
        slabs = stack.meta["distributed_slabs"]
        assert seen == [(k, slabs) for k in range(1, slabs + 1)], what
        if rows is not None:
            assert slabs == -(-n0 // rows), what
        for got, w in zip(stack.planes, want_stack.planes, strict=True):
            assert got.z == w.z and got.alpha == w.alpha and got.beta == w.beta
            np.testing.assert_array_equal(got.x, w.x)
            if w.y is not None:
                np.testing.assert_array_equal(got.y, w.y)
        for k in ("dataset_sha256", "unit", "engine", "correction", "aperture_radius"):
            assert stack.meta[k] == want_stack.meta[k], k


def test_output_written_by_a_worker_and_reference_engine(slab_cluster, runtime, rng,
                                                         tmp_path) -> None:
    """``output=``: the finishing worker writes the stack, equal to what refocus would write;
    ``engine="reference"`` (float64 on the workers) agrees with the float64 reference."""
    from cpi_cl.engines import make_engine

    ds = _dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=True, correction=True)
    path = _write_h5(tmp_path / "gamma.h5", ds, 2)
    out = tmp_path / "stack.h5"
    stack = refocus_dataset_distributed(slab_cluster.client, path, plan, slab_rows=3,
                                        output=out, gamma_sha256=None, timeout=WAIT)
    assert stack.meta["dataset_sha256"] is None
    back = read_stack(out)
    want = read_stack(write_stack(tmp_path / "want.h5",
                                  refocus_stack(ds, plan, OpenCLEngine(runtime))))
    _compare(back, [p.image for p in want.planes], "written")
    with pytest.raises(FileExistsError):  # never replaced unless asked
        refocus_dataset_distributed(slab_cluster.client, path, plan, slab_rows=3, output=out,
                                    timeout=WAIT)
    ref = make_engine("reference").refocus(ds, plan, plan_layouts(ds, plan))
    got = refocus_dataset_distributed(slab_cluster.client, path, plan, slab_rows=2,
                                      engine="reference", timeout=WAIT)
    for pl, w in zip(got.planes, ref, strict=True):
        assert rel_err(pl.image, w) <= 1e-12


def test_finishers_for_batch_and_service(slab_cluster, runtime, rng, tmp_path) -> None:
    """``finish="output"`` writes the output and the sidecar ``cpi-cl batch`` checks (a rerun
    skips it); ``finish="results"`` writes a service job's result files; a service dataset
    description (``info``) opens the file with the service's checked loader, whose size limit
    holds; a caller's cancel Event is not set by the run's own cancel."""
    from distributed import Event

    from cpi_cl.distributed.manifest import is_complete
    from cpi_cl.distributed.tasks import done_path

    ds = _dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=True, correction=True)
    path = _write_h5(tmp_path / "gamma.h5", ds, 2)
    client = slab_cluster.client
    want = OpenCLEngine(runtime).refocus(ds, plan, plan_layouts(ds, plan))
    out = tmp_path / "scan.npz.stack.npz"
    inputs = "ab" * 32
    run = start_refocus_distributed(client, path, plan, slab_rows=2, output=out,
                                    finish="output", record={"inputs_sha256": inputs},
                                    roots=[tmp_path])
    summary = run.final.result(timeout=WAIT)
    assert summary["planes"] == 3 and summary["output"] == str(out)
    assert is_complete(out, inputs) == (True, "complete")
    assert done_path(out).is_file()
    from cpi_cl.volumes.stack import load_stack_npz

    _compare(load_stack_npz(out), want, "finish=output")

    info = {"format": ".h5", "shape": list(ds.gamma.shape), "dtype": "float32",
            "data_bytes": ds.gamma.nbytes, "pitch_a": list(ds.pitch_a),
            "pitch_b": list(ds.pitch_b)}
    folder = tmp_path / "attempt-1"
    cancel = f"cpi-test-caller-{rng.integers(1 << 30)}"
    run = start_refocus_distributed(client, path, plan, slab_rows=3, info=info,
                                    header={"shape": info["shape"]}, finish="results",
                                    results_folder=folder, cancel=cancel)
    manifest = run.final.result(timeout=WAIT)
    assert manifest and (folder / "stack.npz").is_file()
    _compare(load_stack_npz(folder / "stack.npz"), want, "finish=results")
    run.cancel()  # nothing left to cancel; the caller's Event stays unset
    assert not Event(cancel, client=client).is_set()
    with pytest.raises(CPIError):  # the registered size is a limit
        refocus_dataset_distributed(client, path, plan, info={**info, "data_bytes": 64},
                                    timeout=WAIT)


def _gate(client, name: str) -> list:
    """One task per worker that waits for the Event ``name``: the workers (1 thread each) are
    busy, so tasks submitted next stay queued until the Event is set."""
    from distributed import Event

    addrs = sorted(client.scheduler_info(n_workers=-1)["workers"])
    futs = [client.submit(Event.wait, Event(name, client=client), WAIT, workers=[a],
                          pure=False, key=f"gate-{name}-{k}") for k, a in enumerate(addrs)]
    wait_until(lambda: sum(len(v) for v in client.processing().values()) >= len(addrs),
               WAIT, what="both workers busy with the gate")
    return futs


def test_tasks_get_a_path_and_rows_never_gamma(slab_cluster, runtime, rng, tmp_path) -> None:
    """What the scheduler holds for every slab task (its pickled run spec) is a path, a plan
    and two row numbers: a few kB, far below one slab of Gamma, and none of Gamma's bytes."""
    from distributed import Event

    ds = _dataset(rng, True, big=True)
    ds = Dataset.create(np.repeat(ds.gamma, 2, axis=3), ds.pitch_a, ds.pitch_b, ds.offset_a,
                        ds.offset_b)  # wider rows: one row of Gamma > any task's spec
    plan = random_plan(rng, ds, n_planes=3, with_aperture=True, correction=True)
    path = _write_h5(tmp_path / "gamma.h5", ds, 2)
    client = slab_cluster.client
    header = describe_dataset(SlabJob(str(path), plan))
    gate = f"gate-{rng.integers(1 << 30)}"
    blockers = _gate(client, gate)
    try:
        run = start_refocus_distributed(client, path, plan, slab_rows=2, header=header)

        prefix = f"cpi-slab-{run.run_id}-"

        def specs(dask_scheduler, prefix=prefix):
            return {str(k): pickle.dumps(ts.run_spec, protocol=5)
                    for k, ts in dask_scheduler.tasks.items() if str(k).startswith(prefix)}

        # the graph reaches the scheduler on the client's batched stream: wait for all of it
        held = wait_until(lambda: (h := client.run_on_scheduler(specs)) and
                          len(h) == len(run.slabs) and h, WAIT, what="the slab tasks")
    finally:
        Event(gate, client=client).set()
    assert len(held) == len(run.slabs) == -(-ds.gamma.shape[0] // 2)
    # 16 values of every row of Gamma: none is in any task (a task's size alone says nothing
    # about Gamma when a random geometry gives rows of a few hundred bytes)
    probes = [row.tobytes()[:64] for row in ds.gamma]
    for key, spec in held.items():
        assert len(spec) < 16 << 10, (key, len(spec))
        assert not any(p in spec for p in probes), key
    for job, a0, a1 in run.task_args:
        assert isinstance(job, SlabJob) and isinstance(job.dataset, str)
        assert isinstance(a0, int) and isinstance(a1, int)
    want = OpenCLEngine(runtime).refocus(ds, plan, plan_layouts(ds, plan))
    _compare(run.result(timeout=WAIT), want, "after the gate")
    client.gather(blockers)


def test_cancel_releases_queued_slabs_and_writes_nothing(slab_cluster, rng, tmp_path) -> None:
    """Cancelled while every slab is still queued: SlabsCancelled, no slab ran, no output; a
    slab task whose cancel Event is set stops before reading; a progress callback that raises
    cancels the run and its exception comes out."""
    from distributed import Event

    ds = _dataset(rng, False, big=True)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=True, correction=True)
    path = _write_h5(tmp_path / "gamma.h5", ds, 4)
    out = tmp_path / "stack.exr"
    client = slab_cluster.client
    gate = f"gate-{rng.integers(1 << 30)}"
    blockers = _gate(client, gate)
    try:
        run = start_refocus_distributed(client, path, plan, slab_rows=1, output=out,
                                        header=describe_dataset(SlabJob(str(path), plan)))
        run.cancel()
    finally:
        Event(gate, client=client).set()
    with pytest.raises(SlabsCancelled) as info:
        run.result(timeout=WAIT)
    assert info.value.done == 0 and info.value.total == ds.gamma.shape[0]
    client.gather(blockers)
    wait_until(lambda: all(f.status == "cancelled" for f in run.futures), WAIT,
               what="every task cancelled")
    assert run.slabs_done == 0
    assert not out.exists()

    # the Event a running slab task checks
    job = SlabJob(str(path), plan, cancel=f"cpi-test-cancel-{rng.integers(1 << 30)}")
    Event(job.cancel, client=client).set()
    fut = client.submit(slab_partial, job, 0, 1, pure=False)
    with pytest.raises(SlabsCancelled):
        fut.result(timeout=WAIT)

    class Stop(Exception):
        pass

    def stop(done: int, total: int) -> None:
        raise Stop(f"{done}/{total}")

    run = start_refocus_distributed(client, path, plan, slab_rows=1)
    with pytest.raises(Stop):
        run.result(timeout=WAIT, progress=stop)
    assert run.cancelled


def test_killed_worker_mid_run(slab_cluster, runtime, rng, tmp_path) -> None:
    """A worker SIGKILLed after the first slabs: its slabs and partials are computed again
    from their small inputs on the other one; the result is unchanged."""
    ds = _dataset(rng, True, big=True)
    plan = random_plan(rng, ds, n_planes=4, with_aperture=True, correction=True)
    path = _write_h5(tmp_path / "gamma.h5", ds, 1)
    want = OpenCLEngine(runtime).refocus(ds, plan, plan_layouts(ds, plan))
    client = slab_cluster.client
    killed: list[int] = []

    def kill_w1(done: int, total: int) -> None:
        if done == 2 and not killed:
            slab_cluster.kill("w1")
            killed.append(done)

    stack = refocus_dataset_distributed(client, path, plan, slab_rows=1, fan_in=2,
                                        progress=kill_w1, timeout=WAIT)
    assert killed
    _compare(stack, want, "after killing w1")
    slab_cluster.add_worker("w1")  # leave the module's cluster as it was
    client.wait_for_workers(2, timeout=WAIT)


def test_slab_sizes_and_bad_arguments(slab_cluster, rng, tmp_path) -> None:
    assert slab_bounds(7, 3) == [(0, 3), (3, 6), (6, 7)]
    assert slab_bounds(4, 10) == [(0, 4)]
    # whole chunks of axis 0, ~2 slabs per worker (or as asked), none over the byte bound
    assert choose_slab_rows((64, 8, 8, 8), (4, 8, 8, 8), 2) == 16
    assert choose_slab_rows((64, 8, 8, 8), (4, 8, 8, 8), 2, slabs_per_worker=4) == 8
    assert choose_slab_rows((64, 8, 8, 8), (5, 8, 8, 8), 3) == 10
    assert choose_slab_rows((64, 8, 8, 8), (4, 8, 8, 8), 2, slab_bytes=3 * 2048) == 3
    assert choose_slab_rows((5, 10), (1, 10), 8) == 1
    assert use_slabs(info={"format": ".h5", "shape": [64, 64, 64, 64]}, threshold_bytes=1 << 20)
    assert not use_slabs(info={"format": ".npy", "shape": [64, 64, 64, 64]}, threshold_bytes=0)
    assert not use_slabs(info={"format": ".h5", "shape": [8, 8]}, threshold_bytes=1 << 20)
    ds = _dataset(rng, False)
    plan = random_plan(rng, ds, n_planes=2)
    path = _write_h5(tmp_path / "gamma.h5", ds, 2)
    assert use_slabs(path, threshold_bytes=ds.gamma.nbytes - 1)
    assert not use_slabs(path, threshold_bytes=ds.gamma.nbytes)
    assert not use_slabs(path, threshold_bytes=None)
    client = slab_cluster.client
    with pytest.raises(CPIError, match="fan_in"):
        refocus_dataset_distributed(client, path, plan, fan_in=1, timeout=WAIT)
    with pytest.raises(CPIError, match="slab_rows"):
        refocus_dataset_distributed(client, path, plan, slab_rows=0, timeout=WAIT)
    with pytest.raises(CPIError, match="not readable|not found"):
        refocus_dataset_distributed(client, tmp_path / "missing.h5", plan, timeout=WAIT)
    with pytest.raises(CPIError, match="outside"):  # roots: the path must resolve inside
        refocus_dataset_distributed(client, path, plan, roots=[tmp_path / "elsewhere"],
                                    timeout=WAIT)


# --- correlation: tiles x frame ranges -----------------------------------------------------------
#: tiles x ranges vs one process (the chunk-size-independence bound of the correlation tests)
CORR_BOUND = 1e-5


@pytest.mark.parametrize("quantity,kappa,path", [("gamma", 1, "opencl"), ("g2-1", 0, "numpy")])
def test_correlation_tiles_by_frame_ranges(slab_cluster, rng, tmp_path, quantity, kappa,
                                           path) -> None:
    """Tiles of D_A rows x D_B rows (uneven), frame ranges (uneven), each task on a worker
    reading the frame file itself: Gamma, means, pseudo-ghosts and frame sums equal the
    single-process correlation; the file is a chunked dataset that refocusing reads lazily."""
    from cpi_cl.correlation import ArraySource, Binning, Roi, correlate_arrays, resolve_layout
    from cpi_cl.correlation.h5file import read_result
    from cpi_cl.distributed.tiles import correlate_distributed
    from cpi_cl.files.dataset import load_dataset

    n = int(rng.integers(150, 300))
    frames = rng.poisson(5.0, (n, 8, 18)).astype(np.uint16)
    frames[n // 2:] += np.uint16(rng.integers(1, 20))  # drift halfway
    np.save(tmp_path / "frames.npy", frames)
    roi_a, roi_b = Roi(0, 0, 9, 8), Roi(9, 0, 9, 8)
    ref = correlate_arrays(frames, roi_a=roi_a, roi_b=roi_b, bin_a=Binning(1, 1),
                           bin_b=Binning(1, 1), pitch_a=0.2, pitch_b=0.3, kappa=kappa,
                           quantity=quantity, path=path)
    src = ArraySource(frames)
    la = resolve_layout("a", src, roi_a, Binning(1, 1), (0.2, 0.2))
    lb = resolve_layout("b", src, roi_b, Binning(1, 1), (0.3, 0.3))
    rows = (int(rng.integers(2, 6)), int(rng.integers(3, 8)))
    per = int(rng.integers(40, n // 2))
    seen: list[tuple[int, int]] = []
    out = tmp_path / "gamma.h5"
    summary = correlate_distributed(
        slab_cluster.client, tmp_path / "frames.npy", la, lb, out, tile_rows=rows,
        frames_per_task=per, kappa=kappa, quantity=quantity, path=path, unit="mm",
        timeout=WAIT, progress=lambda d, t: seen.append((d, t)))
    tiles = -(-8 // rows[0]) * -(-8 // rows[1])
    ranges = -(-n // per)
    assert summary["tiles"] == tiles and seen[-1] == (tiles * ranges, tiles * ranges)
    got = read_result(out)
    err = rel_err(np.asarray(got.gamma[0:8]), ref.gamma)
    print(f"{tiles} tiles x {ranges} frame ranges, {path}: rel err {err:.2e}")
    assert err <= CORR_BOUND
    np.testing.assert_allclose(got.mean_a, ref.mean_a, rtol=1e-12)
    np.testing.assert_allclose(got.mean_b, ref.mean_b, rtol=1e-12)
    np.testing.assert_allclose(got.frame_sums_a, ref.frame_sums_a, rtol=1e-12)
    np.testing.assert_allclose(got.frame_sums_b, ref.frame_sums_b, rtol=1e-12)
    assert rel_err(got.pseudo_ghost_a, ref.pseudo_ghost_a) <= CORR_BOUND
    assert rel_err(got.pseudo_ghost_b, ref.pseudo_ghost_b) <= CORR_BOUND
    assert got.n_frames == n and got.quantity == quantity and got.kappa == kappa
    lazy = load_dataset(out, lazy=True)
    assert lazy.is_lazy and lazy.unit == "mm" and lazy.gamma.shape == ref.gamma.shape
    assert not any(p.name.startswith(".gamma.h5.tiles") for p in tmp_path.iterdir())
    with pytest.raises(FileExistsError):
        correlate_distributed(slab_cluster.client, tmp_path / "frames.npy", la, lb, out,
                              timeout=WAIT)
    with pytest.raises(CPIError, match="kappa = 1"):
        correlate_distributed(slab_cluster.client, tmp_path / "frames.npy", la, lb,
                              tmp_path / "d.h5", differential=True, kappa=0, timeout=WAIT)


@pytest.mark.parametrize("case,path", [("2d", "opencl"), ("1d", "numpy"), ("bits", "auto")])
def test_differential_tiles_equal_single_process(slab_cluster, rng, tmp_path, case,
                                                 path) -> None:
    """A differential Gamma over uneven tiles x uneven frame ranges (each task computing its
    buckets over the whole ROIs) equals ``cpi-cl correlate --differential`` in one process and
    the float64 definition; the bucket diagnostics and per-frame sums are the whole ROIs'.
    ``bits``: 0/1 frames, ``auto`` path: one process counts them exactly (popcount), the tiles
    take the float path (whole-ROI buckets), and both agree."""
    from cpi_cl.correlation import ArraySource, Binning, Roi, resolve_layout
    from cpi_cl.correlation.h5file import read_result
    from cpi_cl.distributed.tiles import correlate_distributed
    from tests.distributed_fixtures import run_cli
    from tests.test_correlation_differential import differential_error, frames

    n = int(rng.integers(150, 260))
    if case == "1d":  # two detector files, [frame, x]
        a, b = frames(rng, n, (int(rng.integers(9, 14)),), (int(rng.integers(8, 13)),))
        np.save(tmp_path / "a.npy", a)
        np.save(tmp_path / "b.npy", b)
        fa, fb, cli_roi = tmp_path / "a.npy", tmp_path / "b.npy", []
        la = resolve_layout("a", ArraySource(a), None, Binning(1, 1), (0.2, 0.2))
        lb = resolve_layout("b", ArraySource(b), None, Binning(1, 1), (0.3, 0.3))
        ia, ib = a, b
    else:  # two ROIs of one stack, 2x2 binning of D_B
        if case == "bits":  # 0/1 frames with a common-mode fluctuation of the rate
            rate = 0.3 * (1.0 + 0.3 * rng.standard_normal((n, 1, 1)))
            stack = rng.random((n, 8, 17)) < rate
            a, b = stack[:, :, :9].astype(np.uint8), stack[:, :, 9:].astype(np.uint8)
        else:
            a, b = frames(rng, n, (8, 9), (8, 9))
            stack = np.concatenate([a, b], axis=2)
        np.save(tmp_path / "frames.npy", stack)
        fa, fb = tmp_path / "frames.npy", None
        roi_a, roi_b = Roi(0, 0, 9, 8), Roi(9, 0, 8, 8)
        cli_roi = ["--roi-a", "0,0,9,8", "--roi-b", "9,0,8,8", "--bin-b", "2"]
        src = ArraySource(stack)
        la = resolve_layout("a", src, roi_a, Binning(1, 1), (0.2, 0.2))
        lb = resolve_layout("b", src, roi_b, Binning(2, 2), (0.3, 0.3))
        ia = a
        ib = stack[:, :, 9:17].astype(np.int64).reshape(n, 4, 2, 4, 2).sum(axis=(2, 4))
    cli = run_cli("correlate", str(fa), *([] if fb is None else [str(fb)]), "-o",
                  str(tmp_path / "one.h5"), "--differential", "--path", path, "--pitch-a",
                  "0.2", "--pitch-b", "0.3", *cli_roi, "--no-hash", "--quiet", timeout=WAIT)
    assert cli.returncode == 0, cli.stderr
    ref = read_result(tmp_path / "one.h5")
    assert ("popcount" in ref.compute_path) == (case == "bits"), ref.compute_path
    rows = (int(rng.integers(2, 5)), int(rng.integers(1, 4)))
    per = int(rng.integers(40, n // 2))
    out = tmp_path / "tiles.h5"
    summary = correlate_distributed(
        slab_cluster.client, fa, la, lb, out, frames_b=fb, tile_rows=rows,
        frames_per_task=per, differential=True, path=path, timeout=WAIT)
    got = read_result(out)
    assert got.differential and ref.differential and "popcount" not in got.compute_path
    err = rel_err(np.asarray(got.gamma), np.asarray(ref.gamma))
    formula = differential_error(np.asarray(got.gamma).reshape(la.n_pix, lb.n_pix), ia, ib)
    ranges = -(-n // per)
    print(f"differential, {summary['tiles']} tiles x {ranges} frame ranges, {path}: "
          f"vs one process {err:.2e}, vs float64 definition {formula:.2e}")
    assert summary["tiles"] > 1  # one frame-sum task per range, then the tiles read them
    assert summary["tasks"] == summary["tiles"] * (ranges + 1) + ranges + 1
    assert err <= TOL and formula <= TOL
    np.testing.assert_allclose(got.frame_sums_a, ref.frame_sums_a, rtol=1e-12)
    np.testing.assert_allclose(got.frame_sums_b, ref.frame_sums_b, rtol=1e-12)
    np.testing.assert_allclose(got.mean_a, ref.mean_a, rtol=1e-12)
    assert set(got.buckets) == set(ref.buckets)
    for k, v in ref.buckets.items():
        np.testing.assert_allclose(got.buckets[k], v, rtol=1e-9, err_msg=k)


def test_correlation_cancelled_while_queued(slab_cluster, rng, tmp_path) -> None:
    """Cancelled with every task queued: nothing written, the scratch folder removed; a
    progress callback that raises cancels the run and its exception comes out."""
    from distributed import Event

    from cpi_cl.correlation import ArraySource, Binning, Roi, resolve_layout
    from cpi_cl.distributed.tiles import correlate_distributed, start_correlate_distributed

    frames = rng.poisson(3.0, (120, 6, 12)).astype(np.uint16)
    np.save(tmp_path / "frames.npy", frames)
    src = ArraySource(frames)
    la = resolve_layout("a", src, Roi(0, 0, 6, 6), Binning(1, 1), (0.2, 0.2))
    lb = resolve_layout("b", src, Roi(6, 0, 6, 6), Binning(1, 1), (0.2, 0.2))
    out = tmp_path / "gamma.h5"
    client = slab_cluster.client
    gate = f"gate-{rng.integers(1 << 30)}"
    blockers = _gate(client, gate)
    try:
        run = start_correlate_distributed(client, tmp_path / "frames.npy", la, lb, out,
                                          tile_rows=(3, 3), frames_per_task=30, n_frames=120,
                                          path="numpy")
        assert len(run.parts) == 16 and len(run.tiles) == 4
        assert run.scratch.is_dir()
        run.cancel()
    finally:
        Event(gate, client=client).set()
    client.gather(blockers)
    wait_until(lambda: all(f.status == "cancelled" for f in run.futures), WAIT,
               what="every correlation task cancelled")
    assert not out.exists() and not run.scratch.exists()

    class Stop(Exception):
        pass

    def stop(done: int, total: int) -> None:
        raise Stop

    with pytest.raises(Stop):
        correlate_distributed(client, tmp_path / "frames.npy", la, lb, out, tile_rows=(3, 6),
                              path="numpy", timeout=WAIT, progress=stop)
