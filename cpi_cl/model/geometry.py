"""Discrete refocusing geometry of one detector axis (paper Sec. 3, equation numbers in brackets).

Everything here is pure float64 arithmetic on scalars or small arrays. One *axis* means the x
components (or the y components) of both detectors: coordinates ``x_a`` on D_A and ``x_b`` on D_B.

Conventions
-----------
* ``B = [[alpha, beta], [c, d]]`` maps detector coordinates to refocused ones:
  ``(x, t) = B @ (x_a, x_b)`` (eq. 8); ``A = inv(B)`` maps back (eq. 7).
* Detector pixel ``n`` (0-based) of an axis with ``N`` pixels of pitch ``delta`` has its centre at
  ``(n - (N - 1) / 2) * delta + offset``; the photosensitive strip spans
  ``offset +- N * delta / 2``.
* Output grids are regular and, by default (origin ``"centre"``), centred:
  ``x_j = x_c + (j - (M - 1) / 2) * dx`` with ``M = round(FOV / dx)``, and likewise ``t_i`` with
  ``N_t = round(T / dt)``. ``x_c`` is the centre of the field of view,
  ``alpha * offset_a + beta * offset_b`` (the optical axis when the detectors are centred on it).
  ``round`` rounds halves up. Origin ``"edge"`` is the paper's (Sec. 3.3, eq. 17): each axis starts
  at the lower bound of its range, ``x_j = x_0 + j * dx`` with ``x_0 = x_c - FOV / 2`` and
  ``t_i = t_c - T / 2 + i * dt`` (``-radius + i * dt`` with the aperture cut), same ``M`` and
  ``N_t``; its samples sit ``(FOV - (M - 1) dx) / 2`` (about half a step) below the centred ones.
* Interpolation is linear between pixel centres (or nearest-neighbour) and zero beyond the
  outermost pixel centres; a sample within ``EDGE_TOLERANCE`` pixels of the outermost centre counts
  as on it, so that samples which land exactly on pixel centres are not lost to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cpi_cl.errors import GeometryError, ResourceLimitError

#: Samples closer than this (in pixels) to the outermost pixel centre are clamped onto it.
EDGE_TOLERANCE = 1e-9

#: Refuse axis grids with more samples (x * t) than this; each sample costs ~32 bytes on the host.
MAX_AXIS_SAMPLES = 200_000_000

#: Where output grids start (module docstring): centred (default) or at the range's lower edge.
GRID_ORIGINS = ("centre", "edge")


@dataclass(frozen=True)
class DetectorAxis:
    """One axis of one detector: ``n`` pixels of pitch ``pitch`` centred at ``offset``."""

    n: int
    pitch: float
    offset: float = 0.0

    def __post_init__(self) -> None:
        if int(self.n) != self.n or self.n < 1:
            raise GeometryError(f"detector axis needs at least one pixel, got n={self.n!r}")
        if not (math.isfinite(self.pitch) and self.pitch > 0):
            raise GeometryError(f"pixel pitch must be finite and positive, got {self.pitch!r}")
        if not math.isfinite(self.offset):
            raise GeometryError(f"detector offset must be finite, got {self.offset!r}")

    @property
    def first_centre(self) -> float:
        """Coordinate of the centre of pixel 0."""
        return self.offset - (self.n - 1) / 2 * self.pitch

    def centres(self) -> np.ndarray:
        """Pixel-centre coordinates, float64, shape ``(n,)``."""
        return self.first_centre + np.arange(self.n) * self.pitch

    @property
    def length(self) -> float:
        """Photosensitive length ``L = N * delta``."""
        return self.n * self.pitch


@dataclass(frozen=True)
class AxisCoefficients:
    """The refocusing matrix ``B = [[alpha, beta], [c, d]]`` of one axis for one plane."""

    alpha: float
    beta: float
    c: float
    d: float

    def matrix(self) -> np.ndarray:
        """``B`` as a float64 2x2 array (eq. 8, step 3 of Sec. 4)."""
        return refocusing_matrix(self.alpha, self.beta, self.c, self.d)


def refocusing_matrix(alpha: float, beta: float, c: float, d: float) -> np.ndarray:
    """``B = [[alpha, beta], [c, d]]``; refuses non-finite or singular coefficients."""
    b = np.array([[alpha, beta], [c, d]], dtype=np.float64)
    if not np.all(np.isfinite(b)):
        raise GeometryError(f"refocusing coefficients must be finite, got {b.tolist()}")
    det = alpha * d - beta * c
    scale = (abs(alpha) + abs(beta)) * (abs(c) + abs(d))
    if scale == 0.0 or abs(det) <= 1e-12 * scale:
        raise GeometryError(
            f"refocusing matrix B={b.tolist()} is singular (det={det:g}): the second row (c, d) "
            "must not be parallel to (alpha, beta), and (alpha, beta) must not be zero"
        )
    return b


def inverse_matrix(b: np.ndarray) -> np.ndarray:
    """``A = B^-1`` (eq. 7), computed in closed form so that exact zeros stay exact zeros.

    ``A12 = -beta / det`` is exactly 0 when beta is 0 (object in focus on D_A) and
    ``A22 = alpha / det`` when alpha is 0 (in focus on D_B); eqs. 10-12 treat those lines as
    parallel to the t axis.
    """
    (a, b_), (c, d) = b
    det = a * d - b_ * c
    return np.array([[d, -b_], [-c, a]], dtype=np.float64) / det


def field_of_view(alpha: float, beta: float, da: DetectorAxis, db: DetectorAxis) -> float:
    """Eq. (4): ``FOV = |alpha| * delta_a * N_A + |beta| * delta_b * N_B``."""
    return abs(alpha) * da.length + abs(beta) * db.length


def dx_step(alpha: float, beta: float, pitch_a: float, pitch_b: float) -> float:
    """Eq. (22): ``dx = sqrt((alpha * delta_a)^2 + (beta * delta_b)^2)``."""
    return math.hypot(alpha * pitch_a, beta * pitch_b)


def dt_step(b: np.ndarray, pitch_a: float, pitch_b: float) -> float:
    """Eq. (20): ``dt = |det B| / sqrt((beta / delta_a)^2 + (alpha / delta_b)^2)``."""
    (alpha, beta), (c, d) = b
    return abs(alpha * d - beta * c) / math.hypot(beta / pitch_a, alpha / pitch_b)


def pixel_index_matrix(b: np.ndarray, pitch_a: float, pitch_b: float) -> np.ndarray:
    """Eq. (18): ``B' = [[delta_a alpha, delta_b beta], [delta_a c, delta_b d]]``.

    ``B'`` maps pixel indices ``(n_A, n_B)`` to ``(x, t)``; ``|det B'| = dx * dt`` (eq. 21).
    """
    return b * np.array([[pitch_a, pitch_b], [pitch_a, pitch_b]])


def t_range_rectangular(c: float, d: float, da: DetectorAxis, db: DetectorAxis) -> float:
    """Eq. (14): ``b_z - a_z = |c| N_A delta_a + |d| N_B delta_b``."""
    return abs(c) * da.length + abs(d) * db.length


def line_t_interval(
    a: np.ndarray, x: np.ndarray, lo_a: float, hi_a: float, lo_b: float, hi_b: float
) -> tuple[np.ndarray, np.ndarray]:
    """t-interval of the line ``(x_a, x_b) = A @ (x, t)`` inside ``[lo_a, hi_a] x [lo_b, hi_b]``.

    Returns ``(t_lo, t_hi)`` arrays like ``x``; ``t_lo > t_hi`` where the line misses the
    rectangle. Where ``A12 = 0`` (or ``A22 = 0``) the D_A (D_B) bounds do not depend on t: they
    either admit every t or none (the focused-on-a-detector cases of Sec. 3.2.1).
    """
    x = np.asarray(x, dtype=np.float64)
    t_lo = np.full(x.shape, -np.inf)
    t_hi = np.full(x.shape, np.inf)
    for (a1, a2), lo, hi in (((a[0, 0], a[0, 1]), lo_a, hi_a), ((a[1, 0], a[1, 1]), lo_b, hi_b)):
        u = a1 * x
        if a2 == 0.0:
            inside = (u >= lo) & (u <= hi)
            t_lo = np.where(inside, t_lo, np.inf)
            t_hi = np.where(inside, t_hi, -np.inf)
        else:
            with np.errstate(invalid="ignore"):
                t1 = (lo - u) / a2
                t2 = (hi - u) / a2
            t_lo = np.maximum(t_lo, np.minimum(t1, t2))
            t_hi = np.minimum(t_hi, np.maximum(t1, t2))
    return t_lo, t_hi


def integration_extremes(
    a: np.ndarray, x: np.ndarray, da: DetectorAxis, db: DetectorAxis
) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (10)-(12): per-x extremes ``a_z(x), b_z(x)`` of the photosensitive rectangle.

    The rectangle is bounded by the detector edges ``offset +- N delta / 2`` (lines r1, r2, s1,
    s2 of eq. 10). ``a_z > b_z`` where the line misses the detectors.
    """
    return line_t_interval(
        a,
        x,
        da.offset - da.length / 2,
        da.offset + da.length / 2,
        db.offset - db.length / 2,
        db.offset + db.length / 2,
    )


