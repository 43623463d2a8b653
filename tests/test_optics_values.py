"""The optics models against values worked out by hand from the paper's formulas (never from
cpi_cl.model.optics itself): alpha, beta (eq. 3, App. A.1-A.2), the aperture coefficients p1, p2
(eqs. 15-16) and the second row (c, d) of B (Sec. 3.2.2, Fig. 2), per axis, with each arm
mirrored along x, y or both.

Paper: ../shared/paper/refocusing-algorithm-for-cpi.md; conventions: ../shared/design/
cpi-notes.md (sec. 2: the Fig. 1/3 fixture f = 100, za = 210, zb = 190, z = 195 gives
alpha = 0.275, beta = 0.675, p1 = -10.45, p2 = 9.45; mirroring an arm flips the sign of the
coefficients that multiply that detector's coordinates on that axis, "beta_y = -beta_x").
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cpi_cl.model.optics import (
    ArbitraryPlanes,
    CorrelationLightFieldMicroscope,
    Orientation,
    plan_from_coefficients,
    plan_from_model,
)

EXACT = {"rel": 1e-12, "abs": 1e-12}

# --- App. A.2, CPI between arbitrary planes: f = 100, za = 210, zb = 190, object at z = 195 ----
# M_i = f / (z_i - f)                                        (eq. A2)
M_A = 100 / (210 - 100)  # = 10/11
M_B = 100 / (190 - 100)  # = 10/9
# alpha = (z - zb) / (za - zb) / M_A, beta = -(z - za) / (za - zb) / M_B    (App. A.2)
ALPHA = (195 - 190) / (210 - 190) / M_A  # = 0.25 * 1.1 = 0.275
BETA = -(195 - 210) / (210 - 190) / M_B  # = 0.75 * 0.9 = 0.675
# the aperture is the lens, at z = 0: p1 = alpha(0), p2 = beta(0)    (cpi-notes sec. 2)
P1 = (0 - 190) / (210 - 190) / M_A  # = -9.5 * 1.1 = -10.45
P2 = -(0 - 210) / (210 - 190) / M_B  # = 10.5 * 0.9 = 9.45


def test_the_hand_values_are_the_papers_fixture():
    """The arithmetic above reproduces the numbers printed for Fig. 1/3."""
    assert (ALPHA, BETA, P1, P2) == pytest.approx((0.275, 0.675, -10.45, 9.45), **EXACT)


def axis(plane_axis) -> tuple[float, float, float, float]:
    return plane_axis.alpha, plane_axis.beta, plane_axis.c, plane_axis.d


@pytest.mark.parametrize(
    ("flip_a", "flip_b", "sign_ax", "sign_bx", "sign_ay", "sign_by"),
    [
        ((), (), 1, 1, 1, 1),
        ((), ("y",), 1, 1, 1, -1),  # the usual mirrored D_B arm
        (("x",), (), -1, 1, 1, 1),
        (("y",), ("x",), 1, -1, -1, 1),
        (("x", "y"), ("x", "y"), -1, -1, -1, -1),
    ],
)
def test_arbitrary_planes_per_axis_with_mirrored_arms(flip_a, flip_b, sign_ax, sign_bx,
                                                      sign_ay, sign_by):
    """B = [[alpha, beta], [p1, p2]] per axis (aperture transform, c = p1, d = p2, Sec. 3.2.2)
    and the aperture cut |p1 x_a + p2 x_b| <= l (eqs. 15-16), where mirroring D_A along an
    axis negates that axis's alpha and p1, mirroring D_B its beta and p2."""
    plan = plan_from_model(ArbitraryPlanes(100.0, 210.0, 190.0), [195.0], transform="aperture",
                           aperture_radius=50.0, orientation=Orientation(flip_a, flip_b))
    (plane,) = plan.planes
    assert plane.z == 195.0
    assert axis(plane.x) == pytest.approx(
        (sign_ax * 0.275, sign_bx * 0.675, sign_ax * -10.45, sign_bx * 9.45), **EXACT)
    assert axis(plane.y) == pytest.approx(
        (sign_ay * 0.275, sign_by * 0.675, sign_ay * -10.45, sign_by * 9.45), **EXACT)
    ap = plan.aperture
    assert ap.radius == 50.0
    assert (ap.p1_x, ap.p2_x, ap.p1_y, ap.p2_y) == pytest.approx(
        (sign_ax * -10.45, sign_bx * 9.45, sign_ay * -10.45, sign_by * 9.45), **EXACT)


