"""The host engine (NumPy/SciPy float32) against the float64 reference engine, on fresh random
Gamma and geometry (tests/test_engines.py's draws), 2D and 4D: every option, slabs of Gamma vs
in core, partials summed vs apply, a lazy (HDF5) Gamma, the digest of what it read, progress
and cancellation, and the factory. Column blocks of one ``xa`` and two threads make the small
random shapes run the multi-block, multi-thread path."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from cpi_cl.engines import make_engine
from cpi_cl.engines.host import HostEngine
from cpi_cl.files.dataset import load_dataset
from cpi_cl.model.planes import plan_layouts
from cpi_cl.refocus import refocus_stack
from tests.helpers import rel_err
from tests.test_engines import random_dataset, random_plan

#: float32 vs the float64 reference, relative to the image's norm (tests/test_engines.py)
TOL_REFERENCE = 1e-5
#: float32 vs float32 summed in another order (slabs, partials)
TOL_SAME = 1e-6


def _engine(**options) -> HostEngine:
    return HostEngine(threads=2, block_columns=1, **options)


def _compare(got, want, tol: float, what: str) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape, what
        assert rel_err(g, w) <= tol, what


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
@pytest.mark.parametrize("kind", ["generic", "focus-a", "focus-b", "defocused"])
def test_host_matches_reference(rng, four_d, kind):
    for _ in range(3 if four_d else 5):
        ds = random_dataset(rng, four_d)
        plan = random_plan(rng, ds, kind=kind)
        ref = refocus_stack(ds, plan, "reference")
        out = refocus_stack(ds, plan, _engine())
        for r, o in zip(ref.planes, out.planes, strict=True):
            assert o.image.dtype == np.float32 and o.image.shape == r.image.shape
            np.testing.assert_array_equal(o.x, r.x)
            assert rel_err(o.image, r.image) <= TOL_REFERENCE, plan


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
@pytest.mark.parametrize("aperture", [False, True], ids=["full", "aperture"])
@pytest.mark.parametrize("correction", [False, True], ids=["raw", "corrected"])
@pytest.mark.parametrize("interpolation", ["linear", "nearest"])
def test_each_option(rng, four_d, aperture, correction, interpolation):
    ds = random_dataset(rng, four_d)
    plan = random_plan(rng, ds, with_aperture=aperture, correction=correction,
                       interpolation=interpolation)
    layouts = plan_layouts(ds, plan)
    ref = make_engine("reference").refocus(ds, plan, layouts)
    # one thread and whole-width blocks, and many blocks on two threads
    for eng in (HostEngine(threads=1), _engine()):
        _compare(eng.refocus(ds, plan, layouts), ref, TOL_REFERENCE, str(plan.aperture))


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_slabs_match_in_core(rng, four_d):
    """Slabs from a small memory budget, and forced slabs of 1 row and of a random size, all
    read once in order (the digest of the ndarray is the dataset's)."""
    ds = random_dataset(rng, four_d)
    plan = random_plan(rng, ds, n_planes=4, with_aperture=True, correction=True)
    layouts = plan_layouts(ds, plan)
    ref = make_engine("reference").refocus(ds, plan, layouts)
    whole_op = _engine().prepare(ds, plan, layouts)
    assert whole_op.memory.in_core
    whole = whole_op.apply(ds.gamma)
    _compare(whole, ref, TOL_REFERENCE, "in core")
    m = whole_op.memory
    n0 = ds.gamma.shape[0]
    small = _engine(memory_budget=m.fixed_bytes + 2 * m.per_row_bytes).prepare(ds, plan, layouts)
    rows = int(rng.integers(2, max(3, n0)))
    for op in (small, _engine(slab_rows=1).prepare(ds, plan, layouts),
               _engine(slab_rows=rows).prepare(ds, plan, layouts)):
        assert not op.memory.in_core and op.memory.n_slabs > 1, op.memory
        got = op.apply(ds.gamma, sha256=True)
        _compare(got, whole, TOL_SAME, str(op.memory))
        _compare(got, ref, TOL_REFERENCE, str(op.memory))
        assert op.last_sha256 == ds.sha256


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_partials_sum_to_apply(rng, four_d):
    ds = random_dataset(rng, four_d)
    plan = random_plan(rng, ds, n_planes=3, correction=True)
    op = _engine().prepare(ds, plan)
    n0 = ds.gamma.shape[0]
    cuts = sorted({0, n0, *rng.integers(1, n0, size=3).tolist()})
    parts = [op.partial(ds.gamma[a0:a1], a0) for a0, a1 in zip(cuts, cuts[1:], strict=False)]
    assert all(img.dtype == np.float64 for p in parts for img in p.images)
    total = sum(parts[::-1])  # any order
    got = op.finish(total)
    assert all(img.dtype == np.float32 for img in got)
    _compare(got, op.apply(ds.gamma), TOL_SAME, f"cuts {cuts}")
    with pytest.raises(Exception, match="exactly once"):
        op.finish(parts[0] + parts[0])


def test_lazy_gamma(rng, tmp_path):
    """An h5py Dataset (slicing along axis 0) and a lazy HDF5 dataset (ChunkedGamma), in core
    and in slabs: the same images, and the digest of the bytes read is the dataset's."""
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=3, with_aperture=True, correction=True)
    layouts = plan_layouts(ds, plan)
    whole = _engine().refocus(ds, plan, layouts)
    path = tmp_path / "g.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=ds.gamma, chunks=(2, *ds.gamma.shape[1:]))
        f.create_dataset("pitch_a", data=[ds.axis_a("x").pitch, ds.axis_a("y").pitch])
        f.create_dataset("pitch_b", data=[ds.axis_b("x").pitch, ds.axis_b("y").pitch])
    with h5py.File(path, "r") as f:
        for eng in (_engine(), _engine(slab_rows=3)):
            op = eng.prepare(ds, plan, layouts)
            _compare(op.apply(f["gamma"]), whole, TOL_SAME, str(op.memory))
    lazy = load_dataset(path, lazy=True)
    assert lazy.is_lazy
    for eng in (_engine(), _engine(slab_rows=1)):
        op = eng.prepare(ds, plan, layouts)
        _compare(op.apply(lazy.gamma, sha256=True), whole, TOL_SAME, str(op.memory))
        assert op.last_sha256 == ds.sha256


