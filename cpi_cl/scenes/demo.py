"""The embedded default job: a simulated two-object CPI scene refocused into a stack.

Setup: CPI between arbitrary planes (App. A.2) with the paper's f = 100 mm, z_a = 210 mm,
z_b = 190 mm and a lens aperture of radius 50 mm; two 48 x 48-pixel detectors of 0.2 mm pitch
(D_B mirrored in y, as in real setups); gaussian slits at z = 193 mm and discs at z = 199 mm.
Every length is in mm, and the dataset says so (``unit = "mm"``).
"""

from __future__ import annotations

import numpy as np

from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import ArbitraryPlanes, Orientation, RefocusPlan, plan_from_model
from cpi_cl.scenes.simulate import Layer, dots, gaussian_slits, shifted, simulate

MODEL = ArbitraryPlanes(f=100.0, za=210.0, zb=190.0)
UNIT = "mm"
ORIENTATION = Orientation(flip_b=("y",))
APERTURE_RADIUS = 50.0
SCENE_Z = (193.0, 199.0)


def demo_dataset(n: int = 48, pitch: float = 0.2, supersample: int = 1) -> Dataset:
    """Gamma [ya, xa, yb, xb] of the demo scene, lengths in mm (:data:`UNIT`)."""
    slits = shifted(gaussian_slits(width=0.25, spacing=1.0, count=3), dx=-1.6, dy=0.0)
    discs = dots(radius=0.35, positions=((1.6, -1.0), (1.6, 1.0)))
    layers = [
        Layer(slits, *MODEL.coefficients(SCENE_Z[0]), z=SCENE_Z[0]),
        Layer(discs, *MODEL.coefficients(SCENE_Z[1]), z=SCENE_Z[1]),
    ]
    aperture = demo_plan(np.array(SCENE_Z)).aperture
    return simulate(
        layers,
        (n, n),
        (n, n),
        pitch,
        pitch,
        aperture=aperture,
        orientation=ORIENTATION,
        supersample=supersample,
        unit=UNIT,
    )


def demo_plan(z: np.ndarray | None = None) -> RefocusPlan:
    """The demo's stack: z = 189 ... 203 mm in 1 mm steps, aperture transform and cut."""
    zs = np.arange(189.0, 203.5, 1.0) if z is None else z
    return plan_from_model(
        MODEL, zs, transform="aperture", aperture_radius=APERTURE_RADIUS, orientation=ORIENTATION
    )
