"""The train_policy config: representations as a discriminated union, each with only its own fields; the flat form
of older rows, policy files, flags and API calls reads as the nested one; presets resolve into the representation."""

from __future__ import annotations

import json
from typing import Any

import pytest
import torch
from pydantic import ValidationError

from ml.policies.config import PRESETS, PolicyTrainingConfig
from ml.policies.representation_configs import (
    KINDS,
    Autoencoder,
    DescriptorKeypoints,
    EndToEnd,
    EndToEndResNet,
    GroundTruth,
    representation_of,
)
from tests.golden.make_golden import HERE, POLICIES

# kind -> some of its own fields, set to other values than their defaults.
EXAMPLES: dict[str, dict[str, Any]] = {
    "gt_3d": {},
    "gt_2d": {},
    "dd_2d": {"descriptor_mode": "fixed", "eta": 0.2, "second_camera": "right", "descriptor_job_id": 4},
    "dd_3d": {"descriptor_resolution": "image", "reference_frame": -1, "keypoints": 8, "int8_copy": False},
    "ae": {"ae_masked": True, "ae_pretrain_steps": 10, "keypoints": 32, "image_size": [80, 60]},
    "e2e": {"keypoints": 8, "image_size": [80, 60]},
    "e2e_resnet34": {"image_size": [64, 48]},
}


@pytest.mark.parametrize("kind", sorted(EXAMPLES))
def test_flat_and_nested_inputs_give_the_same_config(kind: str) -> None:
    own = EXAMPLES[kind]
    flat = PolicyTrainingConfig.model_validate({"representation": kind, "steps": 7, **own})
    nested = PolicyTrainingConfig.model_validate({"representation": {"kind": kind, **own}, "steps": 7})
    built = PolicyTrainingConfig(representation=KINDS[kind].model_validate({"kind": kind, **own}), steps=7)
    assert flat == nested == built
    assert flat.representation.kind == kind and flat.steps == 7
    dumped = flat.model_dump(mode="json")["representation"]
    assert set(dumped) == set(KINDS[kind].model_fields)  # only its own fields
    assert all(dumped[name] == value for name, value in own.items())