def round_half_up(v: float) -> int:
    """Closest integer, halves rounded up (the 'closest integer' of eq. 17)."""
    return int(math.floor(v + 0.5))


@dataclass(frozen=True)
class AxisGrid:
    """The regular (x, t) grid of one axis for one plane (steps 2-6 of Sec. 4).

    ``x`` and ``t`` are float64 pixel-centre coordinates. ``x`` has ``M = round(FOV / dx)``
    points; ``t`` has ``N_t = round(T / dt)`` points, with ``T`` from eq. (14) or ``2 * radius``
    when the aperture cut with ``c = p1, d = p2`` is used (eqs. 15-16). ``origin``: where both
    start (:data:`GRID_ORIGINS`, module docstring).
    """

    coefficients: AxisCoefficients
    b: np.ndarray
    a: np.ndarray
    fov: float
    dx: float
    dt: float
    t_span: float
    x: np.ndarray
    t: np.ndarray
    origin: str = "centre"

    @property
    def n_x(self) -> int:
        return int(self.x.size)

    @property
    def n_t(self) -> int:
        return int(self.t.size)


def _centred_grid(centre: float, step: float, n: int) -> np.ndarray:
    return centre + (np.arange(n) - (n - 1) / 2) * step


def _edge_grid(centre: float, span: float, step: float, n: int) -> np.ndarray:
    """The paper's ``x_0 + j * step`` with ``x_0 = centre - span / 2``, the range's lower bound."""
    return (centre - span / 2) + np.arange(n) * step


