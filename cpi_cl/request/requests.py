"""A refocus request, typed and validated once, and the plan it gives.

Every entry point describes a refocus the same way and turns it into a :class:`RefocusRequest`:

- the service's JSON ``inputs`` (``POST /processes/refocus/execution``):
  :meth:`RefocusRequest.from_json` (the shape checked by the pydantic models of
  :mod:`cpi_cl.request.schema`, from which the OGC process description is generated);
- the ``cpi-cl refocus`` / ``submit`` / ``optics`` flags: :meth:`RefocusRequest.from_args`;
- a job of a batch manifest: :meth:`RefocusRequest.from_manifest`.

The request then gives *the* plan, :meth:`RefocusRequest.to_plan` (a
:class:`cpi_cl.model.optics.RefocusPlan`), once per job; the service stores it with the job
(:func:`cpi_cl.model.optics.plan_to_json`) and its executors read it back instead of planning again.

Every rule about the planes lives here or in :mod:`cpi_cl.model.optics`, and nowhere else: z finite
and
at most :data:`cpi_cl.model.optics.MAX_PLANES` planes (:func:`cpi_cl.model.optics.check_z`,
:func:`cpi_cl.model.optics.check_plane_count`), ``z`` or ``z_range`` but not both, a range that
gives
planes, the models' parameters, transform, aperture, flips, interpolation, grid origin, unit, and
what a named setup (:data:`cpi_cl.model.setups.SETUPS`) fills in: its optics model, its flips and
its second row of B, each only where the request gives none; and what the dataset's recorded
setup (:class:`cpi_cl.model.setups.RecordedSetup`) fills in for a request that gives no setup and
no flip (:func:`apply_recorded`, :func:`apply_recorded_args`; ``setup_source`` says which).
Every violation is an :class:`InputError` whose ``kind`` is one of :data:`ERROR_KINDS` (the
service answers it as a problem of that type, status 400) and whose message names the field as
the entry point spells it (``--z-range`` on the command line, ``z_range`` in JSON).

Lengths (``f``, ``za``, ``zb``, ``z``, ``aperture``) are in the dataset's unit (``unit``
overrides the dataset's own; nothing is rescaled). Axes: ``flip_a``/``flip_b`` name the detector
axes (``x``, ``y``) along which D_A/D_B are mirrored relative to the object frame; ``()`` is no
mirror, None (only with a setup) the setup's.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Union

from cpi_cl.errors import CPIError
from cpi_cl.model.optics import (
    MAX_PLANES,
    MODELS,
    ExplicitCoefficients,
    Orientation,
    RefocusPlan,
    check_plane_count,
    check_z,
    model_parameters,
    plan_from_coefficients,
    plan_from_model,
)
from cpi_cl.model.setups import SETUPS, RecordedSetup, Setup, SetupError, read_setup_record

#: The problem types of a request that is well-formed but gives no plan.
INVALID_PARAMETER = "invalid-parameter"
NO_VALID_PLANE = "no-valid-plane"
ERROR_KINDS = (INVALID_PARAMETER, NO_VALID_PLANE)
#: keys of a batch manifest's job that are not refocus inputs
MANIFEST_FIELDS = ("dataset", "output", "name")
#: where a request's setup and flips came from: the request itself, the dataset's recorded
#: setup (the request gave no setup and no flip), or neither (nothing is flipped)
SETUP_SOURCES = ("request", "dataset", "none")


class InputError(CPIError):
    """Inputs that are well-formed but give no plan; ``kind`` is one of :data:`ERROR_KINDS`."""

    def __init__(self, kind: str, message: str) -> None:
        if kind not in ERROR_KINDS:
            raise ValueError(f"unknown input error kind {kind!r}")
        super().__init__(message)
        self.kind = kind


#: the optics a request may name: the models of :data:`cpi_cl.model.optics.MODELS`, or explicit
#: coefficients
OPTICS_TYPES: tuple[type, ...] = (*MODELS.values(), ExplicitCoefficients)
Optics = Union[OPTICS_TYPES]  # noqa: UP007 (built from the registry)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


@dataclass(frozen=True)
class RefocusRequest:
    """What to refocus: the optics model, the planes, the second row of B, the aperture cut,
    sampling, correction, grid origin and length unit (see the module docstring).

    ``z`` (a list) or ``z_range`` (start, stop, step; stop inclusive); ``transform`` one of
    :data:`cpi_cl.model.optics.TRANSFORMS`, an explicit ``(c, d)`` pair, or None (the default:
    ``aperture`` for a model, and for explicit coefficients ``aperture`` when ``p`` is given,
    else ``shear-a``); ``p`` = ``(p1, p2)`` overrides the model's aperture coefficients;
    ``dataset`` names the data (a service id, a path) and is not part of the plan. ``setup``
    names a known instrument (:data:`cpi_cl.model.setups.SETUPS`): ``optics`` must be its
    model, and where ``flip_a``, ``flip_b`` (None: not given) or ``transform`` are not given
    the setup's apply (:attr:`orientation`, :meth:`second_row`). ``style`` says how messages
    name the fields (``json`` or ``args``) and is not part of the request's value, nor is
    ``setup_source``: where the setup and flips came from (:data:`SETUP_SOURCES`; the
    constructors that are given the dataset's recorded setup set it, :func:`apply_recorded`;
    by default ``request`` when a setup or a flip is given, else ``none``). Invalid values
    raise :class:`InputError` at construction."""

    optics: Optics
    z: tuple[float, ...] | None = None
    z_range: tuple[float, float, float] | None = None
    transform: str | tuple[float, float] | None = None
    aperture: float | None = None
    p: tuple[float, float] | None = None
    flip_a: tuple[str, ...] | None = ()
    flip_b: tuple[str, ...] | None = ()
    correction: bool = True
    interpolation: str = "linear"
    grid_origin: str = "centre"
    unit: str | None = None
    dataset: str | None = None
    setup: str | None = None
    style: str = field(default="json", compare=False, repr=False)
    setup_source: str | None = field(default=None, compare=False, repr=False)

    # -- validation: the one place ---------------------------------------------------------
    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        n = self._name
        if self.setup_source is None:
            given = self.setup is not None or bool(self.flip_a) or bool(self.flip_b)
            put("setup_source", "request" if given else "none")
        elif self.setup_source not in SETUP_SOURCES:
            raise ValueError(f"setup_source must be one of {SETUP_SOURCES}")
        if not isinstance(self.optics, OPTICS_TYPES):
            raise InputError(INVALID_PARAMETER, f"unknown optics {self.optics!r}")
        if self.z is not None and self.z_range is not None:
            raise InputError(INVALID_PARAMETER,
                             f"give either {n('z')} or {n('z_range')}, not both")
        if self.z is not None:
            put("z", tuple(self._checked(check_z, self.z)))
        if self.z_range is not None:
            put("z_range", self._range_checked(self.z_range))
        if isinstance(self.optics, ExplicitCoefficients):
            a, b = self.optics.alpha, self.optics.beta
            if len(a) != len(b):
                raise InputError(INVALID_PARAMETER,
                                 f"got {len(a)} alpha values but {len(b)} beta values")
            self._checked(check_plane_count, len(a))
        elif self.z is None and self.z_range is None:
            raise InputError(INVALID_PARAMETER, self._no_planes_message())
        # what the optics check themselves is theirs to check, reported when planned (the
        # same InputError): the aperture radius, p1, p2, c, d (cpi_cl.model.optics.Aperture,
        # second_row), transform names, flip axes (Orientation), interpolation and grid origin
        # (RefocusPlan)
        if self.transform is not None:
            put("transform", self._transform_checked(self.transform))
        if self.aperture is not None:
            put("aperture", float(self.aperture))
        if self.p is not None:
            p = tuple(float(v) for v in self.p)
            if len(p) != 2:
                raise InputError(INVALID_PARAMETER, f"p is a (p1, p2) pair, got {list(p)}")
            put("p", p)
        setup = self.setup_info
        if setup is not None:
            got = self.optics.name
            if got != setup.model:
                raise InputError(INVALID_PARAMETER, _setup_model_message(setup, got, self.style))
        for name in ("flip_a", "flip_b"):
            v = getattr(self, name)
            # without a setup "not given" is no mirror: one value, one request
            put(name, None if v is None and setup is not None else tuple(v or ()))
        put("correction", bool(self.correction))
        if self.unit is not None:
            from cpi_cl.model.units import UNKNOWN, parse_unit

            u = self._checked(parse_unit, self.unit)
            put("unit", None if u == UNKNOWN else u)

    @property
    def setup_info(self) -> Setup | None:
        """The named setup (None without one); InputError for an unknown name."""
        if self.setup is None:
            return None
        if self.setup not in SETUPS:
            raise InputError(INVALID_PARAMETER, f"unknown {self._name('setup')} "
                             f"{self.setup!r}; choose one of {', '.join(SETUPS)}")
        return SETUPS[self.setup]

    @property
    def orientation(self) -> Orientation:
        """The flips of both detectors: those given, else the setup's, else none."""
        return resolve_orientation(self.setup_info, self.flip_a, self.flip_b)

    def second_row(self) -> str | tuple[float, float]:
        """The transform of the plan: the one given, else the setup's second row of B, else
        ``aperture`` (a model; for explicit coefficients ``aperture`` with ``p``, else
        ``shear-a``)."""
        if self.transform is not None:
            return self.transform
        if isinstance(self.optics, ExplicitCoefficients):
            return "aperture" if self.p is not None else "shear-a"
        setup = self.setup_info
        row = None if setup is None else setup.second_row(
            self.p if self.p is not None else self.optics.aperture_coefficients())
        return "aperture" if row is None else row

    def _name(self, name: str) -> str:
        """How this request's entry point spells a field (``--z-range`` or ``z_range``)."""
        return _flag(name) if self.style == "args" else name

    def _no_planes_message(self) -> str:
        if self.style == "args":
            return "give the planes with --z Z1,Z2,... or --z-range START STOP STEP"
        return "give the planes with z (a list) or z_range ([start, stop, step])"

    def _checked(self, check, value):
        try:
            return check(value)
        except CPIError as exc:
            raise InputError(INVALID_PARAMETER, str(exc)) from exc

    def _number(self, name: str, value: Any) -> float:
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            raise InputError(INVALID_PARAMETER, f"{self._name(name)} must be a finite number, "
                             f"got {value!r}")
        return v

    def _range_checked(self, zr) -> tuple[float, float, float]:
        zr = tuple(zr)
        if len(zr) != 3:
            raise InputError(INVALID_PARAMETER,
                             f"{self._name('z_range')} is (start, stop, step), got {list(zr)}")
        start, stop, step = (self._number("z_range", v) for v in zr)
        shown = (f"--z-range {start} {stop} {step}" if self.style == "args"
                 else f"z_range {[start, stop, step]}")
        if step == 0 or (stop - start) / step < 0:
            raise InputError(NO_VALID_PLANE, f"{shown} gives no planes")
        if not math.isfinite((stop - start) / step):
            # a subnormal step, or a span past the float range: more planes than any count
            raise InputError(INVALID_PARAMETER, f"{shown} gives more planes than can be "
                             f"counted; the limit is {MAX_PLANES}")
        self._checked(lambda n: check_plane_count(n, f"planes from {self._name('z_range')}"),
                      _range_count(start, stop, step))
        return start, stop, step

    def _transform_checked(self, t) -> str | tuple[float, float]:
        if isinstance(t, str):
            return t
        t = tuple(float(v) for v in t)
        if len(t) != 2:
            raise InputError(INVALID_PARAMETER, f"a transform pair is (c, d), got {list(t)}")
        return t

    # -- what it asks for ------------------------------------------------------------------
    def z_values(self) -> list[float] | None:
        """The planes' z: the list, or the range expanded (``start + k * step``, stop
        inclusive within 1e-9 of a step); None for explicit coefficients without z."""
        if self.z_range is not None:
            start, stop, step = self.z_range
            return [start + k * step for k in range(_range_count(start, stop, step))]
        return None if self.z is None else list(self.z)

    @property
    def planes(self) -> int:
        """How many planes the plan will have."""
        if isinstance(self.optics, ExplicitCoefficients):
            return len(self.optics.alpha)
        if self.z_range is not None:
            return _range_count(*self.z_range)
        return len(self.z or ())

    def to_plan(self, geometry=None) -> RefocusPlan:
        """The refocus plan. ``geometry``: a :class:`cpi_cl.files.dataset.Dataset` (or a header
        dataset with its pitches, offsets and Gamma's shape: nothing of Gamma is read), whose
        dimensionality picks 2D or 4D planes and against which every plane's grid is checked
        (``no-valid-plane`` when one has none); a bool ``four_d`` alone, or None (4D), plans
        without the check."""
        four_d = True if geometry is None else (
            bool(geometry) if isinstance(geometry, bool) else bool(geometry.four_d))
        try:
            common = dict(aperture_radius=self.aperture, p=self.p,
                          orientation=self.orientation, four_d=four_d,
                          interpolation=self.interpolation, correction=self.correction,
                          transform=self.second_row())
            if isinstance(self.optics, ExplicitCoefficients):
                plan = plan_from_coefficients(self.optics.alpha, self.optics.beta,
                                              z=self.z_values(), **common)
            else:
                plan = plan_from_model(self.optics, self.z_values(), **common)
            if plan.grid_origin != self.grid_origin:
                plan = dataclasses.replace(plan, grid_origin=self.grid_origin)
            if self.setup is not None:
                plan.meta["setup"] = self.setup
            o = common["orientation"]
            plan.meta.update(flip_a="".join(o.flip_a) or "none",
                             flip_b="".join(o.flip_b) or "none",
                             setup_source=self.setup_source)
        except CPIError as exc:
            raise InputError(INVALID_PARAMETER, str(exc)) from exc
        if geometry is not None and not isinstance(geometry, bool):
            from cpi_cl.model.planes import plan_layouts

            try:
                plan_layouts(geometry, plan)
            except CPIError as exc:
                raise InputError(NO_VALID_PLANE,
                                 f"no valid plane for this dataset: {exc}") from exc
        return plan

    def with_dataset(self, dataset: str | None) -> RefocusRequest:
        return dataclasses.replace(self, dataset=dataset)

    # -- mappings --------------------------------------------------------------------------
    @classmethod
    def _schema(cls):
        from cpi_cl.request.schema import RefocusInputs

        return RefocusInputs

    @classmethod
    def from_json(cls, inputs: Mapping | Any,
                  recorded: RecordedSetup | None = None) -> RefocusRequest:
        """The request of the service's ``inputs`` (a dict, or its pydantic model already
        validated): shape checked by :mod:`cpi_cl.request.schema` (``invalid-parameter``
        naming the first problems), meaning here. ``recorded``: the dataset's own setup,
        which applies when the inputs give no ``setup``, ``flip_a`` or ``flip_b``
        (:func:`apply_recorded`)."""
        from pydantic import BaseModel, ValidationError

        schema = cls._schema()
        if isinstance(inputs, BaseModel):
            inputs = inputs.model_dump()
        try:
            model = schema.model_validate(dict(inputs))
        except ValidationError as exc:
            raise InputError(INVALID_PARAMETER, _pydantic_message(exc)) from None
        return cls._from_fields(model.model_dump(), "json", recorded)

    @classmethod
    def from_manifest(cls, entry: Mapping, where: str = "job",
                      recorded: RecordedSetup | None = None) -> RefocusRequest:
        """The request of one job of a batch manifest (``[defaults]`` merged in): its fields
        other than ``dataset`` (a path), ``output`` and ``name`` are the service's inputs;
        ``recorded`` the dataset's own setup, as for :meth:`from_json`.
        Errors start with ``where`` (e.g. ``job 3 (name)``)."""
        from pydantic import ValidationError

        for key in ("dataset", "output"):
            if not isinstance(entry.get(key), str) or not entry.get(key):
                raise InputError(INVALID_PARAMETER, f"{where}: '{key}' (a path) is required")
        fields = {k: v for k, v in entry.items() if k not in MANIFEST_FIELDS}
        try:
            model = cls._schema().model_validate({**fields, "dataset": "manifest"})
        except ValidationError as exc:
            raise InputError(INVALID_PARAMETER, f"{where}: {_pydantic_message(exc)}") from None
        d = model.model_dump()
        d["dataset"] = entry["dataset"]
        try:
            return cls._from_fields(d, "json", recorded)
        except InputError as exc:
            raise InputError(exc.kind, f"{where}: {exc}") from None

    @classmethod
    def _from_fields(cls, d: dict, style: str,
                     recorded: RecordedSetup | None = None) -> RefocusRequest:
        d, source = apply_recorded(d, recorded)
        optics = d.get("optics")
        if optics is None:
            raise InputError(INVALID_PARAMETER, "optics is required: the dataset records no "
                             "setup to take it from")
        name = optics["model"]
        if name == ExplicitCoefficients.name:
            model = ExplicitCoefficients(optics["alpha"], optics["beta"])
        else:
            model = _make_model(name, {k: optics.get(k) for k in model_parameters(MODELS[name])},
                                style)
        t = d.get("transform")
        extra = {k: d[k] for k in cls._extra_fields() if k in d}
        return cls(
            optics=model, z=d.get("z"), z_range=d.get("z_range"),
            transform=tuple(t) if isinstance(t, list) else t, aperture=d.get("aperture"),
            p=d.get("p"), flip_a=_axes_field(d.get("flip_a")),
            flip_b=_axes_field(d.get("flip_b")),
            correction=d.get("correction", True), interpolation=d.get("interpolation", "linear"),
            grid_origin=d.get("grid_origin", "centre"), unit=d.get("unit"),
            dataset=d.get("dataset"), setup=d.get("setup"), style=style,
            setup_source=source, **extra)

    @classmethod
    def _extra_fields(cls) -> tuple[str, ...]:
        return ()

    @classmethod
    def from_args(cls, args: argparse.Namespace,
                  recorded: RecordedSetup | None = None) -> RefocusRequest:
        """The request of the refocus flags (the argparse destinations of
        :func:`cpi_cl.cli.options.add_model_options` and ``add_plane_options``, and where the
        command has them ``--interpolation``, ``--no-correction``, ``--unit``; ``dataset`` when
        a positional names it). Messages name the flags. ``recorded``: the dataset's own
        setup, which applies when no ``--setup``, ``--flip-a`` or ``--flip-b`` is given: its
        preset, flips, optics model and the lengths not given (:func:`apply_recorded_args`)."""
        args, source = apply_recorded_args(args, recorded)
        if (args.c is None) != (args.d is None):
            raise InputError(INVALID_PARAMETER, "--c and --d go together")
        p = None
        if args.p1 is not None or args.p2 is not None:
            if args.p1 is None or args.p2 is None:
                raise InputError(INVALID_PARAMETER, "--p1 and --p2 go together")
            p = (args.p1, args.p2)
        model = model_from_args(args)
        if model is None:
            if args.alpha is None or args.beta is None:
                raise InputError(INVALID_PARAMETER,
                                 "explicit coefficients need both --alpha and --beta")
            model = ExplicitCoefficients(args.alpha, args.beta)
        return cls(
            optics=model, z=args.z, z_range=args.z_range,
            transform=(args.c, args.d) if args.c is not None else args.transform,
            aperture=args.aperture, p=p, flip_a=getattr(args, "flip_a", None),
            flip_b=getattr(args, "flip_b", None),
            correction=not getattr(args, "no_correction", False),
            interpolation=getattr(args, "interpolation", None) or "linear",
            grid_origin=getattr(args, "grid_origin", None) or "centre",
            unit=getattr(args, "unit", None),
            dataset=getattr(args, "dataset", None), setup=getattr(args, "setup", None),
            style="args", setup_source=source)

    def recorded(self, aperture: float | None = None) -> RecordedSetup | None:
        """The setup this request describes, as a dataset records it (``aperture``: the
        limiting aperture's radius, where known): its preset, optics model with every
        parameter, and resolved flips; None for explicit coefficients (no model)."""
        o = self.optics
        if isinstance(o, ExplicitCoefficients):
            return None
        flips = self.orientation
        return RecordedSetup(o.name, self.setup,
                             tuple((k, float(getattr(o, k))) for k in model_parameters(o)),
                             flips.flip_a, flips.flip_b,
                             None if aperture is None else float(aperture))

    def parameters(self) -> dict:
        """The request as the schema's complete, canonical inputs (every field, defaults
        filled in) less ``dataset``: what a batch sidecar records and hashes."""
        d = self._schema().model_validate({**self.to_json(), "dataset": "-"}).model_dump()
        d.pop("dataset")
        if d.get("setup") is None:
            # absent, not null: the sidecars of jobs written before setups existed stay valid
            d.pop("setup", None)
        return d

    def to_json(self) -> dict:
        """The service's ``inputs`` for this request (``dataset`` included when known); what
        :meth:`from_json` reads back to an equal request."""
        o = self.optics
        if isinstance(o, ExplicitCoefficients):
            optics = {"model": o.name, "alpha": list(o.alpha), "beta": list(o.beta)}
        else:
            optics = {"model": o.name, **{k: getattr(o, k) for k in model_parameters(o)}}
        d: dict = {"optics": optics, "correction": self.correction,
                   "interpolation": self.interpolation, "grid_origin": self.grid_origin}
        if self.dataset is not None:
            d["dataset"] = self.dataset
        optional = {"z": None if self.z is None else list(self.z),
                    "z_range": None if self.z_range is None else list(self.z_range),
                    "transform": list(self.transform) if isinstance(self.transform, tuple)
                    else self.transform,
                    "aperture": self.aperture, "p": None if self.p is None else list(self.p),
                    "unit": self.unit}
        d.update({k: v for k, v in optional.items() if v is not None})
        for name in ("flip_a", "flip_b"):
            v = getattr(self, name)
            if v:
                d[name] = "".join(v)
            elif v is not None and self.setup is not None:
                d[name] = "none"  # explicitly no mirror, over the setup's
        if self.setup is not None:
            d["setup"] = self.setup
        return d


