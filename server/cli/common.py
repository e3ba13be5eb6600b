"""What the verbs share: settings and database from the common flags, `--set` parsing, and the one path by which a
verb runs work: queue the jobs, run them and their dependants here (helper workers take the rest), print each."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from server.settings import Settings

Verb = Callable[[argparse.Namespace], int]


def settings_from(args: argparse.Namespace) -> Settings:
    overrides = {
        key: getattr(args, key)
        for key in (
            "data_dir",
            "database_url",
            "host",
            "port",
            "api_token",
            "workers",
            "viser_port",
            "lcm_url",
            "worker_offers",
            "robot",
        )
        if getattr(args, key, None) is not None
    }
    return Settings(**overrides)


def check_device(requested: str | None, settings: Settings) -> str:
    """The device a verb's networks will run on (`--device`, else VMC_DEVICE), refused before anything is queued
    when it is misspelt or not on this machine; returns its name (cpu, cuda:0)."""
    from ml.device import DeviceUnavailableError, resolve
    from server.errors import InvalidInputError

    try:
        return str(resolve(requested or settings.device))
    except (DeviceUnavailableError, ValueError) as exc:
        raise InvalidInputError("--device" if requested else "VMC_DEVICE", str(exc)) from None


def add_verb(parent: Any, name: str, func: Verb, help_: str) -> argparse.ArgumentParser:
    """A verb under `parent` (a subparsers action) with the flags every verb takes."""
    p: argparse.ArgumentParser = parent.add_parser(name, help=help_, description=help_)
    p.add_argument("--data-dir", type=Path, help="data folder (VMC_DATA_DIR, default ./data)")
    p.add_argument("--database-url", help="SQLAlchemy URL (VMC_DATABASE_URL, default SQLite in the data folder)")
    p.set_defaults(func=func)
    return p


def add_group(sub: Any, name: str, help_: str) -> Any:
    """A group of verbs (`vmc jobs ...`): its subparsers action."""
    group = sub.add_parser(name, help=help_, description=help_)
    return group.add_subparsers(dest=f"{name}_command", required=True, metavar="ACTION")


def add_config_flags(p: argparse.ArgumentParser) -> None:
    """`--config` (the whole config as JSON) and `--set key=value` (any field), read by `config_from`."""
    p.add_argument("--config", help="the whole config as JSON")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any config field (dots for nesting)")


def open_db(settings: Settings) -> Any:
    from server.db.engine import Database
    from server.startup import ensure_database

    db = Database.from_url(settings.resolved_database_url)
    ensure_database(settings, db)
    return db


def print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=str))


def parse_set(pairs: Sequence[str]) -> dict[str, Any]:
    """`["a.b=1", "c=x"]` -> `{"a": {"b": 1}, "c": "x"}` (values as JSON where they parse, else strings)."""
    config: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set expects key=value, got {pair!r}")
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = config
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return config


def config_from(args: argparse.Namespace, flags: dict[str, Any] | None = None) -> dict[str, Any]:
    """A job config from `--config`, then `--set`, then the model's own flags (`server.cli_flags`) on top."""
    config: dict[str, Any] = json.loads(args.config) if getattr(args, "config", None) else {}
    config.update(parse_set(getattr(args, "set", None) or []))
    if flags is not None:
        from server.cli_flags import model_args

        config.update(model_args(args, flags))
    return config


def submit(db: Any, kind: str, config: dict[str, Any], depends_on: list[int] | None = None, priority: int = 0) -> int:
    from server.jobs.catalogue import BUILTIN
    from server.schemas.jobs import JobCreate
    from server.services import jobs

    body = JobCreate(kind=kind, config=config, depends_on=depends_on or [], priority=priority)
    with db.write() as s:
        return jobs.submit(s, body, BUILTIN).id


def run_jobs(
    settings: Settings, db: Any, roots: list[int], helpers: int = 0, children_of: list[int] | None = None
) -> dict[int, Any]:
    """Run `roots` and everything depending on them (with `children_of`: `roots` and what those jobs queue) to the
    end here, with a progress bar and `helpers` extra worker processes; returns every job of the tree by id."""
    from tqdm import tqdm

    from server.job_runner import run_tree

    with tqdm(total=1000, bar_format="{desc} {bar}| {postfix}") as bar:

        def show(job_id: int, kind: str, fraction: float, message: str | None) -> None:
            bar.set_description_str(f"{kind} (job {job_id})")
            bar.n = int(1000 * fraction)
            bar.set_postfix_str(message or "", refresh=True)

        return run_tree(settings, db, roots, helpers, show, children_of)


def job_line(job: Any) -> str:
    """One finished job as the JSON line the verbs print."""
    outcome = {"status": job.status, "message": job.message, "error": job.error, "result": job.result}
    return json.dumps({"job": job.id, **outcome}, default=str)


def run_and_print(settings: Settings, db: Any, ids: list[int], helpers: int = 0) -> int:
    """Run the queued jobs `ids` (and their dependants) here, print a line per job; 0 when every one succeeded."""
    ran = run_jobs(settings, db, ids, helpers)
    for job_id in ids:
        print(job_line(ran[job_id]))
    return 0 if all(ran[j].status == "succeeded" for j in ids) else 1


def run_verb_jobs(settings: Settings, db: Any, kind: str, configs: list[dict[str, Any]], helpers: int = 0) -> int:
    """Queue one `kind` job per config and run them here (`run_and_print`)."""
    return run_and_print(settings, db, [submit(db, kind, config) for config in configs], helpers)