def test_flip_b_y_mirrors_only_the_y_coefficients_of_d_b():
    """The case a one-letter slip (x signs for y) got past the tests: with --flip-b y,
    p2_y = -p2_x = -9.45 and beta_y = -beta_x = -0.675, everything else as unmirrored."""
    plan = plan_from_model(ArbitraryPlanes(100.0, 210.0, 190.0), [195.0], aperture_radius=50.0,
                           orientation=Orientation(flip_b=("y",)))
    ap = plan.aperture
    assert ap.p2_x == pytest.approx(9.45, **EXACT)
    assert ap.p2_y == pytest.approx(-9.45, **EXACT)
    assert ap.p1_x == ap.p1_y == pytest.approx(-10.45, **EXACT)
    assert plan.planes[0].y.beta == pytest.approx(-0.675, **EXACT)
    assert plan.planes[0].y.d == pytest.approx(-9.45, **EXACT)


def test_a_second_arbitrary_setup_and_several_planes():
    """f = 50, za = 120, zb = 80: M_A = 50/70, M_B = 50/30; planes z = 80 (focused on D_B:
    alpha = 0), 100 and 120 (focused on D_A: beta = 0)."""
    m_a, m_b = 50 / (120 - 50), 50 / (80 - 50)  # eq. A2
    # alpha = c/M_A, beta = (1 - c)/M_B, c = (z - zb)/(za - zb) = (z - 80)/40    (App. A.2)
    want = {80.0: (0 / m_a, 1 / m_b), 100.0: (0.5 / m_a, 0.5 / m_b), 120.0: (1 / m_a, 0 / m_b)}
    assert want[100.0] == pytest.approx((0.7, 0.3), **EXACT)  # 0.5 * 1.4, 0.5 * 0.6
    p1, p2 = (0 - 80) / 40 / m_a, (1 - (0 - 80) / 40) / m_b  # c(0) = -2: -2.8, 1.8
    assert (p1, p2) == pytest.approx((-2.8, 1.8), **EXACT)
    plan = plan_from_model(ArbitraryPlanes(50.0, 120.0, 80.0), [80.0, 100.0, 120.0],
                           aperture_radius=10.0, orientation=Orientation(flip_b=("y",)))
    for plane in plan.planes:
        a, b = want[plane.z]
        assert axis(plane.x) == pytest.approx((a, b, p1, p2), **EXACT)
        assert axis(plane.y) == pytest.approx((a, -b, p1, -p2), **EXACT)
    ap = plan.aperture
    assert (ap.p1_x, ap.p2_x, ap.p1_y, ap.p2_y) == pytest.approx((p1, p2, p1, -p2), **EXACT)


@pytest.mark.parametrize(("flip_a", "flip_b"), [((), ()), ((), ("y",)), (("x",), ("x", "y"))])
def test_clm_per_axis(flip_a, flip_b):
    """App. A.1 with the authors' microscope (cpi-notes sec. 3): f = 30, M_A = 4.2, M_B = 0.32;
    alpha = -(z/f)/M_A, beta = (1 - z/f)/M_B, (p1, p2) = (0, 1/M_B)."""
    z = 28.0
    alpha = -(28 / 30) / 4.2  # = -2/9
    beta = (1 - 28 / 30) / 0.32  # = 5/24
    p1, p2 = 0.0, 1 / 0.32  # = 3.125
    assert (alpha, beta, p2) == pytest.approx((-2 / 9, 5 / 24, 3.125), **EXACT)
    o = Orientation(flip_a, flip_b)
    plan = plan_from_model(CorrelationLightFieldMicroscope(30.0, 4.2, 0.32), [z],
                           aperture_radius=2.0, orientation=o)
    (plane,) = plan.planes
    for name, got in (("x", plane.x), ("y", plane.y)):
        sa = -1 if name in flip_a else 1
        sb = -1 if name in flip_b else 1
        assert axis(got) == pytest.approx((sa * alpha, sb * beta, sa * p1, sb * p2), **EXACT)
    sby = -1 if "y" in flip_b else 1
    sbx = -1 if "x" in flip_b else 1
    ap = plan.aperture
    assert (ap.p1_x, ap.p2_x, ap.p1_y, ap.p2_y) == pytest.approx(
        (0.0, sbx * 3.125, 0.0, sby * 3.125), **EXACT)


