"""Descriptor training on recorded demonstrations: the loss falls, quality beats the untrained network,
an interrupted run resumes exactly where it stopped, and the saved model loads with its config."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from ml.descriptors.config import DescriptorTrainingConfig
from ml.descriptors.model import DescriptorModelError, load_descriptor_model
from ml.descriptors.training import train_descriptors
from ml.training_loop import TrainingHooks


@pytest.fixture(scope="module")
def four_episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    from sim.episodes import run_episode
    from sim.experts import expert_for
    from sim.scenario import scenario_for_task
    from sim.simulation import StationSim
    from sim.task_runtime import configurations

    folder = tmp_path_factory.mktemp("descriptor_episodes")
    scenario = scenario_for_task("reach_tr").with_resolution(160, 120)
    scenario = scenario.model_copy(update={"task": scenario.task.model_copy(update={"time_limit_s": 1.2})})
    sim = StationSim(scenario)
    expert = expert_for(scenario.task, scenario.object_nominal_W)
    paths = []
    for i, config in enumerate(configurations(scenario.task, "train", 100, 4)):
        paths.append(folder / f"ep_{i}.zarr")
        run_episode(sim, config, expert, seed=100 + i, record_to=paths[-1], stop_when_done=False)
    return paths


def tiny(**overrides: Any) -> DescriptorTrainingConfig:
    base: dict[str, Any] = {
        "image_size": (80, 60),
        "backbone": "resnet18",
        "output_stride": 8,
        "pretrained": "none",
        "matches_per_pair": 300,
        "non_matches_per_match": 30,
        "eval_pairs": 6,
        "eval_pixels_per_pair": 60,
    }
    return DescriptorTrainingConfig(**{**base, **overrides})


def test_training_lowers_the_loss_and_beats_the_untrained_network(four_episodes: list[Path], tmp_path: Path) -> None:
    losses: list[float] = []
    hooks = TrainingHooks(on_metrics=lambda step, m: losses.append(m["loss"]))
    result = train_descriptors(tiny(steps=300), four_episodes[:2], four_episodes[2:], tmp_path, hooks=hooks)
    assert len(losses) == 300
    assert np.mean(losses[-50:]) < 0.7 * np.mean(losses[:50])
    trained, untrained = result["quality"]["trained"], result["quality"]["untrained"]
    # A few hundred steps on two episodes teach the other camera's view; other episodes need the real run
    # (the cpu preset on tens of episodes, see `vmc bench descriptors` and the closing notes).
    assert trained["cross_view"]["count"] > 50 and trained["cross_episode"]["count"] > 50
    assert (
        trained["cross_view"]["median_error_over_diagonal"]
        < 0.5 * untrained["cross_view"]["median_error_over_diagonal"]
    )
    assert trained["cross_view"]["pck@5%"] > untrained["cross_view"]["pck@5%"] + 0.2
    assert Path(result["plot_path"]).stat().st_size > 1000
    model = load_descriptor_model(Path(result["model_path"]))
    assert model.config.steps == 300 and model.image_size == (80, 60)
    des = model.describe(torch.rand(3, 60, 80))
    assert des.shape == (16, 60, 80)  # the cpu preset: D = 16


class Interrupt(Exception):
    pass


def test_an_interrupted_run_resumes_from_its_checkpoint_exactly(four_episodes: list[Path], tmp_path: Path) -> None:
    config = tiny(steps=12, checkpoint_every=4, image_size=(40, 30), output_stride=32)
    straight = train_descriptors(config, four_episodes[:2], [], tmp_path / "straight")
    saved: dict[str, Any] = {}

    def stop_at_7(checkpoint: Any) -> None:
        state = checkpoint()
        if state["step"] == 7:
            saved.update(state)  # what the job context's checkpoint-on-shutdown stores
            raise Interrupt

    with pytest.raises(Interrupt):
        train_descriptors(config, four_episodes[:2], [], tmp_path / "cut", hooks=TrainingHooks(check=stop_at_7))
    resumed = train_descriptors(config, four_episodes[:2], [], tmp_path / "cut", resume=saved)
    a = load_descriptor_model(Path(straight["model_path"])).net.state_dict()
    b = load_descriptor_model(Path(resumed["model_path"])).net.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], msg=key)


def test_loading_something_else_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DescriptorModelError, match="no descriptor model"):
        load_descriptor_model(tmp_path / "missing.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(DescriptorModelError, match="not a descriptor model"):
        load_descriptor_model(tmp_path / "other.pt")


def test_the_presets_window_never_exceeds_the_images_asked_for() -> None:
    cpu = DescriptorTrainingConfig().resolve()
    assert cpu.image_size == (320, 240) and cpu.crop_size == (160, 120)
    assert cpu.network().stride8 == "skip" and cpu.network().descriptor_dim == 16 and cpu.network().output_stride == 4
    assert DescriptorTrainingConfig(preset="paper").network().stride8 == "dilated"
    assert DescriptorTrainingConfig(image_size=(120, 90)).resolve().crop_size == (120, 90)
    assert DescriptorTrainingConfig(crop_size=(200, 100)).resolve().crop_size == (200, 100)
    assert DescriptorTrainingConfig(preset="paper").resolve().crop_size == (640, 480)


def test_stride_4_is_refused_with_the_dilated_network_before_any_training() -> None:
    assert DescriptorTrainingConfig(output_stride=4).network().output_stride == 4  # the cpu preset's skip head
    with pytest.raises(ValidationError, match="set stride8 to 'skip'"):
        DescriptorTrainingConfig(preset="paper", output_stride=4)  # the paper preset's dilated network