@dataclass(frozen=True)
class ReconstructRequest(RefocusRequest):
    """A ``reconstruct`` request: a frame stack correlated on two ROIs, then refocused as
    :class:`RefocusRequest` says. ``roi_a``/``roi_b`` are ``(x, y, w, h)`` on the sensor in
    pixels, ``binning`` one factor for both detectors; None: the dataset's upload metadata."""

    roi_a: tuple[int, int, int, int] | None = None
    roi_b: tuple[int, int, int, int] | None = None
    binning: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("roi_a", "roi_b"):
            roi = getattr(self, name)
            if roi is not None:
                roi = tuple(int(v) for v in roi)
                if len(roi) != 4 or roi[2] < 1 or roi[3] < 1:
                    raise InputError(INVALID_PARAMETER,
                                     f"{name} is [x, y, w, h] with w, h >= 1, got {list(roi)}")
                object.__setattr__(self, name, roi)
        if self.binning is not None and not 1 <= int(self.binning) <= 64:
            raise InputError(INVALID_PARAMETER, f"binning must be 1-64, got {self.binning}")

    @classmethod
    def _schema(cls):
        from cpi_cl.request.schema import ReconstructInputs

        return ReconstructInputs

    @classmethod
    def _extra_fields(cls) -> tuple[str, ...]:
        return ("roi_a", "roi_b", "binning")

    def to_plan(self, geometry=None) -> RefocusPlan:
        """4D planes: the Gamma of a frame stack is always ``[ya, xa, yb, xb]``."""
        return super().to_plan(True if geometry is None else geometry)

    def to_json(self) -> dict:
        d = super().to_json()
        for name in ("roi_a", "roi_b"):
            if getattr(self, name) is not None:
                d[name] = list(getattr(self, name))
        if self.binning is not None:
            d["binning"] = self.binning
        return d


