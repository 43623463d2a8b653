"""Debian's chromium through Playwright, for the page tests: one way to skip without it, to
launch it, and to collect what the page reports."""

from __future__ import annotations

import os

import pytest

CHROMIUM = "/usr/bin/chromium"


def playwright_or_skip():
    """``playwright.sync_api``, or a skip that says what is missing."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium; .ci/system-deps.sh "
                    "installs it)")
    return pytest.importorskip("playwright.sync_api", reason="playwright is not installed")


def open_page(pw, width: int = 1280, height: int = 1000, *, console_errors: bool = False,
              **page_args):
    """``(browser, page, errors)``: a headless chromium page of ``width`` x ``height`` CSS
    pixels; ``errors`` collects the page's uncaught errors and every console message about
    its Content Security Policy (and, with ``console_errors``, every console error)."""
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                 args=["--no-sandbox", "--disable-gpu"])
    page = browser.new_page(viewport={"width": width, "height": height}, **page_args)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text)
            if (console_errors and m.type == "error") or "Content Security Policy" in m.text
            else None)
    return browser, page, errors
