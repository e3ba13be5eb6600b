"""Data-parallel training over processes (`torch.distributed`), as the ranks that torchrun starts see it.

Every rank joins one gloo process group (the control plane: the run's plan, the stop flag, the step's metrics, all
CPU tensors) and, on GPUs, one NCCL group for the gradients and BatchNorm statistics; on the CPU gloo carries those
too. Both are made with `PROCESS_GROUP_TIMEOUT_S`, so a collective whose peer is gone fails a rank instead of hanging
it (torchrun's agent then stops the others). A step's global batch is split into equal, contiguous shares, one per
rank in rank order (`Ranks.share`), and DistributedDataParallel averages the gradients: with a loss that is the mean
over the step's samples (each rank's loss its term of it, `weighted_mean`), W ranks with batch / W samples each take
the step one process with the whole batch takes. Descriptor training forwards each pair on its own, and
`BatchNormStatistics` gives the running statistics that one process would have after the whole batch; policy
training forwards a rank's share as one batch, its BatchNorms normalising with the whole batch's statistics
(`ml.split_batch`). A checkpoint does not depend on the world size at all.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

PROCESS_GROUP_TIMEOUT_S = 120  # a collective waits this long for a peer before its rank fails


class RankError(RuntimeError):
    """A rank cannot take part as asked (no GPU for it, a batch that does not split); the message names it."""


@dataclass(frozen=True)
class Ranks:
    """Which process this is among the run's processes (torchrun's RANK, WORLD_SIZE, LOCAL_RANK)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_environment(cls) -> Ranks:
        """The ranks torchrun set in this process's environment (one process alone when it set none)."""
        env = os.environ
        return cls(int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)), int(env.get("LOCAL_RANK", 0)))

    @property
    def writes(self) -> bool:
        """Whether this rank writes (checkpoints, metrics, the model): rank 0 alone."""
        return self.rank == 0

    def share(self, batch_size: int) -> range:
        """This rank's samples of a step's global batch, by their index in it: an equal, contiguous share."""
        if batch_size % self.world_size:
            raise RankError(f"a batch of {batch_size} does not split evenly over {self.world_size} processes")
        each = batch_size // self.world_size
        return range(self.rank * each, (self.rank + 1) * each)


@dataclass(frozen=True)
class RankGroup:
    """The process groups of one rank of a run: `gradients` carries DDP's all-reduces (NCCL on GPUs; None: the
    default gloo group), the default group everything else."""

    ranks: Ranks
    device: torch.device
    gradients: dist.ProcessGroup | None = None


def rank_device(device_type: str, ranks: Ranks) -> torch.device:
    """The device of a rank: the CPU, or the GPU of its local rank (cuda:LOCAL_RANK) made current."""
    if device_type == "cpu":
        return torch.device("cpu")
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if ranks.local_rank >= count:
        raise RankError(
            f"rank {ranks.rank} (local rank {ranks.local_rank} on {socket.gethostname()}) trains on cuda:"
            f"{ranks.local_rank}, but this machine has {count} CUDA GPU(s): start at most {count} processes here"
        )
    device = torch.device("cuda", ranks.local_rank)
    torch.cuda.set_device(device)
    return device


def join(timeout_s: float = PROCESS_GROUP_TIMEOUT_S) -> None:
    """Join the run's gloo process group (torchrun's environment says where), collectives timing out after
    `timeout_s`."""
    dist.init_process_group("gloo", timeout=timedelta(seconds=timeout_s))


def open_group(ranks: Ranks, device: torch.device, timeout_s: float = PROCESS_GROUP_TIMEOUT_S) -> RankGroup:
    """The groups of this rank once it joined: on a GPU a NCCL group for the gradients beside the gloo one."""
    if device.type != "cuda":
        return RankGroup(ranks, device)
    return RankGroup(ranks, device, dist.new_group(backend="nccl", timeout=timedelta(seconds=timeout_s)))


def leave() -> None:
    """Leave the process group (a no-op where none was joined)."""
    if dist.is_initialized():
        dist.destroy_process_group()


def broadcast_object(value: Any) -> Any:
    """Rank 0's `value` on every rank (picklable; the others pass anything, None say)."""
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_objects(value: Any) -> list[Any]:
    """Every rank's `value`, in rank order, on every rank."""
    gathered: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, value)
    return gathered


def broadcast_int(value: int) -> int:
    """Rank 0's `value` on every rank (over gloo, a CPU tensor: no GPU synchronisation)."""
    tensor = torch.tensor([value], dtype=torch.int64)
    dist.broadcast(tensor, src=0)
    return int(tensor.item())


def data_parallel(net: nn.Module, group: RankGroup) -> nn.Module:
    """`net` under DistributedDataParallel on the group's gradient group: rank 0's weights and buffers on every
    rank at the start, no buffer broadcast before each forward (the BatchNorm statistics are merged after each
    step instead, `BatchNormStatistics`)."""
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [group.device.index] if group.device.type == "cuda" else None
    return DistributedDataParallel(
        net, device_ids=device_ids, process_group=group.gradients, forward_sync_buffers=False
    )