#: The request type of each service process.
PROCESS_REQUESTS: dict[str, type[RefocusRequest]] = {"refocus": RefocusRequest,
                                                     "reconstruct": ReconstructRequest}


def _range_count(start: float, stop: float, step: float) -> int:
    """Planes of a valid range (stop inclusive within 1e-9 of a step)."""
    return int(math.floor((stop - start) / step + 1e-9)) + 1


def _axes_field(v: str | None) -> tuple[str, ...] | None:
    """A JSON ``flip_a``/``flip_b``: ``""`` or absent is not given (None), ``"none"`` no
    mirror, else the axes."""
    if not v:
        return None
    return () if v == "none" else tuple(v)


def resolve_orientation(setup: Setup | None, flip_a: tuple[str, ...] | None,
                        flip_b: tuple[str, ...] | None) -> Orientation:
    """The flips given (a tuple, ``()`` for none), else the setup's, else none."""
    def pick(given, preset):
        return tuple(given) if given is not None else tuple(preset)

    return Orientation(pick(flip_a, setup.flip_a if setup else ()),
                       pick(flip_b, setup.flip_b if setup else ()))


def setup_from_args(args: argparse.Namespace) -> Setup | None:
    """The setup ``--setup`` names (None without one)."""
    name = getattr(args, "setup", None)
    if name is None:
        return None
    if name not in SETUPS:
        raise InputError(INVALID_PARAMETER, f"unknown --setup {name!r}; choose one of "
                         f"{', '.join(SETUPS)}")
    return SETUPS[name]


