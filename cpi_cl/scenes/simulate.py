"""Simulated CPI datasets: the geometric model of eq. (3) with pixel integration.

For a scene of planar objects at depths ``z_k`` with intensity profiles ``O_k``, the correlation
function in the geometric-optics approximation is (eq. 3, summed over the incoherent layers)

    Gamma(r_a, r_b) = sum_k O_k(alpha_k r_a + beta_k r_b) * P(p1 r_a + p2 r_b) * chi_A * chi_B

with per-axis coefficients (``alpha_x, beta_x`` act on x components, ``alpha_y, beta_y`` on y)
and ``P`` the limiting aperture (a disk of radius ``radius`` in 4D, a slit in 2D). Each pixel
value is the mean over ``supersample`` points per pixel axis (pixel integration).

Object profiles are callables ``O(x)`` (2D gamma) or ``O(x, y)`` (4D), taking float64 arrays
in object-space length units and returning intensities; a few standard ones are provided.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.geometry import DetectorAxis
from cpi_cl.model.optics import NO_FLIP, Aperture, Orientation

Profile = Callable[..., np.ndarray]


# --- object profiles ------------------------------------------------------------------------
def gaussian_slits(
    width: float = 0.2, spacing: float = 1.0, count: int = 3, axis: str = "x"
) -> Profile:
    """``count`` gaussian slits (FWHM ``width``) centred ``spacing`` apart (Fig. 1: 0.2, 1 mm)."""
    sigma = width / (2 * np.sqrt(2 * np.log(2)))
    centres = (np.arange(count) - (count - 1) / 2) * spacing

    def profile(x, y=None):
        u = x if axis == "x" or y is None else y
        return np.exp(-0.5 * ((u[..., None] - centres) / sigma) ** 2).sum(-1)

    return profile


def dots(radius: float = 0.3, positions: Sequence[tuple[float, float]] = ((0.0, 0.0),)) -> Profile:
    """Uniform discs of ``radius`` at ``(x, y)`` positions (4D)."""
    pos = np.asarray(positions, dtype=np.float64)

    def profile(x, y):
        out = np.zeros(np.broadcast_shapes(np.shape(x), np.shape(y)))
        for px, py in pos:
            out += ((x - px) ** 2 + (y - py) ** 2 <= radius**2).astype(np.float64)
        return out

    return profile


def bars(period: float = 1.0, duty: float = 0.5, extent: float = 3.0, axis: str = "x") -> Profile:
    """Square-wave bars of ``period`` inside ``|u| <= extent`` (a resolution target)."""

    def profile(x, y=None):
        u = x if axis == "x" or y is None else y
        v = np.zeros_like(u) if y is None else (y if axis == "x" else x)
        inside = (np.abs(u) <= extent) & (np.abs(v) <= extent)
        return (((u / period) % 1.0) < duty).astype(np.float64) * inside

    return profile


def shifted(profile: Profile, dx: float = 0.0, dy: float = 0.0) -> Profile:
    """``profile`` translated by ``(dx, dy)``."""

    def moved(x, y=None):
        return profile(x - dx) if y is None else profile(x - dx, y - dy)

    return moved


PROFILES = {"slits": gaussian_slits, "dots": dots, "bars": bars}


# --- simulation ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Layer:
    """A planar object: profile and its coefficients (``alpha``/``beta`` before orientation)."""

    profile: Profile
    alpha: float
    beta: float
    z: float | None = None
    weight: float = 1.0


def layers_for_model(model, scene: Sequence[tuple[float, Profile]]) -> list[Layer]:
    """Layers of a scene ``[(z, profile), ...]`` under an optics model."""
    return [Layer(p, *model.coefficients(z), z=z) for z, p in scene]


def _subsample_offsets(n: int) -> np.ndarray:
    return (np.arange(n) + 0.5) / n - 0.5


def simulate(
    layers: Sequence[Layer],
    shape_a: tuple[int, ...],
    shape_b: tuple[int, ...],
    pitch_a: tuple[float, float] | float,
    pitch_b: tuple[float, float] | float,
    *,
    aperture: Aperture | None = None,
    orientation: Orientation = NO_FLIP,
    offset_a: tuple[float, float] = (0.0, 0.0),
    offset_b: tuple[float, float] = (0.0, 0.0),
    supersample: int = 2,
    noise: float = 0.0,
    seed: int | None = 0,
    unit: str | None = None,
) -> Dataset:
    """Simulate Gamma for ``layers`` on detectors of ``shape_a``/``shape_b`` pixels.

    ``shape_*`` is ``(n,)`` for a 2D gamma or ``(ny, nx)`` for 4D. ``aperture`` carries p1, p2
    (already oriented) and the radius. ``noise`` adds gaussian noise of that standard deviation
    relative to Gamma's maximum. ``unit``: the length unit of every length given (pitches,
    offsets, the layers' coordinates), recorded in the dataset (None: unknown).
    """
    if len(shape_a) != len(shape_b) or len(shape_a) not in (1, 2):
        raise CPIError("shape_a and shape_b must both be (n,) or both (ny, nx)")
    if not layers:
        raise CPIError("the scene has no objects")
    if supersample < 1:
        raise CPIError("supersample must be >= 1")
    pa = (pitch_a, pitch_a) if np.isscalar(pitch_a) else tuple(pitch_a)
    pb = (pitch_b, pitch_b) if np.isscalar(pitch_b) else tuple(pitch_b)
    four_d = len(shape_a) == 2
    sub = _subsample_offsets(supersample)
    if four_d:
        gamma = _simulate_4d(
            layers, shape_a, shape_b, pa, pb, offset_a, offset_b, aperture, orientation, sub
        )
    else:
        gamma = _simulate_2d(
            layers,
            shape_a[0],
            shape_b[0],
            pa[1],
            pb[1],
            offset_a[1],
            offset_b[1],
            aperture,
            orientation,
            sub,
        )
    if noise > 0:
        rng = np.random.default_rng(seed)
        gamma += rng.normal(0.0, noise * float(np.abs(gamma).max() or 1.0), gamma.shape)
    return Dataset.create(gamma.astype(np.float32), pa, pb, offset_a, offset_b, unit=unit)


def _centres(n: int, pitch: float, offset: float) -> np.ndarray:
    return DetectorAxis(n, pitch, offset).centres()


def _simulate_2d(layers, na, nb, pa, pb, oa, ob, aperture, orientation, sub):
    sa, sb = orientation.signs("x")
    ua = _centres(na, pa, oa)[:, None]
    ub = _centres(nb, pb, ob)[None, :]
    gamma = np.zeros((na, nb))
    for da in sub:
        for db in sub:
            xa, xb = ua + da * pa, ub + db * pb
            g = sum(ly.weight * ly.profile(sa * ly.alpha * xa + sb * ly.beta * xb) for ly in layers)
            if aperture is not None:
                g = g * (np.abs(aperture.p1_x * xa + aperture.p2_x * xb) <= aperture.radius)
            gamma += g
    return gamma / len(sub) ** 2


def _simulate_4d(layers, shape_a, shape_b, pa, pb, oa, ob, aperture, orientation, sub):
    (nya, nxa), (nyb, nxb) = shape_a, shape_b
    sax, sbx = orientation.signs("x")
    say, sby = orientation.signs("y")
    xa0 = _centres(nxa, pa[1], oa[1])[:, None, None]  # [xa, 1, 1] within one ya slab
    yb0 = _centres(nyb, pb[0], ob[0])[None, :, None]  # [1, yb, 1]
    xb0 = _centres(nxb, pb[1], ob[1])[None, None, :]  # [1, 1, xb]
    ya_all = _centres(nya, pa[0], oa[0])
    gamma = np.zeros((nya, nxa, nyb, nxb))
    n_sub = len(sub) ** 4
    for iy, ya_c in enumerate(ya_all):
        acc = np.zeros((nxa, nyb, nxb))
        for dya in sub:
            ya = ya_c + dya * pa[0]
            for dxa in sub:
                xa = xa0 + dxa * pa[1]
                for dyb in sub:
                    yb = yb0 + dyb * pb[0]
                    for dxb in sub:
                        xb = xb0 + dxb * pb[1]
                        g = 0.0
                        for ly in layers:
                            x = sax * ly.alpha * xa + sbx * ly.beta * xb
                            y = say * ly.alpha * ya + sby * ly.beta * yb
                            g = g + ly.weight * ly.profile(x, y)
                        if aperture is not None:
                            u = aperture.p1_x * xa + aperture.p2_x * xb
                            v = aperture.p1_y * ya + aperture.p2_y * yb
                            g = g * (u * u + v * v <= aperture.radius**2)
                        acc += g
        gamma[iy] = acc / n_sub
    return gamma


def chaotic_frames(rng: np.random.Generator, gamma: np.ndarray, n: int, *, mean: float = 50.0,
                   sigma: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` frames of Gaussian (chaotic-light) intensity fluctuations whose cross-covariance
    between the detectors is ``gamma`` ``[P_A, P_B]`` (pixels flattened in C order):
    ``a = mean + L_A x + e_a``, ``b = mean + L_B x + e_b`` with ``L_A L_B^T = gamma`` (SVD),
    ``x`` a fresh speckle vector per frame and ``e`` independent detector noise of standard
    deviation ``sigma`` (intensity units). Returns float32 ``(a [n, P_A], b [n, P_B])``; the
    correlation of many such frames tends to ``gamma``."""
    u, s, vt = np.linalg.svd(np.asarray(gamma, dtype=np.float64), full_matrices=False)
    la, lb = u * np.sqrt(s), vt.T * np.sqrt(s)
    x = rng.standard_normal((n, s.size))
    a = mean + x @ la.T + rng.normal(0.0, sigma, (n, la.shape[0]))
    b = mean + x @ lb.T + rng.normal(0.0, sigma, (n, lb.shape[0]))
    return a.astype(np.float32), b.astype(np.float32)
