"""The headless browser the benchmarks and the browser tests drive: Debian's Chromium (Playwright's browser
downloads do not work here), started with the same flags everywhere."""

from __future__ import annotations

import os

CHROMIUM = os.environ.get("VMC_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--headless",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]
