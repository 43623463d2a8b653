"""The job viewer of the web page in headless Debian chromium (Playwright) against a real
``cpi-cl serve --no-auth``: the page signs in by itself, shows the plane under the z slider with
its z and unit, zooms, pans and reads the value under the cursor; a click on an object of the
demo's two-object scene shows the xz and yz sections through it in physical aspect, and the
values along z there peak at that object's depth (the scene's depths, cpi_cl/scenes/demo.py);
shift-drag draws a line profile; the 3D view turns; one colour map and one pair of limits are
shared. Screenshots of the plane view, the sections and the 3D view are saved under tmp_path
(their paths are printed)."""

from __future__ import annotations

import numpy as np
import pytest
import requests

from cpi_cl.clients.client import Client
from cpi_cl.scenes.demo import SCENE_Z
from tests.browser import open_page, playwright_or_skip
from tests.server_fixtures import Server, dataset_file, inputs

Z = [189.0 + k for k in range(15)]
#: a non-uniform z list (mm) holding both objects' depths
UNEVEN = [189.0, 190.0, 193.0, 193.5, 199.0, 203.0]
#: the scene's objects (cpi_cl/scenes/demo.py): a slit centred at x = -1.6 mm (a line along y)
#: at z = 193 mm, a disc centred at (1.6, 1.0) mm at z = 199 mm
SLIT = (-1.6, 0.0, SCENE_Z[0])
DISC = (1.6, 1.0, SCENE_Z[1])
WAIT = 120_000  #: ms: bounded waits, long enough for a loaded machine


def shot(page, path) -> None:
    page.screenshot(path=str(path), full_page=True)
    print(f"screenshot: {path}")


def not_blank(path) -> None:
    from PIL import Image

    img = np.asarray(Image.open(path).convert("L"), dtype=np.float64)
    assert img.std() > 10 and len(np.unique(img)) > 50, f"{path} looks blank"


def click_at(page, x: float, y: float) -> None:
    """Click the plane view at the physical point (x, y) (the viewer converts to pixels)."""
    page.locator("#plane-view").scroll_into_view_if_needed()
    pt = page.evaluate("([x, y]) => Viewer.screenOf(x, y)", [x, y])
    page.mouse.click(pt["x"], pt["y"])


def wait_for_point(page, x: float, y: float) -> None:
    page.wait_for_function("""([x, y]) => {
        const d = document.querySelector('#sections-panel').dataset;
        return d.x && Math.abs(parseFloat(d.x) - x) < 0.1 && Math.abs(parseFloat(d.y) - y) < 0.1;
    }""", arg=[x, y], timeout=WAIT)


def canvas_pixels(page, sel: str) -> str:
    return page.evaluate("sel => document.querySelector(sel).toDataURL()", sel)


