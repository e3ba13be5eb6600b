"""Descriptor training over several processes, from the side of the process that starts them (a job, a bench).

`train_descriptors_on_ranks` plans the run and follows its ranks (`ml.distributed_run`: the run folder, the events,
stopping, failures); each rank runs `ml.descriptors.distributed_main`. Rank 0 writes the model and its plot where a
single-process run puts them. Other machines join a run with `join_descriptor_training` (no plan: rank 0 sends it).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ml.descriptors.config import DescriptorTrainingConfig
from ml.distributed import PROCESS_GROUP_TIMEOUT_S
from ml.distributed_run import RankFailedError, RankPlan, RunFolder, join_run, run_on_ranks
from ml.launch import Launch
from ml.training_loop import TrainingHooks

__all__ = ["ENTRY_MODULE", "RankFailedError", "RunFolder", "join_descriptor_training", "train_descriptors_on_ranks"]

ENTRY_MODULE = "ml.descriptors.distributed_main"


def train_descriptors_on_ranks(
    config: DescriptorTrainingConfig,
    train_paths: list[Path],
    eval_paths: list[Path],
    out_dir: Path,
    data_dir: Path,
    run_folder: Path,
    *,
    device_type: str,
    launch: Launch | None = None,
    resume: Path | None = None,
    hooks: TrainingHooks | None = None,
    keep_checkpoint: Callable[[int, Path], object] | None = None,
    timeout_s: float = PROCESS_GROUP_TIMEOUT_S,
) -> dict[str, Any]:
    """Train with the config's processes (or `launch`'s), this machine being node 0; returns rank 0's summary
    (as `train_descriptors` does). `resume`: a checkpoint file to go on from; `keep_checkpoint(step, path)` takes
    over each checkpoint rank 0 writes (by default they stay in the run folder)."""
    launch = launch or Launch(config.nproc_per_node, config.nnodes, 0, config.master_addr, config.master_port)
    run = RunFolder(run_folder).fresh()
    resolved = config.resolve().model_dump(mode="json")
    plan = RankPlan.of(resolved, train_paths, eval_paths, out_dir, run, resume, device_type, data_dir)
    return run_on_ranks(
        ENTRY_MODULE, plan, run, launch, data_dir, hooks=hooks, keep_checkpoint=keep_checkpoint, timeout_s=timeout_s
    )


def join_descriptor_training(launch: Launch, data_dir: Path, run_folder: Path) -> None:
    """Run this machine's ranks of a descriptor run whose node 0 is elsewhere (`launch.node_rank` > 0), until it
    ends; `RankFailedError` when they fail. Its output goes to `run_folder/torchrun.log`."""
    join_run(ENTRY_MODULE, launch, data_dir, run_folder)
