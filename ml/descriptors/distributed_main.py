"""One rank of a distributed descriptor training: `python -m ml.descriptors.distributed_main`, started by torchrun.

Each rank trains its share of every step's batch under DistributedDataParallel (`fit_descriptor_net` with the
rank's group); rank 0 then saves the model and its plot and evaluates it. Joining, the plan, the events and
stopping are `ml.distributed_rank`'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch.distributed.elastic.multiprocessing.errors import record

from ml.descriptors.config import DescriptorTrainingConfig
from ml.descriptors.training import finish_descriptor_training, fit_descriptor_net
from ml.distributed_rank import RankRun, exit_rank, rank_main


def train(run: RankRun) -> dict[str, Any] | None:
    """This rank's part of the run; rank 0 saves the model and returns the summary."""
    config = DescriptorTrainingConfig.model_validate(run.plan.config)
    train_paths = run.paths(run.plan.train_paths)
    net, pairs = fit_descriptor_net(config, train_paths, run.resume(), run.hooks(), group=run.group)
    if not run.writes:
        return None
    run.trained()
    eval_paths = run.paths(run.plan.eval_paths)
    return finish_descriptor_training(net, pairs, config, eval_paths, run.path(run.plan.out_dir), len(train_paths))


@record
def main(argv: Sequence[str] | None = None) -> int:
    return rank_main(argv, "python -m ml.descriptors.distributed_main", __doc__, train)


if __name__ == "__main__":
    exit_rank(main())