def test_viewer_plane_sections_profile_and_3d(tmp_path):
    sync_api = playwright_or_skip()

    path, _ds = dataset_file(tmp_path, 32)
    with Server(tmp_path / "data", "--no-auth", workers=1) as srv, \
            sync_api.sync_playwright() as pw:
        c = Client(srv.url, "", url_store=tmp_path / "tus-urls.json")
        dataset = c.upload(path)
        r = requests.post(f"{srv.url}/processes/refocus/execution", json=inputs(dataset, Z),
                          timeout=60)
        assert r.status_code == 201, r.text
        job = r.json()["jobID"]
        c.wait(job, progress=False, timeout=300)

        browser, page, errors = open_page(pw, 1400, 1100, console_errors=True)
        page.goto(f"{srv.url}/?f=html#job={job}")
        # no token typed: the server runs without auth and the page knows it
        page.wait_for_function(
            "() => document.querySelector('#whoami').textContent === 'signed in'", timeout=WAIT)
        page.wait_for_selector(f"#viewer[data-ready='{job}']:not([hidden])", timeout=WAIT)
        assert page.get_attribute("#mip-view", "data-angle") == "0"

        # --- the plane view: slider, z and unit, value under the cursor, zoom and pan ------
        page.focus("#zslider")
        for _ in range(Z.index(SLIT[2])):
            page.keyboard.press("ArrowRight")
        page.wait_for_function(
            "z => document.querySelector('#plane-view').dataset.z === String(z)",
            arg=SLIT[2], timeout=WAIT)
        assert page.text_content("#zlabel") == f"z = {SLIT[2]:g} mm"
        page.locator("#plane-view").scroll_into_view_if_needed()
        pt = page.evaluate("([x, y]) => Viewer.screenOf(x, y)", [SLIT[0], SLIT[1]])
        page.mouse.move(pt["x"], pt["y"])
        readout = page.text_content("#cursor")
        assert "mm" in readout and "z = 193 mm" in readout and "value" in readout, readout
        value = float(page.get_attribute("#cursor", "data-value"))
        expect = requests.get(f"{srv.url}/jobs/{job}/view/value", timeout=60, params={
            "plane": Z.index(SLIT[2]), "x": SLIT[0], "y": SLIT[1]}).json()["value"]
        assert value == pytest.approx(expect, rel=1e-6)
        scale = page.evaluate("() => Viewer.view.s")
        page.mouse.wheel(0, -200)
        page.wait_for_function("s => Viewer.view.s > s", arg=scale, timeout=WAIT)
        centre = page.evaluate("() => [Viewer.view.cx, Viewer.view.cy]")
        page.mouse.move(pt["x"], pt["y"])
        page.mouse.down()
        page.mouse.move(pt["x"] + 40, pt["y"] + 25, steps=4)
        page.mouse.up()
        assert page.evaluate("() => [Viewer.view.cx, Viewer.view.cy]") != centre  # panned
        page.click("#view-fit")
        shot(page, tmp_path / "viewer-plane.png")

        # --- a click on each object: the sections through it peak at its depth -------------
        sections = {}
        for name, (x, y, depth) in (("slits", SLIT), ("discs", DISC)):
            click_at(page, x, y)
            wait_for_point(page, x, y)
            page.wait_for_function("() => document.querySelector('#profile').dataset.kind === 'z'",
                                   timeout=WAIT)
            assert float(page.get_attribute("#profile", "data-peak-z")) == depth, name
            assert f"brightest at z = {depth:g} mm" in page.text_content("#profile-title")
            for axis in ("xz", "yz"):
                assert page.get_attribute(f"#{axis}-view", "data-planes") == str(len(Z))
            # physical aspect: the xz plot is as many pixels per mm across as down
            aspect = page.evaluate("""() => {
                const m = Viewer.sections.xz.map, u = Viewer.sections.xz.u, e = m.edges;
                return [m.pw / (u.n * u.step), m.ph / (e[e.length - 1] - e[0])];
            }""")
            assert aspect[0] == pytest.approx(aspect[1], rel=0.03), aspect
            sections[name] = canvas_pixels(page, "#xz-view")
            path = tmp_path / f"viewer-sections-{name}.png"
            shot(page, path)
            not_blank(path)
        assert sections["slits"] != sections["discs"]

        # a click on a section goes to that plane
        page.locator("#xz-view").scroll_into_view_if_needed()
        target = page.evaluate("""z => {
            const c = document.querySelector('#xz-view'), r = c.getBoundingClientRect();
            const m = Viewer.sections.xz.map;
            return {x: r.left + m.m.l + m.pw / 2, y: r.top + m.m.t + (z - m.edges[0]) * m.sz};
        }""", DISC[2])
        point = page.get_attribute("#sections-panel", "data-x")
        page.mouse.click(target["x"], target["y"])
        page.wait_for_function(
            "z => document.querySelector('#plane-view').dataset.z === String(z)",
            arg=DISC[2], timeout=WAIT)
        # ...with the point moved to the x clicked (its sections and z profile redrawn)
        page.wait_for_function(
            "x => document.querySelector('#sections-panel').dataset.x !== x", arg=point,
            timeout=WAIT)
        assert page.text_content("#zlabel") == f"z = {DISC[2]:g} mm"

        # --- shift-drag: a line profile across the slits, its length in mm ------------------
        page.locator("#plane-view").scroll_into_view_if_needed()
        a = page.evaluate("([x, y]) => Viewer.screenOf(x, y)", [-3.0, 0.5])
        b = page.evaluate("([x, y]) => Viewer.screenOf(x, y)", [0.0, 0.5])
        page.keyboard.down("Shift")
        page.mouse.move(a["x"], a["y"])
        page.mouse.down()
        page.mouse.move(b["x"], b["y"], steps=6)
        page.mouse.up()
        page.keyboard.up("Shift")
        page.wait_for_function(
            "() => document.querySelector('#profile').dataset.kind === 'line'", timeout=WAIT)
        assert float(page.get_attribute("#profile", "data-length")) == pytest.approx(3.0, abs=0.1)
        assert "length 3 mm" in page.text_content("#profile-title")

        # --- one colour map and limits for every view; the 3D view turns --------------------
        before = canvas_pixels(page, "#plane-view")
        page.select_option("#cmap", "magma")
        page.fill("#clim-lo", "0.1")
        page.fill("#clim-hi", "0.7")
        page.dispatch_event("#clim-hi", "change")
        bar = page.eval_on_selector("#colorbar", "c => ({...c.dataset})")
        assert bar == {"lo": "0.1", "hi": "0.7", "cmap": "magma"}
        assert page.input_value("#contrast-mode") == "manual"
        assert canvas_pixels(page, "#plane-view") != before
        page.locator("#mip-view").scroll_into_view_if_needed()
        page.wait_for_function("() => document.querySelector('#mip-view').dataset.angle === '0'",
                               timeout=WAIT)
        at0 = canvas_pixels(page, "#mip-view")
        angles = page.evaluate("() => Viewer.doc.mip_angles")
        page.fill("#mip-angle", str(angles.index(90)))
        page.dispatch_event("#mip-angle", "input")
        page.wait_for_function("() => document.querySelector('#mip-view').dataset.angle === '90'",
                               timeout=WAIT)
        assert canvas_pixels(page, "#mip-view") != at0
        assert "90°" in page.text_content("#mip-label")
        path = tmp_path / "viewer-3d.png"
        shot(page, path)
        not_blank(path)
        page.click("#mip-play")  # it turns by itself until stopped
        page.wait_for_function("() => document.querySelector('#mip-view').dataset.angle !== '90'",
                               timeout=WAIT)
        page.click("#mip-play")
        assert page.text_content("#mip-play") == "turn"

        # --- non-uniform z: every plane's band of the section is where it was refocused ----
        r = requests.post(f"{srv.url}/processes/refocus/execution", json=inputs(dataset, UNEVEN),
                          timeout=60)
        uneven = r.json()["jobID"]
        c.wait(uneven, progress=False, timeout=300)
        page.evaluate("id => { location.hash = '#job=' + id; }", uneven)
        page.wait_for_selector(f"#viewer[data-ready='{uneven}']:not([hidden])", timeout=WAIT)
        assert page.evaluate("() => Viewer.doc.planes.length") == len(UNEVEN)
        click_at(page, SLIT[0], SLIT[1])
        wait_for_point(page, SLIT[0], SLIT[1])
        page.wait_for_function("() => document.querySelector('#profile').dataset.peakZ === '193'",
                               timeout=WAIT)
        bands = page.evaluate("""() => {
            const m = Viewer.sections.xz.map, rows = {};
            for (const k of m.rowPlane) rows[k] = (rows[k] || 0) + 1;
            return {edges: m.edges, rows: Object.values(rows), sz: m.sz};
        }""")
        z = sorted(UNEVEN)
        edges = [z[0] - (z[1] - z[0]) / 2, *((a + b) / 2 for a, b in zip(z, z[1:], strict=False)),
                 z[-1] + (z[-1] - z[-2]) / 2]
        assert bands["edges"] == pytest.approx(edges)
        heights = np.diff(edges) * bands["sz"]  # pixels each plane's band should take
        assert np.abs(np.array(bands["rows"]) - heights).max() <= 1.0, (bands, heights)
        shot(page, tmp_path / "viewer-sections-uneven-z.png")
        browser.close()
        assert not errors, errors
