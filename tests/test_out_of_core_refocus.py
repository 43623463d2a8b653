"""Out-of-core refocusing: Gamma streamed through the device in slabs along axis 0, stage 1
summed over slabs, against the in-core engine and the float64 reference on fresh
random geometry, 2D and 4D, with aperture and correction; slab boundaries (slabs of one row, an
uneven last slab), both loop orders, a lazy (HDF5) Gamma, and the additive partials."""

from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest

from cpi_cl.engines import Stage1Partial, make_engine
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.errors import CPIError, ResourceLimitError
from cpi_cl.model.planes import plan_layouts
from cpi_cl.refocus import refocus_stack
from tests.helpers import rel_err
from tests.test_engines import random_dataset, random_plan

#: out-of-core vs in-core (both float32, sums in another order)
TOL_IN_CORE = 1e-6
#: either vs the float64 reference (the bound of tests/test_engines.py)
TOL_REFERENCE = 1e-5


def _compare(got, want, tol, what):
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        assert rel_err(g, w) <= tol, what


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
@pytest.mark.parametrize("h_budget", [256 << 20, 1], ids=["one-batch", "many-batches"])
def test_slabs_match_in_core_and_reference(rng, runtime, four_d, h_budget):
    """Slabs of 1 row, of a random size (uneven last slab); aperture and correction on."""
    for _ in range(3):
        ds = random_dataset(rng, four_d)
        plan = random_plan(rng, ds, n_planes=4, with_aperture=True, correction=True)
        layouts = plan_layouts(ds, plan)
        ref = make_engine("reference").refocus(ds, plan, layouts)
        whole = OpenCLEngine(runtime, h_budget_bytes=h_budget).refocus(ds, plan, layouts)
        n0 = ds.gamma.shape[0]
        for rows in (1, int(rng.integers(2, max(3, n0)))):
            eng = OpenCLEngine(runtime, h_budget_bytes=h_budget, slab_rows=rows)
            op = eng.prepare(ds, plan, layouts)
            assert not op.memory.in_core and op.memory.slab_rows == min(rows, n0)
            got = op.apply(ds.gamma)
            what = f"rows={rows} shape={ds.gamma.shape} {op.memory}"
            _compare(got, whole, TOL_IN_CORE, what)
            _compare(got, ref, TOL_REFERENCE, what)


@pytest.mark.parametrize("order", ["batch-outer", "slab-outer"])
def test_both_loop_orders_with_many_batches(rng, runtime, order):
    """Either loop order forced, the smallest batches (an H cap below one plane: no batch's
    H above the largest plane's, which can still hold two small planes), slabs of random
    size."""
    for _ in range(3):
        ds = random_dataset(rng, True)
        plan = random_plan(rng, ds, n_planes=4, with_aperture=bool(rng.random() < 0.5),
                           correction=True)
        layouts = plan_layouts(ds, plan)
        whole = OpenCLEngine(runtime).refocus(ds, plan, layouts)
        rows = int(rng.integers(1, ds.gamma.shape[0]))
        op = OpenCLEngine(runtime, slab_rows=rows, h_budget_bytes=1,
                          loop_order=order).prepare(ds, plan, layouts)
        rows_of = [lay.gy.n_x for lay in layouts]
        assert op.memory.loop_order == order and op.memory.n_batches == len(op.batches) >= 2
        assert all(sum(rows_of[p] for p in b) <= max(rows_of) for b in op.batches)
        _compare(op.apply(ds.gamma), whole, TOL_IN_CORE, str(op.memory))


@pytest.mark.parametrize("aperture", [False, True], ids=["full", "aperture"])
@pytest.mark.parametrize("correction", [False, True], ids=["raw", "corrected"])
def test_each_option_4d_under_a_tiny_budget(rng, runtime, aperture, correction):
    """A memory budget a few slab rows above the fixed part forces many slabs."""
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=aperture, correction=correction)
    layouts = plan_layouts(ds, plan)
    eng = OpenCLEngine(runtime)
    whole = eng.refocus(ds, plan, layouts)
    m = eng.prepare(ds, plan, layouts).memory
    assert m.in_core
    ref = make_engine("reference").refocus(ds, plan, layouts)
    streamed = 0
    for fraction in (0.9, 0.75, 0.6, 0.5, 0.4, 0.3):
        budget = int(fraction * m.peak_bytes)
        try:
            op = OpenCLEngine(runtime, memory_budget=budget).prepare(ds, plan, layouts)
        except ResourceLimitError:
            break  # below the least this refocus can run in
        assert op.memory.peak_bytes <= budget
        streamed += not op.memory.in_core
        got = op.apply(ds.gamma)
        _compare(got, whole, TOL_IN_CORE, str(op.memory))
        _compare(got, ref, TOL_REFERENCE, str(op.memory))
    assert streamed, "no budget made the engine stream gamma"


