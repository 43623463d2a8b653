"""Geometry against the paper's fixtures (cpi-notes Sec. 2) and brute-force checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cpi_cl.errors import GeometryError
from cpi_cl.model.geometry import (
    AxisCoefficients,
    DetectorAxis,
    axis_grid,
    dt_step,
    dx_step,
    field_of_view,
    integration_extremes,
    inverse_matrix,
    pixel_index_matrix,
    refocusing_matrix,
    t_range_rectangular,
)
from cpi_cl.model.optics import ArbitraryPlanes, CorrelationLightFieldMicroscope, second_row

FIG1 = ArbitraryPlanes(f=100.0, za=210.0, zb=190.0)


def test_fig1_coefficients():
    alpha, beta = FIG1.coefficients(195.0)
    assert alpha == pytest.approx(0.275, abs=1e-12)
    assert beta == pytest.approx(0.675, abs=1e-12)
    p1, p2 = FIG1.aperture_coefficients()
    assert p1 == pytest.approx(-10.45, abs=1e-12)
    assert p2 == pytest.approx(9.45, abs=1e-12)


def test_fig3_refocusing_matrix():
    """A = B^-1 for B = [[0.275, 0.675], [-10.45, 9.45]] (Sec. 3.3)."""
    a = inverse_matrix(refocusing_matrix(0.275, 0.675, -10.45, 9.45))
    np.testing.assert_allclose(a, [[0.98, -0.069], [1.08, 0.028]], atol=0.005)


@pytest.mark.parametrize(
    "transform, expected",
    [("shear-a", [[3.64, -2.45], [0.0, 1.0]]), ("shear-b", [[0.0, 1.0], [1.48, -0.41]])],
)
def test_fig2_shear_matrices(transform, expected):
    alpha, beta = FIG1.coefficients(195.0)
    c, d = second_row(transform, alpha, beta, 0.0, 0.0)
    a = inverse_matrix(refocusing_matrix(alpha, beta, c, d))
    np.testing.assert_allclose(a, expected, atol=0.006)


def test_fig2_rotation_angle():
    """The rotation transform lines up paths of slope -0.41 (theta = -arctan 0.41)."""
    alpha, beta = FIG1.coefficients(195.0)
    c, d = second_row("rotation", alpha, beta, 0.0, 0.0)
    a = inverse_matrix(refocusing_matrix(alpha, beta, c, d))
    # columns of A: the x direction and the t (integration) direction in (x_a, x_b)
    slope = a[1, 1] / a[0, 1]
    assert slope == pytest.approx(-math.tan(math.atan(0.41)), abs=0.005)
    # A is a rotation up to scale: orthogonal columns
    assert abs(a[:, 0] @ a[:, 1]) < 1e-12


def test_clm_coefficients():
    m = CorrelationLightFieldMicroscope(f=30.0, ma=4.2, mb=0.32)
    alpha, beta = m.coefficients(28.0)
    assert alpha == pytest.approx(-(28 / 30) / 4.2)
    assert beta == pytest.approx((1 - 28 / 30) / 0.32)
    assert m.aperture_coefficients() == (0.0, pytest.approx(1 / 0.32))
    # in focus (z = f): beta = 0, the plane of D_A
    assert m.coefficients(30.0)[1] == 0.0


def _random_axes(rng):
    da = DetectorAxis(
        int(rng.integers(5, 40)), float(rng.uniform(0.05, 0.5)), float(rng.normal(0, 0.3))
    )
    db = DetectorAxis(
        int(rng.integers(5, 40)), float(rng.uniform(0.05, 0.5)), float(rng.normal(0, 0.3))
    )
    return da, db


def test_fov_and_t_range_match_rectangle_vertices(rng):
    """Eqs. (4) and (14) equal the spread of x and t over the detector rectangle (App. B)."""
    for _ in range(20):
        da, db = _random_axes(rng)
        alpha, beta, c, d = rng.normal(size=4)
        ea = np.array([-1, 1]) * da.length / 2
        eb = np.array([-1, 1]) * db.length / 2
        xs = [alpha * u + beta * v for u in ea for v in eb]
        ts = [c * u + d * v for u in ea for v in eb]
        assert field_of_view(alpha, beta, da, db) == pytest.approx(max(xs) - min(xs))
        assert t_range_rectangular(c, d, da, db) == pytest.approx(max(ts) - min(ts))


def test_point_density_rule(rng):
    """Eqs. (19)-(21): |A' (0, dt)| = 1 in pixel units and dx * dt = |det B'|."""
    for _ in range(20):
        pa, pb = rng.uniform(0.05, 2.0, size=2)
        alpha, beta, c, d = rng.normal(size=4)
        b = refocusing_matrix(alpha, beta, c, d)
        dx, dt = dx_step(alpha, beta, pa, pb), dt_step(b, pa, pb)
        bp = pixel_index_matrix(b, pa, pb)
        assert dx * dt == pytest.approx(abs(np.linalg.det(bp)))
        assert np.linalg.norm(np.linalg.inv(bp) @ [0.0, dt]) == pytest.approx(1.0)


def test_integration_extremes_brute_force(rng):
    """Eqs. (10)-(12) against a dense walk along each line."""
    for _ in range(10):
        da, db = _random_axes(rng)
        b = refocusing_matrix(*rng.normal(size=4))
        a = inverse_matrix(b)
        x = rng.uniform(-1, 1, size=5) * (abs(b[0, 0]) * da.length + abs(b[0, 1]) * db.length) / 2
        x += b[0, 0] * da.offset + b[0, 1] * db.offset
        lo, hi = integration_extremes(a, x, da, db)
        t = np.linspace(-50, 50, 200001)
        for xi, t_first, t_last in zip(x, lo, hi, strict=True):
            xa = a[0, 0] * xi + a[0, 1] * t
            xb = a[1, 0] * xi + a[1, 1] * t
            inside = (np.abs(xa - da.offset) <= da.length / 2) & (
                np.abs(xb - db.offset) <= db.length / 2
            )
            if inside.any():
                step = t[1] - t[0]
                assert t[inside].min() == pytest.approx(t_first, abs=2 * step)
                assert t[inside].max() == pytest.approx(t_last, abs=2 * step)
            else:
                assert t_first > t_last


def test_focused_on_detector_a_has_a12_zero():
    """beta = 0: A12 = 0 exactly and the D_A bounds do not depend on t (Sec. 3.2.1)."""
    da, db = DetectorAxis(10, 0.2), DetectorAxis(12, 0.3)
    b = refocusing_matrix(0.5, 0.0, 0.0, 1.0)
    a = inverse_matrix(b)
    assert a[0, 1] == 0.0
    lo, hi = integration_extremes(a, np.array([0.0, 0.5 * 0.5 * da.length + 0.01]), da, db)
    assert lo[0] == pytest.approx(-db.length / 2) and hi[0] == pytest.approx(db.length / 2)
    assert lo[1] > hi[1]  # x outside the FOV of D_A: no t at all


def test_singular_and_nonfinite_refused():
    with pytest.raises(GeometryError, match="singular"):
        refocusing_matrix(0.3, 0.6, 0.6, 1.2)
    with pytest.raises(GeometryError, match="singular"):
        refocusing_matrix(0.0, 0.0, 1.0, 0.0)
    with pytest.raises(GeometryError, match="finite"):
        refocusing_matrix(float("nan"), 0.6, 0.0, 1.0)
    # shear along D_A (c, d) = (0, 1) cannot refocus the plane in focus on D_B (alpha = 0)
    with pytest.raises(GeometryError, match="singular"):
        refocusing_matrix(0.0, 0.5, *second_row("shear-a", 0.0, 0.5, 0, 0))


def test_axis_grid_is_centred_and_sized(rng):
    for _ in range(10):
        da, db = _random_axes(rng)
        alpha, beta = rng.normal(size=2)
        co = AxisCoefficients(alpha, beta, *second_row("rotation", alpha, beta, 0, 0))
        g = axis_grid(co, da, db)
        assert g.n_x == math.floor(g.fov / g.dx + 0.5)
        assert g.x.mean() == pytest.approx(alpha * da.offset + beta * db.offset)
        np.testing.assert_allclose(np.diff(g.x), g.dx)
        np.testing.assert_allclose(np.diff(g.t), g.dt)


def test_aperture_grid_spans_radius():
    co = AxisCoefficients(0.275, 0.675, -10.45, 9.45)
    da = db = DetectorAxis(50, 0.2)
    g = axis_grid(co, da, db, aperture_radius=50.0)
    assert g.t_span == 100.0
    assert g.t.mean() == pytest.approx(0.0)
    assert g.n_t == math.floor(100.0 / g.dt + 0.5)
