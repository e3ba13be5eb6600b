"""Metrics served for plotting: every name over the whole run, downsampled on the server so that spikes stay
visible and the curve ends at the run's last step, whatever the number of rows."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from server.db.engine import Database
from server.db.models import Metric
from server.jobs.catalogue import BUILTIN
from server.queue.worker import Worker
from server.schemas.common import MAX_PAGE
from server.settings import Settings

pytestmark = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


def _job(client: TestClient, steps: int) -> int:
    body = {"kind": "count", "config": {"steps": steps, "checkpoint_every": 1_000_000}}
    response = client.post("/api/v1/jobs", json=body)
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def test_the_curve_of_a_run_longer_than_a_page_reaches_its_last_step(client: TestClient, settings: Settings) -> None:
    db: Database = client.app.state.db  # type: ignore[attr-defined]
    steps = MAX_PAGE * 2 + 200  # more rows than one page of /metrics holds
    job_id = _job(client, steps)
    assert Worker(settings, db, BUILTIN).run_one(job_id)
    paged = client.get(f"/api/v1/jobs/{job_id}/metrics", params={"limit": MAX_PAGE}).json()
    assert paged["count"] == steps and paged["data"][-1]["step"] == MAX_PAGE - 1  # one page stops short

    names = client.get(f"/api/v1/jobs/{job_id}/metrics/names").json()
    assert names == {"data": [{"name": "count", "count": steps, "first_step": 0, "last_step": steps - 1}], "count": 1}
    series = client.get(f"/api/v1/jobs/{job_id}/metrics/series", params={"name": "count", "points": 200}).json()
    assert series["count"] == steps and series["downsampled"] and len(series["steps"]) <= 200
    assert (series["steps"][0], series["values"][0]) == (0, 1.0)
    assert (series["steps"][-1], series["values"][-1]) == (steps - 1, float(steps))  # the last step, its value
    assert series["steps"] == sorted(series["steps"])

    whole = client.get(f"/api/v1/jobs/{job_id}/metrics/series", params={"name": "count", "points": steps}).json()
    assert not whole["downsampled"] and whole["steps"] == list(range(steps))  # few enough: every row


def test_downsampling_keeps_spikes_and_dips(client: TestClient) -> None:
    db: Database = client.app.state.db  # type: ignore[attr-defined]
    job_id = _job(client, 0)
    values = {step: 1.0 for step in range(6000)}
    values[2345], values[5001] = 50.0, -3.0  # one-step spike and dip, far narrower than a bucket
    with db.write() as s:
        s.add_all(Metric(job_id=job_id, step=step, name="loss", value=v) for step, v in values.items())
        s.add_all(Metric(job_id=job_id, step=step, name="held_out_loss", value=2.0) for step in range(0, 6000, 250))
    series = client.get(f"/api/v1/jobs/{job_id}/metrics/series", params={"name": "loss", "points": 100}).json()
    assert len(series["steps"]) <= 100 and series["count"] == 6000
    points = dict(zip(series["steps"], series["values"], strict=True))
    assert points[2345] == 50.0 and points[5001] == -3.0
    assert series["steps"][-1] == 5999
    names = client.get(f"/api/v1/jobs/{job_id}/metrics/names").json()["data"]
    assert [(n["name"], n["count"], n["last_step"]) for n in names] == [
        ("held_out_loss", 24, 5750),
        ("loss", 6000, 5999),
    ]


def test_series_errors_name_the_query_parameter(client: TestClient) -> None:
    job_id = _job(client, 0)
    url = f"/api/v1/jobs/{job_id}/metrics/series"
    missing = client.get(url)
    assert missing.status_code == 422 and missing.json()["detail"][0]["loc"] == ["query", "name"]
    few = client.get(url, params={"name": "loss", "points": 3})
    assert few.status_code == 422 and few.json()["detail"][0]["loc"] == ["query", "points"]
    assert client.get(url, params={"name": "loss", "points": 10**6}).status_code == 422
    none = client.get(url, params={"name": "nothing"}).json()
    assert none["count"] == 0 and none["steps"] == [] and none["last_step"] is None
    assert client.get("/api/v1/jobs/999999/metrics/series", params={"name": "loss"}).status_code == 404
    assert client.get("/api/v1/jobs/999999/metrics/names").status_code == 404
