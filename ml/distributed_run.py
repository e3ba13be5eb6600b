"""A training run over several processes, from the side of the process that starts them (a job, a bench, a test);
descriptor and policy training both run this way.

The starter writes the run's plan into a folder of its own (with whatever it prepared once for every rank, such as
the loaded demonstrations), starts this machine's ranks with torchrun (`ml.launch`; each rank runs the family's
entry module, which takes part through `ml.distributed_rank`) and follows them until they end. Rank 0 alone writes,
into that folder: `events.jsonl`, one JSON object a line (a step's metrics, a log line, a checkpoint written, the
end of training, the summary at the end), which this side reads as it grows and hands to the caller's
`TrainingHooks`; checkpoint files, which the caller takes over (`keep_checkpoint`, the job's checkpoint folder); and
the model where a single-process run puts it. Stopping goes the other way: `stop.json`, read by rank 0 before each
step and broadcast, so that every rank stops at the same step (rank 0 first checkpointing where asked).

A rank that dies ends the run: torchrun's agent stops the others and `RankFailedError` names the rank, how it
ended and where the output is. Other machines join a run with `join_run` (no plan: rank 0 sends it).
"""

from __future__ import annotations

import json
import pickle
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ml.distributed import PROCESS_GROUP_TIMEOUT_S
from ml.launch import Launch, describe_failures, start
from ml.training_loop import TrainingHooks
from sim.atomic_io import atomic_write_json

POLL_S = 0.2  # how often the events and the stop request are looked at
STOP_GRACE_S = 60.0  # how long the ranks get to stop (and checkpoint) before they are terminated


class RankFailedError(RuntimeError):
    """A distributed training run ended without its result; the message names the rank that failed first."""


@dataclass(frozen=True)
class RunFolder:
    """The files one distributed run shares between its starter and its rank 0 (on the starter's machine)."""

    path: Path

    @property
    def plan(self) -> Path:
        return self.path / "plan.json"

    @property
    def prepared(self) -> Path:
        """What the starter loaded once for every rank (a family's own format; absent where it loads nothing)."""
        return self.path / "prepared.pkl"

    @property
    def events(self) -> Path:
        return self.path / "events.jsonl"

    @property
    def stop(self) -> Path:
        return self.path / "stop.json"

    @property
    def failures(self) -> Path:
        return self.path / "failures.json"

    @property
    def log(self) -> Path:
        return self.path / "torchrun.log"

    def checkpoint(self, step: int) -> Path:
        return self.path / f"checkpoint_{step:010d}.pkl"

    def fresh(self) -> RunFolder:
        """The folder, emptied of an earlier attempt's plan, data, events, requests and checkpoints (the log
        grows)."""
        self.path.mkdir(parents=True, exist_ok=True)
        stale = (self.plan, self.prepared, self.events, self.stop, self.failures, *self.path.glob("checkpoint_*.pkl"))
        for path in stale:
            path.unlink(missing_ok=True)
        return self


@dataclass(frozen=True)
class RankPlan:
    """What every rank needs to take part, sent by rank 0: the resolved config, and paths relative to the data
    folder where they lie in it (the folder may be mounted elsewhere on another machine)."""

    config: dict[str, Any]
    train_paths: list[str]
    eval_paths: list[str]
    out_dir: str
    run_folder: str
    resume: str | None
    device_type: str

    @classmethod
    def of(
        cls,
        config: dict[str, Any],
        train_paths: list[Path],
        eval_paths: list[Path],
        out_dir: Path,
        run: RunFolder,
        resume: Path | None,
        device_type: str,
        data_dir: Path,
    ) -> RankPlan:
        """The plan of a run, its paths made relative to `data_dir`."""
        return cls(
            config=config,
            train_paths=[relative(p, data_dir) for p in train_paths],
            eval_paths=[relative(p, data_dir) for p in eval_paths],
            out_dir=relative(out_dir, data_dir),
            run_folder=relative(run.path, data_dir),
            resume=relative(resume, data_dir) if resume is not None else None,
            device_type=device_type,
        )

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> RankPlan:
        return cls(**json.loads(text))


def relative(path: Path, data_dir: Path) -> str:
    """`path` relative to the data folder where it lies in it, else absolute."""
    path = path.resolve()
    try:
        return str(path.relative_to(data_dir.resolve()))
    except ValueError:
        return str(path)


