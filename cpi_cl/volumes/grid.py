"""The common-grid cube of a stack: :class:`Volume`, and conversions to and from a Stack.

A :class:`Volume` is a regular cube ``data[z, y, x]`` (``data[z, x]`` for a 2D gamma), float32,
with ``origin`` = coordinates of the centre of voxel ``[0, 0, 0]`` and ``spacing`` = voxel
steps, both in ZYX order and in ``unit`` (:mod:`cpi_cl.model.units`; ``unknown`` unless the stack
says). Row 0 is the smallest y, column 0 the smallest x, slice 0 the smallest z. The cube
formats (OME-TIFF, ImageJ, OME-Zarr, the HDF5 ``/volume``) need planes of known z with equal
steps; the per-plane formats (EXR, HDF5 ``/planes``, NPZ) take any stack."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cpi_cl.model.units import UNKNOWN
from cpi_cl.volumes.checks import StackError, check_stack, z_sorted
from cpi_cl.volumes.meta import stack_unit
from cpi_cl.volumes.stack import Plane, Stack

#: Relative tolerance on equal z steps for a cube.
Z_STEP_RTOL = 1e-6


@dataclass
class Volume:
    """A regular cube. ``z`` holds the exact z of each slice (``origin[0] + k * spacing[0]``
    up to rounding); ``meta`` is JSON-typed provenance (software, engine, dataset_sha256...)."""

    data: np.ndarray
    origin: tuple[float, ...]
    spacing: tuple[float, ...]
    z: np.ndarray
    unit: str = UNKNOWN
    meta: dict = field(default_factory=dict)

    @property
    def axes(self) -> str:
        """``"zyx"`` or ``"zx"`` (2D gamma)."""
        return "zyx" if self.data.ndim == 3 else "zx"

    def coords(self, axis: str) -> np.ndarray:
        """Pixel-centre coordinates along ``axis`` (``"z"``, ``"y"`` or ``"x"``), float64."""
        if axis == "z":
            return np.asarray(self.z, dtype=np.float64)
        i = self.axes.index(axis)
        return self.origin[i] + np.arange(self.data.shape[i]) * self.spacing[i]


def regular_z(z: np.ndarray, what: str = "this format") -> float:
    """The z step of ascending, equally spaced ``z`` (1.0 for one plane); StackError otherwise."""
    if z.size == 1:
        return 1.0
    steps = np.diff(z)
    step = float((z[-1] - z[0]) / (z.size - 1))
    if step <= 0 or np.any(np.abs(steps - step) > Z_STEP_RTOL * abs(step)):
        raise StackError(
            f"{what} stores a regular cube, but the planes' z steps are not equal "
            f"(z = {', '.join(f'{v:g}' for v in z[:8])}{' ...' if z.size > 8 else ''}); "
            "write .exr, .h5 or .npz, which keep each plane's own z"
        )
    return step


def require_image_planes(four_d: bool, what: str) -> None:
    """StackError unless the planes are images ``[y, x]`` (``what`` stores only those)."""
    if not four_d:
        raise StackError(f"{what} needs image planes [y, x]; a 2D-gamma stack has no y axis "
                         "(write .ome.zarr, .exr, .h5 or .npz)")


def check_cube(stack: Stack, what: str = "this format", *,
               image_planes: bool = False) -> tuple[Stack, np.ndarray, float]:
    """``(stack by ascending z, its z, the z step)`` when ``stack`` makes a regular cube (the z
    of every plane known and equally spaced; with ``image_planes``, 4D planes
    :func:`require_image_planes`); StackError saying why not otherwise."""
    check_stack(stack)
    if image_planes:
        require_image_planes(stack.four_d, what)
    if any(p.z is None for p in stack.planes):
        raise StackError(
            f"{what} needs the z of every plane, but this stack was refocused from explicit "
            "alpha/beta coefficients (no z); write .exr, .h5 or .npz"
        )
    st = z_sorted(stack)
    z = st.z_values().astype(np.float64)
    return st, z, regular_z(z, what)


def volume_from_stack(stack: Stack, what: str = "this format", step: float | None = None) -> Volume:
    """Resample ``stack`` onto its common grid (:meth:`Stack.to_common_grid`), slices by
    ascending z. ``step`` overrides the in-plane pitch (default: the finest plane's)."""
    st, z, dz = check_cube(stack, what)
    data, gx, gy = st.to_common_grid(step)
    meta = dict(st.meta)
    meta["plane_alpha"] = [p.alpha for p in st.planes]
    meta["plane_beta"] = [p.beta for p in st.planes]
    meta["resampling"] = "bilinear onto the common grid, 0 outside each plane's field of view"
    axes = [(gx, "x")] if gy is None else [(gy, "y"), (gx, "x")]
    origin = [float(z[0])] + [float(c[0]) for c, _ in axes]
    spacing = [dz] + [_step(c, st, name) for c, name in axes]
    return Volume(np.ascontiguousarray(data, dtype=np.float32), tuple(origin), tuple(spacing),
                  z, stack_unit(st.meta), meta)


def _step(c: np.ndarray, stack: Stack, axis: str) -> float:
    if c.size > 1:
        return float((c[-1] - c[0]) / (c.size - 1))
    steps = [abs(getattr(p, "d" + axis)) for p in stack.planes]
    finite = [s for s in steps if np.isfinite(s)]
    return float(min(finite)) if finite else 1.0


def stack_from_volume(vol: Volume) -> Stack:
    """The cube as a stack of planes sharing one grid; alpha/beta from ``meta`` (NaN if absent)."""
    n = vol.data.shape[0]
    alpha = vol.meta.get("plane_alpha") or [float("nan")] * n
    beta = vol.meta.get("plane_beta") or [float("nan")] * n
    x = vol.coords("x")
    y = vol.coords("y") if vol.axes == "zyx" else None
    planes = [Plane(z=float(vol.z[k]), alpha=float(alpha[k]), beta=float(beta[k]),
                    image=vol.data[k], x=x, y=y) for k in range(n)]
    meta = {k: v for k, v in vol.meta.items() if k not in ("plane_alpha", "plane_beta")}
    meta.setdefault("unit", vol.unit)
    return Stack(planes, meta)
