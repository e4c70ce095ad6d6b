"""Fixtures shared by every area's tests."""
import pytest


@pytest.fixture(scope="session")
def playwright_instance():
    """One Playwright driver for the whole run: its sync API cannot be started
    twice while a first instance is alive, so every browser test launches its
    chromium from this one."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="needs the playwright package")
    with sync_api.sync_playwright() as pw:
        yield pw
