"""Optics models: the coefficients alpha(z), beta(z), p1, p2 of eq. (3) for real CPI setups.

Lengths are in whatever unit the caller uses for ``f`` and ``z`` (mm in the paper); the
coefficients are dimensionless. ``alpha``/``beta`` multiply detector coordinates
(``x = alpha * x_a + beta * x_b`` is the object coordinate, eq. 3); ``p1``/``p2`` give the
coordinate on the limiting aperture, ``p1 * x_a + p2 * x_b``, and do not depend on z.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from cpi_cl.errors import GeometryError
from cpi_cl.model.geometry import GRID_ORIGINS, AxisCoefficients

TRANSFORMS = ("aperture", "rotation", "shear-a", "shear-b")
#: The most planes one request may ask for (a z list, a z range, alpha/beta lists): the one
#: plane limit of the CLI, the service (its JSON schema says it too) and batch manifests.
MAX_PLANES = 10_000


def check_plane_count(n: int, what: str = "planes requested") -> int:
    """``n`` if it is within :data:`MAX_PLANES` (GeometryError naming ``what`` otherwise)."""
    if n > MAX_PLANES:
        raise GeometryError(f"{n} {what}; the limit is {MAX_PLANES}")
    return n


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise GeometryError(f"{name} must be finite, got {value!r}")
    return value


@dataclass(frozen=True)
class ArbitraryPlanes:
    """CPI between arbitrary planes (App. A.2): one lens of focal length ``f`` images the planes
    at ``za`` and ``zb`` onto D_A and D_B.

    ``c(z) = (z - zb) / (za - zb)``, ``M_i = f / (z_i - f)``,
    ``alpha = c / M_A``, ``beta = (1 - c) / M_B``, ``(p1, p2) = (alpha(0), beta(0))`` (lens plane).
    The images are taken upright (``x_i = M_i r``); one lens with both detectors behind it
    inverts them: :class:`SingleLens`.
    """

    f: float
    za: float
    zb: float
    name: ClassVar[str] = "arbitrary-planes"

    def __post_init__(self) -> None:
        for n in ("f", "za", "zb"):
            _finite(n, getattr(self, n))
        if self.za == self.zb:
            raise GeometryError("arbitrary-planes model needs za != zb")
        if self.za == self.f or self.zb == self.f:
            raise GeometryError("za and zb must differ from f (infinite magnification)")
        if self.f == 0:
            raise GeometryError("focal length f must be non-zero")

    def magnifications(self) -> tuple[float, float]:
        return self.f / (self.za - self.f), self.f / (self.zb - self.f)

    def coefficients(self, z: float) -> tuple[float, float]:
        z = _finite("z", z)
        ma, mb = self.magnifications()
        cz = (z - self.zb) / (self.za - self.zb)
        return cz / ma, (1.0 - cz) / mb

    def aperture_coefficients(self) -> tuple[float, float]:
        return self.coefficients(0.0)


@dataclass(frozen=True)
class CorrelationLightFieldMicroscope:
    """Correlation light-field microscopy (App. A.1): objective of focal length ``f``, microscope
    magnification ``ma`` onto D_A, magnification ``mb`` of the objective onto D_B.

    ``alpha = -(z / f) / M_A``, ``beta = (1 - z / f) / M_B``, ``(p1, p2) = (0, 1 / M_B)``.
    """

    f: float
    ma: float
    mb: float
    name: ClassVar[str] = "clm"

    def __post_init__(self) -> None:
        for n in ("f", "ma", "mb"):
            if _finite(n, getattr(self, n)) == 0:
                raise GeometryError(f"clm model needs a non-zero {n}")

    def coefficients(self, z: float) -> tuple[float, float]:
        z = _finite("z", z)
        return -(z / self.f) / self.ma, (1.0 - z / self.f) / self.mb

    def aperture_coefficients(self) -> tuple[float, float]:
        return 0.0, 1.0 / self.mb


@dataclass(frozen=True)
class SingleLens(ArbitraryPlanes):
    """The paper's Fig. 1 layout: CPI between arbitrary planes with one lens of focal length
    ``f`` and both detectors behind it, D_A conjugate to the plane at ``za`` and D_B to the
    plane at ``zb`` (distances from the lens, on the object side; lengths in one unit).

    A single lens forms real, *inverted* images: a point at transverse position ``r`` (a 2D
    vector: x and y alike) on the plane at ``z_i`` is imaged at ``x_i = m_i r`` on its detector
    with the signed lateral magnification ``m_i = -f / (z_i - f)`` (thin-lens equation, image
    distance ``s_i = f z_i / (z_i - f)``, ``m_i = -s_i / z_i``). :class:`ArbitraryPlanes` writes
    eq. (A2) with ``M_i = f / (z_i - f) > 0``, i.e. upright images, so it describes this layout
    only with both detectors mirrored on every axis. Here the coefficients are those of
    App. A.2 with the signed magnifications, ``alpha = c / m_A``, ``beta = (1 - c) / m_B``,
    ``(p1, p2) = (alpha(0), beta(0))`` (the lens plane is the limiting aperture: ``t`` is the
    transverse coordinate on the lens, so ``--aperture`` takes the lens radius).

    Why the inversion is in the model and not in flips: it is what one lens does to both
    images on both axes at once (a point inversion, i.e. a rotation by 180 degrees, with the
    sign given by the thin-lens equation: positive again for a plane inside the focal length),
    not a mirror of one arm along one axis. Flips (:class:`Orientation`) stay free for what
    the layout adds on top - a beam-splitter reflection in one arm, a camera read out
    reversed - and compose with the inversion instead of replacing it: ``--flip-b y`` on top of
    this model is D_B's extra mirror, whereas a preset written as ``--flip-a xy --flip-b xy``
    would lose its x inversion to an explicit ``--flip-b y``. The signed magnifications also
    put an off-axis detector's field of view on the right side (``alpha * offset_a + beta *
    offset_b``).
    """

    name: ClassVar[str] = "single-lens"

    def magnifications(self) -> tuple[float, float]:
        """Signed lateral magnifications ``(m_A, m_B) = (-f / (za - f), -f / (zb - f))``:
        negative for real (inverted) images."""
        return self.f / (self.f - self.za), self.f / (self.f - self.zb)


#: The optics models that give alpha(z), beta(z), p1, p2, by name (``--optics NAME``, the
#: service's ``optics.model``): a frozen dataclass of float parameters (its fields are the
#: parameters' names in every entry point: ``--f``, ``"f"``...) with ``coefficients(z)`` and
#: ``aperture_coefficients()``. A new model goes here (and, for the service's JSON schema, as
#: a pydantic model of the same name and fields in :mod:`cpi_cl.request.schema`;
#: tests/test_request_model.py checks that the two agree).
MODELS: dict[str, type] = {m.name: m for m in (ArbitraryPlanes, SingleLens,
                                               CorrelationLightFieldMicroscope)}


def model_parameters(model: type | object) -> tuple[str, ...]:
    """The parameter names of an optics model (class or instance), in declaration order."""
    return tuple(f.name for f in dataclasses.fields(model))


@dataclass(frozen=True)
class ExplicitCoefficients:
    """The 'explicit' model: per-plane ``alpha``, ``beta`` given directly (no z, no p1, p2)."""

    alpha: tuple[float, ...]
    beta: tuple[float, ...]
    name: ClassVar[str] = "explicit"

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha", tuple(float(v) for v in self.alpha))
        object.__setattr__(self, "beta", tuple(float(v) for v in self.beta))


@dataclass(frozen=True)
class Orientation:
    """Per-axis sign of each detector's coordinates relative to the object frame.

    Real setups mirror one arm: with ``flip_b = ("y",)`` the y coefficients that multiply D_B
    coordinates change sign (``beta_y = -beta_x``, ``p2_y = -p2_x``), as in the authors' code.
    """

    flip_a: tuple[str, ...] = ()
    flip_b: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for f in (*self.flip_a, *self.flip_b):
            if f not in ("x", "y"):
                raise GeometryError(f"flip axes must be 'x' or 'y', got {f!r}")

    def signs(self, axis: str) -> tuple[float, float]:
        return (-1.0 if axis in self.flip_a else 1.0, -1.0 if axis in self.flip_b else 1.0)


NO_FLIP = Orientation()


def second_row(
    transform: str | tuple[float, float], alpha: float, beta: float, p1: float, p2: float
) -> tuple[float, float]:
    """The arbitrary second row ``(c, d)`` of B for a named transform (Fig. 2, Sec. 3.2.2).

    * ``aperture``: ``(p1, p2)`` - t is the coordinate on the limiting aperture (Fig. 3);
    * ``rotation``: ``(-beta, alpha) / |(alpha, beta)|`` - t is arc length along the line;
    * ``shear-a``: ``(0, 1)`` - shear along D_A, ``t = x_b``;
    * ``shear-b``: ``(1, 0)`` - shear along D_B, ``t = x_a``;
    * a ``(c, d)`` pair is used as it is.
    """
    if isinstance(transform, tuple):
        return _finite("c", transform[0]), _finite("d", transform[1])
    if transform == "aperture":
        return p1, p2
    if transform == "rotation":
        n = math.hypot(alpha, beta)
        if n == 0:
            raise GeometryError("rotation transform needs (alpha, beta) != (0, 0)")
        return -beta / n, alpha / n
    if transform == "shear-a":
        return 0.0, 1.0
    if transform == "shear-b":
        return 1.0, 0.0
    raise GeometryError(f"unknown transform {transform!r}; choose one of {', '.join(TRANSFORMS)}")


@dataclass(frozen=True)
class Aperture:
    """Limiting aperture of radius ``radius`` (eqs. 15-16): pixels with
    ``|p1 r_a + p2 r_b| > radius`` are cut. Per-axis ``p`` after orientation signs."""

    radius: float
    p1_x: float
    p2_x: float
    p1_y: float | None = None
    p2_y: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise GeometryError(f"aperture radius must be finite and positive, got {self.radius}")
        for n in ("p1_x", "p2_x", "p1_y", "p2_y"):
            v = getattr(self, n)
            if v is not None:
                _finite(n, v)


@dataclass(frozen=True)
class PlaneSpec:
    """One plane to refocus: its z (or None for explicit coefficients) and B per axis."""

    z: float | None
    x: AxisCoefficients
    y: AxisCoefficients | None = None


@dataclass(frozen=True)
class RefocusPlan:
    """Everything that defines a stack: planes, aperture cut, interpolation, correction, and
    where the output grids start (``grid_origin``, :data:`cpi_cl.model.geometry.GRID_ORIGINS`)."""

    planes: tuple[PlaneSpec, ...]
    aperture: Aperture | None = None
    interpolation: str = "linear"
    correction: bool = True
    meta: dict = field(default_factory=dict, compare=False)
    grid_origin: str = "centre"

    def __post_init__(self) -> None:
        if not self.planes:
            raise GeometryError("no planes to refocus: the z (or alpha/beta) list is empty")
        if self.interpolation not in ("linear", "nearest"):
            raise GeometryError(
                f"interpolation must be 'linear' or 'nearest', got {self.interpolation!r}"
            )
        if self.grid_origin not in GRID_ORIGINS:
            raise GeometryError(
                f"grid origin must be one of {', '.join(GRID_ORIGINS)}, got {self.grid_origin!r}"
            )



def plan_from_model(
    model: ArbitraryPlanes | CorrelationLightFieldMicroscope,
    z: Sequence[float],
    *,
    transform: str | tuple[float, float] = "aperture",
    aperture_radius: float | None = None,
    p: tuple[float, float] | None = None,
    orientation: Orientation = NO_FLIP,
    four_d: bool = True,
    interpolation: str = "linear",
    correction: bool = True,
) -> RefocusPlan:
    """Plan a z-stack for an optics model. ``p`` overrides the model's aperture coefficients."""
    zs = check_z(z)
    p1, p2 = p if p is not None else model.aperture_coefficients()
    meta = {
        "model": model.name,
        **{k: getattr(model, k) for k in ("f", "za", "zb", "ma", "mb") if hasattr(model, k)},
    }
    return _plan(((zi, *model.coefficients(zi)) for zi in zs), p1, p2, transform,
                 aperture_radius, orientation, four_d, interpolation, correction, meta)


