"""Heatmap click latency in a real browser: from a mouse click on the explorer's source image to the heatmap shown.

The browser records the time of the pointer-down and the time the explorer's readout shows that click's answer;
the readout is sent after the heatmap images in the same message batch, so it is a close stand-in for "the heatmap
shown" (the texture may paint a frame later). The first click on an image computes its descriptor image (cold); the
next ones on the same images come from the heatmap service's memory cache (warm), which is what a user exploring one
image feels.

`python -m server.bench.heatmap_click` builds a small world (two expert episodes at 160x120, an untrained
ResNet-18 descriptor model), starts the viser app with the inspection tools and headless Chromium, and prints JSON.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from playwright.sync_api import Page
from playwright.sync_api import TimeoutError as PlaywrightTimeoutError

from server.bench.browser import CHROMIUM, CHROMIUM_ARGS
from server.db.engine import Database
from server.settings import Settings
from server.viser_app.app import ViserApp
from server.viser_app.explorer_scene import SOURCE_TILE
from server.viser_app.explorer_tool import ExplorerTool
from server.viser_app.explorer_view import ExplorerView
from server.viser_app.image_board import pixel_point_W, screen_fraction

WATCH = """() => {
  if (window.__vmcClicks) return;
  const state = {downs: [], shown: {}};
  window.__vmcClicks = state;
  window.addEventListener('pointerdown', () => state.downs.push(performance.now()), true);
  new MutationObserver(() => {
    for (const m of document.body.textContent.matchAll(/click (\\d+): pixel/g)) {
      if (!(m[1] in state.shown)) state.shown[m[1]] = performance.now();
    }
  }).observe(document.body, {subtree: true, childList: true, characterData: true});
}"""


@dataclass
class ExplorerWorld:
    settings: Settings
    db: Database
    episode_ids: list[int]
    model_artifact_id: int
    model_job_id: int


def register_untrained_model(db: Database, data_dir: Path, episode_ids: list[int]) -> tuple[int, int]:
    """An untrained ResNet-18 descriptor model (160x120, D = 3) saved and registered as the `descriptor_model`
    artifact of a succeeded `train_descriptors` job, as that job registers its model; returns (artifact, job) ids."""
    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.descriptors.model import DescriptorModel, save_descriptor_model
    from ml.descriptors.network import DenseDescriptorNet
    from server.db.models import JobStatus
    from server.jobs.catalogue import BUILTIN
    from server.schemas.jobs import JobCreate
    from server.services import artifacts, jobs

    config = DescriptorTrainingConfig(
        image_size=(160, 120), backbone="resnet18", output_stride=8, pretrained="none", steps=1
    )
    with db.write() as s:
        job = jobs.submit(s, JobCreate(kind="train_descriptors", config={"task": "reach_tr", "steps": 1}), BUILTIN)
        job.status = JobStatus.succeeded
        job_id = job.id
    root = data_dir.resolve()
    path = root / "jobs" / str(job_id) / "descriptor_model.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_descriptor_model(DescriptorModel(DenseDescriptorNet(config.network()), config.resolve()), path)
    with db.write() as s:
        meta = {"config": config.model_dump(mode="json"), "train_episode_ids": episode_ids, "held_out_episode_ids": []}
        return artifacts.register(s, root, path, "descriptor_model", job_id=job_id, meta=meta).id, job_id


def explorer_world(root: Path, episodes: int = 2, seed: int = 3) -> ExplorerWorld:
    """Expert episodes of reach_tr at 160x120 and an untrained descriptor model in a fresh data folder `root`."""
    from server.schemas.job_configs import GenerateDemosConfig
    from server.services.demos import generate_demos
    from server.startup import prepare

    settings = Settings(data_dir=root / "data", database_url=f"sqlite:///{root / 'vmc.db'}")
    db = Database.from_url(settings.resolved_database_url)
    prepare(settings, db)
    demos = GenerateDemosConfig(
        task="reach_tr",
        episodes=episodes,
        resolution=(160, 120),
        seed=seed,
        hold_after_done_s=0.5,
        parallel_render=False,
    )
    episode_ids = [int(i) for i in generate_demos(db, settings.data_dir, demos, "bench").episode_ids]
    artifact_id, job_id = register_untrained_model(db, settings.data_dir, episode_ids)
    return ExplorerWorld(settings, db, episode_ids, artifact_id, job_id)


def explorer_view(app: ViserApp, timeout_s: float = 60.0) -> ExplorerView:
    """The explorer view of the (one) connected client, once it is attached."""
    tool = next(t for t in app.tools if isinstance(t, ExplorerTool))
    deadline = time.monotonic() + timeout_s
    while not tool.views:
        if time.monotonic() > deadline:
            raise TimeoutError("no client reached the explorer")
        time.sleep(0.05)
    return next(iter(tool.views.values()))


def wait_for_view_settled(view: ExplorerView, timeout_s: float = 30.0) -> None:
    """Wait until the browser reports a camera that stopped moving (viser animates camera moves)."""
    deadline = time.monotonic() + timeout_s
    last: np.ndarray | None = None
    while time.monotonic() < deadline:
        camera = view.client.camera
        now = np.concatenate([camera.position, camera.wxyz])
        if last is not None and np.allclose(now, last, atol=1e-6):
            return
        last = now
        time.sleep(0.4)
    raise TimeoutError("the browser's camera did not settle")


def source_pixel_on_page(page: Page, view: ExplorerView, u: int, v: int) -> tuple[float, float]:
    """Page coordinates of source-image pixel (u, v) on the viser canvas, from the browser's reported camera."""
    p_W = pixel_point_W(view.board.pose(SOURCE_TILE), view.board.size(SOURCE_TILE), (u, v))
    fx, fy = screen_fraction(view.client.camera, p_W)
    boxes = [b for b in (c.bounding_box() for c in page.locator("canvas").all()) if b is not None]
    box = max(boxes, key=lambda b: b["width"] * b["height"])
    return box["x"] + fx * box["width"], box["y"] + fy * box["height"]


