"""Headless Chromium for the browser tests: Debian's chromium (scripts/setup.sh installs it),
driven by Playwright."""
import contextlib
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@contextlib.contextmanager
def browser_page(width: int = 1200, height: int = 800):
    """A fresh page in headless Chromium; yields ``(page, errors)``, ``errors`` collecting the
    page's JavaScript errors."""
    from playwright import sync_api as pw

    assert CHROMIUM.exists(), "scripts/setup.sh installs Debian's chromium for the browser test"
    with pw.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_FLAGS, timeout=30_000)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            yield page, errors
        finally:
            browser.close()
