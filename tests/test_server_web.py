"""The web page in headless Debian chromium (Playwright): sign in, upload (the page's own tus
script), submit, watch progress, move the z-slider, download; a screenshot that is not blank."""

from __future__ import annotations

import time

import numpy as np

from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.browser import open_page, playwright_or_skip
from tests.server_fixtures import Server, assert_same_stack, dataset_file, expected_plan, make_token


def test_web_page_upload_submit_watch_slide_download(tmp_path):
    sync_api = playwright_or_skip()
    from PIL import Image

    data = tmp_path / "data"
    tok = make_token(data, "webby")
    path, ds = dataset_file(tmp_path, 32, "scene.npz")
    zs = np.arange(189.0, 203.0 + 1e-9, 0.25)
    with Server(data, workers=1) as srv, sync_api.sync_playwright() as pw:
        browser, page, errors = open_page(pw, 1280, 1000, accept_downloads=True)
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
        assert first[1] == f"z = {zs[0]:g} mm"  # the demo dataset's lengths are in mm
        page.focus("#zslider")
        for _ in range(16):
            page.keyboard.press("ArrowRight")
        page.wait_for_function(
            "() => document.querySelector('#preview img').dataset.index === '16'")
        page.wait_for_function("() => document.querySelector('#preview img').naturalWidth > 0")
        assert page.text_content("#zlabel") == f"z = {zs[16]:g} mm"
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
    # the form flips nothing by default
    assert_same_stack(load_stack_npz(got_path),
                      refocus_stack(ds, expected_plan(zs, flip_b=""), "opencl"))
    img = np.asarray(Image.open(shot).convert("L"), dtype=np.float64)
    assert img.shape[0] > 500 and img.shape[1] >= 1280
    assert img.std() > 10 and len(np.unique(img)) > 50, "the screenshot looks blank"
    print(f"screenshot: {shot}")


#: the length fields of the refocus form (input ids): each shows its unit next to it
LENGTH_FIELDS = ("f", "za", "zb", "zstart", "zstop", "zstep", "aperture")


def unit_labels(page) -> dict[str, str]:
    """``{input id: text of its unit label}`` for every length field of the form."""
    return page.evaluate("""ids => Object.fromEntries(ids.map(id => [id,
        document.querySelector(`.unit[data-for=${id}]`).textContent]))""", list(LENGTH_FIELDS))


