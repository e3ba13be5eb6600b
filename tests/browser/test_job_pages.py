"""A job's page in a real browser against a real `vmc serve`: the whole loss curve of a long run (to its last step,
redrawn as it runs), the values under the pointer, the config as it runs, where a job ran its networks, and an
evaluate job's state while its shards wait and run."""

from __future__ import annotations

import re
import time
from pathlib import Path

import httpx
from playwright.sync_api import Page, expect

from tests.browser.conftest import EvaluatedServer, LiveServer, screenshot, wait_for_jobs


def _submit(base: str, kind: str, config: dict[str, object], priority: int = 0, after: list[int] | None = None) -> int:
    body = {"kind": kind, "config": config, "priority": priority, "depends_on": after or []}
    response = httpx.post(f"{base}/api/v1/jobs", json=body, timeout=10)
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def _job(base: str, job_id: int) -> dict[str, object]:
    return dict(httpx.get(f"{base}/api/v1/jobs/{job_id}", timeout=10).json())


def _wait_status(base: str, job_id: int, status: str, timeout_s: float = 300) -> None:
    deadline = time.monotonic() + timeout_s
    while _job(base, job_id)["status"] != status:
        assert time.monotonic() < deadline, f"job {job_id} never became {status}: {_job(base, job_id)}"
        time.sleep(0.2)


def _hover_right_end(page: Page, chart: str) -> None:
    """The pointer at the right end of the chart's plot area (where the last step is)."""
    box = page.locator(f"{chart} .u-over").bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] - 1, box["y"] + box["height"] / 2)


def test_a_long_run_is_drawn_to_its_last_step_with_values_under_the_pointer(
    live_server: LiveServer, page: Page, screenshot_dir: Path
) -> None:
    steps = 1200  # more metric rows than one page of /metrics (500)
    job_id = _submit(live_server.base, "count", {"steps": steps, "checkpoint_every": 1_000_000})
    wait_for_jobs(live_server.base, timeout_s=120)
    page.goto(live_server.base + f"/#/jobs/{job_id}")
    curve = page.locator("#metrics-count")
    expect(curve).to_have_attribute("data-last-x", str(steps - 1))
    caption = f"count: {steps} points, steps 0\N{EN DASH}{steps - 1}"  # all of them, not one page
    expect(page.locator("#job-metrics .chart-caption")).to_contain_text(caption)

    _hover_right_end(page, "#metrics-count")
    tooltip = curve.locator(".chart-tooltip")
    expect(tooltip).to_be_visible()
    expect(tooltip).to_contain_text(f"step {steps - 1}")
    expect(tooltip.locator("[data-series='count']")).to_contain_text(f"count {steps}")
    expect(curve.locator(".u-legend")).to_contain_text("count")
    screenshot(page, screenshot_dir, "job-curve-last-step")


def test_the_curve_is_redrawn_as_the_job_runs(live_server: LiveServer, page: Page, screenshot_dir: Path) -> None:
    job_id = _submit(live_server.base, "count", {"steps": 100_000, "step_seconds": 0.05, "checkpoint_every": 10**6})
    _wait_status(live_server.base, job_id, "running")
    page.goto(live_server.base + f"/#/jobs/{job_id}")
    curve = page.locator("#metrics-count")
    expect(curve).to_have_attribute("data-last-x", re.compile(r"^\d+$"))
    first = int(curve.get_attribute("data-last-x") or "0")
    page.wait_for_function(
        "([el, first]) => Number(el.dataset.lastX) > first + 5", arg=[curve.element_handle(), first]
    )  # new points arrived and were drawn, without reloading the page
    page.click("#job button.cancel")
    expect(page.locator("#job h2 .state")).to_have_attribute("data-state", "cancelled", timeout=60_000)
    last = httpx.get(f"{live_server.base}/api/v1/jobs/{job_id}/metrics/names", timeout=10).json()["data"][0]
    expect(curve).to_have_attribute("data-last-x", str(last["last_step"]))
    screenshot(page, screenshot_dir, "job-curve-redrawn")


