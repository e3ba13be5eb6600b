"""The web dashboard in a real browser, served by a real `vmc serve`: tasks, workers, the job launcher, episodes,
the success map and the rollout replay, and the token rules. Every test saves a screenshot of each page it visits."""

from __future__ import annotations

import json
import re
from pathlib import Path

import httpx
from playwright.sync_api import Page, expect

from tests.browser.conftest import EvaluatedServer, LiveServer, screenshot, start_server, stop_server

PAPER_TASKS = ("reach_t", "reach_tr", "push_box", "push_plate")


def test_dashboard_lists_the_four_tasks(live_server: LiveServer, page: Page, screenshot_dir: Path) -> None:
    page.goto(live_server.base + "/")
    names = page.locator("#tasks-body tr > td:first-child")
    for name in PAPER_TASKS:
        expect(names.filter(has_text=re.compile(f"^{name}$"))).to_have_count(1)
    screenshot(page, screenshot_dir, "dashboard-tasks")

    page.click("nav a[data-page='workers']")  # the one worker `vmc serve` started, and what it offers
    worker = page.locator("#workers-body tr[data-state='running']")
    expect(worker).to_have_count(1)
    expect(worker).to_contain_text("render")
    expect(page.locator("#no-waiting-jobs")).to_be_visible()
    screenshot(page, screenshot_dir, "dashboard-workers")


def test_launcher_queues_a_job_and_shows_it_finish(live_server: LiveServer, page: Page, screenshot_dir: Path) -> None:
    page.goto(live_server.base + "/#/launch")
    page.select_option("#job-kind", "count")
    expect(page.locator("#field-steps")).to_have_value("10")  # the config model's default, from its schema
    page.fill("#field-steps", "6")
    page.fill("#field-step_seconds", "0.2")
    screenshot(page, screenshot_dir, "launcher-count")
    page.click("#launch-submit")
    expect(page).to_have_url(re.compile(r"#/jobs/\d+$"))
    expect(page.locator("#job h2")).to_contain_text("succeeded", timeout=60_000)
    expect(page.locator("#job-config")).to_contain_text('"steps": 6')
    expect(page.locator("#job-metrics .chart[data-series='count']")).to_have_attribute("data-last-x", "5")
    expect(page.locator("#job-log")).to_contain_text("succeeded")
    expect(page.locator("#job-lineage li")).to_have_count(1)
    screenshot(page, screenshot_dir, "job-finished")

    page.click("text=← all jobs")
    row = page.locator("#jobs-body tr").first
    expect(row).to_have_attribute("data-status", "succeeded")
    screenshot(page, screenshot_dir, "jobs-list")


# kind -> (one of its own fields, the value to give its input as JSON, or "check" for a checkbox).
REPRESENTATION_INPUTS: dict[str, tuple[str, str] | None] = {
    "gt_3d": None,
    "gt_2d": None,
    "dd_2d": ("descriptor_mode", '"fixed"'),
    "dd_3d": ("eta", "0.3"),
    "ae": ("ae_masked", "check"),
    "e2e": ("keypoints", "8"),
    "e2e_resnet34": ("image_size", "[64, 48]"),
}


def test_launcher_queues_a_train_policy_job_of_each_representation(
    live_server: LiveServer, page: Page, screenshot_dir: Path
) -> None:
    """The representation is a choice of kinds, each showing only its own fields; the job stores the kind and what
    was changed (and the preset's values), nested. The jobs wait behind a gate: without demonstrations they would
    fail."""
    from ml.policies.representation_configs import KINDS

    body = {"kind": "count", "config": {"steps": 100_000, "step_seconds": 0.05}}
    gate = httpx.post(f"{live_server.base}/api/v1/jobs", json=body, timeout=10).json()["id"]
    for kind, change in REPRESENTATION_INPUTS.items():
        page.goto(live_server.base + "/#/launch?kind=train_policy")
        expect(page.locator("#field-representation")).to_have_value('"dd_2d"')  # the default kind
        page.select_option("#field-representation", f'"{kind}"')
        inputs = page.locator("#field-representation-fields [id^='field-representation-']")
        own = {f"field-representation-{name}" for name in KINDS[kind].model_fields if name != "kind"}
        expect(inputs).to_have_count(len(own))
        assert {inputs.nth(i).get_attribute("id") for i in range(len(own))} == own
        if change is not None:
            name, value = change
            target = f"#field-representation-{name}"
            if value == "check":
                page.check(target)
            elif value.startswith('"'):
                page.select_option(target, value)
            else:
                page.fill(target, value)
        page.fill("#field-steps", "100")
        page.fill("#job-depends-on", str(gate))
        if kind == "dd_3d":
            screenshot(page, screenshot_dir, "launcher-train-policy-dd_3d")
        page.click("#launch-submit")
        expect(page).to_have_url(re.compile(r"#/jobs/\d+$"))
        job_id = int(page.url.rsplit("/", 1)[-1])
        expect(page.locator("#job-config")).to_be_visible()  # the job page, before the next launch
        stored = httpx.get(f"{live_server.base}/api/v1/jobs/{job_id}", timeout=10).json()["config"]
        rep = stored["representation"]
        assert rep["kind"] == kind and set(rep) == set(KINDS[kind].model_fields) and stored["steps"] == 100
        if change is not None:
            name, value = change
            assert rep[name] == (True if value == "check" else json.loads(value)), (kind, rep)
        if kind == "dd_3d":  # the job page marks the representation's fields the preset decides
            eta = page.locator("#job-config tr[data-field='representation.eta']")
            expect(eta).to_have_attribute("data-preset", "differs")
            erosion = page.locator("#job-config tr[data-field='representation.reference_erosion']")
            expect(erosion).to_have_attribute("data-preset", "from-preset")
            screenshot(page, screenshot_dir, "job-config-representation")
    httpx.post(f"{live_server.base}/api/v1/jobs/{gate}/cancel", timeout=10)


