"""Write the golden files of tests/golden/: policy files and a descriptor model's metadata in today's formats, and
the actions and descriptors they give on fixed inputs. Run it only when a format changes on purpose (and say so
in the commit): `python -m tests.golden.make_golden`.

The policies are whole files (a few hundred KB). A descriptor model's weights are tens of MB, so its golden is the
file's metadata (`descriptor_model.json`) with the weights drawn from seed 0 when the test builds the file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
POLICIES = {  # file name -> the training config's fields
    "policy_gt_3d_mlp.pt": {"task": "push_plate", "representation": "gt_3d", "policy": "mlp"},
    "policy_gt_2d_lstm.pt": {"task": "push_box", "representation": "gt_2d", "policy": "lstm"},
}
DESCRIPTOR_CONFIG = {
    "image_size": [40, 30],
    "backbone": "resnet18",
    "output_stride": 32,
    "pretrained": "none",
    "descriptor_dim": 3,
}
PIXELS = [(0, 0), (39, 29), (20, 15), (5, 25), (33, 4), (12, 9)]  # (u, v) where the golden descriptors are kept
INPUTS = 4  # observations per policy


def policy_inputs(z_dim: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(z (N, z_dim), o_robot (N, 13)) that the golden actions answer."""
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 0.1, (INPUTS, z_dim)).astype(np.float32), rng.normal(0.0, 0.1, (INPUTS, 13)).astype(
        np.float32
    )


def descriptor_image() -> torch.Tensor:
    """The (1, 3, 30, 40) image the golden descriptors describe."""
    return torch.from_numpy(np.random.default_rng(5).random((1, 3, 30, 40), dtype=np.float32))


def seeded_descriptor_weights(network: dict) -> dict[str, torch.Tensor]:
    """The descriptor network's weights drawn from seed 0 (the golden file's stand-in for trained weights)."""
    from ml.descriptors.network import DenseDescriptorNet, DescriptorNetConfig

    torch.manual_seed(0)
    return DenseDescriptorNet(DescriptorNetConfig.model_validate({**network, "pretrained": "none"})).state_dict()


def actions(path: Path, z: np.ndarray, o_robot: np.ndarray) -> np.ndarray:
    """The relative actions of the policy file at `path` for each (z, o_robot); an LSTM runs them as one sequence."""
    from ml.policies.runtime import load_policy_model

    model = load_policy_model(path)
    out, state = [], None
    with torch.no_grad():
        for i in range(len(z)):
            action, state = model.action_from_z(
                torch.from_numpy(z[i : i + 1]), torch.from_numpy(o_robot[i : i + 1]), state
            )
            out.append(action[0].numpy())
    return np.stack(out)


def _policy(name: str, fields: dict) -> dict:
    from ml.policies.builders import make_net, make_representation
    from ml.policies.config import PolicyTrainingConfig
    from ml.policies.runtime import Normalization, PolicyModel, save_policy
    from sim.object_points import POINTS_PER_OBJECT
    from sim.scenario import scenario_for_task
    from sim.station import camera_spec
    from sim.tasks import paper_tasks

    config = PolicyTrainingConfig(**fields).resolve()
    camera = camera_spec(scenario_for_task(config.task, render=False).cameras[0])
    torch.manual_seed(1)
    representation = make_representation(config, camera, None, None, None, None, None)
    z_dim = POINTS_PER_OBJECT * (3 if config.representation.three_d else 2)
    rng = np.random.default_rng(2)
    normalization = Normalization.fit(
        o_robot=rng.normal(0.0, 0.2, (64, 13)),
        z=rng.normal(0.0, 0.3, (64, z_dim)),
        action=rng.normal(0.0, 0.01, (64, 7)),
    )
    model = PolicyModel(
        config=config,
        representation=representation,
        net=make_net(config, z_dim).eval(),
        normalization=normalization,
        camera=camera,
        object_name=paper_tasks()[config.task][0].object,
        control_rate_hz=10.0,
    )
    save_policy(model, HERE / name)
    z, o_robot = policy_inputs(z_dim, seed=3)
    return {"z": z.tolist(), "o_robot": o_robot.tolist(), "actions": actions(HERE / name, z, o_robot).tolist()}


def _descriptor() -> dict:
    import tempfile

    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.descriptors.model import DescriptorModel, save_descriptor_model
    from ml.descriptors.network import DenseDescriptorNet

    config = DescriptorTrainingConfig.model_validate(DESCRIPTOR_CONFIG)
    net = DenseDescriptorNet(config.network())
    net.load_state_dict(seeded_descriptor_weights(config.network().model_dump(mode="json")))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "descriptor_model.pt"
        save_descriptor_model(DescriptorModel(net=net, config=config.resolve(), stats={}), path)
        payload = torch.load(path, weights_only=True)
        del payload["state_dict"]
        (HERE / "descriptor_model.json").write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
        with torch.no_grad():
            descriptors = load_descriptor_model_from_golden(HERE / "descriptor_model.json", path)(descriptor_image())
    return {"shape": list(descriptors.shape), "descriptors": pixel_descriptors(descriptors).tolist()}


def pixel_descriptors(descriptors: torch.Tensor) -> np.ndarray:
    """(len(PIXELS), D) descriptors of a (1, D, H, W) descriptor image at the golden pixels."""
    return np.stack([descriptors[0, :, v, u].numpy() for u, v in PIXELS])


def load_descriptor_model_from_golden(metadata: Path, path: Path) -> torch.nn.Module:
    """The descriptor network of the golden file: its metadata with the seeded weights, written to `path` and
    loaded as any descriptor model is."""
    from ml.descriptors.model import load_descriptor_model

    payload = json.loads(metadata.read_text())
    payload["state_dict"] = seeded_descriptor_weights(payload["network"])
    torch.save(payload, path)
    return load_descriptor_model(path).net


def main() -> None:
    expected = {name: _policy(name, fields) for name, fields in POLICIES.items()}
    expected["descriptor_model.json"] = _descriptor()
    (HERE / "expected.json").write_text(json.dumps(expected) + "\n")
    print(f"wrote {', '.join(sorted(expected))} and expected.json in {HERE}")


if __name__ == "__main__":
    main()
