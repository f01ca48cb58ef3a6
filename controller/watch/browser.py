"""A headless Chromium (Debian's `chromium`, driven by playwright) for `hammer dash
--screenshot` and the browser tests: started with no network beyond the page's own origin
(the flags that stop its background requests), a fresh profile each time."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--metrics-recording-only",
]


def chromium_path() -> str | None:
    """The system's Chromium, if there is one ($HAMMER_CHROMIUM first)."""
    for candidate in (os.environ.get("HAMMER_CHROMIUM"), "chromium", "chromium-browser"):
        if candidate and (found := shutil.which(candidate)):
            return found
    return None


def screenshot(url: str, path: Path, wait_s: float, own_certificate: bool = False) -> Path:
    """The page at `url`, `wait_s` after it loads, as a PNG; `own_certificate`: the page is
    this process's own HTTPS server, whose certificate the browser need not know."""
    from playwright.sync_api import sync_playwright

    executable = chromium_path()
    if executable is None:
        raise OSError("no chromium here (Debian: apt-get install chromium)")
    with tempfile.TemporaryDirectory(prefix="hammer-chromium-") as profile, sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            profile,
            executable_path=executable,
            args=FLAGS,
            viewport={"width": 1400, "height": 600},
            ignore_https_errors=own_certificate,
        )
        try:
            page = context.new_page()
            page.goto(url)
            page.wait_for_timeout(wait_s * 1000)
            page.screenshot(path=str(path), full_page=True)
        finally:
            context.close()
    return path