def orientation_from_args(args: argparse.Namespace) -> Orientation:
    """The flips of ``--flip-a``/``--flip-b`` (None: not given), else ``--setup``'s."""
    return resolve_orientation(setup_from_args(args), getattr(args, "flip_a", None),
                               getattr(args, "flip_b", None))


def _setup_model_message(setup: Setup, got: str, style: str) -> str:
    if style == "args":
        return f"--setup {setup.name} is --optics {setup.model}; got --optics {got}"
    return f"setup {setup.name} needs optics model {setup.model!r}; got {got!r}"


def _make_model(name: str, params: dict, style: str):
    missing = [k for k, v in params.items() if v is None]
    if missing:
        what = " ".join(_flag(k) for k in missing) if style == "args" else ", ".join(missing)
        raise InputError(INVALID_PARAMETER, f"--optics {name} needs {what}" if style == "args"
                         else f"optics {name} needs {what}")
    try:
        return MODELS[name](**params)
    except CPIError as exc:
        raise InputError(INVALID_PARAMETER, str(exc)) from exc


def model_from_args(args: argparse.Namespace):
    """The optics model the flags name (``--optics``, else ``--setup``'s, else ``explicit``
    with ``--alpha``, ``clm`` with ``--ma``, else ``arbitrary-planes``), its parameters from the
    flags of the same names; None for explicit coefficients. InputError naming the missing
    flags, or an ``--optics`` that is not ``--setup``'s."""
    setup = setup_from_args(args)
    if setup is not None and args.optics not in (None, setup.model):
        raise InputError(INVALID_PARAMETER, _setup_model_message(setup, args.optics, "args"))
    name = args.optics or (setup.model if setup is not None else None) or (
        "explicit" if getattr(args, "alpha", None) is not None
        else "clm" if getattr(args, "ma", None) is not None else "arbitrary-planes")
    if name == ExplicitCoefficients.name:
        return None
    if name not in MODELS:
        raise InputError(INVALID_PARAMETER, f"unknown --optics {name!r}; choose one of "
                         f"{', '.join([*MODELS, ExplicitCoefficients.name])}")
    return _make_model(name, {k: getattr(args, k, None) for k in model_parameters(MODELS[name])},
                       "args")


