"""The page's refocus form and the setup a dataset records (headless Debian chromium,
Playwright, a real ``cpi-cl serve``): the form shows the dataset's setup and takes its model
and lengths, says "orientation unknown: nothing flipped" for a dataset that records none, and
a submission with the form's defaults uses the dataset's flips (the job says so)."""

from __future__ import annotations

import requests

from cpi_cl.cli.main import main
from cpi_cl.files.dataset import load_dataset, save_dataset_npz
from tests.browser import open_page, playwright_or_skip
from tests.server_fixtures import Server, auth, make_token, wait_until

SCENE = ("--unit", "mm", "--layer", "193:dots:0.15", "--shape-a", "10,10", "--shape-b", "10,10",
         "--pitch-a", "0.2", "--pitch-b", "0.2", "--supersample", "1")


def test_the_form_shows_the_datasets_setup_and_submits_with_it(tmp_path):
    sync_api = playwright_or_skip()
    from cpi_cl.clients.client import Client

    mirrored = tmp_path / "mirrored.npz"
    assert main(["simulate", "-o", str(mirrored), "--optics", "arbitrary-planes", "--f", "100",
                 "--za", "210", "--zb", "190", "--flip-b", "y", *SCENE]) == 0
    lens = tmp_path / "lens.npz"
    assert main(["simulate", "-o", str(lens), "--setup", "single-lens", "--f", "90", "--za",
                 "200", "--zb", "180", *SCENE]) == 0
    bare = save_dataset_npz(tmp_path / "bare.npz", load_dataset(mirrored).with_setup(None))
    data = tmp_path / "data"
    tok = make_token(data, "former")
    with Server(data, workers=1) as srv, sync_api.sync_playwright() as pw:
        c = Client(srv.url, tok, url_store=tmp_path / "tus-urls.json")
        ids = {name: c.upload(path) for name, path in
               (("mirrored", mirrored), ("lens", lens), ("bare", bare))}
        browser, page, errors = open_page(pw, 1280, 1000)
        page.goto(srv.url + "/")
        page.fill("#token", tok)
        page.click("#signin")
        page.wait_for_function(
            "() => document.querySelector('#whoami').textContent === 'signed in'")

        def flip_labels() -> list[str]:
            return [page.eval_on_selector(f"#{s}", "s => s.options[0].textContent")
                    for s in ("flipa", "flipb")]

        page.select_option("#dataset", ids["bare"])
        assert page.text_content("#dataset-setup").startswith(
            "orientation unknown: nothing flipped")
        assert flip_labels() == ["none", "none"]

        page.select_option("#dataset", ids["lens"])
        text = page.text_content("#dataset-setup")
        assert text.startswith("setup from the dataset: single-lens (single-lens)"), text
        assert "f 90 mm, za 200 mm, zb 180 mm" in text and "flip D_B none" in text
        assert page.input_value("#model") == "single-lens"
        assert [page.input_value(f"#{k}") for k in ("f", "za", "zb")] == ["90", "200", "180"]

        page.select_option("#dataset", ids["mirrored"])
        text = page.text_content("#dataset-setup")
        assert text.startswith("setup from the dataset: arbitrary-planes"), text
        assert "flip D_A none, flip D_B y" in text
        assert flip_labels() == ["as the dataset: none", "as the dataset: y"]
        assert page.input_value("#model") == "arbitrary-planes"
        assert [page.input_value(f"#{k}") for k in ("f", "za", "zb")] == ["100", "210", "190"]
        # the form's defaults (its flips send none), a short z range
        for k, v in (("zstart", "192"), ("zstop", "194"), ("zstep", "1")):
            page.fill(f"#{k}", v)
        page.click("#submit")
        page.wait_for_function(
            "() => /accepted/.test(document.querySelector('#submit-status').textContent)")
        job = page.text_content("#submit-status").split()[1]
        browser.close()

        def done():
            st = requests.get(f"{srv.url}/jobs/{job}", headers=auth(tok), timeout=30).json()
            return st if st["status"] in ("successful", "failed") else None

        st = wait_until(done, timeout=300, interval=0.2, what="the form's job")
        assert st["status"] == "successful", st
        meta = st["manifest"]["meta"]
        assert (meta["optics_setup_source"], meta["optics_flip_a"], meta["optics_flip_b"]) == (
            "dataset", "none", "y")
