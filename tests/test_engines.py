"""OpenCL engine vs the float64 reference, and the reference vs an independent interpolator.

Every case draws fresh random Gamma (non-square, unequal pitches, offsets) and random geometry:
coefficients of either sign, each transform or a random (c, d), an aperture cut that removes
part of Gamma, correction on or off, linear or nearest interpolation.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.errors import GeometryError
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import Orientation, plan_from_coefficients
from cpi_cl.model.planes import aperture_mask, plan_layouts
from cpi_cl.refocus import refocus_stack
from tests.helpers import rel_err

TRANSFORMS = ("aperture", "rotation", "shear-a", "shear-b", "random")


def random_dataset(rng, four_d: bool) -> Dataset:
    lo, hi = (4, 11) if four_d else (5, 70)
    shape = tuple(int(n) for n in rng.integers(lo, hi, size=4 if four_d else 2))
    gamma = rng.normal(size=shape).astype(np.float32) + np.float32(rng.uniform(-0.5, 1.0))
    return Dataset.create(
        gamma,
        pitch_a=tuple(rng.uniform(0.05, 0.4, size=2)),
        pitch_b=tuple(rng.uniform(0.05, 0.4, size=2)),
        offset_a=tuple(rng.normal(0, 0.2, size=2)),
        offset_b=tuple(rng.normal(0, 0.2, size=2)),
    )


def _aperture_radius(ds: Dataset, p1: float, p2: float, rng) -> float:
    u = [
        abs(p1 * ds.axis_a(ax).centres()[:, None] + p2 * ds.axis_b(ax).centres()[None, :]).max()
        for ax in (("x", "y") if ds.four_d else ("x",))
    ]
    return float(rng.uniform(0.4, 0.9) * min(u))


def random_plan(
    rng,
    ds: Dataset,
    *,
    n_planes=3,
    kind="generic",
    with_aperture=None,
    interpolation=None,
    correction=None,
):
    """A random plan for ``ds``; ``kind``: generic, focus-a (beta=0), focus-b (alpha=0),
    defocused (|beta| >> |alpha| or the reverse)."""
    while True:
        alpha = rng.uniform(0.1, 1.5, n_planes) * rng.choice([-1, 1], n_planes)
        beta = rng.uniform(0.1, 1.5, n_planes) * rng.choice([-1, 1], n_planes)
        if kind == "focus-a":
            beta[:] = 0.0
        elif kind == "focus-b":
            alpha[:] = 0.0
        elif kind == "defocused":
            alpha *= 0.03
        p = tuple(rng.uniform(0.5, 3.0, 2) * rng.choice([-1, 1], 2))
        transform = rng.choice(TRANSFORMS)
        if transform == "random":
            transform = tuple(rng.normal(size=2))
        ap = rng.random() < 0.5 if with_aperture is None else with_aperture
        try:
            plan = plan_from_coefficients(
                alpha,
                beta,
                transform=transform if isinstance(transform, tuple) else str(transform),
                p=p,
                aperture_radius=_aperture_radius(ds, *p, rng) if ap else None,
                orientation=Orientation(flip_b=("y",) if rng.random() < 0.5 else ()),
                four_d=ds.four_d,
                interpolation=interpolation or str(rng.choice(["linear", "nearest"])),
                correction=bool(rng.random() < 0.5) if correction is None else correction,
            )
            layouts = plan_layouts(ds, plan)  # valid for every plane (e.g. not singular)
        except GeometryError:
            continue
        # the float64 yardsticks visit every sample of the rectangular grid: a rare draw (about
        # 1 in 100 in 4D) has 10^8-10^9 of them, minutes of reference time and, for the SciPy
        # check, tens of GB; draw again
        if max(_grid_samples(lay) for lay in layouts) <= MAX_REFERENCE_SAMPLES:
            return plan


#: samples of one plane's (x, t[, y, t_y]) grid that a random test plan may have
MAX_REFERENCE_SAMPLES = 4_000_000


def _grid_samples(layout) -> int:
    n = layout.gx.n_x * layout.gx.n_t
    return n if layout.gy is None else n * layout.gy.n_x * layout.gy.n_t


def _describe(plan) -> str:
    s = plan.planes[0]
    return (
        f"x={s.x} y={s.y} aperture={plan.aperture} interp={plan.interpolation} "
        f"correction={plan.correction}"
    )


@pytest.fixture(scope="module", params=["blocks", "lanes"])
def engine(runtime, request):
    """Both stage-1 kernels: float16 blocks (chosen on CPUs) and one column per work-item
    (chosen on GPUs); each must match the reference on this device."""
    return OpenCLEngine(runtime, stage1=request.param)


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
@pytest.mark.parametrize("kind", ["generic", "focus-a", "focus-b", "defocused"])
def test_opencl_matches_reference(rng, engine, four_d, kind):
    for _ in range(4 if four_d else 6):
        ds = random_dataset(rng, four_d)
        plan = random_plan(rng, ds, kind=kind)
        ref = refocus_stack(ds, plan, "reference")
        out = refocus_stack(ds, plan, engine)
        for r, o in zip(ref.planes, out.planes, strict=True):
            assert o.image.shape == r.image.shape
            np.testing.assert_array_equal(o.x, r.x)
            assert rel_err(o.image, r.image) <= 1e-5, _describe(plan)


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
@pytest.mark.parametrize("aperture", [False, True], ids=["full", "aperture"])
@pytest.mark.parametrize("correction", [False, True], ids=["raw", "corrected"])
def test_opencl_matches_reference_each_option(rng, engine, four_d, aperture, correction):
    ds = random_dataset(rng, four_d)
    plan = random_plan(
        rng, ds, with_aperture=aperture, correction=correction, interpolation="linear"
    )
    ref = refocus_stack(ds, plan, "reference")
    out = refocus_stack(ds, plan, engine)
    for r, o in zip(ref.planes, out.planes, strict=True):
        assert rel_err(o.image, r.image) <= 1e-5, _describe(plan)


def _direct_refocus_scipy(ds: Dataset, layout, gamma: np.ndarray) -> np.ndarray:
    """Eq. (17) with scipy's RegularGridInterpolator (linear, zero outside the pixel centres)."""
    axes = (
        [
            ds.axis_a("y").centres(),
            ds.axis_a("x").centres(),
            ds.axis_b("y").centres(),
            ds.axis_b("x").centres(),
        ]
        if ds.four_d
        else [ds.axis_a("x").centres(), ds.axis_b("x").centres()]
    )
    interp = RegularGridInterpolator(
        axes, gamma.astype(np.float64), bounds_error=False, fill_value=0.0
    )
    gx, gy = layout.gx, layout.gy
    if gy is None:
        x, t = np.meshgrid(gx.x, gx.t, indexing="ij")
        pts = np.stack([gx.a[0, 0] * x + gx.a[0, 1] * t, gx.a[1, 0] * x + gx.a[1, 1] * t], -1)
        return interp(pts).sum(axis=1)
    y, x, ty, tx = np.meshgrid(gy.x, gx.x, gy.t, gx.t, indexing="ij")
    pts = np.stack(
        [
            gy.a[0, 0] * y + gy.a[0, 1] * ty,
            gx.a[0, 0] * x + gx.a[0, 1] * tx,
            gy.a[1, 0] * y + gy.a[1, 1] * ty,
            gx.a[1, 0] * x + gx.a[1, 1] * tx,
        ],
        -1,
    )
    return interp(pts).sum(axis=(2, 3))


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_reference_matches_independent_interpolator(rng, four_d):
    """The yardstick itself, against scipy on generic geometry (no samples on pixel edges)."""
    for _ in range(3):
        ds = random_dataset(rng, four_d)
        plan = random_plan(rng, ds, interpolation="linear", correction=False, n_planes=2)
        ref = refocus_stack(ds, plan, "reference")
        g = ds.gamma
        if plan.aperture is not None:
            g = np.where(aperture_mask(ds, plan.aperture), g, 0)
        for lay, r in zip(plan_layouts(ds, plan), ref.planes, strict=True):
            assert rel_err(r.image, _direct_refocus_scipy(ds, lay, g)) <= 1e-12


