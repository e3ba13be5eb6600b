"""Real-browser fixtures: Debian's Chromium driven by Playwright, a real `vmc serve`, screenshots as artifacts.

Chromium comes from the `chromium` Debian package (`.ci/run` installs it); Playwright's own browser downloads do
not work here. Screenshots go to `test-artifacts/screenshots/` (or `$VMC_TEST_ARTIFACTS/screenshots/`).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Page, sync_playwright

from server.bench.browser import CHROMIUM, CHROMIUM_ARGS
from tests.server.test_serve import free_port

REPO = Path(__file__).resolve().parents[2]
ACTION_TIMEOUT_MS = 120_000


@pytest.fixture(scope="session")
def browser() -> Iterator[Browser]:
    """One headless Chromium for the whole session."""
    if not Path(CHROMIUM).is_file():
        pytest.fail(f"the browser tests need Chromium at {CHROMIUM}: apt-get install chromium (see .ci/run)")
    with sync_playwright() as pw:
        instance = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield instance
        instance.close()


VIEWPORT = {"width": 1280, "height": 900}
# The viser app's 3D view renders in software here, on the page's main thread: a smaller canvas leaves that thread
# free for the clicks a test makes (the teleop test took 196 s at 1280 x 900 and 113 s at this size, loaded).
VISER_VIEWPORT = {"width": 900, "height": 640}


def _open_page(browser: Browser, viewport: dict[str, int]) -> Iterator[Page]:
    """A fresh browser context and page; console errors fail the test.

    Actions wait up to ACTION_TIMEOUT_MS (Playwright's default is 30 s): on a loaded 2-core machine the software-
    rendered 3D view can hold the page's main thread for tens of seconds while a scene loads, and a click waits.
    """
    context = browser.new_context(viewport=viewport)  # type: ignore[arg-type]
    context.set_default_timeout(ACTION_TIMEOUT_MS)
    tab = context.new_page()
    errors: list[str] = []
    tab.on("pageerror", lambda exc: errors.append(str(exc)))
    yield tab
    context.close()
    assert not errors, f"the page raised: {errors}"


@pytest.fixture
def page(browser: Browser) -> Iterator[Page]:
    """A page for the dashboard and the explorer."""
    yield from _open_page(browser, VIEWPORT)


@pytest.fixture
def viser_page(browser: Browser) -> Iterator[Page]:
    """A page for the teleop app, its 3D view smaller."""
    yield from _open_page(browser, VISER_VIEWPORT)


@pytest.fixture(scope="session")
def screenshot_dir() -> Path:
    root = Path(os.environ.get("VMC_TEST_ARTIFACTS", REPO / "test-artifacts"))
    folder = root / "screenshots"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def screenshot(page: Page, folder: Path, name: str) -> Path:
    """Save a full-page screenshot as a test artifact."""
    path = folder / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


@dataclass
class LiveServer:
    base: str
    data_dir: Path
    process: subprocess.Popen[bytes]


def start_server(
    cwd: Path, extra_args: list[str] | None = None, env_extra: dict[str, str] | None = None, *, viser: bool = False
) -> LiveServer:
    """`vmc serve` on a free port in `cwd` (its data folder is `cwd/data`), with one local worker; the viser app
    only with `viser` (the dashboard's pages do not need it, and its start costs a Drake station's CPU)."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("VMC_")}
    env.update({"VMC_WORKER_POLL_SECONDS": "0.1", "VMC_WORKER_HEARTBEAT_SECONDS": "0.5"})
    env["VMC_VISER_PORT"] = str(free_port())  # never the default port a user's own `vmc serve` may hold
    env.update(env_extra or {})
    command = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--workers", "1"]
    if not viser:
        command.append("--no-viser")
    log = (cwd / "serve.log").open("wb")
    proc = subprocess.Popen(
        [*command, *(extra_args or [])],
        cwd=cwd,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        try:
            if httpx.get(f"{base}/api/v1/health", timeout=2, headers=_auth(env_extra)).status_code == 200:
                return LiveServer(base, cwd / "data", proc)
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"vmc serve did not come up:\n{(cwd / 'serve.log').read_text()[-4000:]}")
        time.sleep(0.2)


def _auth(env: dict[str, str] | None) -> dict[str, str]:
    token = (env or {}).get("VMC_API_TOKEN")
    return {"Authorization": f"Bearer {token}"} if token else {}


def stop_server(server: LiveServer) -> None:
    server.process.terminate()
    try:
        server.process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        server.process.kill()
        server.process.wait()


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    """A real `vmc serve` (API, pages, one worker) on the embedded SQLite default in a fresh folder."""
    server = start_server(tmp_path)
    yield server
    stop_server(server)


FINISHED = ("succeeded", "failed", "cancelled")


def wait_for_jobs(base: str, timeout_s: float, headers: dict[str, str] | None = None) -> list[dict[str, object]]:
    """Poll the API until every job has finished; returns them (newest first)."""
    deadline = time.monotonic() + timeout_s
    jobs: list[dict[str, object]] = []
    while time.monotonic() < deadline:
        jobs = httpx.get(f"{base}/api/v1/jobs", params={"limit": 500}, headers=headers, timeout=10).json()["data"]
        if jobs and all(j["status"] in FINISHED for j in jobs):
            return jobs
        time.sleep(0.5)
    raise AssertionError(f"jobs still running after {timeout_s} s: {[(j['id'], j['kind'], j['status']) for j in jobs]}")


@dataclass
class EvaluatedData:
    """A stopped server's data folder holding two recorded expert demonstrations, a policy trained on one, and its
    evaluation."""

    data_dir: Path
    demo_episode_ids: list[int]
    evaluation_id: int
    rollout_episode_ids: list[int]


@dataclass
class EvaluatedServer:
    """A live server on a copy of the evaluated data folder, its own for one test module."""

    server: LiveServer
    demo_episode_ids: list[int]
    evaluation_id: int
    rollout_episode_ids: list[int]


@pytest.fixture(scope="session")
def evaluated_data(tmp_path_factory: pytest.TempPathFactory) -> EvaluatedData:
    """Demonstrations -> policy -> evaluation the cheap way, as a user queues them: 2 expert episodes at 160x120,
    a gt_2d MLP trained for 40 steps on one (the other held out), 2 recorded rollouts (about 30 s of CPU), once for
    the session."""
    server = start_server(tmp_path_factory.mktemp("evaluated"))
    base = server.base + "/api/v1"

    def submit(kind: str, config: dict[str, object], after: list[int]) -> int:
        response = httpx.post(f"{base}/jobs", json={"kind": kind, "config": config, "depends_on": after}, timeout=10)
        assert response.status_code == 201, response.text
        return int(response.json()["id"])

    try:
        demos = submit(
            "generate_demos",
            {"task": "reach_tr", "episodes": 2, "seed": 3, "resolution": [160, 120], "hold_after_done_s": 0.5},
            [],
        )
        policy = submit(
            "train_policy",
            {"task": "reach_tr", "representation": "gt_2d", "steps": 40, "demos_job_id": demos, "held_out_episodes": 1},
            [demos],
        )
        submit("evaluate", {"policy_job_id": policy, "rollouts": 2, "shards": 1}, [policy])
        jobs = wait_for_jobs(server.base, timeout_s=600)
        assert all(j["status"] == "succeeded" for j in jobs), [(j["kind"], j["error"]) for j in jobs]
        evaluation = httpx.get(f"{base}/evaluations", timeout=10).json()["data"][0]
        rollouts = httpx.get(f"{base}/evaluations/{evaluation['id']}/rollouts", timeout=10).json()["data"]
        demos_job = next(j for j in jobs if j["kind"] == "generate_demos")
        demo_ids = [int(i) for i in demos_job["result"]["episode_ids"]]  # type: ignore[index]
    finally:
        stop_server(server)
    return EvaluatedData(server.data_dir, demo_ids, int(evaluation["id"]), [r["episode_id"] for r in rollouts])


@pytest.fixture(scope="module")
def evaluated_server(
    evaluated_data: EvaluatedData, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[EvaluatedServer]:
    """`vmc serve` on a copy of the evaluated data folder (database, store and installation marker move together,
    as a user moves an installation): each module starts from the same state, whatever another one changed."""
    cwd = tmp_path_factory.mktemp("evaluated_copy")
    shutil.copytree(evaluated_data.data_dir, cwd / "data")
    server = start_server(cwd)
    try:
        yield EvaluatedServer(
            server, evaluated_data.demo_episode_ids, evaluated_data.evaluation_id, evaluated_data.rollout_episode_ids
        )
    finally:
        stop_server(server)
