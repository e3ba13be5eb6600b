"""The web dashboard in a real browser, served by a real `vmc serve`."""

from __future__ import annotations

import re
from pathlib import Path

from playwright.sync_api import Page, expect

from tests.browser.conftest import LiveServer, screenshot

PAPER_TASKS = ("reach_t", "reach_tr", "push_box", "push_plate")


def test_dashboard_lists_the_four_tasks(live_server: LiveServer, page: Page, screenshot_dir: Path) -> None:
    page.goto(live_server.base + "/")
    names = page.locator("#tasks-body tr > td:first-child")
    for name in PAPER_TASKS:
        expect(names.filter(has_text=re.compile(f"^{name}$"))).to_have_count(1)
    screenshot(page, screenshot_dir, "dashboard-tasks")
