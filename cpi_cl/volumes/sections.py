"""What a viewer shows of a stack, computed next to the stack so that a browser never downloads
it whole: each plane at a bounded resolution (or a window of it), the xz and yz sections through
a point, maximum-intensity projections of the volume turned about its y axis, and the value at a
point.

Conventions:

* axis order (z, y, x): images are ``image[y, x]``, sections ``values[z, u]`` (u = x for the xz
  section, y for the yz one), projections ``values[y, u]``; row 0 is the smallest coordinate;
* planes are in ascending z: view index ``k`` is the k-th smallest z (the order of the stack EXR
  and of the plane previews); a stack whose planes have no z is taken in its own order, with the
  plane index standing in for z (:attr:`StackView.z_known` is then False);
* coordinates are pixel centres in the stack's length unit
  (:attr:`cpi_cl.volumes.stack.Stack.unit`), z included; every plane keeps its own grid (its
  field of view and pixel size change with z);
* a section keeps the planes' real z: one row per plane, at that plane's z, never resampled to a
  regular z axis, so a non-uniform z list is drawn where it was refocused;
* values are the planes' image values (float32 in, computed in float64, returned as float32);
  NaN marks a point outside a plane's field of view. A point within half a pixel beyond the
  outermost pixel centre is on that pixel (it lies inside the pixel's box); linear
  interpolation between pixel centres elsewhere.

Pure NumPy on a :class:`~cpi_cl.volumes.stack.Stack`; no HTTP and no image files here (the
service's job routes serve these arrays and encode the projections as PNG).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.volumes.stack import Stack

#: the most pixels along either side of anything returned (a plane window, a section's width)
MAX_SIDE = 1024
#: the most pixels along either side of a projection frame
MAX_FRAME = 512
#: the default frame size: the volume's diagonal spans this many pixels
FRAME_SIZE = 256
#: the voxels of the resampled cube a projection is cast through (planes beyond it are pooled)
MAX_CUBE_VOXELS = 1 << 23
#: ray samples along one ray at most
MAX_RAY_SAMPLES = 1024
#: the angles (degrees) a viewer is offered for the turning projection
MIP_ANGLES = tuple(range(0, 360, 15))
#: the robust contrast limits are these percentiles of every plane's finite values
AUTO_PERCENTILES = (0.5, 99.5)
#: values sampled (evenly over all planes) for the percentiles
LIMIT_SAMPLES = 1 << 20

#: Colour maps as RGB control points in 0..1, evenly spaced from the low to the high limit;
#: the web pages draw with the same table (server/static/common.js).
COLORMAPS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "gray": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
    "viridis": ((0.267, 0.005, 0.329), (0.283, 0.141, 0.458), (0.254, 0.265, 0.530),
                (0.207, 0.372, 0.553), (0.164, 0.471, 0.558), (0.128, 0.567, 0.551),
                (0.135, 0.659, 0.518), (0.267, 0.749, 0.441), (0.478, 0.821, 0.318),
                (0.741, 0.873, 0.150), (0.993, 0.906, 0.144)),
    "magma": ((0.001, 0.000, 0.016), (0.078, 0.055, 0.212), (0.231, 0.059, 0.439),
              (0.392, 0.102, 0.502), (0.549, 0.161, 0.506), (0.718, 0.216, 0.475),
              (0.871, 0.286, 0.408), (0.969, 0.439, 0.361), (0.996, 0.624, 0.427),
              (0.996, 0.812, 0.573), (0.988, 0.992, 0.749)),
    "inferno": ((0.001, 0.000, 0.016), (0.086, 0.043, 0.224), (0.259, 0.039, 0.408),
                (0.416, 0.090, 0.431), (0.576, 0.149, 0.404), (0.737, 0.216, 0.329),
                (0.867, 0.318, 0.227), (0.953, 0.471, 0.098), (0.988, 0.647, 0.039),
                (0.965, 0.843, 0.275), (0.988, 1.000, 0.643)),
}
#: the colour of NaN (outside every field of view, no ray through the volume)
NAN_RGB = (40, 40, 40)


class ViewError(CPIError):
    """A view asked of a stack that it does not have: ``kind`` names the problem
    (``no-such-plane``, ``coordinate-out-of-range``, ``too-large``, ``not-a-volume``,
    ``invalid-parameter``)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Axis:
    """A regular axis of pixel centres ``first + i * step``, ``i < n``, in the stack's unit."""

    first: float
    step: float
    n: int

    def coords(self) -> np.ndarray:
        return self.first + np.arange(self.n, dtype=np.float64) * self.step

    @property
    def last(self) -> float:
        return self.first + (self.n - 1) * self.step

    def as_dict(self) -> dict:
        return {"first": self.first, "step": self.step, "n": self.n}


