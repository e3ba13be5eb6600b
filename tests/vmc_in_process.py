"""`vmc ...` run inside the test process: the command line as a user types it, without paying the imports of a new
interpreter (seconds per call). Its workers run in this process too; tests that check process isolation start
real `vmc worker` processes instead."""

from __future__ import annotations

import contextlib
import io
import os
import signal
from dataclasses import dataclass

import torch

from server.settings import Settings


@dataclass(frozen=True)
class Ran:
    """What a `vmc` command gave, as `subprocess.run(..., capture_output=True, text=True)` would."""

    returncode: int
    stdout: str
    stderr: str


def vmc(settings: Settings, *args: str) -> Ran:
    """`vmc <args> --data-dir ... --database-url ...` for `settings`; process-wide state is put back after."""
    from server.cli.main import main

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    threads, omp = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    out, err = io.StringIO(), io.StringIO()
    argv = [*args, "--data-dir", str(settings.data_dir), "--database-url", settings.resolved_database_url]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse and the commands' own refusals
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
                if isinstance(exc.code, str):
                    err.write(exc.code)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        torch.set_num_threads(threads)
        if omp is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = omp
    return Ran(code, out.getvalue(), err.getvalue())