def plan_from_coefficients(
    alpha: Sequence[float],
    beta: Sequence[float],
    *,
    z: Sequence[float] | None = None,
    transform: str | tuple[float, float] = "shear-a",
    aperture_radius: float | None = None,
    p: tuple[float, float] | None = None,
    orientation: Orientation = NO_FLIP,
    four_d: bool = True,
    interpolation: str = "linear",
    correction: bool = True,
) -> RefocusPlan:
    """Plan a stack from explicit per-plane ``alpha``/``beta`` (the 'explicit' model)."""
    if len(alpha) != len(beta):
        raise GeometryError(f"got {len(alpha)} alpha values but {len(beta)} beta values")
    if len(alpha) == 0:
        raise GeometryError("no planes to refocus: empty alpha/beta lists")
    check_plane_count(len(alpha))
    if z is not None and len(z) != len(alpha):
        raise GeometryError("z list must have one entry per alpha/beta pair")
    if (transform == "aperture" or aperture_radius is not None) and p is None:
        raise GeometryError("explicit coefficients need p1, p2 for the aperture transform or cut")
    p1, p2 = p if p is not None else (0.0, 0.0)
    zs = check_z(z) if z is not None else [None] * len(alpha)
    coefficients = ((zi, _finite("alpha", a), _finite("beta", b))
                    for zi, a, b in zip(zs, alpha, beta, strict=True))
    return _plan(coefficients, p1, p2, transform, aperture_radius, orientation, four_d,
                 interpolation, correction, {"model": "explicit"})


