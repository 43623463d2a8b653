"""The live page (server/static/live.html) in headless Debian chromium against a real
``cpi-cl serve --no-auth``: it signs in by itself (no token, no click), labels every z with the
acquisition's unit (captions and the noise table), and draws every plane of a preview with one
colour map and one pair of contrast limits, chosen on the page, so that planes compare. A
screenshot is saved under tmp_path (its path is printed)."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest
import requests

from tests.browser import open_page, playwright_or_skip
from tests.server_fixtures import Server
from tests.test_live import OCTET, body, frames, geometry

WAIT = 120_000  #: ms


def tile_limits(page) -> list[dict]:
    return page.eval_on_selector_all(
        "#planes img", "imgs => imgs.map(i => ({...i.dataset, w: i.naturalWidth}))")


def test_live_page_signs_in_by_itself_with_units_and_one_contrast(tmp_path, rng):
    sync_api = playwright_or_skip()
    from PIL import Image

    a, b = frames(rng, 32)
    z = [195.0, 200.0, 205.0]
    with Server(tmp_path / "data", "--no-auth", workers=0) as srv, \
            sync_api.sync_playwright() as pw:
        assert requests.get(srv.url + "/?f=json", timeout=60).json()["auth"] == "none"
        lid = requests.post(srv.url + "/live", json=geometry(z=z), timeout=60).json()["id"]
        browser, page, errors = open_page(pw, 1280, 1000, console_errors=True)
        page.goto(f"{srv.url}/static/live.html#live={lid}")
        page.wait_for_function(
            "() => document.querySelector('#whoami').textContent === 'signed in'", timeout=WAIT)
        page.wait_for_function(
            "() => document.querySelector('#live-state').dataset.state === 'receiving'",
            timeout=WAIT)
        assert page.text_content("#depth-unit") == "(z of best focus, mm)"
        r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a, b),
                          headers={**OCTET, "Live-Frame-Offset": "0"}, timeout=60)
        assert r.status_code == 200, r.text
        page.wait_for_function(
            "() => document.querySelector('#preview-info').dataset.frames === '32'",
            timeout=WAIT)
        page.wait_for_function(
            "n => [...document.querySelectorAll('#planes img')].length === n && "
            "[...document.querySelectorAll('#planes img')].every(i => i.naturalWidth > 0)",
            arg=len(z), timeout=WAIT)

        captions = page.eval_on_selector_all("#planes figcaption",
                                             "cs => cs.map(c => c.textContent)")
        assert [c.split(":")[0] for c in captions] == [f"z = {v:g} mm" for v in z], captions
        assert all(re.fullmatch(r"z = \d+ mm: SNR \S+", c) for c in captions), captions
        cells = page.eval_on_selector_all("#noise tbody tr td:nth-child(2)",
                                          "tds => tds.map(t => t.textContent)")
        assert cells == [f"{v:g} mm" for v in z]

        # one contrast for every plane: the tiles' limits are the colour bar's
        bar = page.eval_on_selector("#colorbar", "c => ({...c.dataset})")
        tiles = tile_limits(page)
        assert {(t["lo"], t["hi"], t["cmap"]) for t in tiles} == {(bar["lo"], bar["hi"], "gray")}
        assert float(bar["lo"]) < float(bar["hi"])
        # ...and it is the 0.5-99.5 % range of every plane's values together
        values = np.concatenate([
            np.load(io.BytesIO(requests.get(f"{srv.url}/live/{lid}/planes/{k}.npy",
                                            timeout=60).content)).ravel()
            for k in range(len(z))])
        lo, hi = np.percentile(values, [0.5, 99.5])
        span = hi - lo
        assert abs(float(bar["lo"]) - lo) < 0.02 * span and abs(float(bar["hi"]) - hi) < 0.02 * span

        before = [t["w"] for t in tiles]
        page.select_option("#cmap", "viridis")
        page.wait_for_function(
            "() => [...document.querySelectorAll('#planes img')].every(i => "
            "i.dataset.cmap === 'viridis' && i.naturalWidth > 0)", timeout=WAIT)
        page.select_option("#contrast-mode", "minmax")
        page.wait_for_function("""n => {
            const bar = document.querySelector('#colorbar').dataset;
            const imgs = [...document.querySelectorAll('#planes img')];
            return imgs.length === n && imgs.every(i => i.dataset.lo === bar.lo &&
                                                   i.dataset.hi === bar.hi && i.naturalWidth > 0);
        }""", arg=len(z), timeout=WAIT)
        bar = page.eval_on_selector("#colorbar", "c => ({...c.dataset})")
        assert float(bar["lo"]) == pytest.approx(float(values.min()), rel=1e-6, abs=1e-9)
        assert float(bar["hi"]) == pytest.approx(float(values.max()), rel=1e-6, abs=1e-9)
        assert {(t["lo"], t["hi"]) for t in tile_limits(page)} == {(bar["lo"], bar["hi"])}
        assert [t["w"] for t in tile_limits(page)] == before
        shot = tmp_path / "live-viewer.png"
        page.screenshot(path=str(shot), full_page=True)
        print(f"screenshot: {shot}")
        browser.close()
        assert not errors, errors
    img = np.asarray(Image.open(shot).convert("L"), dtype=np.float64)
    assert img.std() > 10 and len(np.unique(img)) > 50, "the screenshot looks blank"
