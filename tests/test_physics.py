"""Physical ground truth: refocusing resolves objects at their own z (simulated per eq. 3)."""

from __future__ import annotations

import numpy as np
import pytest

from cpi_cl.model.optics import Aperture, ArbitraryPlanes, plan_from_coefficients, plan_from_model
from cpi_cl.refocus import refocus_stack
from cpi_cl.scenes.demo import MODEL as DEMO_MODEL
from cpi_cl.scenes.demo import SCENE_Z, demo_dataset, demo_plan
from cpi_cl.scenes.simulate import Layer, gaussian_slits, simulate
from tests.helpers import rel_err

FIG1 = ArbitraryPlanes(f=100.0, za=210.0, zb=190.0)
P1, P2 = FIG1.aperture_coefficients()


def fig1_dataset(four_d: bool = False):
    """Fig. 1: 200 um gaussian slits 1 mm apart at z = 195 mm, lens radius 50 mm, 50-pixel
    detectors (0.2 mm pitch, so that several slits fit the field of view)."""
    slits = gaussian_slits(width=0.2, spacing=1.0, count=5)
    if four_d:
        ap = Aperture(50.0, P1, P2, P1, P2)
        return simulate(
            [Layer(slits, *FIG1.coefficients(195.0))],
            (24, 24),
            (24, 24),
            0.4,
            0.4,
            aperture=ap,
            supersample=2,
        )
    ap = Aperture(50.0, P1, P2)
    return simulate(
        [Layer(slits, *FIG1.coefficients(195.0))],
        (50,),
        (50,),
        0.2,
        0.2,
        aperture=ap,
        supersample=4,
    )


def slit_visibility(image: np.ndarray, x: np.ndarray) -> float:
    """(peak - valley) / (peak + valley) at the three inner slits and the valleys between."""
    peaks = np.interp([-1.0, 0.0, 1.0], x, image).mean()
    valleys = np.interp([-1.5, -0.5, 0.5, 1.5], x, image).mean()
    return float((peaks - valleys) / (peaks + valleys))


def test_fig1_slits_resolved_only_at_their_plane():
    ds = fig1_dataset()
    z = [185.0, 190.0, 195.0, 200.0, 205.0]
    stack = refocus_stack(ds, plan_from_model(FIG1, z, aperture_radius=50.0, four_d=False))
    vis = {p.z: slit_visibility(p.image, p.x) for p in stack.planes}
    assert vis[195.0] > 0.9, vis
    for zi in (185.0, 190.0, 200.0, 205.0):
        assert abs(vis[zi]) < 0.35, vis
    # the two conventional images (in focus on D_A, z = 210, or D_B, z = 190) do not resolve them
    for image, pitch, coef in (
        (ds.gamma.sum(axis=1), 0.2, FIG1.coefficients(210.0)[0]),
        (ds.gamma.sum(axis=0), 0.2, FIG1.coefficients(190.0)[1]),
    ):
        x = (np.arange(50) - 24.5) * pitch * coef
        order = np.argsort(x)
        assert abs(slit_visibility(image[order], x[order])) < 0.35


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_three_transforms_of_fig2_refocus_the_same_image(four_d):
    """Rotation, shear along D_A, shear along D_B and the aperture transform (Fig. 2, 3) give
    the same refocused image up to discretisation."""
    ds = fig1_dataset(four_d)
    images = {}
    for transform in ("aperture", "rotation", "shear-a", "shear-b"):
        plan = plan_from_model(FIG1, [195.0], transform=transform, four_d=four_d)
        images[transform] = refocus_stack(ds, plan).planes[0].image
    bound = 0.06 if four_d else 0.03
    for transform in ("rotation", "shear-a", "shear-b"):
        assert rel_err(images[transform], images["aperture"]) < bound, transform
    if not four_d:
        assert slit_visibility(images["shear-b"], refocus_stack(ds, plan).planes[0].x) > 0.9


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_point_density_rule_keeps_the_total(four_d):
    """Without correction a plane's total is about Gamma's total (Sec. 3.3)."""
    ds = fig1_dataset(four_d)
    plan = plan_from_model(FIG1, [192.0, 195.0, 198.0], four_d=four_d, correction=False)
    for p in refocus_stack(ds, plan).planes:
        assert p.image.sum() == pytest.approx(
            float(ds.gamma.sum()), rel=0.03 if not four_d else 0.1
        )


def test_two_object_scene_each_contrast_peaks_at_its_own_z():
    ds = demo_dataset(40, pitch=0.24)
    z = np.arange(189.0, 203.5, 1.0)
    stack = refocus_stack(ds, demo_plan(z))

    def contrast(p, xlo, xhi):
        sel = (p.x >= xlo) & (p.x <= xhi)
        region = p.image[:, sel][(p.y >= -2.0) & (p.y <= 2.0)]
        return float(region.std() / abs(region.mean()))

    slits = [contrast(p, -3.2, -0.4) for p in stack.planes]
    discs = [contrast(p, 0.6, 2.6) for p in stack.planes]
    assert abs(z[int(np.argmax(slits))] - SCENE_Z[0]) <= 1.0, slits
    assert abs(z[int(np.argmax(discs))] - SCENE_Z[1]) <= 1.0, discs


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_pseudo_ghost_identity(rng, four_d):
    """The plane in focus on D_A (beta = 0) is Gamma summed over r_b (cpi-notes Sec. 2)."""
    shape = (9, 11, 7, 8) if four_d else (23, 17)
    from cpi_cl.files.dataset import Dataset

    ds = Dataset.create(
        rng.normal(size=shape).astype(np.float32) + 1,
        (0.3, 0.2),
        (0.25, 0.15),
        offset_a=(0.1, -0.2),
        offset_b=(0.3, 0.05),
    )
    alpha = float(rng.uniform(0.2, 2.0))
    plan = plan_from_coefficients(
        [alpha], [0.0], transform="shear-a", four_d=four_d, correction=False
    )
    image = refocus_stack(ds, plan).planes[0].image
    expected = ds.gamma.astype(np.float64).sum(axis=(2, 3) if four_d else 1)
    assert image.shape == expected.shape
    assert rel_err(image, expected) < 1e-6


def test_demo_plane_coordinates_are_physical():
    """The demo's slit layer at z = 193 lands where the simulation put it (x = -1.6 mm)."""
    ds = demo_dataset(40, pitch=0.24)
    plane = refocus_stack(ds, demo_plan(np.array([SCENE_Z[0]]))).planes[0]
    assert DEMO_MODEL.coefficients(SCENE_Z[0])[0] == pytest.approx(plane.alpha)
    profile = plane.image[np.abs(plane.y) < 0.5].mean(axis=0)
    inside = (plane.x > -3.2) & (plane.x < 0.0)
    peaks = plane.x[inside][np.argsort(profile[inside])[-3:]]
    # three slits at -2.6, -1.6, -0.6 (1 mm apart); the brightest samples sit near them
    assert np.min(np.abs(peaks[:, None] - np.array([-2.6, -1.6, -0.6])), axis=1).max() < 0.3
