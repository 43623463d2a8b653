"""Named setups (``--setup NAME``, a request's ``setup``): what is known about an instrument's
layout, beyond the lengths of its optics.

A setup names the optics model (its parameters - ``f``, ``za``/``zb`` or ``ma``/``mb`` - are
the acquisition's and are always given), the mirrors of each detector (:class:`Orientation`
flips, per axis), and where it matters the direction of the integration variable ``t``. It
fills in what a request leaves out; whatever a request gives explicitly (flips, a transform,
``--c``/``--d``) wins. Resolution happens in one place,
:class:`cpi_cl.request.requests.RefocusRequest`, for every entry point (CLI, service, live
acquisitions, batch manifests). Axes: ``x`` and ``y`` are the detectors' own pixel axes
(Gamma ``[ya, xa, yb, xb]``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from cpi_cl.errors import CPIError

#: the longest ``setup`` text a dataset may hold (JSON, characters)
MAX_SETUP_CHARS = 4096


class SetupError(CPIError):
    """A declared setup that the request model's rules refuse (:func:`read_setup_record`)."""


@dataclass(frozen=True)
class Setup:
    """One instrument. ``model``: an optics model of :data:`cpi_cl.model.optics.MODELS`;
    ``flip_a``/``flip_b``: the detector axes along which D_A/D_B are mirrored relative to the
    object frame (one reflection more in that arm than the model assumes);
    ``reversed_raw_t``: the second row of B is ``(c, d) = -(p1, p2)`` on every axis, with the
    model's aperture coefficients taken *without* the flips' signs - t is the aperture
    coordinate read in the detectors' own pixel frames and counted the other way. Summing over
    t does not depend on its direction, so this changes nothing physically; it decides which
    samples are taken on a grid that starts at the lower end of the t range (``--grid-origin
    edge``), and with the default centred grid it is exact to the last bit."""

    name: str
    model: str
    summary: str
    flip_a: tuple[str, ...] = ()
    flip_b: tuple[str, ...] = ()
    reversed_raw_t: bool = False

    def second_row(self, p: tuple[float, float]) -> tuple[float, float] | None:
        """``(c, d)`` for the aperture coefficients ``p = (p1, p2)`` (the model's, or the
        request's ``p``, before the flips' signs), or None where the setup leaves the transform
        to the request's default (``aperture``)."""
        if not self.reversed_raw_t:
            return None
        return (0.0 - p[0], 0.0 - p[1])  # 0.0 - 0.0 is +0.0, not -0.0

    def flags(self) -> str:
        """The flags this setup stands for, as a user would type them."""
        out = [f"--optics {self.model}"]
        if self.flip_a:
            out.append(f"--flip-a {''.join(self.flip_a)}")
        if self.flip_b:
            out.append(f"--flip-b {''.join(self.flip_b)}")
        if self.reversed_raw_t:
            out.append("--c 0 --d=-1/MB" if self.model == "clm" else "--c=-P1 --d=-P2")
        return " ".join(out)


#: The known setups by name (the CLI's ``--setup`` choices, the JSON schema's ``setup`` enum).
SETUPS: dict[str, Setup] = {s.name: s for s in (
    Setup("authors-clm", "clm",
          "the authors' correlation light-field microscope, as their analysis code treats it: "
          "D_B's arm mirrored along y (beta_y = -beta_x, p2_y = -p2_x) and t = -r_b / M_B on "
          "both axes (d = -1/M_B), which gives their samples with --grid-origin edge",
          flip_b=("y",), reversed_raw_t=True),
    Setup("single-lens", "single-lens",
          "the paper's Fig. 1: one lens, D_A and D_B behind it and no mirror in either arm; "
          "both images inverted (x_i = -M_i r_i, on both axes), which the single-lens model's "
          "signed magnifications account for; the lens is the aperture (--aperture takes its "
          "radius)"),
)}


@dataclass(frozen=True)
class RecordedSetup:
    """The setup a dataset was taken with, as its file records it (the dataset's ``setup``
    field, ``docs/dataset-format.md``), already validated
    (:func:`cpi_cl.request.requests.recorded_setup`).

    ``setup``: a preset of :data:`SETUPS`, or None; ``model``: the optics model
    (:data:`cpi_cl.model.optics.MODELS`, the preset's when there is one); ``parameters``: the
    model's lengths and magnifications where known (``f``, ``za``, ``zb`` in the dataset's
    unit; ``ma``, ``mb`` ratios), as ``(name, value)`` pairs in the model's order;
    ``flip_a``/``flip_b``: the detector axes (``x``, ``y`` of each detector's own pixel grid)
    along which D_A/D_B are mirrored relative to the object frame, resolved (a preset's own
    flips unless the acquisition said otherwise; ``()``: not mirrored); ``aperture``: the
    radius of the limiting aperture where known (dataset unit). The aperture is a fact about
    the instrument, not a refocus option: a refocus cuts Gamma only when asked to."""

    model: str
    setup: str | None = None
    parameters: tuple[tuple[str, float], ...] = ()
    flip_a: tuple[str, ...] = ()
    flip_b: tuple[str, ...] = ()
    aperture: float | None = None

    def optics(self) -> dict:
        """The model and its known parameters, as a request's ``optics`` names them."""
        return {"model": self.model, **dict(self.parameters)}

    def to_json(self) -> dict:
        """The canonical JSON object the dataset's ``setup`` field holds: every key present
        (``setup`` and ``aperture`` null when unknown, flips ``"none"`` when not mirrored)."""
        return {"setup": self.setup, "optics": self.optics(),
                "flip_a": "".join(self.flip_a) or "none",
                "flip_b": "".join(self.flip_b) or "none", "aperture": self.aperture}

    def describe(self) -> str:
        """One line for people: ``single-lens (f 100, za 210, zb 190), flip-a none, ...``."""
        params = ", ".join(f"{k} {v:g}" for k, v in self.parameters)
        head = self.setup if self.setup is not None else f"optics {self.model}"
        if self.setup is not None and self.setup != self.model:
            head += f" (optics {self.model})"
        out = f"{head}{f' ({params})' if params else ''}, flip-a {''.join(self.flip_a) or 'none'}"
        out += f", flip-b {''.join(self.flip_b) or 'none'}"
        if self.aperture is not None:
            out += f", aperture radius {self.aperture:g}"
        return out