def accumulating(model: nn.Module, last: bool) -> AbstractContextManager[Any]:
    """Where a rank's pair is forwarded and backpropagated: all but its last pair accumulate their gradients
    locally (DDP's no_sync), the last one's backward all-reduces the sum."""
    no_sync = getattr(model, "no_sync", None)
    if last or no_sync is None:
        return nullcontext()
    context: AbstractContextManager[Any] = no_sync()
    return context


def batch_mean(logs: Sequence[dict[str, float]], batch_size: int, group: RankGroup | None) -> dict[str, float]:
    """The mean of each logged value over the step's global batch (this rank's `logs` are its share)."""
    names = sorted(logs[0])
    sums = torch.tensor([[entry[name] for name in names] for entry in logs], dtype=torch.float64).sum(0)
    if group is not None and group.ranks.world_size > 1:
        dist.all_reduce(sums)
    return {name: float(total) / batch_size for name, total in zip(names, sums.tolist(), strict=True)}


def rank_mean(value: float, group: RankGroup | None) -> float:
    """The mean of a value over the ranks (alone: the value itself): a step's loss when each rank's is its term
    of it (see `weighted_mean`)."""
    if group is None or group.ranks.world_size == 1:
        return value
    total = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(total)
    return float(total.item()) / group.ranks.world_size


def weighted_mean(
    numerator: torch.Tensor, denominator: torch.Tensor, group: RankGroup | None, minimum: float | None = None
) -> torch.Tensor:
    """This rank's term of a weighted mean over the step's global batch, sum(w l) / sum(w), where `numerator` and
    `denominator` are the sums over this rank's share: W * numerator / (the denominators summed over the ranks, no
    gradient through it), whose mean over the ranks (DDP averages the gradients) is the global mean. Alone, it is
    numerator / denominator. `minimum`: a floor of the denominator."""
    if group is None or group.ranks.world_size == 1:
        return numerator / (denominator if minimum is None else denominator.clamp(min=minimum))
    total = denominator.detach().clone()
    dist.all_reduce(total, group=group.gradients)
    if minimum is not None:  # a floor of the global sum
        total = total.clamp(min=minimum)
    return numerator * group.ranks.world_size / total


class BatchNormStatistics:
    """The running statistics of the BatchNorms of a step whose pairs were split over the ranks, made what one
    process forwarding the whole batch in order would have: each forward moves a running value r to
    (1 - m) r + m x, which is linear, so rank k's change from the step's start, discounted by the forwards of the
    ranks after it, adds up over the ranks to the sequential result."""

    def __init__(self, net: nn.Module, group: RankGroup, pairs_per_rank: int) -> None:
        self.norms = [m for m in net.modules() if isinstance(m, _BatchNorm) and m.track_running_stats]
        for norm in self.norms:
            if norm.momentum is None:
                raise RankError("BatchNorm with a cumulative average (momentum None) cannot be merged over ranks")
        self.group = group
        self.pairs = pairs_per_rank
        self.keep = self._keep().double() if self.norms else None  # (1 - m) per element
        self.start: torch.Tensor | None = None
        self.counted: list[torch.Tensor] = []

    def _buffers(self) -> Iterator[torch.Tensor]:
        for norm in self.norms:
            yield from _pair(norm)

    def _keep(self) -> torch.Tensor:
        """(1 - m) for every element of the buffers, in their order (m: each BatchNorm's momentum)."""
        return torch.cat(
            [torch.full_like(b, 1.0 - float(n.momentum or 0.0)).flatten() for n in self.norms for b in _pair(n)]
        )

    def before_step(self) -> None:
        """Note the statistics at the start of a step."""
        if self.norms:
            self.start = torch.cat([b.detach().flatten() for b in self._buffers()]).double()
            self.counted = [n.num_batches_tracked.clone() for n in self.norms if n.num_batches_tracked is not None]

    def after_step(self) -> None:
        """Replace every rank's statistics with the sequential result over the global batch."""
        if self.keep is None or self.start is None:
            return
        world, rank, b, keep = self.group.ranks.world_size, self.group.ranks.rank, self.pairs, self.keep
        local = torch.cat([t.detach().flatten() for t in self._buffers()]).double()
        contribution = (local - keep.pow(b) * self.start) * keep.pow((world - 1 - rank) * b)
        dist.all_reduce(contribution, group=self.group.gradients)
        merged = contribution + keep.pow(world * b) * self.start
        offset = 0
        for buffer in self._buffers():
            size = buffer.numel()
            buffer.copy_(merged[offset : offset + size].view_as(buffer))
            offset += size
        tracked = [n.num_batches_tracked for n in self.norms if n.num_batches_tracked is not None]
        for count, start in zip(tracked, self.counted, strict=True):
            count.copy_(start + world * b)


def _pair(norm: _BatchNorm) -> tuple[torch.Tensor, torch.Tensor]:
    """A BatchNorm's running mean and variance."""
    assert norm.running_mean is not None and norm.running_var is not None
    return norm.running_mean, norm.running_var
