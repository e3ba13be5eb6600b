"""`vmc serve` starts the viser app as a child; its crash leaves the API up and it is started again."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest

from tests.browser.conftest import start_server, stop_server
from tests.server.test_serve import children_of, free_port

pytestmark = pytest.mark.slow


def viser_child(serve_pid: int) -> int | None:
    for pid in children_of(serve_pid):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except (FileNotFoundError, ProcessLookupError):  # the child exited after it was listed
            continue
        if b"viser" in cmdline:
            return pid
    return None


def viser_answers(url: str) -> bool:
    try:
        return httpx.get(url, timeout=2).status_code == 200
    except httpx.TransportError:
        return False


def wait_for(check: Callable[[], bool], what: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.3)


def test_a_crashed_viser_app_leaves_the_api_up_and_comes_back(tmp_path: Path) -> None:
    port = free_port()
    server = start_server(tmp_path, env_extra={"VMC_VISER_PORT": str(port)})
    try:
        url = httpx.get(f"{server.base}/api/v1/health").json()["viser_url"]
        assert url == f"http://127.0.0.1:{port}/"
        wait_for(lambda: viser_answers(url), "the viser app")
        first = viser_child(server.process.pid)
        assert first is not None
        os.kill(first, signal.SIGKILL)
        assert httpx.get(f"{server.base}/api/v1/health").status_code == 200
        assert httpx.get(f"{server.base}/api/v1/tasks").json()["count"] == 4
        wait_for(lambda: viser_child(server.process.pid) not in (None, first), "a new viser app")
        wait_for(lambda: viser_answers(url), "the restarted viser app")
    finally:
        stop_server(server)
    assert server.process.returncode == 0
    assert viser_child(server.process.pid) is None


def test_no_viser_starts_none(tmp_path: Path) -> None:
    server = start_server(tmp_path, extra_args=["--no-viser"])
    try:
        assert httpx.get(f"{server.base}/api/v1/health").json()["viser_url"] is None
        time.sleep(1)
        assert viser_child(server.process.pid) is None
    finally:
        stop_server(server)
