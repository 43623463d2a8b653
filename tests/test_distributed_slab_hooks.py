"""One dataset in slabs from the two cluster entry points: ``BatchRunner`` (what ``cpi-cl batch
--slab-threshold`` drives) and ``cpi-cl serve --dask --dask-slab-threshold``, on a real Dask
cluster; the stacks equal one process's engine, progress reaches every plane, cancel stops it."""

from __future__ import annotations

import h5py

from cpi_cl.distributed.batch import BatchRunner
from cpi_cl.distributed.manifest import BatchJob, is_complete
from cpi_cl.distributed.plugin import OpenCLPlugin
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.files.dataset import load_dataset, save_dataset_npz
from cpi_cl.model.planes import plan_layouts
from cpi_cl.refocus import refocus_stack
from cpi_cl.scenes.demo import demo_dataset
from cpi_cl.volumes.stack import load_stack_npz
from tests.distributed_fixtures import assert_same_stack
from tests.helpers import rel_err
from tests.server_fixtures import Server, expected_plan, refocus_shared
from tests.test_engines import random_dataset, random_plan


def _chunked_h5(path, ds) -> None:
    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=ds.gamma, chunks=(1, *ds.gamma.shape[1:]))
        for k in ("pitch_a", "pitch_b", "offset_a", "offset_b"):
            f.attrs[k] = getattr(ds, k)


def test_batch_runner_splits_a_chunked_dataset_into_slabs(tmp_path, cluster, rng) -> None:
    cluster.client.register_plugin(OpenCLPlugin())
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=4, with_aperture=True, correction=True)
    slabbed, whole = tmp_path / "g.h5", save_dataset_npz(tmp_path / "g.npz", ds)
    _chunked_h5(slabbed, ds)
    jobs = [BatchJob(0, "slabbed", slabbed, tmp_path / "out0.npz", {}, plan, "d" * 64, "e" * 64),
            BatchJob(1, "chunked", whole, tmp_path / "out1.npz", {}, plan, "d" * 64, "f" * 64)]
    runner = BatchRunner(cluster.client, jobs, roots=[tmp_path], scratch=tmp_path / "scratch",
                         chunk_planes=2, slab_threshold=0, slab_rows=2)
    runner.submit()
    planes: list[int] = []
    outcomes = runner.wait(on_planes=planes.append)
    assert [o.row()["status"] for o in outcomes] == ["done", "done"], [o.row() for o in outcomes]
    assert runner.slab_runs, "the HDF5 dataset went through the slab path"
    assert sum(planes) == 2 * len(plan.planes)
    want = OpenCLEngine().refocus(ds, plan, plan_layouts(ds, plan))
    for job in jobs:
        assert is_complete(job.output, job.inputs_sha256)
        got = load_stack_npz(job.output)
        assert max(rel_err(p.image, w) for p, w in zip(got.planes, want, strict=True)) <= 1e-6

    cancelled = [BatchJob(0, "slabbed", slabbed, tmp_path / "out2.npz", {}, plan, "d" * 64,
                          "g" * 64)]
    runner = BatchRunner(cluster.client, cancelled, roots=[tmp_path],
                         scratch=tmp_path / "scratch", slab_threshold=0, slab_rows=1)
    runner.submit()
    runner.cancel()
    (outcome,) = runner.wait()
    assert outcome.status != "done" and not (tmp_path / "out2.npz").exists()


def test_serve_dask_refocuses_one_dataset_in_slabs(tmp_path, cluster) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    _chunked_h5(shared / "scan.h5", demo_dataset(16))
    z = [189.0 + 1.75 * k for k in range(9)]
    with Server(tmp_path / "data", "--no-auth", "--shared-root", str(shared), "--dask",
                cluster.address, "--dask-slab-threshold", "0") as srv:
        st, got = refocus_shared(srv.url, "scan.h5", z, tmp_path)
        assert st["status"] == "successful", (st, srv.tail())
        assert st["planes"] == {"done": len(z), "total": len(z)}
        assert "slab" in srv.tail(400), "the job ran through the slab path"
    want = refocus_stack(load_dataset(shared / "scan.h5"), expected_plan(z), OpenCLEngine())
    assert_same_stack(load_stack_npz(got), want)
