"""Policy training throughput and closed-loop control rate.

- Training: steps per second of the policy training loop (batch 16, MLP) for dd_2d with descriptor images
  computed once and cached, against e2e_resnet34, which runs the ResNet-34 forward and backward every step. The
  paper reports 1-2 orders of magnitude between the two.
- Control: the rate (Hz) of the closed loop with a dd_2d policy at the cpu preset (320x240, ResNet-18 with the
  skip-connection head at output stride 4, the robot's cells left out of the softmax), in the station rollouts
  use (`ml.evaluation.rollouts.rollout_sim`: each camera renders in its own process, no label images): render the policy
  camera, describe the image, find the robot's cells, compute the keypoints, pick the action, simulate 0.1 s. Target
  >= 10 Hz. Also, in the same run: the robot's cells kept (the exclusion's cost), a second camera
  (`second_camera`: two images rendered and described per step), an ensemble of three such policies
  (`ml.policies.ensemble`: the images described once, three keypoint sets and MLPs), the skip head at stride 8
  (the preset before) and the dilated stride-8 ResNet-18 (the one before that).
  The descriptor network in float32 (the default), in bfloat16 (`load_policy(..., precision="bfloat16")`) and as
  its int8 copy (`precision="int8"`, `ml.descriptors.int8`), the keypoints in float32 throughout. Each case's
  steps are spread over four passes over the cases in alternating order, after one untimed step each time.

The networks train and run on `device` (`ml.device`; the int8 copy on the CPU), named in the figures. The
descriptor network is untrained (speed does not depend on its weights); demonstrations are recorded fresh.
`machine_reference_ms` times a fixed workload at the start and at the end (`server.bench.machine`).
"""

from __future__ import annotations

import tempfile
import time
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from server.bench.descriptors import _episodes
from server.settings import Settings
from sim.scenario import POLICY_RESOLUTION

if TYPE_CHECKING:
    from ml.policies.runtime import Precision


def _descriptor_model(path: Path, **overrides: Any) -> Path:
    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.descriptors.model import DescriptorModel, save_descriptor_model
    from ml.descriptors.network import DenseDescriptorNet

    config = DescriptorTrainingConfig(**overrides).resolve()  # the cpu preset's network unless overridden
    torch.manual_seed(0)
    return save_descriptor_model(DescriptorModel(DenseDescriptorNet(config.network()), config), path)


def _train(
    rep: str, steps: int, out: Path, descriptors: Path | None, *, paths: list[Path], device: str, **overrides: Any
) -> dict[str, Any]:
    """Train `rep` for `steps` steps on `paths` on `device`; `overrides` are config fields."""
    from ml.policies.config import PolicyTrainingConfig
    from ml.policies.training import train_policy

    config = PolicyTrainingConfig(
        representation=rep,
        steps=steps,
        eval_every=10 * steps,
        checkpoint_every=10 * steps,
        device=device,
        **overrides,
    )
    started = time.perf_counter()
    result = train_policy(config, paths, [], out, descriptor_model_path=descriptors, cache_dir=out / "cache")
    return {
        "representation": rep,
        "steps": steps,
        "steps_per_second": round(float(result["steps_per_second"]), 2),
        "setup_seconds": round(time.perf_counter() - started - steps / float(result["steps_per_second"]), 2),
        "model_path": result["model_path"],
    }


def _control_steps(
    policy_path: Path, steps: int, precision: Precision, device: torch.device
) -> tuple[float, float, str]:
    """Wall seconds of `steps` closed-loop steps, the seconds of them spent in the policy, the resolution."""
    from ml.evaluation.rollouts import rollout_scenario, rollout_sim
    from ml.policies.runtime import load_policy
    from sim.task_runtime import ObjectConfig

    policy = load_policy(policy_path, device, precision)
    sim = rollout_sim(rollout_scenario(policy, "reach_tr"))
    sim.reset(ObjectConfig(0.0, 0.0, 10.0))
    policy.select_action(sim.observe(render=True))  # warm-up, not timed: the first render and network run allocate
    policy.reset()
    decide = 0.0
    started = time.perf_counter()
    for _ in range(steps):
        obs = sim.observe(render=True)
        t0 = time.perf_counter()
        action = policy.select_action(obs)
        decide += time.perf_counter() - t0
        sim.apply_action(action)
        sim.advance()
    wall = time.perf_counter() - started
    sim.close()
    return wall, decide, f"{policy.model.camera.width}x{policy.model.camera.height}"


