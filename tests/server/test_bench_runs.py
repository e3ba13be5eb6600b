"""Benchmark runs are kept with their figures and served for the dashboard's Benchmarks page."""

from __future__ import annotations

from fastapi.testclient import TestClient

from server.db.engine import Database
from server.services import bench_runs

SIM_FIGURES = {
    "bench": "sim",
    "command": "vmc bench sim --task push_box --episodes 2",
    "machine_reference_ms": {"start": 14.2, "end": 15.0},
    "modes": [{"cameras": "none", "real_time_factor": 3.5, "recording": False}],
    "target_1x_met": True,
}


def test_a_run_is_served_with_every_number_by_its_path(client: TestClient, app_db: Database) -> None:
    with app_db.write() as s:
        first = bench_runs.record(s, "sim", SIM_FIGURES, "abc1234").id
        bench_runs.record(s, "queue", {"sqlite": [{"workers": 1, "jobs_per_second": 120.5}]}, "abc1234")
        last = bench_runs.record(s, "sim", {**SIM_FIGURES, "modes": [{"real_time_factor": 4.0}]}, "def5678").id

    page = client.get("/api/v1/bench-runs", params={"name": "sim"}).json()
    assert page["count"] == 2
    assert [r["id"] for r in page["data"]] == [last, first]  # newest first
    run = page["data"][1]
    assert run["commit"] == "abc1234" and run["figures"] == SIM_FIGURES
    # Numbers by path, list items by index; strings and booleans describe the run and are not figures.
    assert run["numbers"] == {
        "machine_reference_ms.start": 14.2,
        "machine_reference_ms.end": 15.0,
        "modes.0.real_time_factor": 3.5,
    }
    assert client.get("/api/v1/bench-runs").json()["count"] == 3


def test_a_bad_filter_names_its_query_parameter(client: TestClient) -> None:
    response = client.get("/api/v1/bench-runs", params={"name": "a\x00b"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["query", "name"]
