"""`vmc serve` as a user starts it: a real HTTP server on the embedded default with a local worker."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_serve(tmp_path: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("VMC_")}
    env.update({"VMC_WORKER_POLL_SECONDS": "0.1", "VMC_WORKER_HEARTBEAT_SECONDS": "0.5"})
    env["VMC_VISER_PORT"] = str(free_port())  # never the default port a user's own `vmc serve` may hold
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--workers", "1"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while True:
        try:
            if httpx.get(f"{base}/api/v1/health", timeout=2).status_code == 200:
                return proc, base
        except httpx.TransportError:
            pass
        assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
        assert time.monotonic() < deadline, "server did not come up"
        time.sleep(0.2)


def children_of(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_serve_runs_api_pages_and_a_worker_on_the_embedded_default(tmp_path: Path) -> None:
    proc, base = start_serve(tmp_path)
    try:
        assert (tmp_path / "data" / "vmc.db").exists()
        page = httpx.get(f"{base}/")
        assert page.status_code == 200 and "Visuomotor Correspondence" in page.text
        assert httpx.get(f"{base}/app.js").status_code == 200
        assert httpx.get(f"{base}/api/v1/tasks").json()["count"] == 4

        job = httpx.post(f"{base}/api/v1/jobs", json={"kind": "count", "config": {"steps": 3}}).json()
        deadline = time.monotonic() + 90
        while (state := httpx.get(f"{base}/api/v1/jobs/{job['id']}").json())["status"] != "succeeded":
            assert state["status"] in ("queued", "running"), state
            assert time.monotonic() < deadline, state
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0


def test_workers_do_not_outlive_a_killed_server(tmp_path: Path) -> None:
    proc, _ = start_serve(tmp_path)
    workers = children_of(proc.pid)
    assert workers, "vmc serve started no worker"
    proc.kill()
    proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while any(Path(f"/proc/{pid}").exists() and "zombie" not in _state(pid) for pid in workers):
        assert time.monotonic() < deadline, "a worker outlived its server"
        time.sleep(0.2)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split("\n")[0].lower()
    except (OSError, IndexError):
        return "gone"
