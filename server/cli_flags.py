"""Command-line flags made from config models: each flag's type, choices, help and default come from its field, so a
default lives in one place (the model) and a command passes on only what the user gave."""

from __future__ import annotations

import argparse
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, Union

from pydantic import BaseModel
from pydantic.fields import FieldInfo

Flags = Mapping[str, str | None]  # field name -> its flag (None: --field-name)

# The fields each command takes as flags (GenerateDemosConfig, DescriptorTrainingConfig, PolicyTrainingConfig,
# EvaluateConfig).
DEMOS_FLAGS = {
    "task": None,
    "episodes": None,
    "split": None,
    "seed": None,
    "resolution": None,
    "disturbances": None,
    "render": None,
    "hold_after_done_s": "--hold-after-done",
}
DESCRIPTOR_FLAGS = {
    "task": None,
    "preset": None,
    "steps": None,
    "max_episodes": None,
    "seed": None,
    "device": None,
    "batch_size": None,
    "nproc_per_node": None,
    "nnodes": None,
    "master_addr": None,
    "master_port": None,
}
LAUNCH_FLAGS = ("nproc_per_node", "nnodes", "master_addr", "master_port")  # what a machine joining a run needs
POLICY_FLAGS = {
    "task": None,
    "representation": None,
    "policy": None,
    "preset": None,
    "steps": None,
    "seed": None,
    "descriptor_job_id": "--descriptor-job",
    "demos_job_id": "--demos-job",
    "device": None,
    "batch_size": None,
    "nproc_per_node": None,
    "nnodes": None,
    "master_addr": None,
    "master_port": None,
}
DEVICE_FLAGS = {"device": None}  # the same field in every config of a kind that runs networks
EVAL_FLAGS = {
    "policy_job_id": "--policy-job",
    "policy_artifact_id": "--policy-artifact",
    "task": None,
    "rollouts": None,
    "seed": None,
    "shards": None,
    "disturbances": None,
    "record": None,
    "precision": None,
    "device": None,
}


def add_model_flags(
    parser: argparse.ArgumentParser,
    model: type[BaseModel],
    flags: Flags,
    metavars: Mapping[str, str | tuple[str, ...]] | None = None,
) -> None:
    """A flag for each named field of `model` (of its flat form where it has one, `flat_fields()`: a nested
    config's fields by their own names); unset flags stay None, so the model's default applies."""
    flat_fields = getattr(model, "flat_fields", None)
    fields = flat_fields() if callable(flat_fields) else model.model_fields
    for name, flag in flags.items():
        info = fields[name]
        option = flag or "--" + name.replace("_", "-")
        kind = _kind(info.annotation)
        if metavars and name in metavars:
            kind["metavar"] = metavars[name]
        parser.add_argument(option, dest=name, default=None, help=_help(info), **kind)


def model_args(args: argparse.Namespace, flags: Flags) -> dict[str, Any]:
    """The fields the user gave a flag for, by field name."""
    return {name: getattr(args, name) for name in flags if getattr(args, name) is not None}


def _help(info: FieldInfo) -> str:
    text = (info.description or "").rstrip(".")
    if info.is_required() or info.default is None:
        return text
    default = info.default
    if isinstance(default, bool):
        default = "on" if default else "off"
    elif isinstance(default, tuple):
        default = " ".join(map(str, default))
    return f"{text} (default {default})" if text else f"default {default}"


def _kind(annotation: Any) -> dict[str, Any]:
    """argparse's type, choices, nargs or action for a field's annotation (an optional field as its inner type)."""
    inner = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (Union, types.UnionType) and len(inner) == 1:
        annotation = inner[0]
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _kind(typing.get_args(annotation)[0])
    if annotation is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is Literal:
        choices = typing.get_args(annotation)
        return {"choices": choices, "type": type(choices[0])}
    if origin is tuple:
        parts = typing.get_args(annotation)
        return {"nargs": len(parts), "type": _scalar(parts[0])}
    return {"type": _scalar(annotation)}


def _scalar(annotation: Any) -> type:
    if typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    if annotation in (int, float, str):
        return annotation
    raise TypeError(f"no command-line type for {annotation!r}")