def axis_grid(
    coefficients: AxisCoefficients,
    da: DetectorAxis,
    db: DetectorAxis,
    aperture_radius: float | None = None,
    origin: str = "centre",
) -> AxisGrid:
    """Build the (x, t) grid of one axis.

    With ``aperture_radius`` (the transform is then expected to be ``c = p1, d = p2``) the t
    range is ``[-radius, +radius]`` around t = 0, the aperture centre; otherwise it is the
    rectangular range of eq. (14) centred on ``c * offset_a + d * offset_b``. ``origin``
    ``"centre"`` centres both grids on their ranges, ``"edge"`` starts them at the lower bounds
    (the paper's ``x_0``).
    """
    if origin not in GRID_ORIGINS:
        raise GeometryError(f"grid origin must be one of {', '.join(GRID_ORIGINS)}, got "
                            f"{origin!r}")
    co = coefficients
    b = co.matrix()
    a = inverse_matrix(b)
    fov = field_of_view(co.alpha, co.beta, da, db)
    dx = dx_step(co.alpha, co.beta, da.pitch, db.pitch)
    dt = dt_step(b, da.pitch, db.pitch)
    if aperture_radius is None:
        t_span = t_range_rectangular(co.c, co.d, da, db)
        t_centre = co.c * da.offset + co.d * db.offset
    else:
        if not (math.isfinite(aperture_radius) and aperture_radius > 0):
            raise GeometryError(f"aperture radius must be positive, got {aperture_radius!r}")
        t_span = 2.0 * aperture_radius
        t_centre = 0.0
    # fov / dx <= N_A + N_B (eqs. 4, 22), but t_span / dt overflows: 2 * 1e308 is inf
    if not math.isfinite(float(t_span) / float(dt)):
        raise ResourceLimitError(
            "plane grid with an infinite number of t samples per axis; check the coefficients "
            f"and the aperture radius ({aperture_radius!r})")
    n_x = max(1, round_half_up(fov / dx))
    n_t = max(1, round_half_up(t_span / dt))
    if n_x * n_t > MAX_AXIS_SAMPLES:
        raise ResourceLimitError(
            f"plane grid of {n_x} x {n_t} samples per axis exceeds the limit of "
            f"{MAX_AXIS_SAMPLES}; check the coefficients (alpha={co.alpha}, beta={co.beta}, "
            f"c={co.c}, d={co.d}) and the aperture radius"
        )
    x_centre = co.alpha * da.offset + co.beta * db.offset
    if origin == "edge":
        x = _edge_grid(x_centre, fov, dx, n_x)
        t = _edge_grid(t_centre, t_span, dt, n_t)
    else:
        x = _centred_grid(x_centre, dx, n_x)
        t = _centred_grid(t_centre, dt, n_t)
    return AxisGrid(
        coefficients=co,
        b=b,
        a=a,
        fov=fov,
        dx=dx,
        dt=dt,
        t_span=t_span,
        x=x,
        t=t,
        origin=origin,
    )


def yx_pair(value: object, name: str = "value", error: type[Exception] = ValueError,
            default: float | None = None) -> tuple[float, float]:
    """A pitch or offset given as a scalar (same for y and x) or a ``(y, x)`` pair, as two finite
    floats in the same length unit. ``None`` gives ``(default, default)`` when a default is given;
    anything else (three values, NaN, text) raises ``error`` naming ``name``."""
    import numpy as np

    if value is None:
        if default is None:
            raise error(f"missing {name}")
        return (float(default), float(default))
    try:
        arr = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be a number or a (y, x) pair, got {value!r}") from exc
    if arr.size == 1:
        pair = (float(arr[0]), float(arr[0]))
    elif arr.size == 2:
        pair = (float(arr[0]), float(arr[1]))
    else:
        raise error(f"{name} must be a scalar or a (y, x) pair, got {arr.size} values")
    if not all(math.isfinite(v) for v in pair):
        raise error(f"{name} must be finite, got {pair}")
    return pair
