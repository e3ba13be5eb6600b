"""One rank's part in a training run over several processes (`ml.distributed_run` describes the run and its
files), shared by the entry modules torchrun starts (`ml.descriptors.distributed_main`,
`ml.policies.distributed_main`).

Every rank joins the process group, receives the run's plan from rank 0 (which reads it from `--plan`), trains its
share of each step's batch and looks at the stop flag rank 0 broadcasts before each step. Rank 0 alone writes: the
events its starter reads, the checkpoints, the model.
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
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, NoReturn

from ml import distributed
from ml.distributed import PROCESS_GROUP_TIMEOUT_S, RankGroup, Ranks
from ml.distributed_run import RankPlan, RunFolder, on_this_machine, read_checkpoint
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


@dataclass
class RankRun:
    """What one rank takes part with: the plan, its groups, the run's folder, and (rank 0) the events it writes."""

    plan: RankPlan
    group: RankGroup
    folder: RunFolder
    data_dir: Path
    events: Events | None

    @property
    def writes(self) -> bool:
        return self.group.ranks.writes

    def path(self, text: str) -> Path:
        """A path of the plan on this machine."""
        return on_this_machine(text, self.data_dir)

    def paths(self, texts: Sequence[str]) -> list[Path]:
        return [self.path(t) for t in texts]

    def resume(self) -> dict[str, Any] | None:
        """The state of the checkpoint the run goes on from (None: a fresh start)."""
        return read_checkpoint(self.path(self.plan.resume)) if self.plan.resume else None

    def hooks(self) -> TrainingHooks:
        return rank_hooks(self.group.ranks, self.folder, self.events)

    def trained(self) -> None:
        """Say that the last step is taken: the starter forwards no stop request from here on."""
        if self.events is not None:
            self.events.write(trained=True)


TakePart = Callable[[RankRun], dict[str, Any] | None]  # trains; rank 0 returns the run's summary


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


def take_part(plan: RankPlan, ranks: Ranks, data_dir: Path, timeout_s: float, train: TakePart) -> None:
    """Take part in the run `plan` describes as `ranks` with `train`; rank 0 writes the summary it returns."""
    group = distributed.open_group(ranks, distributed.rank_device(plan.device_type, ranks), timeout_s)
    folder = RunFolder(on_this_machine(plan.run_folder, data_dir))
    events = Events(folder.events) if ranks.writes else None
    _introduce(group, events)
    try:
        summary = train(RankRun(plan, group, folder, data_dir, events))
    except RunStopped:
        return
    if events is not None:
        if summary is None:
            raise distributed.RankError("rank 0 trained without a summary")
        events.write(summary=summary)


def rank_main(argv: Sequence[str] | None, prog: str, description: str | None, train: TakePart) -> int:
    """A rank's life: join, get the plan, take part with `train`, leave (the command line of an entry module,
    whose main torch's `record` wraps so that a rank's error reaches the failures file)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--data-dir", type=Path, required=True, help="the data folder as this machine mounts it")
    parser.add_argument("--plan", type=Path, help="the run's plan (the machine of rank 0)")
    parser.add_argument("--timeout-s", type=float, default=PROCESS_GROUP_TIMEOUT_S, help="collective timeout")
    args = parser.parse_args(argv)
    ranks = Ranks.from_environment()
    distributed.join(args.timeout_s)
    try:
        take_part(_plan(ranks, args.plan), ranks, args.data_dir.resolve(), args.timeout_s, train)
    finally:
        distributed.leave()
    return 0


def exit_rank(code: int) -> NoReturn:
    """End a rank that left its process group, skipping the interpreter's finalization: there gloo's threads, torn
    down with the C++ statics after the Python objects, now and then abort a finished rank ("terminate called
    without an active exception", SIGABRT), which would fail a run that succeeded. Everything the rank wrote is
    written and flushed by then."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