def _control_rates(
    cases: dict[str, tuple[Path, Precision]], steps: int, device: torch.device, passes: int = 4
) -> dict[str, dict[str, Any]]:
    """The closed-loop rate of each case, its steps spread over `passes` passes over the cases in alternating
    order, so that no case always runs first or last and a change in this machine's speed (it drifts by up to
    1.8x within minutes) reaches every case alike."""
    totals = {name: [0.0, 0.0, 0] for name in cases}
    resolution = {}
    share = max(1, steps // passes)
    for i in range(passes):
        for name in list(cases) if i % 2 == 0 else list(reversed(cases)):
            path, precision = cases[name]
            wall, decide, resolution[name] = _control_steps(path, share, precision, device)
            totals[name][0] += wall
            totals[name][1] += decide
            totals[name][2] += share
    rates = {}
    for name, (wall, decide, n) in totals.items():
        rates[name] = {
            "precision": cases[name][1],
            "resolution": resolution[name],
            "steps": n,
            "control_rate_hz": round(n / wall, 2),
            "ms_per_step": round(1000 * wall / n, 1),
            "ms_policy_per_step": round(1000 * decide / n, 1),
            "target_10hz_met": n / wall >= 10.0,
        }
    return rates


def _ratio(rates: dict[str, dict[str, Any]], a: str, b: str) -> float:
    return round(rates[a]["control_rate_hz"] / rates[b]["control_rate_hz"], 2)


def bench_policy(
    steps: int = 200, resnet_steps: int = 10, control_steps: int = 50, device: str = "auto"
) -> dict[str, Any]:
    """Training steps/s of dd_2d (cached descriptor images) vs e2e_resnet34, and the dd_2d control rate, on
    `device`."""
    from ml.device import device_name, resolve
    from ml.policies.ensemble import save_ensemble
    from server.bench.machine import reference_ms

    run_on = resolve(device)
    reference_start = reference_ms()
    with tempfile.TemporaryDirectory(prefix="vmc-bench-policy-") as tmp:
        root = Path(tmp)
        settings = Settings(data_dir=root / "data", database_url=f"sqlite:///{root / 'bench.db'}")
        train = partial(_train, paths=[p for _, p in _episodes(settings, 4, POLICY_RESOLUTION)], device=str(run_on))
        descriptors = _descriptor_model(root / "descriptor_model.pt")
        dd = train("dd_2d", steps, root / "dd", descriptors)
        e2e = train("e2e_resnet34", resnet_steps, root / "e2e", None)
        dd_path = Path(dd.pop("model_path"))
        e2e.pop("model_path")
        kept = Path(train("dd_2d", 20, root / "dd_kept", descriptors, exclude_robot=False)["model_path"])
        two = Path(train("dd_2d", 20, root / "dd_two", descriptors, second_camera="right")["model_path"])
        # Three two-camera policies (seeds 0-2) averaged: the images are described once for all three.
        seeds = [two] + [
            Path(train("dd_2d", 20, root / f"dd_two_{s}", descriptors, second_camera="right", seed=s)["model_path"])
            for s in (1, 2)
        ]
        ensemble = root / "ensemble.json"
        save_ensemble(seeds, ensemble)
        # The cpu preset before: the skip head at stride 8, eta 0.2, the robot's cells kept (same run, for ratios).
        stride8_net = _descriptor_model(root / "descriptor_model_stride8.pt", output_stride=8, stride8="skip")
        stride8 = train("dd_2d", 20, root / "dd_stride8", stride8_net, eta=0.2, exclude_robot=False)
        dilated_net = _descriptor_model(root / "descriptor_model_dilated.pt", output_stride=8, stride8="dilated")
        dilated = train("dd_2d", 20, root / "dd_dilated", dilated_net, eta=0.2, exclude_robot=False)
        rates = _control_rates(
            {
                "control": (dd_path, "float32"),
                "control_int8_descriptor_net": (dd_path, "int8"),
                "control_bfloat16_descriptor_net": (dd_path, "bfloat16"),
                "control_robot_cells_kept": (kept, "float32"),
                "control_two_cameras": (two, "float32"),
                "control_two_cameras_int8": (two, "int8"),
                "control_two_cameras_ensemble_3": (ensemble, "float32"),
                "control_two_cameras_ensemble_3_int8": (ensemble, "int8"),
                "control_320x240_skip_stride8": (Path(stride8["model_path"]), "float32"),
                "control_320x240_dilated_resnet18": (Path(dilated["model_path"]), "float32"),
            },
            control_steps,
            run_on,
        )
    return {
        "bench": "policy",
        "command": (
            f"vmc bench policy --policy-steps {steps} --resnet-steps {resnet_steps} --control-steps {control_steps} "
            f"--device {device}"
        ),
        "torch_threads": torch.get_num_threads(),
        "device": str(run_on),
        "device_name": device_name(run_on),
        "machine_reference_ms": {"start": reference_start, "end": reference_ms()},
        "training": {
            "dd_2d_cached": dd,
            "e2e_resnet34": e2e,
            "speedup": round(dd["steps_per_second"] / e2e["steps_per_second"], 1),
        },
        **rates,
        "control_rate_ratio_int8_to_float32": _ratio(rates, "control_int8_descriptor_net", "control"),
        "robot_exclusion_ms_per_step": round(
            rates["control"]["ms_policy_per_step"] - rates["control_robot_cells_kept"]["ms_policy_per_step"], 1
        ),
        "control_rate_ratio_preset_to_two_cameras": _ratio(rates, "control", "control_two_cameras"),
        "control_rate_ratio_two_cameras_to_ensemble_3": _ratio(
            rates, "control_two_cameras", "control_two_cameras_ensemble_3"
        ),
        "control_rate_ratio_int8_to_float32_ensemble_3": _ratio(
            rates, "control_two_cameras_ensemble_3_int8", "control_two_cameras_ensemble_3"
        ),
        "control_rate_ratio_preset_to_stride8": _ratio(rates, "control", "control_320x240_skip_stride8"),
        "control_rate_ratio_preset_to_dilated": _ratio(rates, "control", "control_320x240_dilated_resnet18"),
    }
