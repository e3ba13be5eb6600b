"""The correspondence explorer in a real browser: click a pixel of the source image with the mouse, see the
heatmaps and the best match; pick descriptors; the click latency as a benchmark would measure it (not asserted)."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page

from server.bench.heatmap_click import (
    ExplorerWorld,
    click_source_pixel,
    explorer_view,
    explorer_world,
    heatmap_click_latency,
    wait_for_view_settled,
)
from server.viser_app.app import ViserApp
from server.viser_app.inspection import inspection_tools
from tests.browser.conftest import screenshot
from tests.server.test_serve import free_port

pytestmark = pytest.mark.slow

READOUT = re.compile(r"click (\d+): pixel \((\d+), (\d+)\) of left, frame (\d+)")
BEST = re.compile(r"right: best match \((\d+), (\d+)\), distance (\d+\.\d+)")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> ExplorerWorld:
    return explorer_world(tmp_path_factory.mktemp("explorer_browser"))


@pytest.fixture
def app(world: ExplorerWorld) -> Iterator[ViserApp]:
    viser_app = ViserApp(world.settings, inspection_tools(world.settings, world.db), port=free_port())
    yield viser_app
    viser_app.close()


def test_click_a_pixel_and_see_the_heatmap_with_its_best_match(
    app: ViserApp, world: ExplorerWorld, page: Page, screenshot_dir: Path
) -> None:
    page.goto(f"http://127.0.0.1:{app.port}/")
    page.get_by_text("no pixel clicked yet").wait_for(timeout=60_000)
    view = explorer_view(app)
    page.get_by_role("button", name="look at the images", exact=True).click()
    time.sleep(0.5)
    wait_for_view_settled(view)
    screenshot(page, screenshot_dir, "explorer_before_click")
    assert page.get_by_text("best match (").count() == 0

    click_source_pixel(page, view, 80, 60)
    page.get_by_text("best match (").first.wait_for(timeout=60_000)
    text = page.inner_text("body")
    clicked = READOUT.search(text)
    assert clicked, text
    assert clicked[1] == "1"
    assert abs(int(clicked[2]) - 80) <= 2 and abs(int(clicked[3]) - 60) <= 2  # the mouse hit the pixel it aimed at
    best = BEST.search(text)
    assert best, text
    assert 0 <= int(best[1]) < 160 and 0 <= int(best[2]) < 120
    assert view.board.has("A_1")  # the heatmap tile of the right camera is on the board
    screenshot(page, screenshot_dir, "explorer_heatmap")

    # pick the clicked point into a descriptor set and save it
    page.get_by_text("descriptor set", exact=True).click()
    page.get_by_role("button", name="add the clicked point", exact=True).click()
    page.get_by_text("1 points:").wait_for(timeout=30_000)
    page.get_by_role("button", name="save descriptor set", exact=True).click()
    page.get_by_text(re.compile(r"saved descriptor set artifact \d+")).wait_for(timeout=30_000)
    screenshot(page, screenshot_dir, "explorer_descriptor_set_saved")


def test_heatmap_click_latency_is_measured_in_the_browser(app: ViserApp, page: Page, screenshot_dir: Path) -> None:
    page.goto(f"http://127.0.0.1:{app.port}/")
    page.get_by_text("no pixel clicked yet").wait_for(timeout=60_000)
    result = heatmap_click_latency(page, app, clicks=5)
    print(json.dumps(result))
    assert result["clicks"] == 5 and len(result["click_ms"]) == 5
    assert all(t > 0 for t in result["click_ms"])
    screenshot(page, screenshot_dir, "explorer_latency_run")