@dataclass(frozen=True)
class Window:
    """A plane (or a window of it) at a resolution: ``values[y, x]`` (``[x]`` for a 2D
    Gamma), each pixel the mean of ``step`` x ``step`` pixels of the plane (fewer at the
    far edges), centred at ``x`` / ``y``."""

    values: np.ndarray
    x: Axis
    y: Axis | None
    step: int


@dataclass(frozen=True)
class Section:
    """``values[k, u]``: plane ``k`` (ascending z, at ``z[k]``) along the lateral axis ``u``,
    through ``axis`` = ``"xz"`` (u is x, at y = ``at``) or ``"yz"`` (u is y, at x = ``at``)."""

    axis: str
    at: float | None
    values: np.ndarray
    z: np.ndarray
    u: Axis


@dataclass(frozen=True)
class Projection:
    """A maximum-intensity projection ``values[y, u]`` along rays at ``angle`` degrees from the
    z axis towards +x, turned about the y axis: u = (x - x_c) cos(angle) + (z - z_c) sin(angle)
    (so angle 0 looks along z and u is x; angle 90 looks along -x and u is z - z_c). Pixels are
    square in physical units (``u.step == y.step``); NaN where no ray meets the volume."""

    angle: float
    values: np.ndarray
    u: Axis
    y: Axis
    centre: tuple[float, float]  #: (x_c, z_c), the axis of the turn


def _regular(c: np.ndarray) -> Axis:
    c = np.asarray(c, dtype=np.float64)
    step = float(c[1] - c[0]) if c.size > 1 else 0.0
    return Axis(float(c[0]), step, int(c.size))


def _span(c: np.ndarray) -> tuple[float, float]:
    """The coordinates a pixel axis covers: its centres and half a pixel beyond each end."""
    half = abs(float(c[1] - c[0])) / 2 if c.size > 1 else 0.0
    return float(c[0]) - half, float(c[-1]) + half


def interpolate(coord: np.ndarray, values: np.ndarray, at: np.ndarray, axis: int = 0
                ) -> np.ndarray:
    """``values`` (float64) sampled along ``axis`` at the points ``at``: linear between the
    ascending pixel centres ``coord``, the edge value up to half a pixel beyond an outermost
    centre, NaN further out."""
    coord = np.asarray(coord, dtype=np.float64)
    at = np.atleast_1d(np.asarray(at, dtype=np.float64))
    v = np.moveaxis(np.asarray(values, dtype=np.float64), axis, 0)
    lo, hi = _span(coord)
    tol = 1e-9 * (hi - lo if hi > lo else 1.0)
    outside = ~((at >= lo - tol) & (at <= hi + tol))
    if coord.size == 1:
        out = np.repeat(v[:1], at.size, axis=0)
    else:
        a = np.clip(at, coord[0], coord[-1])
        i = np.clip(np.searchsorted(coord, a, side="right") - 1, 0, coord.size - 2)
        t = ((a - coord[i]) / (coord[i + 1] - coord[i])).reshape((-1,) + (1,) * (v.ndim - 1))
        out = v[i] * (1.0 - t) + v[i + 1] * t
    out[outside] = np.nan
    return np.moveaxis(out, 0, axis)


