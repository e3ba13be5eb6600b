"""Files written by an earlier version still load and act the same: the golden policy files and descriptor model of
tests/golden/ (regenerated on purpose only, by `python -m tests.golden.make_golden`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ml.descriptors.model import FORMAT_VERSION as DESCRIPTOR_FORMAT_VERSION
from ml.policies.runtime import FORMAT_VERSION as POLICY_FORMAT_VERSION
from ml.policies.runtime import load_policy_model
from tests.golden.make_golden import (
    HERE,
    POLICIES,
    actions,
    descriptor_image,
    load_descriptor_model_from_golden,
    pixel_descriptors,
)

EXPECTED = json.loads((HERE / "expected.json").read_text())


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_a_golden_policy_file_loads_and_gives_the_same_actions(name: str) -> None:
    golden = EXPECTED[name]
    path = HERE / name
    payload = torch.load(path, weights_only=True)
    assert payload["format_version"] <= POLICY_FORMAT_VERSION
    model = load_policy_model(path)
    assert (model.config.representation.kind, model.config.policy) == (
        POLICIES[name]["representation"],
        POLICIES[name]["policy"],
    )
    z, o_robot = np.asarray(golden["z"], np.float32), np.asarray(golden["o_robot"], np.float32)
    np.testing.assert_allclose(actions(path, z, o_robot), np.asarray(golden["actions"]), rtol=1e-5, atol=1e-7)


def test_a_golden_descriptor_model_loads_and_gives_the_same_descriptors(tmp_path: Path) -> None:
    golden = EXPECTED["descriptor_model.json"]
    metadata = HERE / "descriptor_model.json"
    assert json.loads(metadata.read_text())["format_version"] <= DESCRIPTOR_FORMAT_VERSION
    net = load_descriptor_model_from_golden(metadata, tmp_path / "descriptor_model.pt")
    with torch.no_grad():
        descriptors = net(descriptor_image())
    assert list(descriptors.shape) == golden["shape"]
    np.testing.assert_allclose(pixel_descriptors(descriptors), np.asarray(golden["descriptors"]), rtol=1e-4, atol=1e-6)
