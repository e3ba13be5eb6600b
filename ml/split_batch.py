"""The layers whose output depends on the whole batch, made the same when a step's batch is split over ranks.

A rank forwards only its share of the global batch (`Ranks.share`: equal, contiguous, in rank order), so two
kinds of layer would see something else than one process forwarding the whole batch:

- BatchNorm normalises with the batch's statistics. `SplitBatchNorm` computes them over the global batch (the
  per-channel sums all-reduced over the ranks, in float64), and its backward all-reduces the two per-channel sums
  the input's gradient needs, as torch's SyncBatchNorm does; the running statistics move as one process's would.
  (torch's own `SyncBatchNorm` refuses CPU tensors, in torch 2.14 too, so the CPU ranks under gloo cannot use it.)
- Dropout draws a mask per element. `SplitDropout` draws the mask of the whole batch on every rank, from the same
  stream, and keeps its share's rows: on the CPU the very mask `nn.Dropout` draws for the whole batch.

`split_over_ranks` puts them in place of a module's BatchNorms (over several ranks) and Dropouts (always, so that
one process draws its masks as every world size does) for the training steps, under DistributedDataParallel over
several ranks, and puts the original layers back afterwards. They share the parameters and buffers of the layers
they replace, so the state dicts, checkpoints and saved models do not change.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _BatchNorm

from ml.distributed import RankGroup, Ranks, data_parallel


def _channel_view(t: Tensor, x: Tensor) -> Tensor:
    """A per-channel (C,) tensor shaped to broadcast over x (N, C, ...)."""
    return t.view(1, -1, *([1] * (x.dim() - 2)))


def _reduced_dims(x: Tensor) -> list[int]:
    return [0, *range(2, x.dim())]


def global_moments(x: Tensor, group: RankGroup) -> tuple[Tensor, Tensor, float]:
    """(mean, biased variance) per channel (float64) of x (N, C, ...) over every rank's share, and the number of
    values per channel."""
    dims = _reduced_dims(x)
    count = torch.tensor([x.numel() / x.shape[1]], dtype=torch.float64, device=x.device)
    sums = torch.cat([x.sum(dims, dtype=torch.float64), count])
    dist.all_reduce(sums, group=group.gradients)
    n = float(sums[-1].item())
    mean = sums[:-1] / n
    # Two passes (the squares about the global mean): no cancellation for channels far from zero.
    squares = (x - _channel_view(mean.to(x.dtype), x)).pow(2).sum(dims, dtype=torch.float64)
    dist.all_reduce(squares, group=group.gradients)
    return mean, squares / n, n


def _working(t: Tensor) -> Tensor:
    """`t` in at least float32 (half-precision activations under autocast are normalised in float32)."""
    return t if t.dtype in (torch.float32, torch.float64) else t.float()


class _Normalize(torch.autograd.Function):
    """y = (x - mean) * invstd * weight + bias with the global batch's mean and invstd (no gradient through them
    here: the backward's all-reduced sums carry it, as in batch norm's closed-form gradient)."""

    @staticmethod
    def forward(
        ctx: Any,
        x: Tensor,
        mean: Tensor,
        invstd: Tensor,
        weight: Tensor | None,
        bias: Tensor | None,
        count: float,
        group: RankGroup,
    ) -> Tensor:
        work = _working(x)
        xhat = (work - _channel_view(mean.to(work.dtype), work)) * _channel_view(invstd.to(work.dtype), work)
        y = xhat
        if weight is not None:
            y = y * _channel_view(weight.to(work.dtype), work)
        if bias is not None:
            y = y + _channel_view(bias.to(work.dtype), work)
        ctx.save_for_backward(xhat, invstd, weight)
        ctx.count, ctx.group, ctx.has_bias, ctx.dtype = count, group, bias is not None, x.dtype
        return y.to(x.dtype)

    @staticmethod
    def backward(ctx: Any, grad_output: Tensor) -> tuple[Tensor | None, ...]:
        xhat, invstd, weight = ctx.saved_tensors
        grad_y = grad_output.to(xhat.dtype)
        dims = _reduced_dims(grad_y)
        sum_dy = grad_y.sum(dims, dtype=torch.float64)
        sum_dy_xhat = (grad_y * xhat).sum(dims, dtype=torch.float64)
        channels = sum_dy.numel()
        both = torch.cat([sum_dy, sum_dy_xhat])
        dist.all_reduce(both, group=ctx.group.gradients)  # over the global batch
        mean_dy, mean_dy_xhat = both[:channels] / ctx.count, both[channels:] / ctx.count
        scale = invstd if weight is None else invstd * weight.double()
        centred = (
            grad_y
            - _channel_view(mean_dy.to(xhat.dtype), xhat)
            - xhat * _channel_view(mean_dy_xhat.to(xhat.dtype), xhat)
        )
        grad_x = (centred * _channel_view(scale.to(xhat.dtype), xhat)).to(ctx.dtype)
        # The parameters' gradients are this rank's share of the sums: DDP averages them over the ranks.
        grad_weight = sum_dy_xhat.to(weight.dtype) if weight is not None else None
        grad_bias = sum_dy.to(weight.dtype if weight is not None else xhat.dtype) if ctx.has_bias else None
        return grad_x, None, None, grad_weight, grad_bias, None, None


class SplitBatchNorm(_BatchNorm):
    """A BatchNorm that trains on the statistics of the step's whole batch, split over the ranks of `group`; it
    holds the very parameters and buffers of the BatchNorm it stands in for (same names, same state dict)."""

    def __init__(self, norm: _BatchNorm, group: RankGroup) -> None:
        super().__init__(norm.num_features, norm.eps, norm.momentum, norm.affine, norm.track_running_stats)
        self.weight, self.bias = norm.weight, norm.bias
        self.running_mean, self.running_var = norm.running_mean, norm.running_var
        self.num_batches_tracked = norm.num_batches_tracked
        self.group = group
        self.train(norm.training)

    def _check_input_dim(self, input: Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (N, C, ...), got {input.dim()}D")

    def forward(self, input: Tensor) -> Tensor:
        if not self.training:
            return super().forward(input)  # the running statistics: nothing of the batch
        self._check_input_dim(input)
        factor = 0.0 if self.momentum is None else self.momentum
        if self.track_running_stats and self.num_batches_tracked is not None:
            self.num_batches_tracked.add_(1)
            if self.momentum is None:  # a cumulative moving average
                factor = 1.0 / float(self.num_batches_tracked.item())
        with torch.no_grad():
            mean, var, count = global_moments(input.detach(), self.group)
            invstd = (var + self.eps).rsqrt()
            if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
                unbiased = var * (count / max(count - 1.0, 1.0))
                self.running_mean.mul_(1.0 - factor).add_(mean.to(self.running_mean.dtype), alpha=factor)
                self.running_var.mul_(1.0 - factor).add_(unbiased.to(self.running_var.dtype), alpha=factor)
        y: Tensor = _Normalize.apply(input, mean, invstd, self.weight, self.bias, count, self.group)
        return y


class SplitDropout(nn.Module):
    """Dropout of one rank's rows of the global batch: the mask of every rank's rows is drawn (the same on each
    rank, from the same random stream) and this rank's are kept."""

    def __init__(self, p: float, ranks: Ranks) -> None:
        super().__init__()
        self.p, self.ranks = p, ranks

    def forward(self, x: Tensor) -> Tensor:
        # As F.dropout on the CPU: nothing drawn at p = 0, a (1 - p) Bernoulli mask divided by (1 - p) otherwise.
        if not self.training or self.p == 0 or x.numel() == 0:
            return x
        if self.p == 1:
            return x * torch.zeros((), dtype=x.dtype, device=x.device)
        rows = x.shape[0]
        mask = x.new_empty((rows * self.ranks.world_size, *x.shape[1:])).bernoulli_(1 - self.p).div_(1 - self.p)
        start = self.ranks.rank * rows
        return x * mask[start : start + rows]


@contextmanager
def split_over_ranks(module: nn.Module, group: RankGroup | None) -> Iterator[nn.Module]:
    """Inside: `module`'s Dropouts drawn for the whole batch and, over several ranks, its BatchNorms normalising
    with the whole batch's statistics; yields the module a training step forwards (under DDP over several ranks).
    The original layers are back in place on exit."""
    ranks = group.ranks if group is not None else Ranks()
    swapped: list[tuple[nn.Module, str, nn.Module]] = []
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            replacement: nn.Module
            if type(child) is nn.Dropout:  # Dropout2d and the like drop channels, not elements
                replacement = SplitDropout(child.p, ranks).train(child.training)
            elif isinstance(child, _BatchNorm) and group is not None and ranks.world_size > 1:
                replacement = SplitBatchNorm(child, group)
            else:
                continue
            setattr(parent, name, replacement)
            swapped.append((parent, name, child))
    try:
        yield data_parallel(module, group) if group is not None and ranks.world_size > 1 else module
    finally:
        for parent, name, child in reversed(swapped):
            child.train(getattr(parent, name).training)
            setattr(parent, name, child)
