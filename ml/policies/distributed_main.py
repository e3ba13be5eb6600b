"""One rank of a distributed policy training: `python -m ml.policies.distributed_main`, started by torchrun.

Each rank seeds the run's streams as one process does, reads the frames its starter prepared, and fits
(`fit_policy` with the rank's group): every rank draws each step's whole batch and its noise, forwards its share
under DistributedDataParallel, BatchNorm and Dropout split over the ranks (`ml.split_batch`). Rank 0 then saves
the policy. Joining, the plan, the events and stopping are `ml.distributed_rank`'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch.distributed.elastic.multiprocessing.errors import record

from ml.distributed_rank import RankRun, exit_rank, rank_main
from ml.policies.config import PolicyTrainingConfig
from ml.policies.distributed import read_prepared
from ml.policies.training import fit_policy, save_trained_policy, seeded


def train(run: RankRun) -> dict[str, Any] | None:
    """This rank's part of the run; rank 0 saves the policy and returns the summary."""
    cfg = PolicyTrainingConfig.model_validate(run.plan.config).resolve()
    rng = seeded(cfg)
    data = read_prepared(run.folder.prepared)
    trained = fit_policy(cfg, data, rng, run.resume(), run.hooks(), run.group.device, run.group)
    if not run.writes:
        return None
    run.trained()
    return save_trained_policy(cfg, trained, data, run.paths(run.plan.train_paths), run.path(run.plan.out_dir))


@record
def main(argv: Sequence[str] | None = None) -> int:
    return rank_main(argv, "python -m ml.policies.distributed_main", __doc__, train)


if __name__ == "__main__":
    exit_rank(main())
