"""Descriptor training throughput (with the data pipeline's overhead) and heatmap latency.

- Training: pairs per second of full steps (sample a pair from the episodes: masks, correspondences,
  augmentation, non-matches; forward, loss, backward, Adam) against bare steps (forward, loss, backward, Adam on
  one prepared pair) of the same network in the same process. Overhead = full / bare - 1 (target <= 15 %).
- Heatmaps: one click through the REST API (TestClient, JSON + PNG overlay) on a target image whose descriptor
  image is not cached yet, and on the same images again (cached), for models at 320 x 240 and 640 x 480.

Both on `device` (`ml.device`), named in the figures.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from server.settings import Settings


def _episodes(settings: Settings, count: int, resolution: tuple[int, int]) -> list[tuple[int, Path]]:
    from server.db.engine import Database
    from server.schemas.job_configs import GenerateDemosConfig
    from server.services.demos import generate_demos
    from server.services.episode_sets import select_episodes
    from server.startup import ensure_database

    db = Database.from_url(settings.resolved_database_url)
    ensure_database(settings, db)
    generate_demos(
        db, settings.data_dir, GenerateDemosConfig(task="reach_tr", episodes=count, resolution=resolution), "bench"
    )
    return select_episodes(db, settings.data_dir, "reach_tr", "train")


def _training(paths: list[Path], steps: int, device: torch.device) -> dict[str, Any]:
    import numpy as np

    from ml.correspondence.loss import ContrastiveLossConfig
    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.descriptors.network import DenseDescriptorNet
    from ml.descriptors.training import make_pairs, training_step
    from ml.device import prepare_module

    cfg = DescriptorTrainingConfig(preset="cpu").resolve()
    assert cfg.matches_per_pair is not None
    net = prepare_module(DenseDescriptorNet(cfg.network()), device)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    pairs = make_pairs(cfg, paths)
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    loss_cfg = ContrastiveLossConfig()

    def sample() -> Any:
        pair = None
        while pair is None:
            pair = pairs.sample(rng, gen)
        return pair

    def train_step(pair: Any) -> None:
        training_step(net, optimizer, pair, loss_cfg)

    fixed = sample()
    for _ in range(3):  # warm-up (the first backward allocates)
        train_step(fixed)
    # Alternate full and bare steps so that a change in machine load hits both alike.
    full_s, bare_s, sample_s = [], [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        pair = sample()
        t1 = time.perf_counter()
        train_step(pair)
        t2 = time.perf_counter()
        train_step(fixed)
        t3 = time.perf_counter()
        full_s.append(t2 - t0)
        sample_s.append(t1 - t0)
        bare_s.append(t3 - t2)
    full, bare = statistics.median(full_s), statistics.median(bare_s)
    return {
        "network": f"{cfg.backbone} stride {cfg.output_stride} ({cfg.stride8}), D={cfg.descriptor_dim}",
        "image_size": list(cfg.size),
        "steps_each": steps,
        "pairs_per_second": round(1.0 / full, 3),
        "bare_steps_per_second": round(1.0 / bare, 3),
        "median_sample_ms": round(1000 * statistics.median(sample_s), 1),
        "pipeline_overhead": round(full / bare - 1.0, 3),
        "target_overhead_met": full / bare - 1.0 <= 0.15,
    }


def _heatmaps(
    settings: Settings, episodes: list[tuple[int, Path]], size: tuple[int, int], repeats: int
) -> dict[str, Any]:
    from fastapi.testclient import TestClient

    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.descriptors.model import DescriptorModel, save_descriptor_model
    from ml.descriptors.network import DenseDescriptorNet
    from server.api.app import create_app
    from server.db.engine import Database
    from server.services import artifacts

    cfg = DescriptorTrainingConfig(preset="cpu", image_size=size, pretrained="none").resolve()
    model_path = settings.data_dir / "artifacts" / f"bench_model_{size[0]}x{size[1]}.pt"
    save_descriptor_model(DescriptorModel(net=DenseDescriptorNet(cfg.network()).eval(), config=cfg), model_path)
    db = Database.from_url(settings.resolved_database_url)
    with db.write() as s:
        model_id = artifacts.register(s, settings.data_dir, model_path, "descriptor_model").id
    ids = [i for i, _ in episodes]
    uncached, cached = [], []
    with TestClient(create_app(settings, prepare_on_start=False)) as client:
        source = {"episode_id": ids[0], "frame": 0, "camera": "left", "u": 320, "v": 240}
        warm = {
            "model_artifact_id": model_id,
            "source": source,
            "targets": [{"episode_id": ids[0], "frame": 0, "camera": "right"}],
        }
        client.post("/api/v1/heatmaps", json=warm)  # loads the model and the source's descriptor image
        for k in range(repeats):
            target = {"episode_id": ids[1 + k % (len(ids) - 1)], "frame": k // (len(ids) - 1), "camera": "left"}
            body = {"model_artifact_id": model_id, "source": source, "targets": [target]}
            t0 = time.perf_counter()
            assert client.post("/api/v1/heatmaps", json=body).status_code == 200
            t1 = time.perf_counter()
            assert client.post("/api/v1/heatmaps", json=body).status_code == 200
            t2 = time.perf_counter()
            uncached.append(t1 - t0)
            cached.append(t2 - t1)
    return {
        "model_size": list(size),
        "uncached_ms": round(1000 * statistics.median(uncached), 1),
        "cached_ms": round(1000 * statistics.median(cached), 1),
        "target_cached_met": statistics.median(cached) <= 0.1,
    }


def bench_descriptors(steps: int = 10, repeats: int = 5, device: str = "auto") -> dict[str, Any]:
    """Training throughput with and without the data pipeline, and heatmap latency, on `device`; a fresh temporary
    data folder."""
    from ml.device import device_name, resolve

    run_on = resolve(device)
    with tempfile.TemporaryDirectory(prefix="vmc-bench-descriptors-") as tmp:
        settings = Settings(
            data_dir=Path(tmp) / "data", database_url=f"sqlite:///{Path(tmp) / 'bench.db'}", device=str(run_on)
        )
        episodes = _episodes(settings, 4, (640, 480))
        training = _training([p for _, p in episodes], steps, run_on)
        heatmaps = [_heatmaps(settings, episodes, size, repeats) for size in ((320, 240), (640, 480))]
    return {
        "bench": "descriptors",
        "command": f"vmc bench descriptors --steps {steps} --device {device}",
        "torch_threads": torch.get_num_threads(),
        "device": str(run_on),
        "device_name": device_name(run_on),
        "training": training,
        "heatmaps": heatmaps,
    }