def test_launcher_shows_the_servers_validation_error(live_server: LiveServer, page: Page, screenshot_dir: Path) -> None:
    page.goto(live_server.base + "/#/launch")
    page.select_option("#job-kind", "generate_demos")
    expect(page.locator("#field-episodes")).to_have_attribute("min", "1")  # the browser checks the bounds
    page.fill("#field-resolution", "[160]")  # the server checks the rest
    page.click("#launch-submit")
    expect(page.locator("#launch-message .error")).to_contain_text("config.resolution")
    screenshot(page, screenshot_dir, "launcher-error")


def test_episodes_show_thumbnails_filter_label_and_discard(
    evaluated_server: EvaluatedServer, page: Page, screenshot_dir: Path
) -> None:
    base = evaluated_server.server.base
    first, second = evaluated_server.demo_episode_ids
    page.goto(base + "/#/episodes")
    cards = page.locator("#episodes-list article")
    expect(cards).to_have_count(4)  # two demonstrations and two recorded rollouts
    thumb = page.locator(f"article[data-episode-id='{first}'] img.thumb")
    expect(thumb).to_be_visible()
    page.wait_for_function("img => img.complete && img.naturalWidth === 160", arg=thumb.element_handle())
    screenshot(page, screenshot_dir, "episodes-all")

    page.select_option("#filter-source", "expert")
    expect(cards).to_have_count(2)
    page.select_option("#filter-split", "test")
    expect(cards).to_have_count(0)
    page.select_option("#filter-split", "train")
    expect(cards).to_have_count(2)
    screenshot(page, screenshot_dir, "episodes-filtered")

    card = page.locator(f"article[data-episode-id='{second}']")
    card.locator("button.label-failure").click()
    expect(card.locator(".label")).to_have_text("failure")
    card.locator("button.discard").click()
    expect(card.locator(".status")).to_have_text("discarded")
    page.select_option("#filter-status", "discarded")
    expect(cards).to_have_count(1)
    screenshot(page, screenshot_dir, "episodes-discarded")
    row = httpx.get(f"{base}/api/v1/episodes/{second}").json()
    assert row["status"] == "discarded" and row["success"] is False

    page.goto(base + f"/#/episodes/{first}/replay")
    frame = page.locator("canvas.frame[data-camera='left']")
    expect(frame).to_have_attribute("data-frame", "0")
    page.locator("#replay-slider").fill("5")
    expect(frame).to_have_attribute("data-frame", "5")
    screenshot(page, screenshot_dir, "episode-replay")


def test_success_map_hover_and_click_opens_the_replay(
    evaluated_server: EvaluatedServer, page: Page, screenshot_dir: Path
) -> None:
    base = evaluated_server.server.base
    page.goto(base + "/#/evaluations")
    rows = page.locator("#comparison-body tr")
    expect(rows).to_have_count(1)
    expect(rows.first).to_contain_text("gt_2d/mlp")
    expect(rows.first).to_contain_text("/2")
    screenshot(page, screenshot_dir, "evaluations-comparison")

    rows.first.locator("a").first.click()
    points = page.locator("#success-map circle.point")
    expect(points).to_have_count(2)
    expect(page.locator("#success-map path.train")).to_have_count(1)  # one training episode, one held out
    points.first.hover()
    tooltip = page.locator("#map-tooltip")
    expect(tooltip).to_be_visible()
    expect(tooltip).to_contain_text("rollout 0")
    expect(tooltip).to_contain_text("yaw")
    expect(tooltip).to_contain_text("error")
    screenshot(page, screenshot_dir, "success-map-hover")

    points.first.click()
    rollout_episode = evaluated_server.rollout_episode_ids[0]
    expect(page).to_have_url(re.compile(rf"#/episodes/{rollout_episode}/replay/{evaluated_server.evaluation_id}$"))
    info = page.locator("#replay-info")
    expect(info).to_contain_text("configuration")
    expect(info).to_contain_text("translation error")
    expect(info).to_contain_text("recorded")  # the policy keypoints
    expect(page.locator("#replay-policy")).to_have_attribute("href", re.compile(r"^/api/v1/artifacts/\d+/download$"))
    expect(info).not_to_contain_text(str(evaluated_server.server.data_dir.resolve()))  # no server path
    canvas = page.locator("canvas.frame").first
    expect(canvas).not_to_have_attribute("data-keypoints", "0")  # the gt_2d policy's 16 points, drawn
    page.locator("#replay-slider").fill("20")
    expect(canvas).to_have_attribute("data-frame", "20")
    screenshot(page, screenshot_dir, "rollout-replay")


def test_pages_need_the_token_when_one_is_set(tmp_path: Path, page: Page, screenshot_dir: Path) -> None:
    server = start_server(tmp_path, env_extra={"VMC_API_TOKEN": "s3cret-token"})
    try:
        response = page.goto(server.base + "/")
        assert response is not None and response.status == 401
        expect(page.locator("#token-required")).to_have_text("Token required")
        screenshot(page, screenshot_dir, "token-required")

        page.goto(server.base + "/?token=s3cret-token")
        expect(page).to_have_url(server.base + "/")  # the token leaves the address bar
        names = page.locator("#tasks-body tr > td:first-child")
        expect(names).to_have_count(len(PAPER_TASKS))
        screenshot(page, screenshot_dir, "token-accepted")
    finally:
        stop_server(server)