def test_loop_order_reads_gamma_the_fewest_times(rng, runtime):
    """One batch: batch-outer, Gamma read once, H summed over slabs. Many batches: slab-outer
    (Gamma read once) rather than once per batch; the plan says how many bytes it reads."""
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=4, with_aperture=False)
    layouts = plan_layouts(ds, plan)
    one = OpenCLEngine(runtime, slab_rows=1).prepare(ds, plan, layouts).memory
    assert one.n_batches == 1 and one.loop_order == "batch-outer"
    assert one.gamma_bytes_read <= one.gamma_bytes
    many = OpenCLEngine(runtime, slab_rows=1, h_budget_bytes=1).prepare(ds, plan, layouts)
    m = many.memory
    assert m.n_batches == 4
    assert m.gamma_bytes_read <= m.gamma_bytes
    if m.loop_order == "batch-outer":  # only when the batches read disjoint slabs
        assert m.gamma_bytes_read <= m.gamma_bytes
    else:
        assert m.loop_order == "slab-outer"


def test_lazy_gamma_from_hdf5(rng, runtime, tmp_path):
    """Any Gamma with shape/dtype and slicing along axis 0 (an h5py Dataset here, as a lazy
    chunked Gamma of contract C1) streams slab by slab."""
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=True, correction=True)
    layouts = plan_layouts(ds, plan)
    whole = OpenCLEngine(runtime).refocus(ds, plan, layouts)
    with h5py.File(tmp_path / "g.h5", "w") as f:
        f.create_dataset("gamma", data=ds.gamma, chunks=(1, *ds.gamma.shape[1:]))
    with h5py.File(tmp_path / "g.h5", "r") as f:
        lazy = f["gamma"]
        for rows in (1, 3):
            op = OpenCLEngine(runtime, slab_rows=rows).prepare(ds, plan, layouts)
            _compare(op.apply(lazy), whole, TOL_IN_CORE, str(op.memory))
        # in-core from the lazy object too
        _compare(OpenCLEngine(runtime).prepare(ds, plan, layouts).apply(lazy), whole,
                 TOL_IN_CORE, "in-core, lazy")


def test_progress_in_order_when_streaming(rng, runtime):
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=5, with_aperture=True, correction=True)
    for h in (1, 256 << 20):
        seen = []
        refocus_stack(ds, plan, OpenCLEngine(runtime, slab_rows=2, h_budget_bytes=h),
                      progress=lambda d, t, seen=seen: seen.append((d, t)))
        assert seen == [(k, 5) for k in range(1, 6)]


def test_budget_too_small_is_a_clear_error(rng, runtime):
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=2)
    with pytest.raises(ResourceLimitError, match="too small"):
        OpenCLEngine(runtime, memory_budget=1024).prepare(ds, plan)


def test_apply_refuses_another_shape(rng, runtime):
    ds = random_dataset(rng, True)
    op = OpenCLEngine(runtime).prepare(ds, random_plan(rng, ds, n_planes=1))
    with pytest.raises(CPIError, match="shape"):
        op.apply(np.zeros((2, 2, 2, 2), np.float32))


def _random_split(rng, n: int) -> list[tuple[int, int]]:
    cuts = np.sort(rng.choice(np.arange(1, n), size=min(n - 1, int(rng.integers(1, 4))),
                              replace=False)) if n > 1 else []
    edges = [0, *map(int, cuts), n]
    return list(zip(edges[:-1], edges[1:], strict=True))


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
@pytest.mark.parametrize("engine_name", ["opencl", "reference"])
def test_sum_of_partials_equals_apply(rng, runtime, four_d, engine_name):
    """Partials of a random split of axis 0, pickled (as Dask would ship them) and summed in a
    random order, give apply's images; a missing or doubled slab is refused."""
    ds = random_dataset(rng, four_d)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=True, correction=True)
    eng = (make_engine("opencl", runtime, h_budget_bytes=int(rng.choice([1, 256 << 20])))
           if engine_name == "opencl" else make_engine("reference"))
    op = eng.prepare(ds, plan)
    want = op.apply(ds.gamma)
    split = _random_split(rng, ds.gamma.shape[0])
    parts = [pickle.loads(pickle.dumps(op.partial(ds.gamma[a0:a1], a0))) for a0, a1 in split]
    assert all(isinstance(p, Stage1Partial) for p in parts)
    rng.shuffle(parts)
    got = op.finish(sum(parts))
    tol = TOL_IN_CORE if engine_name == "opencl" else 1e-12
    _compare(got, want, tol, f"split={split}")
    if len(parts) > 1:
        with pytest.raises(CPIError, match="not exactly"):
            op.finish(sum(parts[1:]))
    with pytest.raises(CPIError, match="not exactly"):
        op.finish(sum(parts) + parts[0])