def click_source_pixel(page: Page, view: ExplorerView, u: int, v: int) -> None:
    """A real mouse click on pixel (u, v) of the source image."""
    x, y = source_pixel_on_page(page, view, u, v)
    page.mouse.click(x, y)


def heatmap_click_latency(page: Page, app: ViserApp, clicks: int = 8, timeout_s: float = 60.0) -> dict[str, Any]:
    """Click `clicks` pixels of the explorer's source image in `page` (a loaded viser page of `app`) and time each
    from the pointer-down to its readout in the browser. The first click is on a fresh source image (cold caches
    unless the service already has it), the others hit the caches."""
    view = explorer_view(app)
    page.evaluate(WATCH)
    view.look_at_all()  # as the "look at the images" button does
    time.sleep(0.5)
    wait_for_view_settled(view)
    src = view.state.source
    if src is None:
        raise RuntimeError("the explorer has no source image (no episodes with images?)")
    h, w = src.rgb.shape[:2]
    rng = np.random.default_rng(0)
    times_ms: list[float] = []
    server_ms: list[float] = []
    for _ in range(clicks):
        seq = view.state.seq + 1
        u, v = int(rng.integers(w // 8, w - w // 8)), int(rng.integers(h // 8, h - h // 8))
        for attempt in range(4):  # a click before the board reached the browser hits nothing: click again
            click_source_pixel(page, view, u, v)
            try:
                page.wait_for_function(
                    f"() => window.__vmcClicks.shown['{seq}'] !== undefined", timeout=timeout_s * 1000 / 4
                )
                break
            except PlaywrightTimeoutError:
                if attempt == 3:
                    raise
        down, shown = page.evaluate(f"() => [window.__vmcClicks.downs.at(-1), window.__vmcClicks.shown['{seq}']]")
        times_ms.append(float(shown) - float(down))
        assert view.state.last is not None
        server_ms.append(1000.0 * view.state.last.elapsed_s)
        time.sleep(0.2)
    warm = times_ms[1:] or times_ms
    return {
        "clicks": clicks,
        "image": f"{w}x{h}",
        "first_click_ms": round(times_ms[0], 1),
        "cached_click_ms_median": round(statistics.median(warm), 1),
        "cached_click_ms_max": round(max(warm), 1),
        "server_ms_median": round(statistics.median(server_ms[1:] or server_ms), 1),
        "click_ms": [round(t, 1) for t in times_ms],
    }


def run(clicks: int = 8) -> dict[str, Any]:
    """The benchmark: a fresh world in a temporary folder, the app, one headless Chromium client."""
    import socket

    from playwright.sync_api import sync_playwright

    from server.viser_app.inspection import inspection_tools

    with tempfile.TemporaryDirectory() as tmp:
        world = explorer_world(Path(tmp))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        app = ViserApp(world.settings, inspection_tools(world.settings, world.db), port=port)
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
                page = browser.new_context(viewport={"width": 1280, "height": 900}).new_page()
                page.goto(f"http://127.0.0.1:{app.port}/")
                page.get_by_text("no pixel clicked yet").wait_for(timeout=120_000)
                result = heatmap_click_latency(page, app, clicks=clicks)
                browser.close()
        finally:
            app.close()
    result.update({"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()})
    return result


if __name__ == "__main__":
    print(json.dumps(run()))
