"""Polling for something a test waits on (a process, a page, a job), with a message that says what never came."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_for(
    check: Callable[[], object],
    what: str = "the condition",
    timeout_s: float = 120.0,
    poll_s: float = 0.05,
    shown: Callable[[], str] | None = None,
) -> None:
    """Poll `check` until it is true; AssertionError after `timeout_s`, saying what was waited for (and what the page
    showed, given `shown`)."""
    deadline = time.monotonic() + timeout_s
    while not check():
        if time.monotonic() > deadline:
            seen = f"; the page showed: {shown()!r}" if shown is not None else ""
            raise AssertionError(f"timed out waiting for {what}{seen}")
        time.sleep(poll_s)