def on_this_machine(text: str, data_dir: Path) -> Path:
    """A plan's path on this machine (a relative one lies in this machine's data folder)."""
    return data_dir / text


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The state of a checkpoint file (a pickle of {"step", "state"}, the job context's format)."""
    with open(path, "rb") as f:
        state: dict[str, Any] = pickle.load(f)["state"]
    return state


class EventTail:
    """The events rank 0 has written so far, each read once (a line still being written waits for its end)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0

    def __iter__(self) -> Iterator[dict[str, Any]]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return
        end = data.rfind(b"\n") + 1
        self.offset += end
        for line in data[:end].splitlines():
            if line.strip():
                yield json.loads(line)


def rank_args(data_dir: Path, plan: Path | None, timeout_s: float) -> list[str]:
    """The entry module's arguments on this machine (the plan only where rank 0 runs)."""
    args = ["--data-dir", str(data_dir), "--timeout-s", str(timeout_s)]
    return [*args, "--plan", str(plan)] if plan is not None else args


def run_on_ranks(
    entry_module: str,
    plan: RankPlan,
    run: RunFolder,
    launch: Launch,
    data_dir: Path,
    *,
    hooks: TrainingHooks | None = None,
    keep_checkpoint: Callable[[int, Path], object] | None = None,
    timeout_s: float = PROCESS_GROUP_TIMEOUT_S,
) -> dict[str, Any]:
    """Start this machine's ranks of `entry_module` on `plan` (this machine being node 0; `run` is fresh, with what
    the ranks need prepared in it) and follow them to the end; rank 0's summary. `keep_checkpoint(step, path)`
    takes over each checkpoint rank 0 writes (by default they stay in the run folder)."""
    atomic_write_json(run.plan, json.loads(plan.to_json()))
    process = start(launch, run.failures, entry_module, rank_args(data_dir, run.plan, timeout_s), run.log)
    return _Supervisor(process, run, hooks or TrainingHooks(), keep_checkpoint).follow()


def join_run(entry_module: str, launch: Launch, data_dir: Path, run_folder: Path) -> None:
    """Run this machine's ranks of a run whose node 0 is elsewhere (`launch.node_rank` > 0), until it ends;
    `RankFailedError` when they fail. Its output goes to `run_folder/torchrun.log`."""
    if launch.node_rank < 1:
        raise ValueError("node 0 starts the run; a machine joining it has node_rank > 0")
    run = RunFolder(run_folder).fresh()
    process = start(launch, run.failures, entry_module, rank_args(data_dir, None, PROCESS_GROUP_TIMEOUT_S), run.log)
    try:
        returncode = process.wait()
    finally:
        _end(process)
    if returncode != 0:
        raise RankFailedError(describe_failures(run.failures, run.log, returncode))


class _Supervisor:
    """Follows a run's ranks from its starter: events to hooks, stop requests to the ranks, failures to errors."""

    def __init__(
        self,
        process: subprocess.Popen[bytes],
        run: RunFolder,
        hooks: TrainingHooks,
        keep_checkpoint: Callable[[int, Path], object] | None,
    ) -> None:
        self.process, self.run, self.hooks, self.keep = process, run, hooks, keep_checkpoint
        self.events = EventTail(run.events)
        self.summary: dict[str, Any] | None = None
        self.stop_checkpoint: Path | None = None
        self.trained = False  # the last step is taken: rank 0 saves and evaluates, stopping no more

    def follow(self) -> dict[str, Any]:
        try:
            while self.process.poll() is None:
                self._read_events()
                if not self.trained:
                    self.hooks.check(self._checkpoint_on_stop)
                time.sleep(POLL_S)
            self._read_events()
        finally:
            if self.process.poll() is None:
                self._request_stop(checkpoint=False)
                _end(self.process, STOP_GRACE_S)
        if self.process.returncode != 0:
            raise RankFailedError(describe_failures(self.run.failures, self.run.log, self.process.returncode))
        if self.summary is None:
            raise RankFailedError(f"the ranks ended without a result (output in {self.run.log})")
        return self.summary

    def _read_events(self) -> None:
        for event in self.events:
            if "metrics" in event:
                self.hooks.on_metrics(int(event["step"]), event["metrics"])
            elif "log" in event:
                self.hooks.log(str(event["log"]))
            elif "checkpoint" in event:
                path = self.run.path / event["checkpoint"]
                if event.get("on_stop"):
                    self.stop_checkpoint = path
                elif self.keep is not None:
                    self.keep(int(event["step"]), path)
            elif "trained" in event:
                self.trained = True
            elif "summary" in event:
                self.summary = event["summary"]

    def _request_stop(self, checkpoint: bool) -> None:
        if not self.run.stop.exists():
            atomic_write_json(self.run.stop, {"checkpoint": checkpoint})

    def _checkpoint_on_stop(self) -> dict[str, Any]:
        """The state to keep when the run must stop and resume later: rank 0 checkpoints at its next step."""
        self._request_stop(checkpoint=True)
        deadline = time.monotonic() + STOP_GRACE_S
        while self.stop_checkpoint is None and self.process.poll() is None and time.monotonic() < deadline:
            time.sleep(POLL_S)
            self._read_events()
        self._read_events()
        if self.stop_checkpoint is None:
            raise RankFailedError(f"the ranks did not checkpoint within {STOP_GRACE_S:.0f} s of the stop request")
        state = read_checkpoint(self.stop_checkpoint)
        self.stop_checkpoint.unlink(missing_ok=True)
        return state


def _end(process: subprocess.Popen[bytes], grace_s: float = 10.0) -> None:
    """Wait up to `grace_s` for the ranks to end, then terminate torchrun (which stops them), then kill it."""
    for signal_it in (None, process.terminate, process.kill):
        if signal_it is not None:
            signal_it()
        try:
            process.wait(timeout=grace_s)
            return
        except subprocess.TimeoutExpired:
            continue
