"""A training job over several processes (torchrun): checked before it starts, then followed from the job.

`train_descriptors` and `train_policy` (its representations trained on images) run this way when their config asks
for more than one process. The job's own process starts this machine's ranks and stays their parent: it records
rank 0's metrics and progress, takes over its checkpoints into the job's checkpoint folder (so a job resumes from
the newest one, with any world size) and passes stop requests on. It is node 0 of a run over several machines; the
others join with `vmc train descriptors --node-rank R` (`ml.policies.distributed.join_policy_training` for a
policy run).
"""

from __future__ import annotations

import socket
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from server.errors import InvalidInputError
from server.queue.context import JobContext

if TYPE_CHECKING:
    import torch

    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.policies.config import PolicyTrainingConfig
    from ml.training_loop import TrainingHooks

    LaunchedConfig = DescriptorTrainingConfig | PolicyTrainingConfig

RUN_FOLDER = "ranks"  # in the job's folder: the plan, rank 0's events, torchrun's output


def check_ranks_fit(config: LaunchedConfig, device: torch.device) -> None:
    """Refuse, naming the field, what this machine cannot run: more GPU ranks than GPUs, a single GPU named for
    several ranks, node 0 of several machines away from master_addr."""
    import torch

    if device.type == "cuda" and config.nproc_per_node > 1:
        count = torch.cuda.device_count()
        if config.nproc_per_node > count:
            raise InvalidInputError(
                "config.nproc_per_node",
                f"{config.nproc_per_node} processes take a GPU each; this machine has {count}",
            )
        if device.index not in (None, 0):
            raise InvalidInputError(
                "config.device" if config.device else "VMC_DEVICE",
                f"{device} names one GPU, but the {config.nproc_per_node} ranks take cuda:0..cuda:"
                f"{config.nproc_per_node - 1} (choose them with CUDA_VISIBLE_DEVICES); use cuda",
            )
    if config.nnodes > 1 and config.master_addr is not None and not is_local_address(config.master_addr):
        raise InvalidInputError(
            "config.master_addr",
            f"{config.master_addr} is not an address of this machine ({socket.gethostname()}): the job is node 0 "
            "of the run and hosts its rendezvous there, so it must run on the machine the others reach",
        )


def is_local_address(host: str) -> bool:
    """Whether `host` names this machine (a socket can be bound to it)."""
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError:
        return False
    for family, kind, proto, _, address in infos:
        try:
            with socket.socket(family, kind, proto) as probe:
                probe.bind((address[0], 0))
            return True
        except OSError:
            continue
    return False


def train_descriptors_on_ranks(
    ctx: JobContext,
    config: DescriptorTrainingConfig,
    device: torch.device,
    train_paths: list[Path],
    eval_paths: list[Path],
    hooks: TrainingHooks,
    resume: Path | None = None,
) -> dict[str, Any]:
    """Train over the config's processes from this job, the model and plot where a one-process job puts them;
    `resume`: the checkpoint file to go on from."""
    from ml.descriptors.distributed import train_descriptors_on_ranks as on_ranks

    return _on_ranks(on_ranks, ctx, config, device, train_paths, eval_paths, hooks, resume)


def train_policy_on_ranks(
    ctx: JobContext,
    config: PolicyTrainingConfig,
    device: torch.device,
    train_paths: list[Path],
    eval_paths: list[Path],
    hooks: TrainingHooks,
    resume: Path | None = None,
) -> dict[str, Any]:
    """Train a policy over the config's processes from this job, the policy where a one-process job puts it;
    `resume`: the checkpoint file to go on from. The demonstrations are loaded here, once for every rank."""
    from ml.policies.distributed import train_policy_on_ranks as on_ranks

    return _on_ranks(on_ranks, ctx, config, device, train_paths, eval_paths, hooks, resume)


def _on_ranks(
    on_ranks: Callable[..., dict[str, Any]],
    ctx: JobContext,
    config: LaunchedConfig,
    device: torch.device,
    train_paths: list[Path],
    eval_paths: list[Path],
    hooks: TrainingHooks,
    resume: Path | None,
) -> dict[str, Any]:
    """Check the ranks fit this machine, say how they run, and follow them (`on_ranks`: a family's starter) with
    the job's folders, hooks and checkpoint folder."""
    check_ranks_fit(config, device)
    where = f"{config.nproc_per_node} process(es) here" + (f" of {config.nnodes} machines" if config.nnodes > 1 else "")
    ctx.log(f"data-parallel training over {config.world_size} ranks ({where}); torchrun's output in {RUN_FOLDER}/")
    return on_ranks(
        config,
        train_paths,
        eval_paths,
        ctx.job_dir,
        ctx.data_dir,
        ctx.job_dir / RUN_FOLDER,
        device_type=device.type,
        resume=resume,
        hooks=hooks,
        keep_checkpoint=ctx.adopt_checkpoint,
    )
