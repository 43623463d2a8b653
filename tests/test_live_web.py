"""The live page (server/static/live.html) in headless Debian chromium: it follows the event
stream of a real acquisition and shows each refreshed preview (planes, noise, depth map) as
blocks of frames are pushed; screenshots at two moments of one acquisition differ."""

from __future__ import annotations

import numpy as np
import requests

from tests.browser import open_page, playwright_or_skip
from tests.server_fixtures import Server, auth, make_token
from tests.test_live import OCTET, body, frames, geometry


def test_live_page_updates_on_events(tmp_path, rng):
    sync_api = playwright_or_skip()
    from PIL import Image

    data = tmp_path / "data"
    tok = make_token(data, "viewer")
    h = auth(tok)
    a, b = frames(rng, 64)
    with Server(data, workers=0) as srv, sync_api.sync_playwright() as pw:
        lid = requests.post(srv.url + "/live", json=geometry(z=[195.0, 200.0, 205.0, 210.0]),
                            headers=h, timeout=60).json()["id"]
        browser, page, errors = open_page(pw, 1280, 1000)
        page.goto(f"{srv.url}/static/live.html#live={lid}")
        page.fill("#token", tok)
        page.click("#signin")
        page.wait_for_function(
            "() => document.querySelector('#live-state').dataset.state === 'receiving'",
            timeout=60_000)
        geom = page.text_content("#live-geometry")  # what the frames are, the preview pace
        assert "8×8 + 6×8" in geom and "preview every 32 frames" in geom, geom
        shots = []
        for k0, k1 in ((0, 32), (32, 64)):
            r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[k0:k1], b[k0:k1]),
                              headers={**h, **OCTET, "Live-Frame-Offset": str(k0)}, timeout=60)
            assert r.status_code == 200, r.text
            page.wait_for_function(
                f"() => document.querySelector('#preview-info').dataset.frames === '{k1}'",
                timeout=120_000)
            page.wait_for_function(
                "() => [...document.querySelectorAll('#planes img')].length === 4 && "
                "[...document.querySelectorAll('#planes img')].every(i => i.naturalWidth > 0)",
                timeout=60_000)
            assert page.text_content("#live-frames") == str(k1)
            assert len(page.query_selector_all("#noise tbody tr")) == 4
            page.wait_for_function("() => document.querySelector('#depth img')?.naturalWidth > 0",
                                   timeout=60_000)
            shot = tmp_path / f"live-{k1}.png"
            page.screenshot(path=str(shot), full_page=True)
            shots.append(np.asarray(Image.open(shot).convert("L"), dtype=np.float64))
        page.click("#finish")
        page.wait_for_function(
            "() => document.querySelector('#live-state').dataset.state === 'finished'",
            timeout=120_000)
        assert lid in page.text_content("#live-dataset")
        browser.close()
        assert not errors, errors
    for img in shots:
        assert img.std() > 10 and len(np.unique(img)) > 50, "the screenshot looks blank"
    same = min(s.shape[0] for s in shots)
    assert np.abs(shots[0][:same] - shots[1][:same]).mean() > 0.1, "the page did not change"