def test_the_default_representation_is_dd_2d_with_the_presets_values() -> None:
    config = PolicyTrainingConfig()
    rep = config.descriptor_keypoints
    assert rep is not None and rep.kind == "dd_2d" and config.method == "dd_2d/mlp"
    assert (rep.eta, rep.reference_erosion, rep.exclude_robot) == (0.05, 1, True)
    paper = PolicyTrainingConfig.model_validate({"preset": "paper", "representation": "dd_3d"}).descriptor_keypoints
    assert paper is not None and (paper.eta, paper.reference_erosion, paper.exclude_robot) == (0.02, 0, False)
    assert PolicyTrainingConfig(representation=EndToEnd()).descriptor_keypoints is None


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"representation": "gt_3d", "ae_masked": True}, "ae_masked goes with representation ae, not 'gt_3d'"),
        ({"representation": "e2e", "eta": 0.1}, "eta goes with representation dd_2d / dd_3d, not 'e2e'"),
        ({"representation": "e2e_resnet34", "keypoints": 8}, "keypoints goes with .* not 'e2e_resnet34'"),
        ({"representation": "dd_2d", "image_size": [80, 60]}, "image_size goes with .*e2e.* not 'dd_2d'"),
        ({"second_camera": "right", "representation": "ae"}, "second_camera goes with .* not 'ae'"),
        ({"representation": "e2e", "exclude_robot": True}, "exclude_robot goes with .* not 'e2e'"),  # the preset's
        ({"descriptor_mode": "dense", "sharpest_fraction": 0.5}, "sharpest_fraction goes with .* 'dense'"),
        ({"representation": {"kind": "gt_3d"}, "eta": 0.1}, "eta: with a nested representation its fields go"),
    ],
)
def test_a_field_of_another_representation_is_refused_naming_it(config: dict[str, Any], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        PolicyTrainingConfig.model_validate(config)


def test_a_nested_representation_refuses_fields_it_does_not_have_and_unknown_kinds() -> None:
    with pytest.raises(ValidationError) as refused:
        PolicyTrainingConfig.model_validate({"representation": {"kind": "gt_3d", "ae_masked": True}})
    assert refused.value.errors()[0]["loc"] == ("representation", "gt_3d", "ae_masked")
    for given in ({"representation": "pixels"}, {"representation": {"kind": "pixels"}}):
        with pytest.raises(ValidationError, match="'pixels' found using 'kind' does not match"):
            PolicyTrainingConfig.model_validate(given)
    with pytest.raises(ValueError, match="unknown representation 'pixels'; choose from gt_3d"):
        representation_of("pixels")


@pytest.mark.parametrize("kind", sorted(EXAMPLES))
def test_the_stored_config_round_trips(kind: str) -> None:
    config = PolicyTrainingConfig.model_validate({"representation": kind, "policy": "lstm", **EXAMPLES[kind]})
    stored = json.loads(json.dumps(config.model_dump(mode="json")))  # as a job row or a policy file keeps it
    assert isinstance(stored["representation"], dict) and stored["representation"]["kind"] == kind
    again = PolicyTrainingConfig.model_validate(stored)
    assert again == config and again.resolve() == config and again.method == config.method


def test_an_old_flat_policy_file_config_loads() -> None:
    """The golden policy files store the flat config of their time: every field, those gt_* never read included
    (eta and the erosion from the preset, the autoencoder's and descriptor fields at their defaults)."""
    for name, fields in POLICIES.items():
        stored = torch.load(HERE / name, weights_only=True)["config"]
        assert stored["representation"] == fields["representation"] and "eta" in stored and "ae_masked" in stored
        config = PolicyTrainingConfig.model_validate(stored)
        assert config.representation == GroundTruth(kind=fields["representation"])
        assert config.model_dump(mode="json")["representation"] == {"kind": fields["representation"]}
        assert (config.task, config.policy, config.steps) == (stored["task"], stored["policy"], stored["steps"])


def test_an_old_flat_job_row_of_each_representation_loads() -> None:
    """A job row as older versions stored it: every field of every representation, flat, the unused ones at their
    default or at the preset's value (paper preset here)."""
    unused: dict[str, Any] = {
        "descriptor_mode": "optimize",
        "descriptor_job_id": None,
        "descriptor_set_artifact_id": None,
        "descriptor_resolution": "coarse",
        "keypoints": 16,
        "reference_erosion": 0,
        "reference_frame": 0,
        "eta": 0.02,
        "exclude_robot": False,
        "second_camera": None,
        "image_size": None,
        "ae_pretrain_steps": 1500,
        "ae_masked": False,
        "ae_finetune": False,
        "int8_copy": True,
    }
    for kind, own in EXAMPLES.items():
        row = {"preset": "paper", "representation": kind, "camera": "left", **unused, **own}
        config = PolicyTrainingConfig.model_validate(row)
        assert (
            config.representation
            == PolicyTrainingConfig.model_validate(
                {"preset": "paper", "representation": {"kind": kind, **own}}
            ).representation
        )
    with pytest.raises(ValidationError, match="eta goes with"):  # the cpu preset's eta is 0.05: 0.02 was asked for
        PolicyTrainingConfig.model_validate({"representation": "gt_3d", "eta": 0.02})


def test_what_each_representation_needs() -> None:
    """The facts the training code reads from the representation (formerly sets of kind names)."""
    facts = {
        kind: (r.needs_descriptors, r.three_d, r.image_trained, r.uses_camera_images)
        for kind in KINDS
        for r in [representation_of(kind)]
    }
    assert facts == {
        "gt_3d": (False, True, False, False),
        "gt_2d": (False, False, False, False),
        "dd_2d": (True, False, False, True),
        "dd_3d": (True, True, False, True),
        "ae": (False, False, True, True),
        "e2e": (False, False, True, True),
        "e2e_resnet34": (False, False, True, True),
    }
    dense = DescriptorKeypoints(descriptor_mode="dense")
    assert not dense.frozen_descriptors and DescriptorKeypoints(descriptor_mode="fixed").frozen_descriptors
    assert DescriptorKeypoints(second_camera="right").camera_views == 2 and GroundTruth().camera_views == 0
    assert Autoencoder(image_size=(80, 60)).resize_images_to == (80, 60) and EndToEndResNet().resize_images_to is None


def test_method_names_say_what_sets_a_run_apart() -> None:
    def method(config: dict[str, Any]) -> str:
        return PolicyTrainingConfig.model_validate(config).method

    assert method({"representation": "gt_3d", "policy": "lstm"}) == "gt_3d/lstm"
    assert method({"descriptor_mode": "fixed", "second_camera": "right"}) == "dd_2d[fixed][2-cameras]/mlp"
    assert method({"descriptor_mode": "fixed", "sharpest_fraction": 0.5}) == "dd_2d[fixed][sharpest-50%]/mlp"
    assert method({"representation": "ae", "ae_masked": True, "ae_finetune": True}) == "ae[mask][e2e]/mlp"
    assert method({"representation": "e2e", "noise": {"enabled": False}}) == "e2e[no-noise]/mlp"


def test_resolve_fills_the_representations_preset_fields_of_a_copy() -> None:
    """As the job page does to show what the preset gives: fields set back to None come back as the preset's."""
    config = PolicyTrainingConfig.model_validate({"representation": "dd_2d", "eta": 0.3})
    rep = config.descriptor_keypoints
    assert rep is not None and rep.eta == 0.3
    cleared = config.model_copy(update={"representation": rep.model_copy(update={"eta": None}), "steps": None})
    resolved = cleared.resolve()
    assert resolved.descriptor_keypoints is not None
    assert resolved.descriptor_keypoints.eta == PRESETS["cpu"]["representation"]["eta"]
    assert resolved.steps == PRESETS["cpu"]["mlp"]["steps"]
    assert rep.eta == 0.3  # the copy's representation is a new one
    dense = PolicyTrainingConfig.model_validate({"descriptor_mode": "dense"}).descriptor_keypoints
    assert dense is not None and dense.exclude_robot is False  # only descriptor-set keypoints leave cells out


def test_the_schema_is_a_discriminated_union_of_every_kind() -> None:
    """The dashboard's launch form and the docs read it."""
    schema = PolicyTrainingConfig.model_json_schema()
    prop = schema["properties"]["representation"]
    assert prop["discriminator"]["propertyName"] == "kind"
    assert set(prop["discriminator"]["mapping"]) == set(KINDS)
    assert prop["default"]["kind"] == "dd_2d"
