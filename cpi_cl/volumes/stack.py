"""Refocused planes and stacks: per-plane grids, a common voxel grid, and the stack ``.npz``.

A :class:`Plane` keeps its own grid (FOV and dx change with z): ``image[y, x]`` (or ``image[x]``
for a 2D gamma) with pixel-centre coordinates ``x`` and ``y`` in object-space length units:
the dataset's unit, kept as ``meta["unit"]`` (:mod:`cpi_cl.model.units`; absent = unknown).
:meth:`Stack.to_common_grid` resamples every plane onto one regular cube ``volume[z, y, x]``.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.system.atomic import atomic_path


@dataclass(frozen=True)
class Plane:
    """One refocused plane. ``y`` is None for a 2D gamma; ``alpha``/``beta`` are the x-axis
    coefficients (the y ones are in ``coefficients``)."""

    z: float | None
    alpha: float
    beta: float
    image: np.ndarray
    x: np.ndarray
    y: np.ndarray | None
    coefficients: dict = field(default_factory=dict)

    @property
    def dx(self) -> float:
        return float(self.x[1] - self.x[0]) if self.x.size > 1 else float("nan")

    @property
    def dy(self) -> float | None:
        if self.y is None:
            return None
        return float(self.y[1] - self.y[0]) if self.y.size > 1 else float("nan")


@dataclass
class Stack:
    """A list of planes in the order requested, plus provenance metadata."""

    planes: list[Plane]
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.planes)

    @property
    def unit(self) -> str:
        """The canonical length unit of the coordinates (``unknown`` when the meta lacks it)."""
        from cpi_cl.model.units import parse_unit

        return parse_unit(self.meta.get("unit"), "stack length unit")

    @property
    def four_d(self) -> bool:
        return bool(self.planes) and self.planes[0].y is not None

    def z_values(self) -> np.ndarray:
        return np.array([np.nan if p.z is None else p.z for p in self.planes])

    def common_grid(self, step: float | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """A regular grid covering the union of the planes' FOVs, step = finest plane step."""

        def axis(get):
            lo = min(float(get(p)[0]) for p in self.planes)
            hi = max(float(get(p)[-1]) for p in self.planes)
            d = step or min(
                abs(float(get(p)[1] - get(p)[0])) for p in self.planes if get(p).size > 1
            )
            n = int(np.floor((hi - lo) / d + 1e-9)) + 1
            centre = (lo + hi) / 2
            return centre + (np.arange(n) - (n - 1) / 2) * d

        gx = axis(lambda p: np.sort(p.x))
        gy = axis(lambda p: np.sort(p.y)) if self.four_d else None
        return gx, gy

    def to_common_grid(
        self, step: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Resample all planes (bi)linearly onto one grid; zero outside each plane's FOV.

        Returns ``(volume, x, y)`` with ``volume[z, y, x]`` (or ``[z, x]`` for 2D), float32,
        read-only: the result is kept for these planes and this step, since every cube writer
        and the previews ask for it (a job's results ask four times).
        """
        planes = tuple(self.planes)  # the planes themselves: compared by identity
        kept = self.__dict__.get("_common_grid")
        if (kept is not None and kept[0] == step and len(kept[1]) == len(planes)
                and all(a is b for a, b in zip(kept[1], planes, strict=True))):
            return kept[2]
        result = self._resample_common_grid(step)
        for a in result:
            if a is not None:
                a.flags.writeable = False
        self.__dict__["_common_grid"] = (step, planes, result)
        return result

    def _resample_common_grid(
        self, step: float | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        gx, gy = self.common_grid(step)
        out = []
        for p in self.planes:
            if p.y is None:
                xs, img = _ascending(p.x, p.image, axis=0)
                out.append(np.interp(gx, xs, img, left=0.0, right=0.0))
                continue
            xs, img = _ascending(p.x, p.image, axis=1)
            ys, img = _ascending(p.y, img, axis=0)
            # bilinear = linear along y, then along x (a tensor product): two gathers of two
            # taps each, O(pixels), where a 2D interpolator costs a search per output point
            iy, wy = _linear_taps(ys, gy)
            ix, wx = _linear_taps(xs, gx)
            img = np.asarray(img, dtype=np.float64)
            below = img[np.minimum(iy + 1, ys.size - 1)]
            rows = img[iy] * (1.0 - wy)[:, None] + below * wy[:, None]
            rows[~np.isfinite(wy)] = 0.0
            plane = rows[:, ix] * (1.0 - wx) + rows[:, np.minimum(ix + 1, xs.size - 1)] * wx
            plane[:, ~np.isfinite(wx)] = 0.0
            out.append(plane)
        return np.asarray(out, dtype=np.float32), gx, gy


def _linear_taps(coord: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation from ascending ``coord`` onto ``at``: ``(i, t)`` with value =
    ``(1 - t) v[i] + t v[i + 1]``; ``t`` is NaN where ``at`` lies outside ``[coord[0],
    coord[-1]]`` (the caller writes 0 there). A point within 1e-9 of a step outside an end is
    on it: the common grid's ends are the planes' ends up to rounding, and a grid read back
    from a file as ``x0 + k dx`` must not lose its edge column. A single-sample axis takes its
    value at its coordinate (to the same tolerance of the common grid's step, else 1e-9)."""
    at = np.asarray(at, dtype=np.float64)
    coord = np.asarray(coord, dtype=np.float64)
    if coord.size == 1:
        step = float(np.min(np.abs(np.diff(at)))) if at.size > 1 else 1.0
        near = np.abs(at - coord[0]) <= 1e-9 * step
        return np.zeros(at.size, np.intp), np.where(near, 0.0, np.nan)
    tol = 1e-9 * float(np.min(np.diff(coord)))
    outside = (at < coord[0] - tol) | (at > coord[-1] + tol) | np.isnan(at)
    at = np.clip(at, coord[0], coord[-1])
    i = np.clip(np.searchsorted(coord, at, side="right") - 1, 0, coord.size - 2)
    t = (at - coord[i]) / (coord[i + 1] - coord[i])
    return i, np.where(outside, np.nan, t)


def _ascending(coord: np.ndarray, image: np.ndarray, axis: int):
    if coord.size > 1 and coord[1] < coord[0]:
        return coord[::-1], np.flip(image, axis=axis)
    return coord, image


def save_stack_npz(path: str | os.PathLike, stack: Stack, *, overwrite: bool = True) -> Path:
    """The stack ``.npz``: ``z``, ``alpha``, ``beta`` per plane; ``image_{p:04d}``, ``x_{p:04d}``
    (and ``y_{p:04d}`` in 4D); metadata as 0-d string arrays ``meta_<key>`` (``meta_unit``: the
length unit, e.g. ``um``, or ``unknown``). Written atomically."""
    arrays: dict[str, np.ndarray] = {
        "z": stack.z_values(),
        "alpha": np.array([p.alpha for p in stack.planes]),
        "beta": np.array([p.beta for p in stack.planes]),
    }
    for k, p in enumerate(stack.planes):
        arrays[f"image_{k:04d}"] = np.asarray(p.image, dtype=np.float32)
        arrays[f"x_{k:04d}"] = p.x
        if p.y is not None:
            arrays[f"y_{k:04d}"] = p.y
    for key, value in stack.meta.items():
        arrays[f"meta_{key}"] = np.array(str(value))
    final = Path(path)
    with atomic_path(final, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return final


def load_stack_npz(path: str | os.PathLike) -> Stack:
    """Read a stack written by :func:`save_stack_npz`."""
    try:
        with np.load(path, allow_pickle=False) as f:
            n = int(f["z"].size)
            planes = []
            for k in range(n):
                z = float(f["z"][k])
                planes.append(
                    Plane(
                        z=None if np.isnan(z) else z,
                        alpha=float(f["alpha"][k]),
                        beta=float(f["beta"][k]),
                        image=f[f"image_{k:04d}"],
                        x=f[f"x_{k:04d}"],
                        y=f[f"y_{k:04d}"] if f"y_{k:04d}" in f.files else None,
                    )
                )
            meta = {k[5:]: str(f[k]) for k in f.files if k.startswith("meta_")}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise CPIError(f"{path} is not a readable cpi-cl stack: {exc}") from exc
    return Stack(planes, meta)
