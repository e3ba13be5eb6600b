"""Queue throughput: jobs claimed (and completed) per second by 1 and 4 worker processes, claim latency.

Each worker process loops `claim_next` + `finish` until the queue is empty, so the figure is the queue's own
cost, not a handler's. Runs on a fresh SQLite file, and on PostgreSQL (in a private schema) when
VMC_DATABASE_URL points at one.
"""

from __future__ import annotations

import multiprocessing as mp
import platform
import statistics
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sqlalchemy import create_engine, insert, text

from server.db.engine import Database
from server.db.migrate import upgrade
from server.db.models import Job, JobStatus
from server.queue import leases
from server.settings import Settings


def _drain(url: str, worker_id: str, start: Any, out: Any) -> None:
    db = Database.from_url(url)
    latencies: list[float] = []
    start.wait()  # every worker imported and connected: they begin together
    began = time.perf_counter()
    while True:
        t0 = time.perf_counter()
        claimed = leases.claim_next(db, worker_id, lease_seconds=60)
        latencies.append(time.perf_counter() - t0)
        if claimed is None:
            break
        leases.finish(db, claimed.id, worker_id, JobStatus.succeeded, result={})
    out.put((worker_id, began, time.perf_counter(), latencies[:-1]))


def _run(url: str, jobs: int, workers: int) -> dict[str, Any]:
    db = Database.from_url(url)
    upgrade(db.engine)
    with db.write() as s:
        s.execute(text("DELETE FROM jobs"))
        s.execute(insert(Job), [{"kind": "count", "config": {"steps": 0}, "message": "queued"}] * jobs)
    ctx = mp.get_context("spawn")
    out, start = ctx.Queue(), ctx.Barrier(workers, timeout=600)
    procs = [ctx.Process(target=_drain, args=(url, f"bench-{i}", start, out)) for i in range(workers)]
    for p in procs:
        p.start()
    results = [out.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    began = min(r[1] for r in results)
    ended = max(r[2] for r in results)
    latencies = [lat for r in results for lat in r[3]]
    claimed = len(latencies)
    return {
        "workers": workers,
        "jobs": jobs,
        "claimed": claimed,
        "jobs_per_second": round(claimed / (ended - began), 1),
        "median_claim_latency_ms": round(statistics.median(latencies) * 1000, 3),
        "p95_claim_latency_ms": round(statistics.quantiles(latencies, n=20)[-1] * 1000, 3),
    }


def _postgres_schema_url(base: str) -> tuple[str, str]:
    schema = f"vmc_bench_{uuid.uuid4().hex[:8]}"
    with create_engine(base).begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    sep = "&" if "?" in base else "?"
    return f"{base}{sep}options={quote(f'-csearch_path={schema}')}", schema


def bench_queue(settings: Settings, jobs: int = 200) -> dict[str, Any]:
    """Figures for 1 and 4 workers on SQLite, and on PostgreSQL when configured."""
    report: dict[str, Any] = {
        "bench": "queue",
        "command": f"vmc bench queue --jobs {jobs}",
        "machine": {"cpus": mp.cpu_count(), "python": platform.python_version()},
        "sqlite": [],
    }
    with tempfile.TemporaryDirectory(prefix="vmc-bench-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        report["sqlite"] = [_run(url, jobs, n) for n in (1, 4)]
    if settings.database_url and settings.database_url.startswith("postgresql"):
        url, schema = _postgres_schema_url(settings.database_url)
        try:
            report["postgresql"] = [_run(url, jobs, n) for n in (1, 4)]
        finally:
            with create_engine(settings.database_url).begin() as conn:
                conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
    for backend in ("sqlite", "postgresql"):
        runs = report.get(backend)
        if runs:
            report[f"{backend}_speedup_4_vs_1"] = round(runs[1]["jobs_per_second"] / runs[0]["jobs_per_second"], 2)
    return report
