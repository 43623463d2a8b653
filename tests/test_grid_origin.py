"""The paper's grid origin (``--grid-origin edge``): x_j = x_0 + j dx with x_0 the lower bound of
the field of view (Sec. 3.3, eq. 17), through the plan, both engines and the stack file; and the
``--setup authors-clm`` preset for the authors' mirrored arm and their t."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cpi_cl.cli.main import build_parser, main
from cpi_cl.cli.options import plan_from_args
from cpi_cl.errors import GeometryError
from cpi_cl.files.dataset import Dataset, save_dataset_npz
from cpi_cl.model.geometry import AxisCoefficients, DetectorAxis, axis_grid
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import aperture_mask, plan_layouts
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.helpers import rel_err
from tests.test_engines import _direct_refocus_scipy, random_dataset, random_plan

#: the Fig. 1/3 setup of the paper: B = [[0.275, 0.675], [-10.45, 9.45]], 50 pixels each
FIG3 = AxisCoefficients(0.275, 0.675, -10.45, 9.45)


def test_edge_grid_is_the_papers_formula_by_hand():
    da = db = DetectorAxis(50, 1.0)
    g = axis_grid(FIG3, da, db, origin="edge")
    # eq. (4): FOV = 0.275 * 50 + 0.675 * 50 = 47.5; eq. (22): dx = hypot(0.275, 0.675)
    fov, dx = 47.5, math.sqrt(0.275**2 + 0.675**2)
    m = math.floor(fov / dx + 0.5)  # "the closest integer to FOV / dx"
    assert (g.fov, g.n_x, m) == (47.5, 65, 65) and g.dx == dx
    assert g.x[0] == -23.75 == -fov / 2  # x_0: the lower bound of the FOV
    assert g.x.tolist() == [-fov / 2 + j * dx for j in range(m)]
    # the integration axis from its lower bound too: T = 10.45 * 50 + 9.45 * 50 (eq. 14)
    t_span, dt = 995.0, abs(0.275 * 9.45 + 0.675 * 10.45) / math.hypot(0.675, 0.275)
    n_t = math.floor(t_span / dt + 0.5)
    assert g.t_span == t_span and g.dt == pytest.approx(dt, rel=1e-15) and g.n_t == n_t
    assert g.t.tolist() == [-t_span / 2 + i * g.dt for i in range(n_t)]
    # the default stays centred; the two differ by (FOV - (M - 1) dx) / 2, about dx / 2
    c = axis_grid(FIG3, da, db)
    assert c.origin == "centre" and g.origin == "edge"
    assert c.x[0] == -(m - 1) / 2 * dx and c.n_x == g.n_x and c.n_t == g.n_t
    np.testing.assert_allclose(c.x - g.x, (fov - (m - 1) * dx) / 2, rtol=1e-12)


def test_edge_grid_with_offsets_pitches_and_the_aperture_range():
    da, db = DetectorAxis(31, 0.13, offset=0.4), DetectorAxis(24, 0.21, offset=-0.3)
    co = AxisCoefficients(-0.8, 0.35, 0.0, 1.0)
    g = axis_grid(co, da, db, origin="edge")
    fov = 0.8 * 31 * 0.13 + 0.35 * 24 * 0.21
    x_c = -0.8 * 0.4 + 0.35 * -0.3  # the FOV's centre: alpha offset_a + beta offset_b
    dx = math.hypot(-0.8 * 0.13, 0.35 * 0.21)
    np.testing.assert_allclose(g.x, x_c - fov / 2 + np.arange(round(fov / dx)) * dx,
                               rtol=0, atol=1e-14)
    np.testing.assert_allclose(g.t, -0.3 - 24 * 0.21 / 2 + np.arange(g.n_t) * g.dt, atol=1e-14)
    ap = axis_grid(co, da, db, aperture_radius=2.0, origin="edge")
    assert ap.t[0] == -2.0 and ap.t[1] == -2.0 + ap.dt  # [-radius, +radius) from -radius
    with pytest.raises(GeometryError, match="grid origin"):
        axis_grid(co, da, db, origin="left")
    with pytest.raises(GeometryError, match="grid origin"):
        RefocusPlan(planes=random_plan(np.random.default_rng(0), random_dataset(
            np.random.default_rng(0), False)).planes, grid_origin="corner")


@pytest.mark.parametrize("four_d", [False, True], ids=["2d", "4d"])
def test_edge_refocus_equals_the_float64_reference_on_the_same_grid(rng, runtime, four_d):
    for correction in (False, True, False):
        ds = random_dataset(rng, four_d)
        plan = dataclasses.replace(
            random_plan(rng, ds, interpolation="linear", correction=correction),
            grid_origin="edge")
        layouts = plan_layouts(ds, plan)
        ref = refocus_stack(ds, plan, "reference")
        out = refocus_stack(ds, plan, "opencl")
        assert out.meta["grid_origin"] == ref.meta["grid_origin"] == "edge"
        for lay, r, o in zip(layouts, ref.planes, out.planes, strict=True):
            gx = lay.gx
            np.testing.assert_array_equal(o.x, gx.x)
            assert o.x[0] == pytest.approx(
                gx.coefficients.alpha * ds.axis_a("x").offset
                + gx.coefficients.beta * ds.axis_b("x").offset - gx.fov / 2, abs=1e-12)
            assert rel_err(o.image, r.image) <= 1e-5
        if not plan.correction:  # the reference itself, against scipy on the edge grid
            g = ds.gamma
            if plan.aperture is not None:
                g = np.where(aperture_mask(ds, plan.aperture), g, 0)
            for lay, r in zip(layouts, ref.planes, strict=True):
                assert rel_err(r.image, _direct_refocus_scipy(ds, lay, g)) <= 1e-12


def test_cli_refocus_writes_the_edge_grid(rng, tmp_path, capsys):
    gamma = rng.normal(size=(40, 30)).astype(np.float32) + 1
    ds_path = save_dataset_npz(tmp_path / "g.npz", Dataset.create(gamma, 0.2, 0.3))
    out = tmp_path / "s.npz"
    rc = main(["refocus", str(ds_path), "-o", str(out), "--alpha=0.5,-0.7", "--beta=0.4,0.9",
               "--grid-origin", "edge", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    stack = load_stack_npz(out)
    assert stack.meta["grid_origin"] == "edge"
    for p, (a, b) in zip(stack.planes, ((0.5, 0.4), (-0.7, 0.9)), strict=True):
        fov = abs(a) * 40 * 0.2 + abs(b) * 30 * 0.3
        dx = math.hypot(a * 0.2, b * 0.3)
        x = -fov / 2 + np.arange(math.floor(fov / dx + 0.5)) * dx
        np.testing.assert_array_equal(p.x, x)
    centred = tmp_path / "c.npz"
    assert main(["refocus", str(ds_path), "-o", str(centred), "--alpha=0.5", "--beta=0.4",
                 "--quiet"]) == 0
    c = load_stack_npz(centred)
    assert c.meta["grid_origin"] == "centre" and c.planes[0].x[0] == -c.planes[0].x[-1]


def _plan(argv: list[str]):
    args = build_parser("refocus").parse_args(["refocus", "ds.npz", "-o", "s.npz", *argv])
    return args, plan_from_args(args, four_d=True)


def test_setup_authors_clm_is_the_clm_with_the_mirrored_arm_and_their_t():
    clm = ["--f", "30000", "--ma", "4.2", "--mb", "0.32", "--z-range", "28000", "30000", "500"]
    _, preset = _plan(["--setup", "authors-clm", *clm])
    d = -1 / 0.32  # t = -r_b / M_B on both axes, the mirror on y only
    _, by_hand = _plan(["--optics", "clm", "--flip-b", "y", "--c", "0", f"--d={d!r}", *clm])
    assert preset == by_hand and preset.meta["setup"] == "authors-clm"
    for s in preset.planes:
        z = s.z
        alpha, beta = -(z / 30000) / 4.2, (1 - z / 30000) / 0.32
        assert (s.x.alpha, s.x.beta, s.x.c, s.x.d) == pytest.approx((alpha, beta, 0, d))
        assert (s.y.alpha, s.y.beta, s.y.c, s.y.d) == pytest.approx((alpha, -beta, 0, d))
    # explicit flags win over the preset, given before or after it; none undoes its flip
    for argv in (["--flip-b", "x", "--setup", "authors-clm"],
                 ["--setup", "authors-clm", "--flip-b", "x"]):
        s = _plan([*argv, *clm])[1].planes[0]
        assert s.x.beta == -s.y.beta < 0 and s.x.d == s.y.d == d
    s = _plan(["--setup", "authors-clm", "--flip-b", "none", *clm])[1].planes[0]
    assert s.x.beta == s.y.beta > 0
    s = _plan(["--setup", "authors-clm", "--transform", "aperture", *clm])[1].planes[0]
    assert (s.x.d, s.y.d) == pytest.approx((-d, d))  # (p1, p2) with the flips' signs
    from cpi_cl.request.requests import InputError

    with pytest.raises(InputError, match="--setup authors-clm is --optics clm"):
        _plan(["--setup", "authors-clm", "--optics", "arbitrary-planes", "--za", "1", "--zb",
               "2", *clm])
    assert _plan(["--grid-origin", "edge", *clm])[1].grid_origin == "edge"
    assert _plan(clm)[1].grid_origin == "centre"


def test_service_inputs_and_submit_carry_the_grid_origin():
    from cpi_cl.cli.submit_cmd import inputs_from_args
    from cpi_cl.request.requests import build_plan
    from cpi_cl.request.schema import RefocusInputs

    argv = ["submit", "d.npz", "-o", "s.npz", "--setup", "authors-clm", "--f", "30", "--ma",
            "4.2", "--mb", "0.32", "--z", "29", "--grid-origin", "edge"]
    inputs = inputs_from_args(build_parser("submit").parse_args(argv))
    assert inputs["grid_origin"] == "edge" and inputs["setup"] == "authors-clm"
    assert inputs["optics"]["model"] == "clm" and "flip_b" not in inputs
    body = RefocusInputs(dataset="x", **inputs).model_dump()
    plan = build_plan(body, four_d=True)
    assert plan.grid_origin == "edge" and plan.planes[0].y.beta == -plan.planes[0].x.beta
    assert build_plan(RefocusInputs(dataset="x", optics=inputs["optics"], z=[29.0])
                      .model_dump(), four_d=True).grid_origin == "centre"
    with pytest.raises(ValueError, match="grid_origin"):
        RefocusInputs(dataset="x", optics=inputs["optics"], z=[29.0], grid_origin="corner")