def test_the_config_shows_the_presets_values_and_marks_what_differs(
    live_server: LiveServer, page: Page, screenshot_dir: Path
) -> None:
    gate = _submit(live_server.base, "count", {"steps": 100_000, "step_seconds": 0.05})
    job_id = _submit(live_server.base, "train_policy", {"steps": 100, "representation": "gt_2d"}, after=[gate])
    page.goto(live_server.base + f"/#/jobs/{job_id}")  # queued behind the gate: its config is what matters here
    steps = page.locator("#job-config tr[data-field='steps']")
    expect(steps).to_have_attribute("data-preset", "differs")
    expect(steps).to_contain_text("≠ cpu preset: 20000")
    batch = page.locator("#job-config tr[data-field='batch_size']")
    expect(batch).to_have_attribute("data-preset", "from-preset")
    expect(batch.locator("td").first).to_have_text("16")  # the preset's value, resolved when the job was queued
    expect(page.locator("#job-config-stored")).to_contain_text('"batch_size": 16')  # stored as it runs
    screenshot(page, screenshot_dir, "job-config-presets")
    httpx.post(f"{live_server.base}/api/v1/jobs/{gate}/cancel", timeout=10)


def test_an_evaluate_job_reads_as_its_shards_until_the_summary_is_done(
    evaluated_server: EvaluatedServer, page: Page, screenshot_dir: Path
) -> None:
    """One worker; long `count` jobs hold the shards queued (queued before them at the evaluation's priority, which
    its shards take), then the second shard while the first is done (at a higher one), so each state is on screen
    for as long as the test needs it."""
    base = evaluated_server.server.base
    jobs = httpx.get(f"{base}/api/v1/jobs", params={"kind": "train_policy"}, timeout=10).json()["data"]
    policy_job = int(jobs[0]["id"])
    page.goto(base + f"/#/jobs/{policy_job}")  # the training job says where it ran its networks
    expect(page.locator("#job-device")).to_have_text(re.compile(r"^device: (cpu|cuda:\d+) \(.+\)$"))
    hold: dict[str, object] = {"steps": 100_000, "step_seconds": 0.05, "checkpoint_every": 10**6}
    first_gate = _submit(base, "count", hold)
    _wait_status(base, first_gate, "running")
    evaluate = _submit(base, "evaluate", {"policy_job_id": policy_job, "rollouts": 2, "shards": 2}, priority=10)
    second_gate = _submit(base, "count", hold, priority=10)  # after the evaluation, before its shards
    httpx.post(f"{base}/api/v1/jobs/{first_gate}/cancel", timeout=10)
    _wait_status(base, evaluate, "succeeded")  # its own part: the evaluation row and the queued jobs

    page.goto(base + f"/#/jobs/{evaluate}")
    state = page.locator("#job h2 .state")
    expect(state).to_have_attribute("data-state", "queued", timeout=60_000)
    expect(state).to_contain_text("0/3 done, 3 queued")
    expect(page.locator("#job h2")).not_to_contain_text("succeeded")
    screenshot(page, screenshot_dir, "evaluate-shards-queued")
    page.goto(base + "/#/jobs")
    expect(page.locator(f"#jobs-body tr[data-job-id='{evaluate}']")).to_have_attribute("data-state", "queued")

    shards = _job(base, evaluate)["result"]["shard_job_ids"]  # type: ignore[index]
    httpx.post(f"{base}/api/v1/jobs/{second_gate}/cancel", timeout=10)
    _wait_status(base, shards[0], "running")
    third_gate = _submit(base, "count", hold, priority=11)  # taken before the second shard once the first is done
    _wait_status(base, shards[0], "succeeded")
    page.goto(base + f"/#/jobs/{evaluate}")
    expect(state).to_have_attribute("data-state", "running", timeout=60_000)
    expect(state).to_contain_text("1/3 done")
    screenshot(page, screenshot_dir, "evaluate-shards-running")

    httpx.post(f"{base}/api/v1/jobs/{third_gate}/cancel", timeout=10)
    expect(state).to_have_attribute("data-state", "succeeded", timeout=300_000)  # the page follows on its own
    summary = _job(base, int(_job(base, evaluate)["result"]["summary_job_id"]))  # type: ignore[index]
    assert summary["status"] == "succeeded"
    expect(page.locator("#job-work")).to_contain_text("3/3 done")
    screenshot(page, screenshot_dir, "evaluate-done")
