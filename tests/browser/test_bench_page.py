"""The Benchmarks page in a real browser: figures of real `vmc bench` runs, kept in the server's database, drawn
across runs by the same chart component as the loss curves (ticks, legend, the value under the pointer)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
from playwright.sync_api import Page, expect

from tests.browser.conftest import LiveServer, screenshot

FIGURE = "sqlite.0.jobs_per_second"  # one worker on SQLite


def _bench_queue(cwd: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("VMC_")}
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", "bench", "queue", "--jobs", "10"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]


def _as_page_writes(value: float) -> str:
    """`formatNumber` of server/web/pages/charts.js for a value of a few significant digits."""
    short = float(f"{value:.4g}")
    return str(int(short)) if short.is_integer() else str(short)


def test_benchmark_figures_are_drawn_across_runs_with_values_under_the_pointer(
    live_server: LiveServer, page: Page, screenshot_dir: Path
) -> None:
    cwd = live_server.data_dir.parent  # the server's folder: `vmc bench` keeps its figures in the same database
    _bench_queue(cwd)
    _bench_queue(cwd)
    runs = httpx.get(f"{live_server.base}/api/v1/bench-runs", params={"name": "queue"}, timeout=10).json()["data"]
    assert len(runs) == 2
    last = runs[0]

    page.goto(live_server.base + "/#/benchmarks?name=queue")
    page.select_option("#bench-figures", FIGURE)
    curve = page.locator("#bench-chart")
    expect(curve).to_have_attribute("data-series", FIGURE)
    expect(curve).to_have_attribute("data-last-x", str(last["id"]))  # the newest run is the curve's last point
    expect(page.locator("#bench-runs-body tr")).to_have_count(2)
    expect(page.locator("#bench-runs-body tr").first).to_contain_text(last["commit"])

    box = curve.locator(".u-over").bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] - 1, box["y"] + box["height"] / 2)
    tooltip = curve.locator(".chart-tooltip")
    expect(tooltip).to_be_visible()
    expect(tooltip).to_contain_text(f"run {last['id']}")
    expect(tooltip.locator(f"[data-series='{FIGURE}']")).to_contain_text(
        f"{FIGURE} {_as_page_writes(last['numbers'][FIGURE])}"
    )
    expect(curve.locator(".u-legend")).to_contain_text(FIGURE)
    screenshot(page, screenshot_dir, "benchmarks")
