"""Teleop speed: loop rate with both cameras streaming to a browser, and command-to-render latency.

For each camera size the real viser app runs (TeleopTool in a ViserServer) with one headless Chromium client
connected, so every step's two camera images and body poses are really encoded and sent:

- `loop_rate_hz`: the loop stepping as fast as it can (physics for one control period, both renders, publishing);
  the app runs it at the control rate (10 Hz), so this is its headroom.
- `command_to_render_ms`: in real time, from a jog command reaching the server to the step that applied it being
  published (server clock), and `click_to_readout_ms`: from a click on "+x" in the browser to the hand readout
  changing there (includes Playwright's click overhead: an upper bound).
- `heatmap_click_ms`: the correspondence explorer's click latency measured in the browser
  (`server/bench/heatmap_click.py`): first click and the median of cached clicks, pointer-down to readout.
"""

from __future__ import annotations

import os
import platform
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.browser import CHROMIUM, CHROMIUM_ARGS
from server.settings import Settings
from server.viser_app.app import ViserApp
from server.viser_app.recording import TaskChoice
from server.viser_app.teleop import TeleopSession
from server.viser_app.teleop_tool import TeleopTool
from sim.scenario import CPU_RESOLUTION
from sim.tasks import paper_tasks

HAND_X = re.compile(r"hand x (-?\d+\.\d+)")
READOUT_CHANGED = """(x0) => {
  const m = document.body.innerText.match(/hand x (-?\\d+\\.\\d+)/);
  return m !== null && Math.abs(parseFloat(m[1]) - x0) > 0.0005;
}"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_steps(tool: TeleopTool, count: int, timeout_s: float = 300.0) -> None:
    deadline = time.monotonic() + timeout_s
    while len(tool.loop.step_s) < count and time.monotonic() < deadline:
        time.sleep(0.05)


def _mode(task: str, resolution: tuple[int, int], steps: int, clicks: int, page: Any | None) -> dict[str, Any]:
    tasks = {name: TaskChoice(name, None, config) for name, (config, _) in paper_tasks().items()}
    with tempfile.TemporaryDirectory(prefix="vmc-bench-teleop-") as tmp:
        settings = Settings(data_dir=Path(tmp), viser_port=_free_port())
        t0 = time.perf_counter()
        tool = TeleopTool(lambda: TeleopSession(tasks, task, resolution=resolution, hold_after_s=0.5))
        build_s = time.perf_counter() - t0
        app = ViserApp(settings, [tool])
        try:
            out: dict[str, Any] = {
                "cameras": f"2 x {resolution[0]}x{resolution[1]}",
                "browser_connected": page is not None,
                "build_seconds": round(build_s, 2),
            }
            if page is not None:
                page.goto(f"http://127.0.0.1:{app.port}/")
                page.get_by_role("button", name="+x", exact=True).wait_for(timeout=120_000)
            else:
                tool.session.take_control(0)
                tool.loop.active = lambda: True
            # Capacity: free-running steps with the browser streaming.
            tool.loop.realtime = False
            time.sleep(1.0)  # let the first steps (and the page's first frames) pass
            tool.loop.step_s.clear()
            _wait_steps(tool, steps)
            step_s = list(tool.loop.step_s)
            out["steps_timed"] = len(step_s)
            out["ms_per_step"] = round(1000 * float(np.mean(step_s)), 1)
            out["loop_rate_hz"] = round(1.0 / float(np.mean(step_s)), 1)
            # Latency: the app's real-time loop (control rate), commands from the browser or the server.
            tool.loop.realtime = True
            time.sleep(0.5)
            tool.loop.latency_s.clear()
            click_ms: list[float] = []
            for i in range(clicks):
                if page is not None:
                    x0 = float(HAND_X.search(page.inner_text("body"))[1])  # type: ignore[index]
                    started = time.perf_counter()
                    page.get_by_role("button", name="+x" if i % 2 == 0 else "-x", exact=True).click()
                    page.wait_for_function(READOUT_CHANGED, arg=x0, polling="raf", timeout=30_000)
                    click_ms.append(1000 * (time.perf_counter() - started))
                else:
                    tool.session.jog(0, dp_W=(0.01 if i % 2 == 0 else -0.01, 0.0, 0.0))
                time.sleep(0.7)  # the arm settles and holds between commands
            latency = list(tool.loop.latency_s)
            out["control_rate_hz"] = round(1.0 / tool.session.sim.control_dt, 1)
            out["command_to_render_ms"] = {
                "median": round(1000 * float(np.median(latency)), 1) if latency else None,
                "max": round(1000 * float(np.max(latency)), 1) if latency else None,
                "commands": len(latency),
            }
            out["click_to_readout_ms"] = (
                {"median": round(float(np.median(click_ms)), 1), "max": round(float(np.max(click_ms)), 1)}
                if click_ms
                else None
            )
            return out
        finally:
            app.close()


def bench_teleop(task: str = "push_box", steps: int = 60, clicks: int = 6) -> dict[str, Any]:
    """Teleop loop rate and latency at the CPU preset's camera size and at 640 x 480."""
    from contextlib import ExitStack

    with ExitStack() as stack:
        page = None
        if Path(CHROMIUM).is_file():
            from playwright.sync_api import sync_playwright

            pw = stack.enter_context(sync_playwright())
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
            stack.callback(browser.close)
            page = browser.new_page(viewport={"width": 1280, "height": 900})
        modes = [_mode(task, res, steps, clicks, page) for res in (CPU_RESOLUTION, (640, 480))]
    heatmap = None
    if Path(CHROMIUM).is_file():
        from server.bench.heatmap_click import run as heatmap_click_run

        heatmap = heatmap_click_run(clicks=max(clicks, 4))
    cpu = modes[0]
    return {
        "bench": "teleop",
        "command": f"vmc bench teleop --task {task} --teleop-steps {steps}",
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
        },
        "task": task,
        "modes": modes,
        "loop_rate_hz_cpu_preset": cpu["loop_rate_hz"],
        "loop_rate_hz_640x480": modes[1]["loop_rate_hz"],
        "target_20hz_at_cpu_preset_met": cpu["loop_rate_hz"] >= 20.0,
        "heatmap_click_ms": heatmap,  # pointer-down to the readout, in the browser (correspondence explorer)
        "heatmap_cached_click_150ms_met": None if heatmap is None else heatmap["cached_click_ms_median"] <= 150.0,
        "notes": "browser: headless Chromium, software WebGL" if page is not None else "no Chromium: no client",
    }