def _plan(coefficients: Iterable[tuple[float | None, float, float]], p1: float, p2: float,
          transform: str | tuple[float, float], aperture_radius: float | None,
          orientation: Orientation, four_d: bool, interpolation: str, correction: bool,
          meta: dict) -> RefocusPlan:
    """The plan of the planes ``(z, alpha, beta)`` in ``coefficients`` (z None when only the
    coefficients are known), with the aperture coefficients ``p1``, ``p2`` for the transform and
    the cut ``|p1 r_a + p2 r_b| > aperture_radius`` (:class:`Aperture`; None: no cut)."""
    planes = tuple(
        _plane(zi, a, b, p1, p2, transform, orientation, four_d) for zi, a, b in coefficients
    )
    return RefocusPlan(
        planes=planes,
        aperture=_aperture(aperture_radius, p1, p2, orientation, four_d),
        interpolation=interpolation,
        correction=correction,
        meta=meta,
    )


def check_z(z: Sequence[float]) -> list[float]:
    """The planes' z as floats: at least one, at most :data:`MAX_PLANES`, each finite (the one
    check of a z list, for every entry point)."""
    zs = [float(v) for v in np.atleast_1d(np.asarray(z, dtype=np.float64))]
    if not zs:
        raise GeometryError("no planes to refocus: the z list is empty")
    check_plane_count(len(zs))
    for v in zs:
        _finite("z", v)
    return zs