def _pydantic_message(exc) -> str:
    return "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
                     for e in exc.errors()[:5])


def recorded_setup(value: object, where: str = "setup") -> RecordedSetup:
    """A declared setup validated as a request's setup is
    (:func:`cpi_cl.model.setups.read_setup_record`), an :class:`InputError` otherwise."""
    try:
        return read_setup_record(value, where)
    except SetupError as exc:
        raise InputError(INVALID_PARAMETER, str(exc)) from None


def apply_recorded(d: dict, recorded: RecordedSetup | None) -> tuple[dict, str]:
    """The service's (or a manifest's) validated inputs ``d`` with the dataset's recorded setup
    filled in, and where the setup came from (:data:`SETUP_SOURCES`).

    Inputs that give ``setup``, ``flip_a`` or ``flip_b`` keep their own (``request``); a
    dataset that records no setup leaves them as they are (``none``: nothing is flipped).
    Otherwise (``dataset``) the record's preset and flips apply, and its optics (model and
    parameters, all of them recorded) where the inputs give no ``optics``; inputs that give
    another optics model than the record's are refused (the record's flips are relative to its
    model), explicit coefficients take the record's flips only."""
    given = d.get("setup") is not None or bool(d.get("flip_a")) or bool(d.get("flip_b"))
    if given:
        return d, "request"
    if recorded is None:
        return d, "none"
    d = dict(d)
    if d.get("optics") is None:
        known = dict(recorded.parameters)
        missing = [k for k in model_parameters(MODELS[recorded.model]) if k not in known]
        if missing:
            raise InputError(INVALID_PARAMETER, f"optics is required: the dataset's setup "
                             f"({recorded.describe()}) does not record {', '.join(missing)}")
        d["optics"] = recorded.optics()
    name = d["optics"]["model"]
    if name != ExplicitCoefficients.name:
        if name != recorded.model:
            params = {k: d["optics"].get(k) for k in model_parameters(MODELS[name])}
            _make_model(name, params, "json")  # the optics' own errors first (za == zb...)
            raise InputError(INVALID_PARAMETER, _recorded_model_message(recorded, name, "json"))
        d["setup"] = recorded.setup
    d["flip_a"] = "".join(recorded.flip_a) or "none"
    d["flip_b"] = "".join(recorded.flip_b) or "none"
    return d, "dataset"


