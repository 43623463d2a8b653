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

from dataclasses import dataclass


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