def test_page_shows_the_dataset_unit_on_every_length_and_offers_stack_h5(tmp_path):
    """A µm dataset: every length field says µm, a dataset without a unit says "unknown unit"
    plainly, an override is shown as chosen, an upload can give the unit of a file that lacks
    one; the viewer labels z in µm, and stack.h5 downloads from the page (h5py reads µm)."""
    sync_api = playwright_or_skip()
    import h5py

    from cpi_cl.clients.client import Client
    from cpi_cl.files.dataset import save_dataset_npz
    from cpi_cl.scenes.demo import demo_dataset
    from cpi_cl.volumes.read import read_stack

    data = tmp_path / "data"
    tok = make_token(data, "units")
    um = demo_dataset(16).with_unit("um")
    um_path = save_dataset_npz(tmp_path / "scene-um.npz", um)
    bare_path = save_dataset_npz(tmp_path / "scene-bare.npz", demo_dataset(12).with_unit(None))
    late_path = save_dataset_npz(tmp_path / "scene-late.npz", demo_dataset(8).with_unit(None))
    zs = np.arange(189.0, 193.0 + 1e-9, 1.0)
    with Server(data, workers=1) as srv, sync_api.sync_playwright() as pw:
        c = Client(srv.url, tok, url_store=tmp_path / "tus-urls.json")
        um_id, bare_id = c.upload(um_path), c.upload(bare_path)
        assert (c.dataset(um_id)["unit"], c.dataset(bare_id)["unit"]) == ("um", "unknown")
        browser, page, errors = open_page(pw, 1280, 1000, accept_downloads=True)
        page.goto(srv.url + "/")
        # signed out, no dataset: the fields say their unit is the dataset's, not a guess
        assert all("dataset's unit" in t for t in unit_labels(page).values()), unit_labels(page)
        # every number field of the form is a length with its unit, or a ratio that says so
        unlabelled = page.evaluate("""() => [...document.querySelectorAll(
            '#submit-form input[type=number]')].filter(i => !i.parentElement.querySelector(
            '.unit')).map(i => [i.id, i.parentElement.textContent])""")
        assert sorted(i for i, _ in unlabelled) == ["ma", "mb"], unlabelled
        assert all("no unit" in text for _, text in unlabelled), unlabelled
        page.fill("#token", tok)
        page.click("#signin")
        page.wait_for_function(
            "() => document.querySelector('#whoami').textContent === 'signed in'")

        page.select_option("#dataset", um_id)
        assert unit_labels(page) == dict.fromkeys(LENGTH_FIELDS, "(µm)")
        assert "µm" in page.text_content(f"#dataset option[value='{um_id}']")
        # the dataset's pitches and offsets, in its unit
        assert page.text_content("#dataset-unit") == \
            "lengths in µm; pitch a 0.2 µm, pitch b 0.2 µm, offset a 0 µm, offset b 0 µm"
        page.select_option("#dataset", bare_id)
        assert unit_labels(page) == dict.fromkeys(LENGTH_FIELDS, "(unknown unit)")
        assert "unknown" in page.text_content("#dataset-unit")
        page.select_option("#unit", "mm")  # the job's override of an unknown unit
        assert unit_labels(page) == dict.fromkeys(LENGTH_FIELDS, "(mm)")
        page.select_option("#unit", "")

        # an upload of a file that has no unit can say it (the pitch field shows it)
        assert "unknown" in page.text_content(".unit[data-for=pitch]")
        page.select_option("#upload-unit", "nm")
        assert page.text_content(".unit[data-for=pitch]") == "(nm)"
        page.set_input_files("#file", str(late_path))
        page.click("#upload")
        page.wait_for_selector("#upload-status[data-id]", timeout=60_000)
        late_id = page.get_attribute("#upload-status", "data-id")
        assert c.dataset(late_id)["unit"] == "nm"
        assert unit_labels(page) == dict.fromkeys(LENGTH_FIELDS, "(nm)")  # it is selected now

        page.select_option("#dataset", um_id)
        page.fill("#zstart", "189")
        page.fill("#zstop", "193")
        page.fill("#zstep", "1")
        page.click("#submit")
        page.wait_for_selector("#job-section:not([hidden])")
        page.wait_for_function(
            "() => document.querySelector('#job-section').dataset.status === 'successful'",
            timeout=180_000)
        page.wait_for_selector("#viewer:not([hidden])")
        page.wait_for_function("() => document.querySelector('#preview img').naturalWidth > 0")
        assert page.text_content("#zlabel") == f"z = {zs[0]:g} µm"
        assert "µm" in page.text_content("#depth-unit")
        page.focus("#zslider")
        page.keyboard.press("ArrowRight")
        page.wait_for_function(
            "() => document.querySelector('#preview img').dataset.index === '1'")
        assert page.text_content("#zlabel") == f"z = {zs[1]:g} µm"
        button = "#downloads button[data-format=hdf5]"
        assert "stack.h5" in page.text_content(button)
        assert page.get_attribute(button, "title") == "application/x-hdf5"
        with page.expect_download() as dl:
            page.click(button)
        got = tmp_path / "from-browser.h5"
        dl.value.save_as(got)
        shot = tmp_path / "units.png"
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
        assert not errors, errors
    with h5py.File(got, "r") as f:
        assert f.attrs["unit"] == "um" and f["planes/z0000/x"].attrs["units"] == "um"
    stack = read_stack(got)
    assert stack.unit == "um"
    assert_same_stack(stack, refocus_stack(um, expected_plan(zs, flip_b=""), "opencl"))
    print(f"screenshot: {shot}")
