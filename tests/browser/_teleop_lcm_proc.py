"""The viser page driving the real station over UDP multicast: `vmc robot sim-driver` in its own process, a real
`vmc serve --robot lcm` and Chromium, all inside one private network namespace.

    unshare -n bash -c "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec python _teleop_lcm_proc.py \
        WORK_DIR SCREENSHOT_DIR"

The browser presses +x and sees the hand move as the driver measures it, records and saves an episode; the driver is
then paused (SIGSTOP: its status goes stale), the page and /api/v1/health show the fault, and once the driver runs
again the page's re-arm button clears it. Prints one JSON object of what was seen; the test judges it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import httpx
from playwright.sync_api import Page, sync_playwright

from server.bench.browser import CHROMIUM, CHROMIUM_ARGS
from tests.browser.conftest import ACTION_TIMEOUT_MS, VISER_VIEWPORT, screenshot, start_server, stop_server
from tests.browser.test_teleop import hand, open_app, status, viser_url
from tests.waiting import wait_for

URL = "udpm://239.255.76.67:7667?ttl=0"


def main() -> None:
    work, shots = Path(sys.argv[1]), Path(sys.argv[2])
    driver = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "robot", "sim-driver", "--lcm-url", URL], stdout=subprocess.PIPE, text=True
    )
    assert driver.stdout is not None
    report: dict[str, object] = {"driver_started": json.loads(driver.stdout.readline())}
    server = start_server(
        work, ["--robot", "lcm", "--lcm-url", URL, "--workers", "0"], {"VMC_CAMERAS": "none"}, viser=True
    )
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
            context = browser.new_context(viewport=VISER_VIEWPORT)  # type: ignore[arg-type]
            context.set_default_timeout(ACTION_TIMEOUT_MS)
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            _drive(page, server.base, driver, shots, report)
            report["page_errors"] = errors
            context.close()
            browser.close()
        report["episodes"] = httpx.get(f"{server.base}/api/v1/episodes", params={"source": "teleop"}).json()["data"]
    finally:
        stop_server(server)
        if driver.poll() is None:
            os.kill(driver.pid, signal.SIGCONT)
            driver.terminate()
        report["driver_stopped"] = json.loads(driver.communicate(timeout=30)[0].strip().splitlines()[-1])
    print(json.dumps(report), flush=True)


def _drive(page: Page, base: str, driver: subprocess.Popen[str], shots: Path, report: dict[str, object]) -> None:
    open_app(page, viser_url(base))
    plus_x = page.get_by_role("button", name="+x", exact=True)
    plus_x.wait_for(timeout=120_000)
    wait_for(lambda: "controlled by you" in status(page), "control", shown=lambda: status(page))
    start = hand(page)
    report["hand_start"] = start
    page.get_by_role("button", name="record", exact=True).click()
    for _ in range(5):  # each press moves the target 1 cm
        plus_x.click()
        time.sleep(0.1)
    wait_for(lambda: hand(page)[0] > start[0] + 0.035, "the hand to move in +x", shown=lambda: status(page))
    wait_for(lambda: "holding still" in status(page), "the arm to hold", shown=lambda: status(page))
    report["hand_moved"] = hand(page)
    screenshot(page, shots, "teleop_lcm_moved_plus_x")
    page.get_by_role("button", name="save", exact=True).click()
    wait_for(lambda: "saved episode" in page.inner_text("body"), "the save", shown=lambda: page.inner_text("body"))
    report["body_after_save"] = page.inner_text("body")
    report["hand_before_fault"] = _still_hand(page)

    os.kill(driver.pid, signal.SIGSTOP)  # the driver's status goes stale, as a real driver's does when it stops
    rearm = page.get_by_role("button", name="re-arm the robot", exact=True)
    rearm.wait_for(timeout=60_000)
    wait_for(lambda: "robot fault" in status(page), "the fault on the page", shown=lambda: status(page))
    report["fault_status"] = status(page)
    wait_for(lambda: _health_fault(base) is not None, "the fault in /api/v1/health")
    report["health_fault"] = _health_fault(base)
    screenshot(page, shots, "teleop_lcm_fault")
    page.get_by_role("button", name="+x", exact=True).click()  # refused while faulted: nothing is commanded
    time.sleep(0.5)
    report["hand_while_faulted"] = hand(page)
    os.kill(driver.pid, signal.SIGCONT)
    time.sleep(0.5)
    rearm.click()
    wait_for(lambda: "robot fault" not in status(page), "the re-arm", shown=lambda: status(page))
    wait_for(lambda: _health_fault(base) is None, "the fault to clear in /api/v1/health")
    report["status_rearmed"] = status(page)
    rearmed = _still_hand(page)
    report["hand_rearmed"] = rearmed
    plus_x.click()
    wait_for(lambda: hand(page)[0] > rearmed[0] + 0.005, "the hand to move, re-armed", shown=lambda: status(page))
    report["hand_jogged_after_rearm"] = hand(page)


def _still_hand(page: Page) -> tuple[float, float, float]:
    """The hand's position once two readings half a second apart agree (the arm has settled)."""
    readings = [hand(page)]
    while True:
        time.sleep(0.5)
        readings.append(hand(page))
        if readings[-1] == readings[-2]:
            return readings[-1]
        if len(readings) > 60:
            raise AssertionError(f"the hand never settled: {readings[-5:]}")


def _health_fault(base: str) -> str | None:
    fault = httpx.get(f"{base}/api/v1/health", timeout=5).json()["viser"]["robot_fault"]
    return None if fault is None else str(fault)


if __name__ == "__main__":
    main()