SetupName = Literal[tuple(SETUPS)]
Axes = Annotated[str, Field(pattern=r"^(|none|x|y|xy|yx)$",
                            description="mirrored axes: x, y or xy; none: no mirror (over a "
                                        "setup's); empty: the setup's, or none")]
_RECORD = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


def _model_names() -> tuple[str, ...]:
    from cpi_cl.model.optics import MODELS

    return tuple(MODELS)


class RecordedOptics(BaseModel):
    """The optics model of a recorded setup, with the parameters that are known (a dataset may
    know the model and not its lengths): ``f``, ``za``, ``zb`` (arbitrary-planes,
    single-lens), ``f``, ``ma``, ``mb`` (clm)."""

    model_config = _RECORD
    model: Literal[_model_names()]  # cpi_cl.model.optics.MODELS
    f: float | None = None
    za: float | None = None
    zb: float | None = None
    ma: float | None = None
    mb: float | None = None


class SetupRecord(BaseModel):
    """The ``setup`` field of a dataset (docs/dataset-format.md): the setup the dataset was
    taken with. Strict types: a number is a JSON number, a name a string."""

    model_config = _RECORD
    setup: Annotated[SetupName | None, Field(description="a known instrument (--setup)")] = None
    optics: Annotated[RecordedOptics | None, Field(
        description="the optics model and the lengths that are known; at least one of setup "
                    "and optics")] = None
    flip_a: Axes = ""
    flip_b: Axes = ""
    aperture: Annotated[float | None, Field(gt=0, description="limiting aperture radius "
                                            "(information: a refocus cuts Gamma only with "
                                            "its own aperture)")] = None


def read_setup_record(value: object, where: str = "setup") -> RecordedSetup:
    """A declared setup validated by the rules a request's setup follows: the JSON text of a
    dataset's ``setup`` field (at most :data:`MAX_SETUP_CHARS` characters), the object itself,
    or a bare preset name (``single-lens``). The shape is :class:`SetupRecord`'s (strict types);
    the rules: a known preset whose model is the optics' model, parameters of that model only,
    and when all of them are known, a model that they make (``za != zb``...). Everything else
    is a :class:`SetupError` whose message starts with ``where``."""
    from cpi_cl.model.optics import MODELS, model_parameters

    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if isinstance(value, str):
        if len(value) > MAX_SETUP_CHARS:
            raise SetupError(f"{where} is longer than {MAX_SETUP_CHARS} characters")
        text = value.strip()
        if text.startswith("{"):
            try:
                value = json.loads(text)
            except (ValueError, RecursionError) as exc:
                raise SetupError(f"{where} is not valid JSON: {str(exc)[:200]}") from None
        else:
            value = {"setup": text}
    if not isinstance(value, dict):
        raise SetupError(f"{where} must be a JSON object or the name of a setup "
                         f"({', '.join(SETUPS)}), got {type(value).__name__}")
    try:
        rec = SetupRecord.model_validate(value)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
                             for e in exc.errors()[:5])
        raise SetupError(f"{where}: {problems}") from None
    preset = SETUPS[rec.setup] if rec.setup is not None else None
    if rec.optics is None and preset is None:
        raise SetupError(f"{where} names neither a setup nor an optics model")
    model = rec.optics.model if rec.optics is not None else preset.model
    if preset is not None and model != preset.model:
        raise SetupError(f"{where}: setup {preset.name} needs optics model {preset.model!r}; "
                         f"got {model!r}")
    names = model_parameters(MODELS[model])
    params: dict[str, float] = {}
    if rec.optics is not None:
        given = {k: v for k, v in rec.optics.model_dump().items() if k != "model" and v is not None}
        foreign = sorted(set(given) - set(names))
        if foreign:
            raise SetupError(f"{where}: optics {model} has no {', '.join(foreign)} (it takes "
                             f"{', '.join(names)})")
        params = {k: float(given[k]) for k in names if k in given}
        if len(params) == len(names):
            try:
                MODELS[model](**params)
            except CPIError as exc:
                raise SetupError(f"{where}: {exc}") from None

    def flips(given: str, preset_flips: tuple[str, ...]) -> tuple[str, ...]:
        axes = preset_flips if not given else () if given == "none" else tuple(given)
        return tuple(sorted(axes))

    return RecordedSetup(model, rec.setup, tuple((k, params[k]) for k in names if k in params),
                         flips(rec.flip_a, preset.flip_a if preset else ()),
                         flips(rec.flip_b, preset.flip_b if preset else ()), rec.aperture)