def test_clm_at_focus_is_the_microscope():
    """At z = f, beta = 0 and alpha = -1/M_A: the CLM image is the microscope's (App. A.1)."""
    (plane,) = plan_from_model(CorrelationLightFieldMicroscope(30.0, 4.2, 0.32), [30.0],
                               transform="shear-a").planes
    assert axis(plane.x) == pytest.approx((-1 / 4.2, 0.0, 0.0, 1.0), **EXACT)


def test_explicit_coefficients_with_p_and_mirrored_arms():
    """Explicit alpha, beta, (p1, p2): the same sign rule, on x for D_B and on y for D_A."""
    plan = plan_from_coefficients([0.3], [-0.2], transform="aperture", aperture_radius=5.0,
                                  p=(1.5, 2.0), orientation=Orientation(("y",), ("x",)))
    (plane,) = plan.planes
    assert axis(plane.x) == pytest.approx((0.3, 0.2, 1.5, -2.0), **EXACT)
    assert axis(plane.y) == pytest.approx((-0.3, -0.2, -1.5, 2.0), **EXACT)
    ap = plan.aperture
    assert (ap.p1_x, ap.p2_x, ap.p1_y, ap.p2_y) == pytest.approx((1.5, -2.0, -1.5, 2.0), **EXACT)


def test_two_d_plans_have_no_y():
    plan = plan_from_model(ArbitraryPlanes(100.0, 210.0, 190.0), [195.0], aperture_radius=50.0,
                           orientation=Orientation(flip_b=("y",)), four_d=False)
    assert plan.planes[0].y is None
    assert (plan.aperture.p1_x, plan.aperture.p2_x) == pytest.approx((-10.45, 9.45), **EXACT)
    assert plan.aperture.p1_y is None and plan.aperture.p2_y is None


def test_the_transforms_of_fig_2():
    """Fig. 2 and cpi-notes sec. 2: at the Fig. 1/3 plane the refocusing matrices A = B^-1 of
    the shears along D_A ((c, d) = (0, 1)) and D_B ((1, 0)), and of the aperture transform
    ((p1, p2)), printed to 2-3 digits; the rotation's second row is (-beta, alpha)/|(alpha,
    beta)| (Sec. 3.2.2)."""
    model = ArbitraryPlanes(100.0, 210.0, 190.0)

    def a_matrix(transform) -> np.ndarray:
        (plane,) = plan_from_model(model, [195.0], transform=transform).planes
        return np.linalg.inv(plane.x.matrix())

    np.testing.assert_allclose(a_matrix("shear-a"), [[3.64, -2.45], [0, 1]], atol=0.006)
    np.testing.assert_allclose(a_matrix("shear-b"), [[0, 1], [1.48, -0.41]], atol=0.006)
    np.testing.assert_allclose(a_matrix("aperture"), [[0.98, -0.069], [1.08, 0.028]],
                               atol=0.006)
    # by hand: |(0.275, 0.675)| = sqrt(0.075625 + 0.455625) = sqrt(0.53125)
    n = math.sqrt(0.53125)
    (plane,) = plan_from_model(model, [195.0], transform="rotation",
                               orientation=Orientation(flip_b=("y",))).planes
    assert axis(plane.x) == pytest.approx((0.275, 0.675, -0.675 / n, 0.275 / n), **EXACT)
    assert axis(plane.y) == pytest.approx((0.275, -0.675, 0.675 / n, 0.275 / n), **EXACT)
