"""Debian's chromium driven by Playwright (never a downloaded browser), and the page's off-origin requests."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

CHROMIUM = os.environ.get("SLOPEWATCH_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-dev-shm-usage"]


def chromium_available() -> bool:
    """Whether Debian's chromium and the playwright package are installed."""
    try:
        import playwright  # noqa: F401
    except ImportError:
        return False
    return os.access(CHROMIUM, os.X_OK)


@contextmanager
def browser() -> Iterator[Any]:
    """A headless chromium (Playwright's sync API with executable_path; PLAYWRIGHT_BROWSERS_PATH unused)."""
    from playwright.sync_api import sync_playwright

    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def sign_in(page: Any, base_url: str, token: str, next_path: str = "/") -> None:
    """Sign in through the form with the keyboard."""
    page.goto(f"{base_url}/signin?next={next_path}")
    page.get_by_label("Token").fill(token)
    page.keyboard.press("Enter")
    page.wait_for_url(f"{base_url}{next_path}")
