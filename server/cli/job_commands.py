"""`vmc jobs submit | list | show | cancel`: the queue by hand."""

from __future__ import annotations

import argparse
from typing import Any

from server.cli.common import add_config_flags, add_group, add_verb, config_from, open_db, print_json, settings_from


def cmd_jobs_submit(args: argparse.Namespace) -> int:
    from server.jobs.catalogue import BUILTIN
    from server.schemas.jobs import JobCreate
    from server.services import jobs

    body = JobCreate(
        kind=args.kind,
        config=config_from(args),
        priority=args.priority,
        max_attempts=args.max_attempts,
        depends_on=args.depends_on or [],
    )
    with open_db(settings_from(args)).write() as s:
        print_json(jobs.to_public(s, [jobs.submit(s, body, BUILTIN)])[0].model_dump(mode="json"))
    return 0


def cmd_jobs_list(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from server.db.models import JobStatus
    from server.services import jobs

    with open_db(settings_from(args)).read() as s:
        status = JobStatus(args.status) if args.status else None
        rows, count = jobs.list_jobs(s, 0, args.limit, kind=args.kind, status=status)
        table = Table(title=f"jobs ({count} matching)")
        for col in ("id", "kind", "status", "progress", "attempts", "message"):
            table.add_column(col)
        for j in rows:
            attempts = f"{j.attempts}/{j.max_attempts}"
            table.add_row(str(j.id), j.kind, j.status.value, f"{j.progress:.0%}", attempts, j.message)
    Console().print(table)
    return 0


def cmd_jobs_show(args: argparse.Namespace) -> int:
    from server.services import jobs

    with open_db(settings_from(args)).read() as s:
        print_json(jobs.to_public(s, [jobs.get(s, args.id)])[0].model_dump(mode="json"))
    return 0


def cmd_jobs_cancel(args: argparse.Namespace) -> int:
    from server.services import jobs

    with open_db(settings_from(args)).write() as s:
        job = jobs.cancel(s, args.id)
        print(f"job {job.id}: {job.status.value} ({job.message})")
    return 0


def register(sub: Any) -> None:
    group = add_group(sub, "jobs", "submit and inspect jobs")
    p = add_verb(group, "submit", cmd_jobs_submit, "queue a job")
    p.add_argument("kind", help="job kind, e.g. count")
    add_config_flags(p)
    p.add_argument("--priority", type=int, default=0, help="higher runs first")
    p.add_argument("--max-attempts", type=int, default=3)
    p.add_argument("--depends-on", type=int, action="append", metavar="JOB_ID", help="parent job (repeatable)")
    p = add_verb(group, "list", cmd_jobs_list, "list jobs, newest first")
    p.add_argument("--kind")
    p.add_argument("--status", choices=["queued", "running", "succeeded", "failed", "cancelled"])
    p.add_argument("--limit", type=int, default=50)
    p = add_verb(group, "show", cmd_jobs_show, "show one job as JSON")
    p.add_argument("id", type=int)
    p = add_verb(group, "cancel", cmd_jobs_cancel, "cancel a job")
    p.add_argument("id", type=int)