def test_cli_memory_budget_streams_and_reports_the_plan(rng, tmp_path):
    """``cpi-cl refocus --memory-budget`` on a chunked HDF5 file: the plan is printed with
    --json and -v, the stack equals the in-core run's."""
    import json
    import subprocess
    import sys

    from cpi_cl.volumes.stack import load_stack_npz

    g = rng.normal(size=(9, 8, 7, 10)).astype(np.float32) + 1
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=g, chunks=(2, 8, 7, 10))
        f.create_dataset("pitch_a", data=[0.2, 0.2])
        f.create_dataset("pitch_b", data=[0.2, 0.2])
    flags = ["--optics", "arbitrary-planes", "--f", "100", "--za", "210", "--zb", "190",
             "--z", "193,195,197", "--aperture", "1.0"]

    def run(*extra):
        out = tmp_path / f"s{len(extra)}.npz"
        proc = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "refocus", str(path),
                               "-o", str(out), *flags, *extra], capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout, load_stack_npz(out)

    out, whole = run("--json")
    plan = json.loads(out)["memory"]
    assert plan["in_core"] is True and plan["budget_source"] != "given"
    budget = str(int(0.6 * plan["peak_bytes"]))
    out, streamed = run("--json", "--memory-budget", budget)
    memory = json.loads(out)["memory"]
    assert memory["budget"] == int(budget) and memory["budget_source"] == "given"
    assert memory["in_core"] is False and memory["n_slabs"] > 1
    for a, b in zip(streamed.planes, whole.planes, strict=True):
        assert rel_err(a.image, b.image) <= TOL_IN_CORE
    out, _ = run("-v", "--memory-budget", budget, "--quiet")
    assert "(given)" in out and "slabs of" in out
    proc = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "refocus", str(path),
                           "-o", str(tmp_path / "x.npz"), *flags, "--memory-budget", "lots"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "cannot read memory size" in proc.stderr


class _CountingLazyGamma:
    """A lazy Gamma (contract C1) over an array that counts the rows read."""

    is_lazy = True

    def __init__(self, g: np.ndarray, chunk0: int) -> None:
        self.g, self.rows_read = g, 0
        self.shape, self.ndim, self.dtype = g.shape, g.ndim, g.dtype
        self.size, self.nbytes, self.chunks = g.size, g.nbytes, (chunk0, *g.shape[1:])

    def __getitem__(self, key):
        out = np.ascontiguousarray(self.g[key])
        self.rows_read += out.shape[0] if isinstance(key, slice) else 1
        return out

    def sha256(self) -> str:
        from cpi_cl.system.hashing import array_sha256

        return array_sha256(np.ascontiguousarray(self[0 : self.shape[0]]))


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_a_lazy_gamma_is_read_once_for_refocus_and_hash(rng, runtime, four_d):
    """refocus_stack on a lazy Gamma: the provenance digest comes from the refocus's own read
    (each row once), in-core and in slabs aligned to the stored chunks; equal to the digest of
    the array; results equal in-core."""
    from cpi_cl.files.dataset import Dataset
    from cpi_cl.system.hashing import array_sha256

    ds = random_dataset(rng, four_d)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=False)
    want = refocus_stack(ds, plan, OpenCLEngine(runtime))
    for rows in (None, 2):
        lazy = _CountingLazyGamma(ds.gamma, chunk0=2)
        lds = Dataset.create(lazy, ds.pitch_a, ds.pitch_b, ds.offset_a, ds.offset_b)
        got = refocus_stack(lds, plan, OpenCLEngine(runtime, slab_rows=rows))
        assert got.meta["dataset_sha256"] == array_sha256(ds.gamma)
        assert lazy.rows_read == ds.gamma.shape[0], rows
        for a, b in zip(got.planes, want.planes, strict=True):
            assert rel_err(a.image, b.image) <= TOL_IN_CORE
