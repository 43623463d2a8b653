"""The viewer's views of a stack (:mod:`cpi_cl.volumes.sections`), checked in float64 against
fields whose values are known everywhere: a field linear in x, y and z is reproduced exactly by
linear interpolation, so every section, block mean, value and projection has a closed form
(computed here from the field, not from the module's own numbers). Planes have their own grids
and non-uniform z, given out of order."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from cpi_cl.volumes.sections import COLORMAPS, NAN_RGB, StackView, ViewError, colour
from cpi_cl.volumes.stack import Plane, Stack

ROOT = Path(__file__).resolve().parent.parent
A, BX, BY, BZ = 0.5, 0.3, -0.2, 0.05  #: f = A + BX x + BY y + BZ z


def field(x, y, z):
    return A + BX * np.asarray(x, dtype=np.float64) + BY * np.asarray(y, dtype=np.float64) \
        + BZ * np.asarray(z, dtype=np.float64)


def axis(first: float, step: float, n: int) -> np.ndarray:
    return first + step * np.arange(n)


#: (z, x first, dx, nx, y first, dy, ny): non-uniform z, each plane its own grid, out of order
GRIDS = [
    (3.0, -2.0, 0.25, 17, -1.5, 0.25, 13),
    (1.0, -1.8, 0.2, 19, -1.2, 0.2, 13),
    (1.5, -2.2, 0.3, 15, -1.8, 0.3, 13),
    (3.2, -1.0, 0.1, 21, -1.0, 0.125, 17),
]


def linear_stack(grids=GRIDS, unit: str = "mm") -> Stack:
    planes = []
    for z, x0, dx, nx, y0, dy, ny in grids:
        x, y = axis(x0, dx, nx), axis(y0, dy, ny)
        img = field(x[None, :], y[:, None], z).astype(np.float32)
        planes.append(Plane(z=z, alpha=1.0, beta=0.0, image=img, x=x, y=y))
    return Stack(planes, {"unit": unit})


def test_planes_in_ascending_z_with_their_grids():
    view = StackView(linear_stack())
    doc = view.describe()
    assert [p["z"] for p in doc["planes"]] == [1.0, 1.5, 3.0, 3.2]
    assert doc["unit"] == "mm" and doc["dims"] == "zyx" and doc["z_known"]
    assert doc["planes"][0]["x"] == {"first": -1.8, "step": pytest.approx(0.2), "n": 19}
    # the extent is every plane's pixel boxes together
    assert doc["extent"]["x"] == pytest.approx([-2.2 - 0.15, -2.2 + 14 * 0.3 + 0.15])
    assert doc["extent"]["z"] == [1.0, 3.2]
    values = np.concatenate([np.asarray(p.image, np.float64).ravel()
                             for p in linear_stack().planes])
    lim = doc["limits"]
    assert lim["min"] == pytest.approx(values.min(), abs=1e-6)
    assert lim["max"] == pytest.approx(values.max(), abs=1e-6)
    lo, hi = np.percentile(values, [0.5, 99.5])
    assert lim["lo"] == pytest.approx(lo, abs=1e-5) and lim["hi"] == pytest.approx(hi, abs=1e-5)


@pytest.mark.parametrize("at", [0.0, -0.37, 0.6])
def test_xz_section_is_the_field_at_each_planes_own_z(at):
    view = StackView(linear_stack())
    sec = view.section("xz", at)
    assert sec.z.tolist() == [1.0, 1.5, 3.0, 3.2]  # the planes' real z, not a regular axis
    u = sec.u.coords()
    assert sec.u.step == pytest.approx(0.1)  # the finest plane's pixel
    by_z = {g[0]: g for g in GRIDS}
    for k, z in enumerate(sec.z):
        _, x0, dx, nx, y0, dy, ny = by_z[z]
        inside = (u >= x0 - 1e-9) & (u <= x0 + (nx - 1) * dx + 1e-9)
        np.testing.assert_allclose(sec.values[k, inside], field(u[inside], at, z),
                                   rtol=0, atol=2e-6)
        beyond = (u < x0 - dx / 2 - 1e-9) | (u > x0 + (nx - 0.5) * dx + 1e-9)
        assert np.isnan(sec.values[k, beyond]).all()


def test_yz_section_and_a_point_beyond_the_last_centre():
    view = StackView(linear_stack())
    sec = view.section("yz", 0.42)
    u = sec.u.coords()
    by_z = {g[0]: g for g in GRIDS}
    for k, z in enumerate(sec.z):
        _, x0, dx, nx, y0, dy, ny = by_z[z]
        inside = (u >= y0 - 1e-9) & (u <= y0 + (ny - 1) * dy + 1e-9)
        np.testing.assert_allclose(sec.values[k, inside], field(0.42, u[inside], z),
                                   rtol=0, atol=2e-6)
    # half a pixel beyond plane 1.0's last x centre (1.8) is still its last pixel, and so is
    # half a pixel beyond its last y centres (1.2 and -1.2)
    edge = view.section("yz", 1.8 + 0.09).values[0]
    seen = np.isfinite(edge)
    assert u[seen].min() >= -1.3 - 1e-9 and u[seen].max() <= 1.3 + 1e-9
    np.testing.assert_allclose(edge[seen], field(1.8, np.clip(u[seen], -1.2, 1.2), 1.0),
                               atol=2e-6)
    with pytest.raises(ViewError) as exc:
        view.section("yz", 9.0)
    assert exc.value.kind == "coordinate-out-of-range"


def test_section_width_bounds_the_columns():
    sec = StackView(linear_stack()).section("xz", 0.0, width=16)
    assert sec.values.shape == (4, 16) and sec.u.n == 16
    with pytest.raises(ViewError):
        StackView(linear_stack()).section("xz", 0.0, width=1)


def test_plane_windows_are_means_of_blocks():
    st = linear_stack()
    view = StackView(st)
    img = np.asarray(st.planes[3].image, dtype=np.float64)  # z = 3.2, 17 x 21 pixels
    w = view.plane(3, step=4)
    assert w.values.shape == (5, 6) and w.step == 4
    for i in range(5):
        for j in range(6):
            np.testing.assert_allclose(w.values[i, j], img[4 * i:4 * i + 4, 4 * j:4 * j + 4].mean(),
                                       atol=1e-6)
    assert w.x.first == pytest.approx(-1.0 + 0.1 * 1.5) and w.x.step == pytest.approx(0.4)
    win = view.plane(3, step=2, rows=(3, 9), cols=(5, 12))
    assert win.values.shape == (3, 4)
    np.testing.assert_allclose(win.values[1, 1], img[5:7, 7:9].mean(), atol=1e-6)
    assert win.y.first == pytest.approx(-1.0 + 0.125 * 3.5)
    assert view.plane(3).step == 1  # small planes come whole
    assert view.plane(3, max_side=8).step == 3  # the smallest step that fits
    for bad, kind in [({"rows": (9, 3)}, "coordinate-out-of-range"),
                      ({"cols": (0, 99)}, "coordinate-out-of-range"),
                      ({"step": 1, "max_side": 8}, "too-large")]:
        with pytest.raises(ViewError) as exc:
            view.plane(3, **bad)
        assert exc.value.kind == kind
    with pytest.raises(ViewError) as exc:
        view.plane(4)
    assert exc.value.kind == "no-such-plane"


def test_value_is_the_pixel_that_holds_the_point():
    view = StackView(linear_stack())
    v = view.value(0, 0.31, -0.49)  # z = 1.0: x = -1.8 + 0.2 j, y = -1.2 + 0.2 i
    assert (v["j"], v["i"]) == (11, 4) and v["z"] == 1.0 and v["unit"] == "mm"
    assert v["value"] == pytest.approx(field(-1.8 + 0.2 * 11, -1.2 + 0.2 * 4, 1.0), abs=1e-6)
    for args in [(0, 5.0, 0.0), (0, 0.0, -9.0), (0, float("nan"), 0.0)]:
        with pytest.raises(ViewError):
            view.value(*args)


def test_projection_along_z_and_along_x():
    """One grid for every plane, pixel size = the frame's: the cube holds the planes as they
    are. Along z (0 degrees) a ray's maximum of a field rising with z is the last plane's
    value; along -x (90 degrees) it is the value at the largest x, linear in z between planes
    (and exact, the field being linear)."""
    grids = [(z, -1.0, 0.1, 21, -0.5, 0.1, 11) for z in (0.0, 0.4, 1.0, 1.8)]
    view = StackView(linear_stack(grids))
    size = 32  # diagonal hypot(2.1, 1.8) / 32 < 0.1: the pixel is the planes' own
    p0 = view.projection(0.0, size)
    assert p0.u.step == pytest.approx(0.1) and p0.y.step == pytest.approx(0.1)
    y = p0.y.coords()
    x = p0.u.coords() + p0.centre[0]
    hit = np.isfinite(p0.values)
    inside = (x >= -1.0 - 1e-9) & (x <= 1.0 + 1e-9)
    assert hit[:, inside].all() and not hit[:, np.abs(x) > 1.06].any()
    expect = field(x[None, inside], y[:, None], 1.8)
    np.testing.assert_allclose(p0.values[:, inside], expect, atol=2e-6)
    p90 = view.projection(90.0, size)
    assert p90.values.shape == p0.values.shape  # the frames of a turn line up
    z = p90.u.coords() + p90.centre[1]
    zin = (z >= 0.0 + 1e-9) & (z <= 1.8 - 1e-9)
    np.testing.assert_allclose(p90.values[:, zin], field(1.0, y[:, None], z[None, zin]),
                               atol=2e-6)
    assert not np.isfinite(p90.values[:, (z < -0.1) | (z > 1.9)]).any()
    with pytest.raises(ViewError):
        view.projection(float("inf"))


def test_two_d_stacks_have_one_section_and_no_projection():
    planes = [Plane(z=z, alpha=1.0, beta=0.0, x=axis(-1.0, 0.1, 21),
                    image=field(axis(-1.0, 0.1, 21), 0.0, z).astype(np.float32), y=None)
              for z in (2.0, 1.0, 1.25)]
    view = StackView(Stack(planes, {"unit": "um"}))
    sec = view.section("xz")
    assert sec.z.tolist() == [1.0, 1.25, 2.0]
    np.testing.assert_allclose(sec.values, field(sec.u.coords()[None, :], 0.0, sec.z[:, None]),
                               atol=2e-6)
    assert view.value(1, 0.04)["value"] == pytest.approx(field(0.0, 0.0, 1.25), abs=1e-6)
    for call in (lambda: view.section("yz", 0.0), lambda: view.projection(0.0)):
        with pytest.raises(ViewError) as exc:
            call()
        assert exc.value.kind == "not-a-volume"
    assert view.describe()["mip_angles"] == []


def test_planes_without_z_keep_their_order():
    st = linear_stack()
    st = Stack([Plane(None, p.alpha, p.beta, p.image, p.x, p.y) for p in st.planes], st.meta)
    view = StackView(st)
    assert not view.z_known and view.z.tolist() == [0.0, 1.0, 2.0, 3.0]
    assert [p["z"] for p in view.describe()["planes"]] == [None] * 4
    with pytest.raises(ViewError):
        view.projection(0.0)


def test_colour_maps_ends_and_nan():
    for name, points in COLORMAPS.items():
        rgb = colour(np.array([-1.0, 0.0, 1.0, 2.0, np.nan]), 0.0, 1.0, name)
        first = np.round(np.asarray(points[0]) * 255).astype(int)
        last = np.round(np.asarray(points[-1]) * 255).astype(int)
        np.testing.assert_array_equal(rgb[0], first)
        np.testing.assert_array_equal(rgb[1], first)
        np.testing.assert_array_equal(rgb[2], last)
        np.testing.assert_array_equal(rgb[3], last)
        assert tuple(rgb[4]) == NAN_RGB
    with pytest.raises(ViewError):
        colour(np.zeros(2), 0.0, 1.0, "jet")


def test_the_pages_draw_with_the_same_colour_maps():
    """The web pages colour planes and sections in the browser, the server the 3D frames:
    common.js holds the same control points as the library."""
    text = (ROOT / "server" / "static" / "common.js").read_text()
    block = re.search(r"const COLORMAPS = (\{.*?\n\});", text, re.S)
    assert block, "COLORMAPS not found in common.js"
    as_json = re.sub(r"(\w+):", r'"\1":', re.sub(r",(\s*[\]}])", r"\1", block[1]))
    js = json.loads(as_json)
    assert list(js) == list(COLORMAPS)
    for name, points in COLORMAPS.items():
        np.testing.assert_allclose(js[name], points, rtol=0, atol=0)
