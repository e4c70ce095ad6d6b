"""Fixtures shared by every area's tests."""
from pathlib import Path

import pytest

from tests.helpers import CHROMIUM, CHROMIUM_ARGS


@pytest.fixture(scope="session")
def playwright_instance():
    """One Playwright driver for the whole run: its sync API cannot be started
    twice while a first instance is alive, so every browser test launches its
    chromium from this one."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="needs the playwright package")
    with sync_api.sync_playwright() as pw:
        yield pw


@pytest.fixture(scope="session")
def chromium(playwright_instance):
    """Debian's chromium, headless, launched once for the run (no browser download)."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"needs {CHROMIUM} (Debian's chromium package)")
    browser = playwright_instance.chromium.launch(executable_path=CHROMIUM, headless=True,
                                                  args=CHROMIUM_ARGS)
    yield browser
    browser.close()
