"""Per-plane grids and the aperture mask: the engine-independent part of a refocus."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cpi_cl.errors import GeometryError, ResourceLimitError
from cpi_cl.model.geometry import AxisCoefficients, AxisGrid, axis_grid
from cpi_cl.model.optics import Aperture, PlaneSpec, RefocusPlan

if TYPE_CHECKING:  # pragma: no cover - typing only
    from cpi_cl.files.dataset import Dataset

#: Refuse planes whose image has more pixels than this.
MAX_IMAGE_PIXELS = 1 << 26


@dataclass(frozen=True)
class PlaneLayout:
    """The grids of one plane: ``gx`` always, ``gy`` for a 4D dataset."""

    spec: PlaneSpec
    gx: AxisGrid
    gy: AxisGrid | None

    @property
    def shape(self) -> tuple[int, ...]:
        """Image shape: ``(n_y, n_x)`` in 4D, ``(n_x,)`` in 2D."""
        return (self.gx.n_x,) if self.gy is None else (self.gy.n_x, self.gx.n_x)


def _t_radius(aperture: Aperture | None, axis: str, co) -> float | None:
    """Radius to use as the t range of ``axis``: only when its second row is the aperture's
    (``c = p1, d = p2``, eq. 16), or its opposite (t the aperture coordinate counted the other
    way, as in the authors' CLM code: the same range ``[-radius, radius]``); any other
    transform keeps the rectangular range of eq. (14)."""
    if aperture is None:
        return None
    p1, p2 = (aperture.p1_x, aperture.p2_x) if axis == "x" else (aperture.p1_y, aperture.p2_y)
    return aperture.radius if (co.c, co.d) in ((p1, p2), (-p1, -p2)) else None


def plane_layout(ds: Dataset, spec: PlaneSpec, aperture: Aperture | None,
                 grid_origin: str = "centre") -> PlaneLayout:
    """Grids of one plane for ``ds`` (steps 2-6 of Sec. 4), starting at ``grid_origin``
    (:data:`cpi_cl.model.geometry.GRID_ORIGINS`); errors name the plane."""
    try:
        return _plane_layout(ds, spec, aperture, grid_origin)
    except (GeometryError, ResourceLimitError) as exc:
        where = (
            f"z={spec.z:g}"
            if spec.z is not None
            else f"alpha={spec.x.alpha:g}, beta={spec.x.beta:g}"
        )
        raise type(exc)(f"plane {where}: {exc}") from exc


def _plane_layout(ds: Dataset, spec: PlaneSpec, aperture: Aperture | None,
                  grid_origin: str) -> PlaneLayout:
    if ds.four_d != (spec.y is not None):
        raise GeometryError(
            "plane coefficients do not match the dataset: "
            f"{'4D' if ds.four_d else '2D'} gamma but {'y' if spec.y else 'no y'} coefficients"
        )

    def grid(axis: str, co: AxisCoefficients) -> AxisGrid:
        return axis_grid(co, ds.axis_a(axis), ds.axis_b(axis), _t_radius(aperture, axis, co),
                         grid_origin)

    gx = grid("x", spec.x)
    gy = None if spec.y is None else grid("y", spec.y)
    layout = PlaneLayout(spec, gx, gy)
    if int(np.prod(layout.shape)) > MAX_IMAGE_PIXELS:
        raise ResourceLimitError(
            f"image of {layout.shape} pixels exceeds the limit of {MAX_IMAGE_PIXELS}"
        )
    return layout


def plan_layouts(ds: Dataset, plan: RefocusPlan) -> list[PlaneLayout]:
    """The grids of every plane of ``plan`` (its aperture cut and grid origin)."""
    return [plane_layout(ds, s, plan.aperture, plan.grid_origin) for s in plan.planes]


def aperture_coordinate_sq(ds: Dataset, aperture: Aperture, axis: str) -> np.ndarray:
    """Squared aperture coordinate ``(p1 * u_a + p2 * u_b)^2`` on pixel centres, ``[na, nb]``."""
    p1, p2 = (aperture.p1_x, aperture.p2_x) if axis == "x" else (aperture.p1_y, aperture.p2_y)
    u = p1 * ds.axis_a(axis).centres()[:, None] + p2 * ds.axis_b(axis).centres()[None, :]
    return u * u


def aperture_mask(ds: Dataset, aperture: Aperture) -> np.ndarray:
    """Boolean mask of the pixels inside the aperture, Gamma's shape (eq. 15; a disk in 4D).

    A pixel pair is kept when ``v^2 <= radius^2 - u^2`` with ``u``, ``v`` the x and y aperture
    coordinates of its pixel centres (this exact float64 form is the definition everywhere).
    """
    r2 = aperture.radius**2
    ux = aperture_coordinate_sq(ds, aperture, "x")
    if not ds.four_d:
        return ux <= r2
    vy = aperture_coordinate_sq(ds, aperture, "y")
    # gamma[ya, xa, yb, xb]: vy[ya, yb], ux[xa, xb]
    return vy[:, None, :, None] <= (r2 - ux)[None, :, None, :]