def _plane(
    z: float | None,
    alpha: float,
    beta: float,
    p1: float,
    p2: float,
    transform: str | tuple[float, float],
    orientation: Orientation,
    four_d: bool,
) -> PlaneSpec:
    def axis(name: str) -> AxisCoefficients:
        sa, sb = orientation.signs(name)
        a, b = sa * alpha, sb * beta
        c, d = second_row(transform, a, b, sa * p1, sb * p2)
        return AxisCoefficients(a, b, c, d)

    return PlaneSpec(z=z, x=axis("x"), y=axis("y") if four_d else None)


def _aperture(
    radius: float | None, p1: float, p2: float, orientation: Orientation, four_d: bool
) -> Aperture | None:
    if radius is None:
        return None
    sax, sbx = orientation.signs("x")
    say, sby = orientation.signs("y")
    return Aperture(
        radius=float(radius),
        p1_x=sax * p1,
        p2_x=sbx * p2,
        p1_y=say * p1 if four_d else None,
        p2_y=sby * p2 if four_d else None,
    )


# --- plans as JSON: built once per job, stored, read back by every executor -------------------
PLAN_FORMAT = "cpi-cl-plan/1"


def _axis_dict(co: AxisCoefficients | None) -> dict | None:
    return None if co is None else {"alpha": co.alpha, "beta": co.beta, "c": co.c, "d": co.d}


def _axis_from(d: dict | None) -> AxisCoefficients | None:
    if d is None:
        return None
    return AxisCoefficients(*(_finite(k, d[k]) for k in ("alpha", "beta", "c", "d")))


def plan_to_dict(plan: RefocusPlan) -> dict:
    """``plan`` as a JSON-ready dict (:data:`PLAN_FORMAT`); floats kept exactly (JSON writes a
    float's shortest repr, which reads back to the same double), so that
    ``plan_from_dict(plan_to_dict(p)) == p``."""
    ap = plan.aperture
    return {
        "format": PLAN_FORMAT,
        "planes": [{"z": s.z, "x": _axis_dict(s.x), "y": _axis_dict(s.y)} for s in plan.planes],
        "aperture": None if ap is None else dataclasses.asdict(ap),
        "interpolation": plan.interpolation,
        "correction": plan.correction,
        "grid_origin": plan.grid_origin,
        "meta": dict(plan.meta),
    }


def plan_from_dict(d: dict) -> RefocusPlan:
    """The plan :func:`plan_to_dict` wrote (GeometryError for another format or a bad one)."""
    if not isinstance(d, dict) or d.get("format") != PLAN_FORMAT:
        got = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise GeometryError(f"not a stored refocus plan ({PLAN_FORMAT}): {got!r}")
    try:
        planes = tuple(PlaneSpec(None if p["z"] is None else _finite("z", p["z"]),
                                 _axis_from(p["x"]), _axis_from(p.get("y")))
                       for p in d["planes"])
        ap = d.get("aperture")
        return RefocusPlan(planes=planes, aperture=None if ap is None else Aperture(**ap),
                           interpolation=d["interpolation"], correction=bool(d["correction"]),
                           meta=dict(d.get("meta") or {}), grid_origin=d["grid_origin"])
    except (KeyError, TypeError) as exc:
        raise GeometryError(f"malformed stored refocus plan: {exc!r}") from exc


def plan_to_json(plan: RefocusPlan) -> str:
    """:func:`plan_to_dict` as a JSON text."""
    import json

    return json.dumps(plan_to_dict(plan), allow_nan=False)


def plan_from_json(text: str) -> RefocusPlan:
    """The plan of a :func:`plan_to_json` text."""
    import json

    try:
        return plan_from_dict(json.loads(text))
    except ValueError as exc:
        if isinstance(exc, GeometryError):
            raise
        raise GeometryError(f"malformed stored refocus plan: {exc}") from exc
