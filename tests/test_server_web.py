"""The web page in headless Debian chromium (Playwright): sign in, upload (the page's own tus
script), submit, watch progress, move the z-slider, download; a screenshot that is not blank."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from cpi_cl.refocus import refocus_stack
from cpi_cl.stack import load_stack_npz
from tests.server_fixtures import Server, assert_same_stack, dataset_file, expected_plan, make_token

CHROMIUM = "/usr/bin/chromium"


def test_web_page_upload_submit_watch_slide_download(tmp_path):
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium; .ci/system-deps.sh "
                    "installs it as root)")
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright is not installed (pip install '.[test]')")
    from PIL import Image

    data = tmp_path / "data"
    tok = make_token(data, "webby")
    path, ds = dataset_file(tmp_path, 32, "scene.npz")
    zs = np.arange(189.0, 203.0 + 1e-9, 0.25)
    with Server(data, workers=1) as srv, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page(viewport={"width": 1280, "height": 1000}, accept_downloads=True)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("console", lambda m: errors.append(m.text)
                if "Content Security Policy" in m.text else None)  # the page keeps to its CSP
        page.goto(srv.url + "/")
        # signed out, the page says how to get a token
        assert "cpi-cl token create" in page.text_content("#whoami")
        page.fill("#token", tok)
        page.click("#signin")
        page.wait_for_function(  # functions, not strings: the page's CSP forbids eval
            "() => document.querySelector('#whoami').textContent === 'signed in'")
        # the token lives in the tab's sessionStorage, not on disk in localStorage
        assert page.evaluate("() => sessionStorage.getItem('cpi-token')") == tok
        assert page.evaluate("() => localStorage.getItem('cpi-token')") is None

        page.set_input_files("#file", str(path))
        page.click("#upload")
        page.wait_for_selector("#upload-status[data-id]", timeout=60_000)
        dataset = page.get_attribute("#upload-status", "data-id")
        assert page.input_value("#dataset") == dataset
        assert page.evaluate("document.querySelector('#upload-progress').value") == 100

        page.fill("#zstep", "0.25")
        page.click("#submit")
        page.wait_for_selector("#job-section:not([hidden])")
        seen = set()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            status = page.get_attribute("#job-section", "data-status") or ""
            seen.add(page.text_content("#job-status"))
            if status == "successful":
                break
            assert status in ("", "accepted", "running"), page.text_content("#job-message")
            time.sleep(0.1)
        assert any(s and s.startswith("running") for s in seen), seen  # progress was shown
        page.wait_for_selector("#viewer:not([hidden])")
        page.wait_for_function("() => document.querySelector('#preview img').naturalWidth > 0")
        first = (page.get_attribute("#preview img", "src"), page.text_content("#zlabel"))
        assert first[1] == f"z = {zs[0]:g}"
        page.focus("#zslider")
        for _ in range(16):
            page.keyboard.press("ArrowRight")
        page.wait_for_function(
            "() => document.querySelector('#preview img').dataset.index === '16'")
        page.wait_for_function("() => document.querySelector('#preview img').naturalWidth > 0")
        assert page.text_content("#zlabel") == f"z = {zs[16]:g}"
        assert page.get_attribute("#preview img", "src") != first[0]
        page.wait_for_function("() => document.querySelector('#depth img').naturalWidth > 0")
        buttons = page.eval_on_selector_all("#downloads button",
                                            "bs => bs.map(b => b.dataset.format)")
        assert "npz" in buttons
        extras = page.eval_on_selector_all("#downloads button[data-extra]",
                                           "bs => bs.map(b => b.dataset.extra)")
        assert {"mip.png", "all_in_focus.png", "depth.tif"} <= set(extras), extras
        with page.expect_download() as dl:
            page.click("#downloads button[data-extra='mip.png']")
        mip = tmp_path / "mip.png"
        dl.value.save_as(mip)
        assert Image.open(mip).size[0] > 0
        with page.expect_download() as dl:
            page.click("#downloads button[data-format=npz]")
        got_path = tmp_path / "from-browser.npz"
        dl.value.save_as(got_path)
        # the address names the open job; opened fresh in a new tab (same session storage is
        # not shared across tabs: sign in there too) it shows that job
        job_id = page.text_content("#job-id")
        assert page.evaluate("() => location.hash") == f"#job={job_id}"
        tab = browser.new_page(viewport={"width": 1280, "height": 1000})
        tab.on("pageerror", lambda e: errors.append(str(e)))
        tab.goto(f"{srv.url}/#job={job_id}")
        tab.fill("#token", tok)
        tab.click("#signin")
        tab.wait_for_selector("#job-section:not([hidden])")
        assert tab.text_content("#job-id") == job_id
        tab.wait_for_function(
            "() => document.querySelector('#job-section').dataset.status === 'successful'")
        tab.close()
        # the job list scrolls in its own box: many jobs do not push the viewer down
        box = page.evaluate("() => getComputedStyle(document.querySelector('#jobs-scroll'))"
                            ".overflowY")
        assert box == "auto", box
        shot = tmp_path / "page.png"
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
        assert not errors, errors
    assert_same_stack(load_stack_npz(got_path), refocus_stack(ds, expected_plan(zs), "opencl"))
    img = np.asarray(Image.open(shot).convert("L"), dtype=np.float64)
    assert img.shape[0] > 500 and img.shape[1] >= 1280
    assert img.std() > 10 and len(np.unique(img)) > 50, "the screenshot looks blank"
    print(f"screenshot: {shot}")
