"""Episodes recorded by the real simulator, shared by the ml tests (generated once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.episode_reader import EpisodeReader

# Reach T+R at the CPU preset's resolution. 1.5 s (15 frames at 10 Hz) is enough: the hand comes down from
# high above the box (frames 0-6) and hovers about 1 cm above it (frames 7-14).
EPISODE_TIME_S = 1.5
HIGH_FRAMES = (0, 3)  # hand well above the box
CLOSE_FRAMES = (7, 8, 14)  # finger tips within about a centimetre of the box top


@pytest.fixture(scope="session")
def reach_episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two recorded reach_tr episodes (160 x 120, both cameras) from different box configurations."""
    from sim.episodes import run_episode
    from sim.experts import expert_for
    from sim.scenario import scenario_for_task
    from sim.simulation import StationSim
    from sim.task_runtime import configurations

    folder = tmp_path_factory.mktemp("reach_tr_episodes")
    scenario = scenario_for_task("reach_tr").with_resolution(160, 120)
    scenario = scenario.model_copy(update={"task": scenario.task.model_copy(update={"time_limit_s": EPISODE_TIME_S})})
    sim = StationSim(scenario)
    expert = expert_for(scenario.task, scenario.object_nominal_W)
    paths = []
    for i, config in enumerate(configurations(scenario.task, "train", 0, 2)):
        path = folder / f"ep_{i}.zarr"
        run_episode(sim, config, expert, seed=i, record_to=path, stop_when_done=False)
        paths.append(path)
    return paths


def record_blind_episode(path: Path, time_limit_s: float = 1.0) -> Path:
    """Record a reach_tr episode without cameras (no images, no depth) at `path`."""
    from sim.episodes import run_episode
    from sim.experts import expert_for
    from sim.scenario import scenario_for_task
    from sim.simulation import StationSim
    from sim.task_runtime import ObjectConfig

    scenario = scenario_for_task("reach_tr", render=False)
    scenario = scenario.model_copy(update={"task": scenario.task.model_copy(update={"time_limit_s": time_limit_s})})
    expert = expert_for(scenario.task, scenario.object_nominal_W)
    run_episode(StationSim(scenario), ObjectConfig(0.0, 0.0, 0.0), expert, seed=0, record_to=path, stop_when_done=False)
    return path


@pytest.fixture(scope="session")
def reach_readers(reach_episodes: list[Path]) -> list[EpisodeReader]:
    """Readers of `reach_episodes`."""
    return [EpisodeReader(path) for path in reach_episodes]


@pytest.fixture(scope="session")
def descriptor_model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained ResNet-18 descriptor model for 160 x 120 images (speed and plumbing do not need training)."""
    import torch

    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.descriptors.model import DescriptorModel, save_descriptor_model
    from ml.descriptors.network import DenseDescriptorNet

    config = DescriptorTrainingConfig(image_size=(160, 120), backbone="resnet18", pretrained="none").resolve()
    path = tmp_path_factory.mktemp("descriptors") / "descriptor_model.pt"
    torch.manual_seed(0)
    return save_descriptor_model(DescriptorModel(DenseDescriptorNet(config.network()), config), path)
