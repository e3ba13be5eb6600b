"""`vmc serve` starts the viser app as a child; its crash leaves the API up and it is started again; a child that
keeps failing at start is given up, and /health says so instead of naming its address."""

from __future__ import annotations

import os
import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.settings import Settings
from server.viser_app.process import ViserProcess, supervised_viser
from tests.browser.conftest import start_server, stop_server
from tests.server.test_serve import children_of, free_port
from tests.waiting import wait_for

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


def test_a_crashed_viser_app_leaves_the_api_up_and_comes_back(tmp_path: Path) -> None:
    port = free_port()
    server = start_server(tmp_path, env_extra={"VMC_VISER_PORT": str(port)}, viser=True)
    try:
        body = httpx.get(f"{server.base}/api/v1/health").json()
        url = body["viser_url"]
        assert url == f"http://127.0.0.1:{port}/" and body["viser"]["status"] == "running"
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
    server = start_server(tmp_path, viser=False)  # vmc serve --no-viser
    try:
        body = httpx.get(f"{server.base}/api/v1/health").json()
        assert body["viser_url"] is None and body["viser"]["status"] == "off"
        time.sleep(1)
        assert viser_child(server.process.pid) is None
    finally:
        stop_server(server)


@pytest.fixture
def taken_port() -> Iterator[int]:
    """A loopback port someone else listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield int(s.getsockname()[1])


def test_health_names_no_viser_url_while_the_viser_app_is_down(tmp_path: Path, taken_port: int) -> None:
    server = start_server(tmp_path, env_extra={"VMC_VISER_PORT": str(taken_port)}, viser=True)
    try:
        seen: list[dict[str, Any]] = []

        def down() -> bool:  # one answer is checked whole: between two, the supervisor may start the app again
            seen.append(httpx.get(f"{server.base}/api/v1/health").json())
            return bool(seen[-1]["viser"]["status"] != "running")

        wait_for(down, "the viser app to fail")
        body = seen[-1]
        assert body["viser_url"] is None
        assert body["viser"]["status"] in ("restarting", "failed")
        assert f"viser port {taken_port}" in body["viser"]["error"] and "is taken" in body["viser"]["error"]
    finally:
        stop_server(server)


def test_a_viser_app_that_keeps_failing_at_start_is_given_up(tmp_path: Path, taken_port: int) -> None:
    settings = Settings(data_dir=tmp_path / "data", viser_port=taken_port)
    viser = ViserProcess(settings, restart_delay_s=0.1, max_start_failures=3)
    viser.start()
    try:
        wait_for(lambda: viser.state.status == "failed", "the supervisor to give up")
        assert viser.proc is not None and viser.proc.poll() is not None  # nothing is started again
        assert viser.state.restarts == 2
        assert viser.state.error is not None and "gave up after 3 tries" in viser.state.error
        assert "is taken" in viser.state.error
        with TestClient(create_app(settings)) as client:
            body = client.get("/api/v1/health").json()
        assert body["viser_url"] is None
        assert body["viser"] == {"status": "failed", "error": viser.state.error, "restarts": 2, "robot_fault": None}
    finally:
        viser.stop()
    assert supervised_viser() is None