def apply_recorded_args(args: argparse.Namespace, recorded: RecordedSetup | None
                        ) -> tuple[argparse.Namespace, str]:
    """:func:`apply_recorded` for the refocus flags: without ``--setup``, ``--flip-a`` and
    ``--flip-b``, the dataset's recorded preset and flips, its optics model (unless
    ``--alpha`` gives explicit coefficients, which take only its flips) and each of its
    parameters that no flag gives. ``--optics`` naming another model than the record's is
    refused. Returns the flags to read (a copy when anything was filled in) and the source."""
    given = any(getattr(args, k, None) is not None for k in ("setup", "flip_a", "flip_b"))
    if given:
        return args, "request"
    if recorded is None:
        return args, "none"
    optics = getattr(args, "optics", None)
    explicit = optics == ExplicitCoefficients.name or (
        optics is None and getattr(args, "alpha", None) is not None)
    fill: dict = {"flip_a": recorded.flip_a, "flip_b": recorded.flip_b}
    if not explicit:
        if optics not in (None, recorded.model):
            model_from_args(args)  # the flags' own errors first (a missing --ma...)
            raise InputError(INVALID_PARAMETER, _recorded_model_message(recorded, optics, "args"))
        fill.update(optics=recorded.model, setup=recorded.setup)
        fill.update({k: v for k, v in recorded.parameters if getattr(args, k, None) is None})
    return argparse.Namespace(**{**vars(args), **fill}), "dataset"


