"""Previews of a live acquisition: its Gamma refocused at the chosen planes, per-plane noise, depth.

One :class:`Previewer` per acquisition holds the refocus operator, prepared once for the
acquisition's geometry (the weights depend only on pitches, offsets, Gamma's shape and the plan,
never on Gamma's values): :func:`make_operator` is the one place that makes it,
``cpi_cl.engines.make_engine(name).prepare(template, plan, layouts)``, and every preview calls
its ``apply(gamma)``.

Noise: refocusing is linear in Gamma, so the image of the half difference ``D = Gamma_even -
Gamma_odd`` is the difference of the halves' images; a plane's ``noise`` is ``rms(R(D)) / 2``
(the standard error of the full image, pixel rms), its ``signal`` the standard deviation of the
full image over its pixels, ``snr = signal / noise``. Units: those of Gamma (counts^2 per frame
for raw integer frames).
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cpi_cl import __version__
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import PlaneLayout, plan_layouts
from cpi_cl.volumes.stack import Plane, Stack

Operator = Callable[[np.ndarray], list[np.ndarray]]


def make_operator(engine_name: str, template: Dataset, plan: RefocusPlan,
                  layouts: list[PlaneLayout]) -> tuple[Operator, str]:
    """``(apply, device)``: ``apply(gamma)`` refocuses a Gamma of the template's shape at every
    plane of ``plan`` with weights built once for ``template``'s geometry (see the module
    docstring for the engine API chosen)."""
    from cpi_cl.engines import make_engine

    engine = make_engine(engine_name)
    prepared = engine.prepare(template, plan, layouts)  # every engine is a prepared operator
    return (lambda g: [np.asarray(x) for x in prepared.apply(g)]), engine.device_description()


@dataclass
class Preview:
    """One refreshed preview: ``images`` per plane (the layouts' grids), per-plane ``noise``,
    ``signal`` (None before both halves have frames), the stack and its depth map."""

    seq: int
    frames: int
    images: list[np.ndarray]
    noise: list[float | None]
    signal: list[float]
    stack: Stack
    depth: object | None = None  # cpi_cl.volumes.depth.DepthMap
    volume: object | None = None
    seconds: float = 0.0
    done: float = 0.0  #: time.time() when ready
    pushed: float | None = None  #: time.time() of the push that asked for it
    png: dict = field(default_factory=dict)  #: cache of rendered PNGs by name


class Previewer:
    """The refocus operator of one acquisition, built on first use (in the preview thread)."""

    def __init__(self, engine_name: str, template: Dataset, plan: RefocusPlan) -> None:
        self.engine_name = engine_name
        self.template = template
        self.plan = plan
        self.layouts = plan_layouts(template, plan)
        self._apply: Operator | None = None
        self.device = ""
        self.builds = 0  #: how many times the operator was made (1 per acquisition)

    def apply(self, gamma: np.ndarray) -> list[np.ndarray]:
        if self._apply is None:
            self._apply, self.device = make_operator(self.engine_name, self.template,
                                                     self.plan, self.layouts)
            self.builds += 1
        return self._apply(np.ascontiguousarray(gamma, dtype=np.float32))

    def stack(self, images: list[np.ndarray]) -> Stack:
        planes = []
        for lay, img in zip(self.layouts, images, strict=True):
            planes.append(Plane(z=lay.spec.z, alpha=lay.spec.x.alpha, beta=lay.spec.x.beta,
                                image=np.asarray(img, dtype=np.float32), x=lay.gx.x,
                                y=None if lay.gy is None else lay.gy.x))
        return Stack(planes, {"software": f"cpi-cl {__version__}",
                              "unit": self.template.unit, "engine": self.engine_name})


def noise_of(diff_images: list[np.ndarray] | None, n: int) -> list[float | None]:
    if diff_images is None:
        return [None] * n
    return [float(np.sqrt(np.mean(np.square(d, dtype=np.float64))) / 2) for d in diff_images]


def depth_of(stack: Stack):
    """``(volume, depth map)`` of a 4D stack with at least 2 planes of known z, else
    ``(None, None)``: :func:`cpi_cl.volumes.depth.depth_map` on the common grid."""
    if len(stack.planes) < 2 or stack.planes[0].y is None:
        return None, None
    from cpi_cl.volumes.depth import depth_map, plane_extents
    from cpi_cl.volumes.previews import preview_volume

    st, vol = preview_volume(stack)
    return vol, depth_map(vol, extents=plane_extents(st))


def plane_png(p: Preview, k: int) -> bytes:
    """PNG of plane ``k`` (own grid, robust stretch, z label, scale bar; a 2D Gamma's
    ``[x]`` profile drawn as a band of rows)."""
    from dataclasses import replace

    from cpi_cl.volumes.previews import render_plane

    plane = p.stack.planes[k]
    if np.ndim(plane.image) == 1:  # a 2D Gamma's plane is a profile: drawn as a band
        plane = replace(plane, image=np.tile(plane.image, (max(8, plane.image.size // 4), 1)))
    return _png(render_plane(plane, k, p.stack.meta.get("unit", "unknown")))


def depth_png(p: Preview) -> bytes | None:
    if p.depth is None:
        return None
    from cpi_cl.volumes.previews import render_depth

    return _png(render_depth(p.volume, p.depth))


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


def _png(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()
