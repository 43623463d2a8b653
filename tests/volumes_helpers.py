"""Builders shared by the tests/test_volumes_*.py files: synthetic stacks with an analytic
ground truth, and a simulated two-object CPI scene with known depths."""

from __future__ import annotations

import numpy as np

from cpi_cl.volumes.stack import Plane, Stack

#: provenance of the synthetic stacks; their lengths are in mm, and they say so
META = {"software": "cpi-cl test", "engine": "reference", "device": "none", "correction": True,
        "dataset_sha256": "0" * 64, "aperture_radius": None, "optics_f": 100.0, "unit": "mm"}


def field(x: np.ndarray, y: np.ndarray, z: float) -> np.ndarray:
    """A bilinear function of (x, y) per z: bilinear resampling reproduces it exactly."""
    return 2.0 + 0.3 * x - 0.2 * y + 0.05 * x * y + 0.01 * (z - 190.0)


def analytic_stack(rng: np.random.Generator, n: int = 5, z0: float = 190.0, dz: float = 0.5,
                   order: str = "shuffled") -> Stack:
    """Planes of different sizes, pitches and centres sampling :func:`field` (float32)."""
    planes = []
    for k in range(n):
        z = z0 + k * dz
        nx, ny = int(rng.integers(9, 30)), int(rng.integers(9, 30))
        dx, dy = float(rng.uniform(0.08, 0.2)), float(rng.uniform(0.08, 0.2))
        cx, cy = float(rng.normal(0, 0.2)), float(rng.normal(0, 0.2))
        x = cx + (np.arange(nx) - (nx - 1) / 2) * dx
        y = cy + (np.arange(ny) - (ny - 1) / 2) * dy
        img = field(x[None, :], y[:, None], z).astype(np.float32)
        coeffs = {"x": {"alpha": 0.1 * k, "beta": 0.9, "c": 0.0, "d": 1.0},
                  "y": {"alpha": 0.1 * k, "beta": -0.9, "c": 0.0, "d": -1.0}}
        planes.append(Plane(z=z, alpha=0.1 * k, beta=0.9, image=img, x=x, y=y,
                            coefficients=coeffs))
    if order == "shuffled":
        planes = [planes[i] for i in rng.permutation(n)]
    return Stack(planes, dict(META))


def random_stack(rng: np.random.Generator, n: int = 4, four_d: bool = True) -> Stack:
    """Random float32 planes (full mantissas) of different shapes, regular z."""
    planes = []
    for k in range(n):
        nx = int(rng.integers(5, 40))
        x = -1.0 + np.arange(nx) * float(rng.uniform(0.05, 0.3))
        if four_d:
            ny = int(rng.integers(5, 40))
            y = -2.0 + np.arange(ny) * float(rng.uniform(0.05, 0.3))
            img = rng.normal(size=(ny, nx)).astype(np.float32)
        else:
            y, img = None, rng.normal(size=nx).astype(np.float32)
        planes.append(Plane(z=195.0 - k, alpha=float(rng.normal()), beta=float(rng.normal()),
                            image=img, x=x, y=y, coefficients={"x": {"alpha": 1.5}}))
    return Stack(planes, dict(META))


def assert_same_planes(a: Stack, b: Stack, exact_coords: bool = False) -> None:
    """Planes of ``b`` equal those of ``a`` sorted by z: bit-identical pixels, same z/alpha/
    beta/coefficients; coordinates exact or to 1e-12 (rebuilt from x0 + k * dx)."""
    ref = sorted(a.planes, key=lambda p: p.z)
    assert len(ref) == len(b.planes)
    for p, q in zip(ref, b.planes, strict=True):
        assert q.image.dtype == np.float32
        assert np.array_equal(np.asarray(p.image, dtype=np.float32), q.image)
        assert (q.z, q.alpha, q.beta) == (p.z, p.alpha, p.beta)
        assert q.coefficients == p.coefficients
        for c, d in ((p.x, q.x), (p.y, q.y)):
            if c is None:
                assert d is None
            elif exact_coords:
                assert np.array_equal(c, d)
            else:
                np.testing.assert_allclose(d, c, rtol=0, atol=1e-12)


def two_object_scene(n: int = 40):
    """A CPI scene (the demo's optics) with gaussian slits at z = 193 around x = -1.6 and
    two discs (r = 0.35) at z = 199 at (1.6, 1.1) and (1.2, -1.0); returns
    ``(dataset, plan, objects)`` with ``objects = [(z_true, mask(x, y)), ...]``."""
    from cpi_cl.scenes.demo import MODEL, ORIENTATION, demo_plan
    from cpi_cl.scenes.simulate import Layer, dots, gaussian_slits, shifted, simulate

    slits = shifted(gaussian_slits(width=0.25, spacing=1.0, count=3), dx=-1.6)
    discs_at = ((1.6, 1.1), (1.2, -1.0))
    discs = dots(radius=0.35, positions=discs_at)
    layers = [Layer(slits, *MODEL.coefficients(193.0), z=193.0),
              Layer(discs, *MODEL.coefficients(199.0), z=199.0)]
    plan = demo_plan()
    ds = simulate(layers, (n, n), (n, n), 0.2, 0.2, aperture=plan.aperture,
                  orientation=ORIENTATION, supersample=1)

    def slit_mask(x, y):
        return (np.abs(x + 1.6) < 1.2) & (np.abs(y) < 2.0)

    def disc_mask(x, y):
        return np.any([(x - px) ** 2 + (y - py) ** 2 < 0.3**2 for px, py in discs_at], axis=0)

    return ds, plan, [(193.0, slit_mask), (199.0, disc_mask)]