def _recorded_model_message(recorded: RecordedSetup, got: str, style: str) -> str:
    if style == "args":
        return (f"the dataset records its setup ({recorded.describe()}), whose flips are those "
                f"of --optics {recorded.model}; --optics {got} needs its own: give --setup, "
                "--flip-a or --flip-b (none for no mirror), or leave --optics out")
    return (f"the dataset records its setup ({recorded.describe()}), whose flips are those of "
            f"optics {recorded.model!r}; optics {got!r} needs its own: give setup, flip_a or "
            "flip_b (\"none\" for no mirror), or leave optics out")


def setup_record_from_args(args: argparse.Namespace, aperture: float | None = None
                           ) -> RecordedSetup | None:
    """The setup an acquisition's flags describe, for its dataset to record (``cpi-cl
    simulate``, ``correlate``): ``--setup``, ``--optics`` (else ``--setup``'s, else ``clm``
    with ``--ma``, else ``arbitrary-planes``), the model's parameters that are given,
    ``--flip-a``/``--flip-b`` (over the preset's) and ``aperture``; None when no setup flag
    is given. Checked as a declared setup is (:func:`recorded_setup`), messages naming the
    flags' values."""
    keys = ("setup", "optics", "flip_a", "flip_b", "f", "za", "zb", "ma", "mb")
    if all(getattr(args, k, None) is None for k in keys):
        return None
    setup = setup_from_args(args)
    optics = getattr(args, "optics", None)
    if setup is not None and optics not in (None, setup.model):
        raise InputError(INVALID_PARAMETER, _setup_model_message(setup, optics, "args"))
    name = optics or (setup.model if setup is not None else None) or (
        "clm" if getattr(args, "ma", None) is not None else "arbitrary-planes")
    if name not in MODELS:
        raise InputError(INVALID_PARAMETER, f"a dataset records an optics model "
                         f"({', '.join(MODELS)}), not --optics {name}")
    names = model_parameters(MODELS[name])
    foreign = [_flag(k) for k in ("f", "za", "zb", "ma", "mb")
               if getattr(args, k, None) is not None and k not in names]
    if foreign:
        raise InputError(INVALID_PARAMETER, f"--optics {name} takes "
                         f"{' '.join(_flag(k) for k in names)}, not {' '.join(foreign)}")
    doc: dict = {"setup": None if setup is None else setup.name,
                 "optics": {"model": name, **{k: getattr(args, k) for k in names
                                              if getattr(args, k, None) is not None}},
                 "aperture": aperture}
    for k in ("flip_a", "flip_b"):
        v = getattr(args, k, None)
        if v is not None:
            doc[k] = "".join(v) or "none"
    return recorded_setup(doc, "the setup flags")


def build_plan(inputs: dict, four_d: bool) -> RefocusPlan:
    """The refocus plan of validated service ``inputs`` (the fields of
    :class:`~cpi_cl.request.schema.RefocusInputs`, or of ``ReconstructInputs`` when they name
    ROIs or a binning), 4D or 2D."""
    keys = ("roi_a", "roi_b", "binning")
    cls = ReconstructRequest if any(k in inputs for k in keys) else RefocusRequest
    return cls.from_json(inputs).to_plan(bool(four_d))