def test_aperture_mask_is_a_disk_in_4d(rng):
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, with_aperture=True)
    ap = plan.aperture
    m = aperture_mask(ds, ap)
    ya, xa, yb, xb = np.meshgrid(
        *(d.centres() for d in (ds.axis_a("y"), ds.axis_a("x"), ds.axis_b("y"), ds.axis_b("x"))),
        indexing="ij",
    )
    u = ap.p1_x * xa + ap.p2_x * xb
    v = ap.p1_y * ya + ap.p2_y * yb
    r = np.hypot(u, v)
    far = np.abs(r - ap.radius) > 1e-9 * ap.radius
    np.testing.assert_array_equal(m[far], (r <= ap.radius)[far])
    assert 0 < m.mean() < 1


def test_small_batches_give_the_same_stack(rng, runtime):
    """The stage-1 intermediate split into many batches changes nothing."""
    ds = random_dataset(rng, True)
    plan = random_plan(rng, ds, n_planes=5)
    whole = refocus_stack(ds, plan, OpenCLEngine(runtime))
    split = refocus_stack(ds, plan, OpenCLEngine(runtime, h_budget_bytes=1))
    for a, b in zip(whole.planes, split.planes, strict=True):
        np.testing.assert_array_equal(a.image, b.image)


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_progress_per_plane_and_an_exception_from_it_stops_the_run(rng, runtime, four_d):
    """Progress comes once per plane, in order, even when planes share a pass over gamma; an
    exception raised from the callback (how the service cancels) stops at that plane."""
    ds = random_dataset(rng, four_d)
    plan = random_plan(rng, ds, n_planes=6, with_aperture=True, correction=True)
    seen = []
    refocus_stack(ds, plan, OpenCLEngine(runtime), progress=lambda d, t: seen.append((d, t)))
    assert seen == [(k, 6) for k in range(1, 7)]

    class Stop(Exception):
        pass

    calls = []

    def cancel_at_two(done, total):
        calls.append(done)
        if done == 2:
            raise Stop

    with pytest.raises(Stop):
        refocus_stack(ds, plan, OpenCLEngine(runtime), progress=cancel_at_two)
    assert calls == [1, 2]
