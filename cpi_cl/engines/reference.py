"""The reference engine: NumPy float64, a plain transcription of eq. (17) on the rectangular grid.

For every plane it samples Gamma at ``A @ (x, t)`` on the whole regular (x, t) grid (zero
padding included), interpolates, and sums over t. Slow and readable: the yardstick for tests.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cpi_cl.engines.partial import Stage1Partial
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.geometry import AxisGrid
from cpi_cl.model.interpolation import stencil as _stencil
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import PlaneLayout, aperture_mask, plan_layouts
from cpi_cl.system.hashing import array_sha256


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


def _refocus_plane(g: np.ndarray, ds: Dataset, lay: PlaneLayout, method: str) -> np.ndarray:
    """The uncorrected float64 image of one plane (``[y, x]``, or ``[x]`` for a 2D Gamma)."""
    if lay.gy is None:
        return _refocus_2d(g, ds, lay.gx, method)
    return _refocus_4d(g, ds, lay.gx, lay.gy, method)


class ReferenceOperator:
    """The reference refocus of one geometry (:meth:`ReferenceEngine.prepare`): float64, Gamma
    read whole (``np.asarray(gamma[0:n])``); slabs and partials as the OpenCL operator's."""

    def __init__(self, ds: Dataset, plan: RefocusPlan, layouts: list[PlaneLayout]) -> None:
        self.ds, self.plan, self.layouts = ds, plan, list(layouts)
        self.shape = tuple(int(n) for n in ds.gamma.shape)
        self._char: np.ndarray | None = None
        self.last_sha256: str | None = None

    def _characteristic(self) -> np.ndarray:
        if self._char is None:
            ap = self.plan.aperture
            self._char = (np.ones(self.shape) if ap is None
                          else aperture_mask(self.ds, ap).astype(np.float64))
        return self._char

    def _masked(self, g: np.ndarray) -> np.ndarray:
        g = np.asarray(g, dtype=np.float64)
        return g if self.plan.aperture is None else g * self._characteristic()

    def _raw(self, g: np.ndarray, lay: PlaneLayout) -> np.ndarray:
        return _refocus_plane(g, self.ds, lay, self.plan.interpolation)

    def _corrected(self, image: np.ndarray, lay: PlaneLayout) -> np.ndarray:
        if not self.plan.correction:
            return image
        divisor = _refocus_plane(self._characteristic(), self.ds, lay, self.plan.interpolation)
        return image / np.maximum(divisor, 1.0)

    def apply(self, gamma, progress: Callable[[int], None] | None = None, *,
              sha256: bool = False) -> list[np.ndarray]:
        """Float64 images of ``gamma`` (the prepared shape); ``sha256``: its digest into
        :attr:`last_sha256` from the same read."""
        if tuple(gamma.shape) != self.shape:
            raise CPIError(f"prepared for gamma of shape {self.shape}, got {tuple(gamma.shape)}")
        whole = np.ascontiguousarray(gamma[0 : self.shape[0]], dtype=np.float32)
        self.last_sha256 = array_sha256(whole) if sha256 else None
        g = self._masked(whole)
        images = []
        for k, lay in enumerate(self.layouts):
            images.append(self._corrected(self._raw(g, lay), lay))
            if progress is not None:
                progress(k + 1)
        return images

    def partial(self, gamma_slab: np.ndarray, start: int) -> Stage1Partial:
        """Uncorrected images of rows ``start...`` of Gamma alone (the rest taken as zero)."""
        slab = np.asarray(gamma_slab, dtype=np.float64)
        n = slab.shape[0]
        if slab.shape[1:] != self.shape[1:] or start < 0 or start + n > self.shape[0]:
            raise CPIError(f"a slab of shape {slab.shape} at row {start} is not part of gamma "
                           f"of shape {self.shape}")
        g = np.zeros(self.shape)
        g[start : start + n] = slab
        rows = np.zeros(self.shape[0], np.int64)
        rows[start : start + n] = 1
        g = self._masked(g)
        return Stage1Partial([self._raw(g, lay) for lay in self.layouts], rows)

    def finish(self, partial: Stage1Partial) -> list[np.ndarray]:
        partial.check_complete()
        return [self._corrected(img, lay)
                for img, lay in zip(partial.images, self.layouts, strict=True)]


class ReferenceEngine:
    """NumPy float64 engine (eq. 17 on the rectangular grid); returns float64 images."""

    name = "reference"

    def device_description(self) -> str:
        return "NumPy float64 (host)"

    def close(self) -> None:
        """Nothing to free (every engine has a close)."""

    def prepare(self, ds: Dataset, plan: RefocusPlan, layouts: list[PlaneLayout] | None = None,
                *, memory_budget: int | None = None) -> ReferenceOperator:
        """The reference operator (Gamma must fit in RAM: ``memory_budget`` is not used)."""
        return ReferenceOperator(ds, plan, plan_layouts(ds, plan) if layouts is None
                                 else layouts)

    def refocus(
        self,
        ds: Dataset,
        plan: RefocusPlan,
        layouts: list[PlaneLayout],
        progress: Callable[[int], None] | None = None,
    ) -> list[np.ndarray]:
        return self.prepare(ds, plan, layouts).apply(ds.gamma, progress)