def test_sha256_in_core(rng):
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=2)
    op = _engine().prepare(ds, plan)
    op.apply(ds.gamma)
    assert op.last_sha256 is None
    op.apply(ds.gamma, sha256=True)
    assert op.last_sha256 == ds.sha256


@pytest.mark.parametrize("slab_rows", [None, 1])
def test_progress_and_cancel(rng, slab_rows):
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=5)
    seen = []
    refocus_stack(ds, plan, _engine(slab_rows=slab_rows),
                  progress=lambda d, t: seen.append((d, t)))
    assert seen == [(k, 5) for k in range(1, 6)]

    class Cancelled(Exception):
        pass

    def cancel(done, total):
        raise Cancelled

    with pytest.raises(Cancelled):
        refocus_stack(ds, plan, _engine(slab_rows=slab_rows), progress=cancel)


def test_prepare_keeps_the_operator(rng):
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=2)
    eng = _engine()
    assert eng.last_memory_plan is None
    op = eng.prepare(ds, plan)
    assert eng.prepare(ds, plan) is op
    assert eng.last_memory_plan is op.memory and op.memory.in_core
    assert eng.prepare(ds, plan, memory_budget=1 << 40) is not op
    budget, why = eng.memory_budget_choice()
    assert budget > 0 and why
    assert eng.memory_budget_choice(123) == (123, "given")
    eng.release()
    assert eng.last_memory_plan is None


def test_non_finite_gamma_propagates(rng):
    """As in the OpenCL engine, the operator does not check Gamma (the dataset readers do): a
    NaN that a plane samples comes out as NaN in that plane."""
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=2, with_aperture=False, correction=False)
    op = _engine().prepare(ds, plan)
    g = np.array(ds.gamma)
    g[:] = np.nan
    assert all(np.isnan(img).any() for img in op.apply(g))


def test_make_engine_host_through_refocus_stack(rng):
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=2)
    eng = make_engine("host", memory_budget=1 << 30, threads=2, h_budget_bytes=1 << 20)
    assert isinstance(eng, HostEngine) and eng.threads == 2
    stack = refocus_stack(ds, plan, eng)
    assert stack.meta["engine"] == "host"
    assert stack.meta["device"] == "host CPU (NumPy/SciPy float32, 2 threads)"
    assert stack.meta["device_choice"] == "requested (--engine host)"
    assert stack.meta["dataset_sha256"] == ds.sha256
    ref = refocus_stack(ds, plan, "reference")
    _compare([p.image for p in stack.planes], [p.image for p in ref.planes], TOL_REFERENCE,
             "make_engine")
    assert HostEngine(choice="fallback: why").device_choice() == "fallback: why"
    assert HostEngine(threads=1).device_description().endswith("1 thread)")
