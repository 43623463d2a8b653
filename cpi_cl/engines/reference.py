"""The reference engine: NumPy float64, a plain transcription of eq. (17) on the rectangular grid.

For every plane it samples Gamma at ``A @ (x, t)`` on the whole regular (x, t) grid (zero
padding included), interpolates, and sums over t. Slow and readable: the yardstick for tests.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cpi_cl.dataset import Dataset
from cpi_cl.geometry import AxisGrid
from cpi_cl.interpolation import stencil as _stencil
from cpi_cl.optics import RefocusPlan
from cpi_cl.planes import PlaneLayout, aperture_mask


def _refocus_2d(g: np.ndarray, ds: Dataset, gx: AxisGrid, method: str) -> np.ndarray:
    gp = np.pad(g, ((0, 1), (0, 1)))
    x, t = gx.x[:, None], gx.t[None, :]
    a = gx.a
    xa = a[0, 0] * x + a[0, 1] * t
    xb = a[1, 0] * x + a[1, 1] * t
    samples = np.zeros(np.broadcast_shapes(xa.shape, xb.shape))
    for ia, wa in _stencil(xa, ds.axis_a("x"), method):
        for ib, wb in _stencil(xb, ds.axis_b("x"), method):
            samples += wa * wb * gp[ia, ib]
    return samples.sum(axis=1)


def _refocus_4d(g: np.ndarray, ds: Dataset, gx: AxisGrid, gy: AxisGrid, method: str) -> np.ndarray:
    gp = np.pad(g, ((0, 1), (0, 1), (0, 1), (0, 1)))
    ax, ay = gx.a, gy.a
    # x samples: [1, Mx, Ntx]; y samples for one t_y: [My, 1, 1]
    x, tx = gx.x[None, :, None], gx.t[None, None, :]
    xa = ax[0, 0] * x + ax[0, 1] * tx
    xb = ax[1, 0] * x + ax[1, 1] * tx
    sxa = _stencil(xa, ds.axis_a("x"), method)
    sxb = _stencil(xb, ds.axis_b("x"), method)
    y = gy.x[:, None, None]  # the y grid of the plane is the "x" of its y-axis grid
    image = np.zeros((gy.n_x, gx.n_x))
    for ty in gy.t:
        ya = ay[0, 0] * y + ay[0, 1] * ty
        yb = ay[1, 0] * y + ay[1, 1] * ty
        samples = np.zeros((gy.n_x, gx.n_x, gx.n_t))
        for iya, wya in _stencil(ya, ds.axis_a("y"), method):
            for iyb, wyb in _stencil(yb, ds.axis_b("y"), method):
                for ixa, wxa in sxa:
                    for ixb, wxb in sxb:
                        samples += wya * wyb * wxa * wxb * gp[iya, ixa, iyb, ixb]
        image += samples.sum(axis=2)
    return image


class ReferenceEngine:
    """NumPy float64 engine (eq. 17 on the rectangular grid); returns float64 images."""

    name = "reference"

    def device_description(self) -> str:
        return "NumPy float64 (host)"

    def refocus(
        self,
        ds: Dataset,
        plan: RefocusPlan,
        layouts: list[PlaneLayout],
        progress: Callable[[int], None] | None = None,
    ) -> list[np.ndarray]:
        g = ds.gamma.astype(np.float64)
        char = np.ones_like(g)
        if plan.aperture is not None:
            char = aperture_mask(ds, plan.aperture).astype(np.float64)
            g = g * char
        images = []
        for k, lay in enumerate(layouts):
            image = self._one(g, ds, lay, plan.interpolation)
            if plan.correction:
                divisor = self._one(char, ds, lay, plan.interpolation)
                image = image / np.maximum(divisor, 1.0)
            images.append(image)
            if progress is not None:
                progress(k + 1)
        return images

    @staticmethod
    def _one(g: np.ndarray, ds: Dataset, lay: PlaneLayout, method: str) -> np.ndarray:
        if lay.gy is None:
            return _refocus_2d(g, ds, lay.gx, method)
        return _refocus_4d(g, ds, lay.gx, lay.gy, method)
