"""One rank of a distributed descriptor training: `python -m ml.descriptors.distributed_main`, started by torchrun.

Every rank joins the process group, receives the run's plan from rank 0 (which reads it from `--plan`), trains its
share of each step's batch under DistributedDataParallel and looks at the stop flag rank 0 broadcasts before each
step. Rank 0 alone writes: the events its starter reads, the checkpoints, the model and its plot
(`ml.descriptors.distributed` describes the files).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import socket
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

from torch.distributed.elastic.multiprocessing.errors import record

from ml import distributed
from ml.descriptors.config import DescriptorTrainingConfig
from ml.descriptors.distributed import RankPlan, RunFolder, on_this_machine, read_checkpoint
from ml.descriptors.training import finish_descriptor_training, fit_descriptor_net
from ml.distributed import PROCESS_GROUP_TIMEOUT_S, RankGroup, Ranks
from ml.training_loop import TrainingHooks
from sim.atomic_io import atomic_open

GO_ON, STOP, CHECKPOINT_AND_STOP = 0, 1, 2


class RunStopped(Exception):
    """Every rank stops here, at the same step: the starter asked."""


class Events:
    """Rank 0's events file: one JSON object a line, each flushed as it is written."""

    def __init__(self, path: Path) -> None:
        self.file: IO[str] = open(path, "a", encoding="utf-8")  # noqa: SIM115 (open for the whole run)

    def write(self, **event: Any) -> None:
        self.file.write(json.dumps(event) + "\n")
        self.file.flush()


def _stop_request(run: RunFolder) -> int:
    """What the starter asks of the run now (rank 0 reads it)."""
    try:
        request = json.loads(run.stop.read_text())
    except FileNotFoundError:
        return GO_ON
    except ValueError:
        return STOP
    return CHECKPOINT_AND_STOP if request.get("checkpoint") else STOP


def _write_checkpoint(run: RunFolder, step: int, state: dict[str, Any]) -> Path:
    path = run.checkpoint(step)
    with atomic_open(path, "wb") as f:
        pickle.dump({"step": step, "state": state}, f, protocol=pickle.HIGHEST_PROTOCOL)
    return path


def rank_hooks(ranks: Ranks, run: RunFolder, events: Events | None) -> TrainingHooks:
    """Hooks of a rank: rank 0's write events and checkpoints; every rank's `check` stops at rank 0's word."""

    def check(checkpoint: Callable[[], dict[str, Any]]) -> None:
        request = distributed.broadcast_int(_stop_request(run) if ranks.writes else GO_ON)
        if request == GO_ON:
            return
        if events is not None:
            if request == CHECKPOINT_AND_STOP:
                state = checkpoint()
                path = _write_checkpoint(run, int(state["step"]), state)
                events.write(checkpoint=path.name, step=int(state["step"]), on_stop=True)
            events.write(stopped=True)
        raise RunStopped

    if events is None:
        return TrainingHooks(check=check)

    def save_state(step: int, state: dict[str, Any]) -> None:
        events.write(checkpoint=_write_checkpoint(run, step, state).name, step=step)

    return TrainingHooks(
        on_metrics=lambda step, metrics: events.write(step=step, metrics=metrics, time=time.time()),
        save_state=save_state,
        check=check,
        log=lambda line: events.write(log=line),
    )


def _plan(ranks: Ranks, plan_file: Path | None) -> RankPlan:
    """The run's plan on every rank, as rank 0 read it."""
    text = None
    if ranks.writes:
        if plan_file is None:
            raise distributed.RankError("rank 0 runs on the machine that started the run and needs --plan")
        text = plan_file.read_text()
    return RankPlan.from_json(distributed.broadcast_object(text))


def _introduce(group: RankGroup, events: Events | None) -> None:
    """Rank 0 logs where each rank runs (host, pid, device)."""
    here = f"{socket.gethostname()}, pid {os.getpid()}, {group.device}"
    everyone = distributed.gather_objects(here)
    if events is not None:
        world = group.ranks.world_size
        events.write(log=f"{world} ranks: " + "; ".join(f"rank {r} on {where}" for r, where in enumerate(everyone)))


def train(plan: RankPlan, ranks: Ranks, data_dir: Path, timeout_s: float) -> None:
    """Take part in the run `plan` describes as `ranks`; rank 0 saves the model and writes the summary."""
    group = distributed.open_group(ranks, distributed.rank_device(plan.device_type, ranks), timeout_s)
    run = RunFolder(on_this_machine(plan.run_folder, data_dir))
    events = Events(run.events) if ranks.writes else None
    _introduce(group, events)
    config = DescriptorTrainingConfig.model_validate(plan.config)
    train_paths = [on_this_machine(p, data_dir) for p in plan.train_paths]
    resume = read_checkpoint(on_this_machine(plan.resume, data_dir)) if plan.resume else None
    try:
        net, pairs = fit_descriptor_net(config, train_paths, resume, rank_hooks(ranks, run, events), group=group)
    except RunStopped:
        return
    if events is None:
        return
    events.write(trained=True)
    eval_paths = [on_this_machine(p, data_dir) for p in plan.eval_paths]
    out_dir = on_this_machine(plan.out_dir, data_dir)
    summary = finish_descriptor_training(net, pairs, config, eval_paths, out_dir, len(train_paths))
    events.write(summary=summary)


@record
def main(argv: Sequence[str] | None = None) -> int:
    """A rank's life: join, get the plan, train, leave."""
    parser = argparse.ArgumentParser(prog="python -m ml.descriptors.distributed_main", description=__doc__)
    parser.add_argument("--data-dir", type=Path, required=True, help="the data folder as this machine mounts it")
    parser.add_argument("--plan", type=Path, help="the run's plan (the machine of rank 0)")
    parser.add_argument("--timeout-s", type=float, default=PROCESS_GROUP_TIMEOUT_S, help="collective timeout")
    args = parser.parse_args(argv)
    ranks = Ranks.from_environment()
    distributed.join(args.timeout_s)
    try:
        train(_plan(ranks, args.plan), ranks, args.data_dir.resolve(), args.timeout_s)
    finally:
        distributed.leave()
    return 0


if __name__ == "__main__":
    sys.exit(main())
