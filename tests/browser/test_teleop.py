"""The viser teleop app in a real browser, started by a real `vmc serve`: drive the arm, record, save, find it."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Page

from tests.browser.conftest import (
    ACTION_TIMEOUT_MS,
    VISER_VIEWPORT,
    LiveServer,
    screenshot,
    start_server,
    stop_server,
)
from tests.server.test_serve import free_port
from tests.waiting import wait_for

pytestmark = pytest.mark.slow

TOKEN = "teleop-test-token"
HAND = re.compile(r"hand x (-?\d+\.\d+) y (-?\d+\.\d+) z (-?\d+\.\d+)")


@pytest.fixture
def teleop_server(tmp_path: Path) -> Iterator[LiveServer]:
    server = start_server(tmp_path, env_extra={"VMC_VISER_PORT": str(free_port())}, viser=True)
    yield server
    stop_server(server)


def viser_url(base: str, headers: dict[str, str] | None = None) -> str:
    """The viser app's address, as `vmc serve` at `base` reports it."""
    url = httpx.get(f"{base}/api/v1/health", headers=headers).json()["viser_url"]
    assert isinstance(url, str) and url.startswith("http://127.0.0.1:")
    return url


def open_app(page: Page, url: str) -> None:
    """Load the viser page; the app is a child process that may still be building its station."""
    deadline = time.monotonic() + 120
    while True:
        try:
            page.goto(url)
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(1)


def status(page: Page) -> str:
    """The teleop panel's status line (task, time, who controls, hand pose, motion)."""
    return page.get_by_text("controlled by").first.inner_text()


def hand(page: Page) -> tuple[float, float, float]:
    text = status(page)
    match = HAND.search(text)
    assert match, text
    return float(match[1]), float(match[2]), float(match[3])


def button(page: Page, name: str) -> object:
    return page.get_by_role("button", name=name, exact=True)


def test_teleoperate_record_save_and_find_the_episode_in_the_api(
    teleop_server: LiveServer, viser_page: Page, browser: Browser, screenshot_dir: Path
) -> None:
    page = viser_page
    url = viser_url(teleop_server.base)
    open_app(page, url)
    plus_x = page.get_by_role("button", name="+x", exact=True)
    plus_x.wait_for(timeout=120_000)
    wait_for(lambda: "controlled by you" in status(page), "control", shown=lambda: status(page))
    x0, y0, _ = hand(page)

    for _ in range(6):  # buttons: each press moves the target 1 cm
        plus_x.click()
        time.sleep(0.1)
    wait_for(lambda: hand(page)[0] > x0 + 0.04, "the hand to move in +x", shown=lambda: status(page))
    _, y1, _ = hand(page)
    assert abs(y1 - y0) < 0.01
    wait_for(lambda: "holding still" in status(page), "the arm to hold", shown=lambda: status(page))
    screenshot(page, screenshot_dir, "teleop_moved_plus_x")

    page.mouse.click(400, 450)  # focus the page, away from any input
    for _ in range(4):  # keys: J is +y
        page.keyboard.press("j")
        time.sleep(0.1)
    wait_for(lambda: hand(page)[1] > y1 + 0.02, "the J key to move the hand in +y", shown=lambda: status(page))

    # A second browser watches: it sees the same arm, its controls are off until it takes control.
    watcher_context = browser.new_context(viewport=VISER_VIEWPORT)  # type: ignore[arg-type]
    watcher_context.set_default_timeout(ACTION_TIMEOUT_MS)
    watcher = watcher_context.new_page()
    open_app(watcher, url)
    watcher.get_by_role("button", name="+x", exact=True).wait_for(timeout=60_000)
    wait_for(lambda: "controlled by client" in status(watcher), "watching", shown=lambda: status(watcher))
    assert watcher.get_by_role("button", name="+x", exact=True).is_disabled()
    assert abs(hand(watcher)[0] - hand(page)[0]) < 0.01
    screenshot(watcher, screenshot_dir, "teleop_watcher")
    watcher_context.close()

    page.get_by_role("button", name="record", exact=True).click()
    wait_for(
        lambda: re.search(r"recording\s+episode \d+: (\d\d+) frames", page.inner_text("body")) is not None, "10 frames"
    )
    for _ in range(3):
        page.get_by_role("button", name="-y", exact=True).click()
        time.sleep(0.1)
    page.get_by_role("button", name="save", exact=True).click()
    wait_for(lambda: "saved episode" in page.inner_text("body"), "the save")
    screenshot(page, screenshot_dir, "teleop_saved")
    saved = re.search(r"saved episode (\d+) \((\d+) frames, success\)", page.inner_text("body"))
    assert saved, page.inner_text("body")

    body = httpx.get(f"{teleop_server.base}/api/v1/episodes", params={"source": "teleop"}).json()
    (episode,) = body["data"]
    assert episode["id"] == int(saved[1])
    assert episode["status"] == "complete" and episode["success"] is True
    assert episode["frame_count"] == int(saved[2]) >= 10
    assert (teleop_server.data_dir / episode["store_path"] / "zarr.json").is_file()


def test_with_a_token_the_app_shows_nothing_until_it_is_given(
    tmp_path: Path, viser_page: Page, screenshot_dir: Path
) -> None:
    page = viser_page
    server = start_server(tmp_path, env_extra={"VMC_VISER_PORT": str(free_port()), "VMC_API_TOKEN": TOKEN}, viser=True)
    try:
        url = viser_url(server.base, {"Authorization": f"Bearer {TOKEN}"})
        open_app(page, url)
        # viser's label is not tied to its input: take the input that follows it
        field = page.locator("label", has_text="access token").locator("xpath=following::input[1]")
        field.wait_for(timeout=120_000)
        assert page.get_by_role("button", name="+x", exact=True).count() == 0
        field.fill("not-the-token")
        page.get_by_role("button", name="unlock", exact=True).click()
        page.get_by_text("wrong token").wait_for(timeout=30_000)
        assert page.get_by_role("button", name="+x", exact=True).count() == 0
        screenshot(page, screenshot_dir, "teleop_token_gate")
        field.fill(TOKEN)
        page.get_by_role("button", name="unlock", exact=True).click()
        page.get_by_role("button", name="+x", exact=True).wait_for(timeout=60_000)
    finally:
        stop_server(server)