def colour(values: np.ndarray, lo: float, hi: float, cmap: str = "gray") -> np.ndarray:
    """RGB uint8 ``[..., 3]`` of ``values`` on the colour map ``cmap`` (:data:`COLORMAPS`),
    ``lo`` and below the first colour, ``hi`` and above the last; NaN is :data:`NAN_RGB`."""
    if cmap not in COLORMAPS:
        raise ViewError("invalid-parameter", f"unknown colour map {cmap!r}; use one of "
                        f"{', '.join(COLORMAPS)}")
    points = np.asarray(COLORMAPS[cmap], dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.full(v.shape, 0.5)
    pos = np.nan_to_num(t, nan=0.0) * (len(points) - 1)
    i = np.minimum(pos.astype(np.intp), len(points) - 2)
    f = (pos - i)[..., None]
    rgb = ((points[i] * (1.0 - f) + points[i + 1] * f) * 255.0 + 0.5).astype(np.uint8)
    rgb[~np.isfinite(v)] = NAN_RGB
    return rgb


def _finite(name: str, v: float) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise ViewError("invalid-parameter", f"{name} must be a finite number, got {v!r}")
    return v


class StackView:
    """The views of one stack (planes sorted by z, lateral axes ascending); what is costly to
    compute (the contrast limits, the cube of a projection) is kept for the next request."""

    def __init__(self, stack: Stack) -> None:
        if not stack.planes:
            raise ViewError("invalid-parameter", "the stack has no planes")
        self.unit = stack.unit
        self.four_d = stack.four_d
        self.z_known = all(p.z is not None for p in stack.planes)
        order = list(range(len(stack.planes)))
        if self.z_known:
            order.sort(key=lambda k: stack.planes[k].z)
        self.images: list[np.ndarray] = []
        self.xs: list[np.ndarray] = []
        self.ys: list[np.ndarray | None] = []
        for k in order:
            p = stack.planes[k]
            img = np.asarray(p.image, dtype=np.float32)
            x = np.asarray(p.x, dtype=np.float64)
            if x.size > 1 and x[1] < x[0]:
                x, img = x[::-1], np.flip(img, axis=-1)
            y = None if p.y is None else np.asarray(p.y, dtype=np.float64)
            if y is not None and y.size > 1 and y[1] < y[0]:
                y, img = y[::-1], np.flip(img, axis=0)
            self.images.append(img)
            self.xs.append(x)
            self.ys.append(y)
        self.z = np.array([stack.planes[k].z if self.z_known else float(i)
                           for i, k in enumerate(order)], dtype=np.float64)
        self._limits: dict | None = None
        self._cubes: dict = {}
        self._frames: dict[tuple[float, int], Projection] = {}
        self._lock = threading.Lock()  # the kept results are shared by a server's threads
        self.nbytes = sum(img.nbytes for img in self.images)

    def __len__(self) -> int:
        return len(self.images)

    # --- what there is -----------------------------------------------------------------------
    def extent(self) -> dict[str, tuple[float, float]]:
        """The lateral span every plane covers together (pixel boxes, not centres) and the z
        range, in the stack's unit (z: plane indices when the planes have no z)."""
        xs = [_span(x) for x in self.xs]
        out = {"x": (min(a for a, _ in xs), max(b for _, b in xs)),
               "z": (float(self.z[0]), float(self.z[-1]))}
        if self.four_d:
            ys = [_span(y) for y in self.ys]  # type: ignore[arg-type]
            out["y"] = (min(a for a, _ in ys), max(b for _, b in ys))
        return out

    def limits(self) -> dict[str, float]:
        """``{min, max, lo, hi}`` of the finite values of every plane: ``lo``/``hi`` their
        :data:`AUTO_PERCENTILES` (estimated from at most :data:`LIMIT_SAMPLES` values spread
        evenly over the planes), the shared contrast a viewer starts with."""
        with self._lock:
            return dict(self._compute_limits())

    def _compute_limits(self) -> dict[str, float]:
        if self._limits is None:
            total = sum(img.size for img in self.images)
            stride = max(1, math.ceil(total / LIMIT_SAMPLES))
            vmin, vmax, sample = math.inf, -math.inf, []
            for img in self.images:
                v = img[np.isfinite(img)]
                if v.size:
                    vmin, vmax = min(vmin, float(v.min())), max(vmax, float(v.max()))
                    sample.append(v.reshape(-1)[::stride].astype(np.float64))
            if not sample:
                self._limits = {"min": 0.0, "max": 0.0, "lo": 0.0, "hi": 0.0}
            else:
                lo, hi = np.percentile(np.concatenate(sample), AUTO_PERCENTILES)
                if not hi > lo:
                    lo, hi = vmin, vmax
                self._limits = {"min": vmin, "max": vmax, "lo": float(lo), "hi": float(hi)}
        return self._limits

    def describe(self) -> dict:
        """The viewer's table of contents: unit, planes (z and grid), extent, shared limits."""
        planes = []
        for k in range(len(self)):
            d = {"index": k, "z": float(self.z[k]) if self.z_known else None,
                 "shape": list(self.images[k].shape), "x": _regular(self.xs[k]).as_dict()}
            if self.four_d:
                d["y"] = _regular(self.ys[k]).as_dict()  # type: ignore[arg-type]
            planes.append(d)
        ext = self.extent()
        return {"unit": self.unit, "dims": "zyx" if self.four_d else "zx",
                "z_known": self.z_known, "planes": planes,
                "extent": {k: list(v) for k, v in ext.items()}, "limits": self.limits(),
                "max_side": MAX_SIDE, "max_frame": MAX_FRAME,
                "mip_angles": list(MIP_ANGLES) if self.four_d and self.z_known else [],
                "colormaps": list(COLORMAPS)}

    def _plane_index(self, k: int) -> int:
        if not 0 <= k < len(self):
            raise ViewError("no-such-plane", f"no plane {k}: the stack has planes 0 ... "
                            f"{len(self) - 1} (ascending z)")
        return k

    # --- a plane -------------------------------------------------------------------------------
    def plane(self, k: int, step: int | None = None, rows: tuple[int, int] | None = None,
              cols: tuple[int, int] | None = None, max_side: int = MAX_SIDE) -> Window:
        """Plane ``k`` (ascending z), or the window ``rows`` x ``cols`` of it (pixel index
        ranges ``[start, stop)``), each output pixel the mean of ``step`` x ``step`` plane
        pixels; ``step`` None: the smallest that keeps both sides within ``max_side``."""
        img = self.images[self._plane_index(k)]
        ny, nx = (img.shape if self.four_d else (1, img.shape[0]))
        r0, r1 = self._range("rows", rows, ny) if self.four_d else (0, 1)
        c0, c1 = self._range("cols", cols, nx)
        if step is None:
            step = max(1, math.ceil(max(r1 - r0, c1 - c0) / max_side))
        if step < 1:
            raise ViewError("invalid-parameter", f"step must be >= 1, got {step}")
        out_y, out_x = math.ceil((r1 - r0) / step), math.ceil((c1 - c0) / step)
        if max(out_y if self.four_d else 1, out_x) > max_side:
            raise ViewError("too-large", f"{out_y} x {out_x} pixels at step {step}: at most "
                            f"{max_side} per side; use step >= "
                            f"{math.ceil(max(r1 - r0, c1 - c0) / max_side)}")
        block = np.asarray(img, dtype=np.float64)
        if self.four_d:
            block = _block_mean(block[r0:r1, c0:c1], step, axis=0)
            block = _block_mean(block, step, axis=1)
        else:
            block = _block_mean(block[c0:c1], step, axis=0)
        x = self.xs[k]
        dx = float(x[1] - x[0]) if x.size > 1 else 0.0
        xa = Axis(float(x[c0]) + dx * (step - 1) / 2, dx * step, out_x)
        ya = None
        if self.four_d:
            y = self.ys[k]
            dy = float(y[1] - y[0]) if y.size > 1 else 0.0
            ya = Axis(float(y[r0]) + dy * (step - 1) / 2, dy * step, out_y)
        return Window(block.astype(np.float32), xa, ya, step)

    @staticmethod
    def _range(name: str, r: tuple[int, int] | None, n: int) -> tuple[int, int]:
        if r is None:
            return 0, n
        a, b = int(r[0]), int(r[1])
        if not 0 <= a < b <= n:
            raise ViewError("coordinate-out-of-range", f"{name} {a}:{b} is not a range within "
                            f"0:{n}")
        return a, b

    # --- a value -------------------------------------------------------------------------------
    def value(self, k: int, x: float, y: float | None = None) -> dict:
        """The pixel of plane ``k`` whose box holds the point ``(x, y)``: its value, indices
        ``(i, j)`` (row, column), centre and z. ViewError when the point is outside the
        plane's field of view."""
        k = self._plane_index(k)
        x = _finite("x", x)
        j = self._pixel("x", self.xs[k], x, k)
        out = {"index": k, "z": float(self.z[k]) if self.z_known else None, "j": j,
               "x": float(self.xs[k][j])}
        if self.four_d:
            if y is None:
                raise ViewError("invalid-parameter", "a 4D stack's value needs y as well as x")
            i = self._pixel("y", self.ys[k], _finite("y", y), k)  # type: ignore[arg-type]
            out.update(i=i, y=float(self.ys[k][i]), value=float(self.images[k][i, j]))  # type: ignore[index]
        else:
            out["value"] = float(self.images[k][j])
        out["unit"] = self.unit
        return out

    def _pixel(self, name: str, c: np.ndarray, v: float, k: int) -> int:
        lo, hi = _span(c)
        tol = 1e-9 * max(hi - lo, 1e-300)
        if not lo - tol <= v <= hi + tol:
            raise ViewError("coordinate-out-of-range", f"{name} = {v:g} is outside plane {k}'s "
                            f"field of view ({lo:g} ... {hi:g} {self.unit})")
        if c.size == 1:
            return 0
        return int(np.clip(round((v - c[0]) / (c[1] - c[0])), 0, c.size - 1))

    # --- sections ------------------------------------------------------------------------------
    def section(self, axis: str, at: float | None = None, width: int = MAX_SIDE) -> Section:
        """The ``axis`` section (``"xz"`` at y = ``at``, ``"yz"`` at x = ``at``; a 2D Gamma's
        stack has only ``"xz"``, with no ``at``) on a lateral grid covering every plane, at the
        finest plane's pixel size or coarser so that it has at most ``width`` columns."""
        if axis not in ("xz", "yz"):
            raise ViewError("invalid-parameter", f"axis must be xz or yz, got {axis!r}")
        if not 2 <= width <= MAX_SIDE:
            raise ViewError("invalid-parameter", f"width must be 2 ... {MAX_SIDE}, got {width}")
        if not self.four_d:
            if axis != "xz" or at is not None:
                raise ViewError("not-a-volume", "a 2D Gamma's stack has one section, xz, "
                                "through every plane (no y)")
            rows = [img.astype(np.float64) for img in self.images]
            coords = self.xs
        else:
            if at is None:
                raise ViewError("invalid-parameter", f"the {axis} section needs "
                                f"{'y' if axis == 'xz' else 'x'}")
            at = _finite("y" if axis == "xz" else "x", at)
            across = self.ys if axis == "xz" else self.xs
            lo = min(_span(c)[0] for c in across)  # type: ignore[arg-type]
            hi = max(_span(c)[1] for c in across)  # type: ignore[arg-type]
            if not lo <= at <= hi:
                raise ViewError("coordinate-out-of-range",
                                f"{'y' if axis == 'xz' else 'x'} = {at:g} is outside every "
                                f"plane ({lo:g} ... {hi:g} {self.unit})")
            rows, coords = [], []
            for k in range(len(self)):
                if axis == "xz":
                    rows.append(interpolate(self.ys[k], self.images[k], at, axis=0)[0])
                    coords.append(self.xs[k])
                else:
                    rows.append(interpolate(self.xs[k], self.images[k], at, axis=1)[:, 0])
                    coords.append(self.ys[k])
        u = _lateral_grid(coords, width)
        uc = u.coords()
        values = np.stack([interpolate(c, r, uc) for c, r in zip(coords, rows, strict=True)])
        return Section(axis, at, values.astype(np.float32), self.z.copy(), u)

    # --- projections ---------------------------------------------------------------------------
    def projection(self, angle: float, size: int = FRAME_SIZE) -> Projection:
        """The maximum-intensity projection at ``angle`` degrees (see :class:`Projection`):
        the volume is the planes resampled onto a common lateral grid of the frame's pixel
        size (bilinear) and linear in z between neighbouring planes at their real z; rays are
        sampled at most a pixel and a plane spacing apart (the volume's faces held one sample
        beyond, so that no ray steps over its first or last plane). The pixel size is the same
        for every angle (the volume's x-z diagonal spans ``size`` pixels), so the frames of a
        turn line up. A stack with more planes than the cube holds pools neighbouring planes
        by their maximum first."""
        if not self.four_d:
            raise ViewError("not-a-volume", "a 2D Gamma's stack is one xz image: it has no "
                            "projection to turn")
        if not self.z_known:
            raise ViewError("not-a-volume", "the planes have no z: there is no volume to turn")
        if not 8 <= size <= MAX_FRAME:
            raise ViewError("invalid-parameter", f"size must be 8 ... {MAX_FRAME}, got {size}")
        angle = _finite("angle", angle)
        if abs(angle) > 720:
            raise ViewError("invalid-parameter", f"angle must be within ±720 degrees, got "
                            f"{angle:g}")
        with self._lock:
            kept = self._frames.get((angle, size))
            if kept is None:
                kept = self._project(angle, size)
                if len(self._frames) >= 2 * len(MIP_ANGLES):
                    self._frames.pop(next(iter(self._frames)))
                self._frames[(angle, size)] = kept
            return kept

    def _project(self, angle: float, size: int) -> Projection:
        ext = self.extent()
        (x0, x1), (z0, z1) = ext["x"], ext["z"]
        xc, zc = (x0 + x1) / 2, (z0 + z1) / 2
        diag = math.hypot(x1 - x0, z1 - z0)
        steps = [abs(float(c[1] - c[0])) for c in (*self.xs, *self.ys)  # type: ignore[union-attr]
                 if c.size > 1]
        h = max(min(steps, default=0.0), diag / size)
        cube, gx, gy, gz = self._cube(h)
        theta = math.radians(angle)
        cos, sin = math.cos(theta), math.sin(theta)
        nu = max(1, math.ceil(diag / h))
        u = (np.arange(nu) - (nu - 1) / 2) * h
        dz = float(np.min(np.diff(gz))) if gz.size > 1 else h
        ds = min(h, dz)
        ns = min(MAX_RAY_SAMPLES, max(2, math.ceil(diag / ds) + 1))
        s = np.linspace(-diag / 2, diag / 2, ns)
        out = np.full((nu, gy.size), np.nan)
        for chunk in np.array_split(s, max(1, ns // 16)):
            # a point (u, s) of the view is x - x_c = u cos - s sin, z - z_c = u sin + s cos
            px = (u[:, None] * cos - chunk[None, :] * sin + xc).reshape(-1)
            pz = (u[:, None] * sin + chunk[None, :] * cos + zc).reshape(-1)
            samples = _trilinear_rows(cube, gx, gz, px, pz, ds)
            out = np.fmax(out, np.fmax.reduce(samples.reshape(nu, chunk.size, gy.size), axis=1))
        return Projection(angle, out.T.astype(np.float32), Axis(float(u[0]), h, nu),
                          _regular(gy), (xc, zc))

    def _cube(self, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(cube[z, y, x], x, y, z)``: every plane resampled onto one lateral grid of step
        ``h`` (NaN outside its field of view), neighbouring planes pooled by their maximum
        when the cube would pass :data:`MAX_CUBE_VOXELS`."""
        kept = self._cubes.get(h)
        if kept is not None:
            return kept
        ext = self.extent()
        gx = _centred(ext["x"], h)
        gy = _centred(ext["y"], h)
        per_plane = gx.size * gy.size
        groups = max(1, min(len(self), MAX_CUBE_VOXELS // max(per_plane, 1)))
        bounds = np.linspace(0, len(self), groups + 1).round().astype(int)
        cube = np.full((groups, gy.size, gx.size), np.nan, dtype=np.float32)
        gz = np.empty(groups)
        for g in range(groups):
            members = range(bounds[g], bounds[g + 1])
            for k in members:
                rows = interpolate(self.ys[k], self.images[k], gy, axis=0)  # type: ignore[arg-type]
                plane = interpolate(self.xs[k], rows, gx, axis=1)
                cube[g] = np.fmax(cube[g], plane)
            gz[g] = float(np.mean(self.z[bounds[g]:bounds[g + 1]]))
        self._cubes = {h: (cube, gx, gy, gz)}  # one turn at a time: the last size asked for
        return self._cubes[h]


def _block_mean(a: np.ndarray, step: int, axis: int) -> np.ndarray:
    """Means of consecutive blocks of ``step`` along ``axis`` (the last block may be short)."""
    if step == 1:
        return a
    n = a.shape[axis]
    starts = np.arange(0, n, step)
    sums = np.add.reduceat(a, starts, axis=axis)
    counts = np.diff(np.append(starts, n)).astype(np.float64)
    shape = [1] * a.ndim
    shape[axis] = counts.size
    return sums / counts.reshape(shape)


def _centred(span: tuple[float, float], h: float) -> np.ndarray:
    """Pixel centres of step ``h`` covering ``span``, centred on it."""
    lo, hi = span
    n = max(1, math.ceil((hi - lo) / h - 1e-9))
    return (lo + hi) / 2 + (np.arange(n) - (n - 1) / 2) * h


def _lateral_grid(coords: list[np.ndarray], width: int) -> Axis:
    """A regular axis over the centres of every plane, at the finest plane's step, coarser
    when that would pass ``width`` samples."""
    lo = min(float(c[0]) for c in coords)
    hi = max(float(c[-1]) for c in coords)
    steps = [abs(float(c[1] - c[0])) for c in coords if c.size > 1]
    if not steps or hi <= lo:
        return Axis(lo, 0.0, 1)
    d = min(steps)
    n = int(math.floor((hi - lo) / d + 1e-9)) + 1
    if n > width:
        n, d = width, (hi - lo) / (width - 1)
    centre = (lo + hi) / 2
    return Axis(centre - (n - 1) / 2 * d, d, n)


def _trilinear_rows(cube: np.ndarray, gx: np.ndarray, gz: np.ndarray, px: np.ndarray,
                    pz: np.ndarray, pad: float) -> np.ndarray:
    """``cube`` (``[z, y, x]``) at the points ``(px, pz)``, every row y at once: linear in x
    between the regular centres ``gx``, linear in z between the planes at ``gz`` (ascending,
    any spacing); the edge pixels and the end planes are held up to ``pad`` beyond (at least
    half a pixel: the pixel's box), so that a ray sampled every ``pad`` meets them; NaN
    outside. Returns ``[point, y]``."""
    h = float(gx[1] - gx[0]) if gx.size > 1 else 1.0
    fx = (px - gx[0]) / h
    reach = max(0.5, pad / h)
    inside = ((fx >= -reach) & (fx <= gx.size - 1 + reach)
              & (pz >= gz[0] - pad) & (pz <= gz[-1] + pad))
    fx = np.clip(fx, 0, gx.size - 1)
    ix = np.clip(np.floor(fx).astype(np.intp), 0, max(gx.size - 2, 0))
    tx = (fx - ix) if gx.size > 1 else np.zeros_like(fx)
    ix1 = np.minimum(ix + 1, gx.size - 1)
    if gz.size > 1:
        iz = np.clip(np.searchsorted(gz, pz, side="right") - 1, 0, gz.size - 2)
        tz = np.clip((pz - gz[iz]) / (gz[iz + 1] - gz[iz]), 0.0, 1.0)
        iz1 = iz + 1
    else:
        iz = iz1 = np.zeros(pz.shape, np.intp)
        tz = np.zeros_like(pz)
    sel = np.flatnonzero(inside)
    out = np.full((px.size, cube.shape[1]), np.nan, dtype=np.float32)
    if sel.size:
        a, b, c = ix[sel], ix1[sel], tx[sel, None].astype(np.float32)
        lo = cube[iz[sel], :, a] * (1 - c) + cube[iz[sel], :, b] * c
        hi = cube[iz1[sel], :, a] * (1 - c) + cube[iz1[sel], :, b] * c
        t = tz[sel, None].astype(np.float32)
        out[sel] = lo * (1 - t) + hi * t
    return out
