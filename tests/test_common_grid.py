"""The common-grid resampling of a stack (``Stack.to_common_grid``, used by every cube format and
the previews) against SciPy's ``RegularGridInterpolator`` (linear, 0 outside) as the independent
reference, on fresh random planes: own pitches, own fields of view, ascending or descending
coordinates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from cpi_cl.volumes.stack import Plane, Stack


def _axis(rng: np.random.Generator, n: int) -> np.ndarray:
    step = float(rng.uniform(0.01, 0.03))
    c = float(rng.uniform(-0.5, 0.5)) + (np.arange(n) - (n - 1) / 2) * step
    return c[::-1].copy() if rng.random() < 0.5 else c


def _snap(at: np.ndarray, coord: np.ndarray) -> np.ndarray:
    tol = 1e-9 * float(np.min(np.diff(coord)))
    out = at.copy()
    out[(at < coord[0]) & (at >= coord[0] - tol)] = coord[0]
    out[(at > coord[-1]) & (at <= coord[-1] + tol)] = coord[-1]
    return out


def _reference(stack: Stack, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    out = []
    for p in stack.planes:
        xs, ys, img = p.x, p.y, np.asarray(p.image, np.float64)
        if xs[1] < xs[0]:
            xs, img = xs[::-1], img[:, ::-1]
        if ys[1] < ys[0]:
            ys, img = ys[::-1], img[::-1]
        rgi = RegularGridInterpolator((ys, xs), img, bounds_error=False, fill_value=0.0)
        # a grid point within 1e-9 of a step past an end counts as on it (rounding)
        yy, xx = np.meshgrid(_snap(gy, ys), _snap(gx, xs), indexing="ij")
        out.append(rgi(np.stack([yy.ravel(), xx.ravel()], axis=1)).reshape(yy.shape))
    return np.asarray(out)


@pytest.mark.parametrize("step", [None, 0.007])
def test_common_grid_matches_scipy(rng, step):
    planes = []
    for k in range(int(rng.integers(2, 6))):
        ny, nx = (int(v) for v in rng.integers(3, 40, size=2))
        planes.append(Plane(z=float(k), alpha=1.0, beta=0.0,
                            image=rng.standard_normal((ny, nx)).astype(np.float32),
                            x=_axis(rng, nx), y=_axis(rng, ny)))
    stack = Stack(planes, {"unit": "mm"})
    vol, gx, gy = stack.to_common_grid(step)
    assert vol.dtype == np.float32 and vol.shape == (len(planes), gy.size, gx.size)
    ref = _reference(stack, gx, gy)
    assert np.max(np.abs(vol - ref)) <= 1e-5 * max(1.0, float(np.max(np.abs(ref))))
    # outside each plane's field of view: exactly 0; inside: some non-zero sample
    for p, v in zip(planes, vol, strict=True):
        outside_x = (gx < p.x.min()) | (gx > p.x.max())
        assert np.all(v[:, outside_x] == 0.0)
        assert np.any(v != 0.0)


def test_single_row_plane_is_taken_at_its_coordinate(rng):
    """A plane one sample high contributes only on the common-grid row at its y."""
    x = np.linspace(-0.1, 0.1, 9)
    img = rng.random((1, 9)).astype(np.float32) + 1.0
    wide = Plane(z=0.0, alpha=1.0, beta=0.0, image=np.ones((5, 9), np.float32), x=x,
                 y=np.linspace(-0.1, 0.1, 5))
    thin = Plane(z=1.0, alpha=1.0, beta=0.0, image=img, x=x, y=np.array([0.0]))
    vol, gx, gy = Stack([wide, thin], {}).to_common_grid()
    row = int(np.flatnonzero(gy == 0.0)[0])
    np.testing.assert_allclose(vol[1, row], img[0], rtol=1e-6)
    assert np.all(np.delete(vol[1], row, axis=0) == 0.0)


def test_common_grid_is_kept_per_planes_and_step(rng):
    """The cube is computed once per stack, planes and step (every cube writer and the previews
    ask for it), read-only, and computed again when the planes change."""
    x = np.linspace(-0.1, 0.1, 7)
    planes = [Plane(z=float(k), alpha=1.0, beta=0.0, image=rng.random((7, 7)).astype(np.float32),
                    x=x, y=x) for k in range(3)]
    stack = Stack(list(planes), {})
    first = stack.to_common_grid()
    assert stack.to_common_grid() is first
    assert not first[0].flags.writeable
    assert stack.to_common_grid(0.01) is not first
    stack.planes[1] = Plane(z=1.0, alpha=1.0, beta=0.0, image=np.zeros((7, 7), np.float32),
                            x=x, y=x)
    again = stack.to_common_grid()
    assert again is not first and np.all(again[0][1] == 0.0) and np.any(first[0][1] != 0.0)


def test_a_grid_read_back_to_rounding_keeps_its_edge_columns(rng):
    """A plane whose grid is the same as another's to rounding (``x0 + k dx`` from a file
    against ``centre + (k - (n - 1) / 2) d``) still fills the common grid's edge columns."""
    n, d = 11, 0.0143270
    exact = (np.arange(n) - (n - 1) / 2) * d
    rounded = exact[0] + np.arange(n) * ((exact[-1] - exact[0]) / (n - 1))
    rounded[0] += 2e-16  # an end a hair inside
    rounded[-1] -= 2e-16
    img = rng.random((n, n)).astype(np.float32) + 1.0
    a = Plane(z=0.0, alpha=1.0, beta=0.0, image=img, x=exact, y=exact)
    b = Plane(z=1.0, alpha=1.0, beta=0.0, image=img, x=rounded, y=rounded)
    vol, gx, gy = Stack([a, b], {}).to_common_grid()
    assert np.all(vol[1] > 0.0)  # no empty edge row or column
    np.testing.assert_allclose(vol[1], vol[0], rtol=1e-6)
