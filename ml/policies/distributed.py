"""Policy training over several processes, from the side of the process that starts them (a job, a test): the
representations trained on images end to end (`IMAGE_TRAINED`: ae, with its autoencoder's pre-training, e2e,
e2e_resnet34), where a step's images through the encoder are the cost worth spreading over GPUs.

`train_policy_on_ranks` loads the demonstrations once (decoded, resized) into the run folder's `prepared.pkl`, plans
the run and follows its ranks (`ml.distributed_run`: the events, stopping, failures); each rank runs
`ml.policies.distributed_main`, reads the prepared frames and takes its share of every batch. Rank 0 writes the
checkpoints and the policy where a single-process run puts it. Other machines join with `join_policy_training`.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ml.distributed import PROCESS_GROUP_TIMEOUT_S
from ml.distributed_run import RankPlan, RunFolder, join_run, run_on_ranks
from ml.launch import Launch
from ml.policies.config import IMAGE_TRAINED, PolicyTrainingConfig
from ml.policies.data import PolicyDataset
from ml.policies.training import PolicyData, load_policy_data
from ml.training_loop import TrainingHooks
from sim.atomic_io import atomic_open

ENTRY_MODULE = "ml.policies.distributed_main"


def write_prepared(data: PolicyData, path: Path) -> None:
    """The loaded episodes of a run, for its ranks (each builds its datasets from them, as one process does)."""
    held_out = None if data.held_out is None else data.held_out.episodes
    state = {
        "train": data.train.episodes,
        "held_out": held_out,
        "stride": data.train.stride,
        "control_rate_hz": data.control_rate_hz,
    }
    with atomic_open(path, "wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)


def read_prepared(path: Path) -> PolicyData:
    """The data `write_prepared` wrote."""
    with open(path, "rb") as f:
        state: dict[str, Any] = pickle.load(f)
    stride = int(state["stride"])
    held_out = None if state["held_out"] is None else PolicyDataset(state["held_out"], stride=stride)
    return PolicyData(PolicyDataset(state["train"], stride=stride), held_out, float(state["control_rate_hz"]))


def train_policy_on_ranks(
    config: PolicyTrainingConfig,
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
    (as `train_policy` does). `resume`: a checkpoint file to go on from; `keep_checkpoint(step, path)` takes over
    each checkpoint rank 0 writes (by default they stay in the run folder)."""
    cfg = config.resolve()
    launch = launch or Launch(cfg.nproc_per_node, cfg.nnodes, 0, cfg.master_addr, cfg.master_port)
    if launch.world_size > 1 and not cfg.representation.image_trained:
        raise ValueError(
            f"{cfg.representation.kind} trains in one process: only the representations trained on images "
            f"({', '.join(IMAGE_TRAINED)}) train over several"
        )
    if not train_paths:
        raise ValueError("no training episodes")
    hooks = hooks or TrainingHooks()
    run = RunFolder(run_folder).fresh()
    write_prepared(load_policy_data(cfg, train_paths, eval_paths, out_dir, hooks), run.prepared)
    plan = RankPlan.of(
        cfg.model_dump(mode="json"), train_paths, eval_paths, out_dir, run, resume, device_type, data_dir
    )
    return run_on_ranks(
        ENTRY_MODULE, plan, run, launch, data_dir, hooks=hooks, keep_checkpoint=keep_checkpoint, timeout_s=timeout_s
    )


def join_policy_training(launch: Launch, data_dir: Path, run_folder: Path) -> None:
    """Run this machine's ranks of a policy run whose node 0 is elsewhere (`launch.node_rank` > 0), until it ends;
    `RankFailedError` when they fail. Its output goes to `run_folder/torchrun.log`."""
    join_run(ENTRY_MODULE, launch, data_dir, run_folder)
