"""torchrun for the project's multi-process training: the command that starts the ranks, and a failure that says
which rank died.

`python -m ml.launch --failures FILE [--parent-pid PID] TORCHRUN-ARGUMENTS` is torchrun (`torch.distributed.run`'s
own parser and launcher, with `--max-restarts 0`): its elastic agent starts the ranks, notices one that dies and
stops the others. The agent's `ChildFailedError` is written to FILE as JSON (each failed rank: its exit code or
signal, pid, host and error message), which `describe_failures` turns into one line for the caller. With
`--parent-pid` the agent ends (stopping its ranks) when that process is gone, so no rank outlives the job that
started it.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.atomic_io import atomic_write_json

PR_SET_PDEATHSIG = 1  # prctl(2): the signal this process gets when its parent exits
STOPPED_BY_AGENT = -signal.SIGTERM  # the exit of a rank the agent stopped after another one failed


@dataclass(frozen=True)
class Launch:
    """How many processes on how many machines, and this machine's place among them (torchrun's flags)."""

    nproc_per_node: int = 1
    nnodes: int = 1
    node_rank: int = 0
    master_addr: str | None = None
    master_port: int = 29500

    @property
    def world_size(self) -> int:
        return self.nproc_per_node * self.nnodes

    def torchrun_args(self) -> list[str]:
        """torchrun's arguments: one machine rendezvous on a free local port (--standalone), several at
        master_addr:master_port (the static rendezvous, node 0 hosting it); no restarts."""
        common = ["--nproc-per-node", str(self.nproc_per_node), "--max-restarts", "0"]
        if self.nnodes == 1:
            return ["--standalone", *common]
        if self.master_addr is None:
            raise ValueError(f"{self.nnodes} machines need master_addr, the address of node 0")
        placement = ["--nnodes", str(self.nnodes), "--node-rank", str(self.node_rank)]
        return [*placement, "--master-addr", self.master_addr, "--master-port", str(self.master_port), *common]


def launch_command(launch: Launch, failures: Path, module: str, module_args: Sequence[str]) -> list[str]:
    """The command that starts this machine's ranks of `module` (`python -m module module_args` each)."""
    ours = ["--failures", str(failures), "--parent-pid", str(os.getpid())]
    return [sys.executable, "-m", "ml.launch", *ours, *launch.torchrun_args(), "-m", module, *module_args]


def launch_environment(launch: Launch) -> dict[str, str]:
    """The ranks' environment: this one, with the cores shared among this machine's ranks for torch's intra-op
    threads (an OMP_NUM_THREADS already set is kept)."""
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // launch.nproc_per_node)))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start(
    launch: Launch, failures: Path, module: str, module_args: Sequence[str], log: Path
) -> subprocess.Popen[bytes]:
    """Start this machine's ranks; torchrun's and the ranks' output go to `log` (appended)."""
    failures.unlink(missing_ok=True)
    command = launch_command(launch, failures, module, module_args)
    with open(log, "ab") as out:
        return subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=launch_environment(launch))


def describe_failures(failures: Path, log: Path, returncode: int) -> str:
    """One line on why the ranks failed: the rank that died first (its exit code or signal, host, pid, error),
    then the others, and where the full output is."""
    try:
        found: list[dict[str, Any]] = json.loads(failures.read_text())["failures"]
    except (OSError, ValueError, KeyError):
        return f"torchrun exited with code {returncode} before any rank failed (see {log})"
    # The agent stops the others with SIGTERM once one fails; the rank that died on its own is the cause.
    found.sort(key=lambda f: (f["exitcode"] == STOPPED_BY_AGENT, f["order"]))
    first, others = found[0], found[1:]
    text = (
        f"rank {first['rank']} {_how(first)} (local rank {first['local_rank']} on {first['host']}, pid {first['pid']})"
    )
    if first.get("message"):
        text += f": {first['message']}"
    if others:
        text += "; then " + ", ".join(f"rank {f['rank']} {_how(f)}" for f in others)
    return f"{text}. torchrun stopped the run (max_restarts 0); output in {log}"


def _how(failure: dict[str, Any]) -> str:
    if failure["exitcode"] == STOPPED_BY_AGENT:
        return "was stopped (SIGTERM)"
    if failure["signal"]:
        return f"died from signal {failure['signal']}"
    return f"exited with code {failure['exitcode']}"


def _error_message(failure: Any) -> str:
    """The rank's own error (from its error file, written by `@record` on its main), else nothing."""
    message = failure.message
    if isinstance(message, dict):
        message = message.get("message", "")
    text = str(message or "")
    return "" if text.startswith("To enable traceback") or text.startswith("Signal ") else text.strip()[-2000:]


def _failures_json(error: Any) -> dict[str, Any]:
    """A ChildFailedError's failed ranks, in the order torch lists them (its first observed failure first)."""
    first, _ = error.get_first_failure()
    ranks = sorted(error.failures, key=lambda r: (r != first, list(error.failures).index(r)))
    host = socket.gethostname()
    rows = []
    for order, rank in enumerate(ranks):
        f = error.failures[rank]
        name = f.signal_name()
        rows.append(
            {
                "rank": rank,
                "local_rank": f.local_rank,
                "pid": f.pid,
                "exitcode": f.exitcode,
                "signal": None if name == "<N/A>" else name,
                "host": host,
                "message": _error_message(f),
                "order": order,
            }
        )
    return {"failures": rows}


def _follow_parent(parent_pid: int | None) -> None:
    """End with SIGTERM when `parent_pid` exits (Linux; torchrun's agent then stops its ranks)."""
    if parent_pid is None or not sys.platform.startswith("linux"):
        return
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent_pid:  # gone before the request above was made
        sys.exit(1)


def main(argv: Sequence[str] | None = None) -> int:
    """torchrun, writing its failed ranks to --failures."""
    parser = argparse.ArgumentParser(
        prog="python -m ml.launch", description=__doc__.split("\n\n")[0], allow_abbrev=False
    )
    parser.add_argument("--failures", type=Path, required=True, help="where to write failed ranks (JSON)")
    parser.add_argument("--parent-pid", type=int, help="end when this process is gone")
    ours, torchrun_argv = parser.parse_known_args(argv)
    _follow_parent(ours.parent_pid)
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import parse_args, run

    try:
        run(parse_args(torchrun_argv))
    except ChildFailedError as error:
        atomic_write_json(ours.failures, _failures_json(error))
        print(error.format_msg(), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
