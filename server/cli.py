"""The `vmc` command line: serve, worker, db, jobs, bench."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from server.settings import Settings, UnsafeBindError


def _settings(args: argparse.Namespace) -> Settings:
    overrides = {
        key: getattr(args, key)
        for key in ("data_dir", "database_url", "host", "port", "api_token", "workers", "viser_port")
        if getattr(args, key, None) is not None
    }
    return Settings(**overrides)


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", type=Path, help="data folder (VMC_DATA_DIR, default ./data)")
    p.add_argument("--database-url", help="SQLAlchemy URL (VMC_DATABASE_URL, default SQLite in the data folder)")


def _db(settings: Settings) -> Any:
    from server.db.engine import Database
    from server.startup import ensure_database

    db = Database.from_url(settings.resolved_database_url)
    ensure_database(settings, db)
    return db


def cmd_serve(args: argparse.Namespace) -> int:
    from server.supervisor import serve

    if args.no_viser:
        args.viser_port = 0
    settings = _settings(args)
    viser = None
    if settings.viser_port:
        from server.db.engine import Database
        from server.startup import prepare
        from server.viser_app.process import ViserProcess

        settings.check_bind()
        prepare(settings, Database.from_url(settings.resolved_database_url))  # migrated before the app starts
        viser = ViserProcess(settings)
        viser.start()
    try:
        serve(settings)
    finally:
        if viser is not None:
            viser.stop()
    return 0


def cmd_viser(args: argparse.Namespace) -> int:
    from server.viser_app.process import run_viser_app

    return run_viser_app(_settings(args))


def cmd_worker(args: argparse.Namespace) -> int:
    from server.jobs.catalogue import BUILTIN
    from server.queue.worker import Worker

    settings = _settings(args)
    worker = Worker(settings, _db(settings), BUILTIN, kinds=args.kind or None)
    worker.install_signal_handlers()
    logging.getLogger("vmc").info("worker %s ready", worker.worker_id)
    if args.once:
        worker.run_one()
    else:
        worker.run_forever()
    return 0


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from server.db.migrate import current_revision

    settings = _settings(args)
    db = _db(settings)
    print(f"database {db.engine.url.render_as_string(hide_password=True)} at revision {current_revision(db.engine)}")
    return 0


def cmd_auth_revoke(args: argparse.Namespace) -> int:
    from server.services.sessions import revoke_all

    with _db(_settings(args)).write() as s:
        print(f"revoked {revoke_all(s)} session(s); each browser must open a page with ?token= again")
    return 0


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=str))


def _parse_set(pairs: Sequence[str]) -> dict[str, Any]:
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


def cmd_jobs_submit(args: argparse.Namespace) -> int:
    from server.jobs.catalogue import BUILTIN
    from server.schemas.jobs import JobCreate
    from server.services import jobs

    config = json.loads(args.config) if args.config else {}
    config.update(_parse_set(args.set or []))
    body = JobCreate(
        kind=args.kind,
        config=config,
        priority=args.priority,
        max_attempts=args.max_attempts,
        depends_on=args.depends_on or [],
    )
    with _db(_settings(args)).write() as s:
        _print_json(jobs.to_public(s, [jobs.submit(s, body, BUILTIN)])[0].model_dump(mode="json"))
    return 0


def cmd_jobs_list(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from server.db.models import JobStatus
    from server.services import jobs

    with _db(_settings(args)).read() as s:
        rows, count = jobs.list_jobs(
            s, 0, args.limit, kind=args.kind, status=JobStatus(args.status) if args.status else None
        )
        table = Table(title=f"jobs ({count} matching)")
        for col in ("id", "kind", "status", "progress", "attempts", "message"):
            table.add_column(col)
        for j in rows:
            table.add_row(
                str(j.id),
                j.kind,
                j.status.value,
                f"{j.progress:.0%}",
                f"{j.attempts}/{j.max_attempts}",
                j.message,
            )
    Console().print(table)
    return 0


def cmd_jobs_show(args: argparse.Namespace) -> int:
    from server.services import jobs

    with _db(_settings(args)).read() as s:
        _print_json(jobs.to_public(s, [jobs.get(s, args.id)])[0].model_dump(mode="json"))
    return 0


def cmd_jobs_cancel(args: argparse.Namespace) -> int:
    from server.services import jobs

    with _db(_settings(args)).write() as s:
        job = jobs.cancel(s, args.id)
        print(f"job {job.id}: {job.status.value} ({job.message})")
    return 0


def cmd_demos_check_expert(args: argparse.Namespace) -> int:
    """Print the expert's success on the test configurations, run as `vmc eval` runs a policy, as JSON."""
    from server.schemas.job_configs import EvaluateConfig, GenerateDemosConfig
    from server.services.demos import check_expert

    settings = _settings(args)
    task = args.task or GenerateDemosConfig().task
    rollouts = EvaluateConfig().rollouts if args.rollouts is None else args.rollouts
    seed = EvaluateConfig().seed if args.seed is None else args.seed
    print(json.dumps(check_expert(_db(settings), task, rollouts, seed, args.disturbances)))
    return 0


def cmd_demos_generate(args: argparse.Namespace) -> int:
    from datetime import UTC, datetime

    from tqdm import tqdm

    from server.cli_flags import DEMOS_FLAGS, model_args
    from server.jobs.preflight import check_generate_demos
    from server.schemas.job_configs import GenerateDemosConfig
    from server.services.demos import generate_demos, task_row

    settings = _settings(args)
    config = GenerateDemosConfig.model_validate(model_args(args, DEMOS_FLAGS))
    check_generate_demos(config, task_row(_db(settings), config.task)[1], settings.data_dir)  # as the job does
    prefix = args.prefix or f"cli_{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}"
    with tqdm(total=config.episodes, desc=f"{config.task} demos", unit="episode") as bar:

        def step(progress: Any) -> None:
            bar.update(1)
            bar.set_postfix(success=progress.success)

        summary = generate_demos(_db(settings), settings.data_dir, config, prefix, on_episode=step)
    print(summary.model_dump_json())
    return 0


def _run_here(settings: Settings, kind: str, config: dict[str, Any]) -> int:
    """Queue a job and run it in this process with a progress bar (it shows in the dashboard like any job)."""
    from tqdm import tqdm

    from server.jobs.catalogue import BUILTIN
    from server.queue.worker import Worker
    from server.schemas.jobs import JobCreate
    from server.services import jobs

    db = _db(settings)
    with db.write() as s:
        job_id = jobs.submit(s, JobCreate(kind=kind, config=config, priority=100), BUILTIN).id
    with tqdm(total=1000, desc=f"{kind} (job {job_id})", bar_format="{l_bar}{bar}| {postfix}") as bar:

        def show(fraction: float, message: str | None) -> None:
            bar.n = int(1000 * fraction)
            bar.set_postfix_str(message or "", refresh=True)

        worker = Worker(settings, db, BUILTIN, on_progress=show)
        worker.install_signal_handlers()
        worker.run_one(job_id)
    with db.read() as s:
        job = jobs.to_public(s, [jobs.get(s, job_id)])[0]
    print(json.dumps({"job": job.id, "status": job.status, "message": job.message, "result": job.result}, default=str))
    return 0 if job.status == "succeeded" else 1


def cmd_train_descriptors(args: argparse.Namespace) -> int:
    config = json.loads(args.config) if args.config else {}
    config.update(_parse_set(args.set or []))
    from server.cli_flags import DESCRIPTOR_FLAGS, model_args

    config.update(model_args(args, DESCRIPTOR_FLAGS))
    return _run_here(_settings(args), "train_descriptors", config)


def cmd_train_policy(args: argparse.Namespace) -> int:
    from server.cli_policy import cmd_train_policy as run
    from server.cli_policy import policy_config_from_args

    settings = _settings(args)
    return run(settings, _db(settings), policy_config_from_args(args, _parse_set), args.ensemble)


def cmd_train_ensemble(args: argparse.Namespace) -> int:
    from server.cli_policy import cmd_train_ensemble as run

    try:
        ids = [int(v) for v in args.policy_jobs.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"--policy-jobs takes comma-separated job ids, got {args.policy_jobs!r}") from None
    settings = _settings(args)
    return run(settings, _db(settings), ids)


def cmd_eval(args: argparse.Namespace) -> int:
    from server.cli_flags import EVAL_FLAGS, model_args
    from server.cli_policy import cmd_eval as run

    settings = _settings(args)
    return run(settings, _db(settings), model_args(args, EVAL_FLAGS))


def cmd_experiment_compare(args: argparse.Namespace) -> int:
    from server.cli_policy import cmd_experiment_compare as run

    settings = _settings(args)
    return run(settings, _db(settings), args, _parse_set)


def cmd_experiment_table1(args: argparse.Namespace) -> int:
    from server.cli_policy import cmd_experiment_table1 as run

    settings = _settings(args)
    return run(settings, _db(settings), args)


def cmd_bench(args: argparse.Namespace) -> int:
    from server.bench import run_bench

    if args.name == "teleop":
        from server.bench.teleop import bench_teleop

        task = args.task if args.task else "push_box"
        result = bench_teleop(task=task, steps=args.teleop_steps)
    else:
        result = run_bench(args.name, _settings(args), args)
    if args.store:
        from server.bench.machine import source_commit
        from server.services import bench_runs

        with _db(_settings(args)).write() as session:
            bench_runs.record(session, args.name, result, source_commit())
    print(json.dumps(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.policies.config import PolicyTrainingConfig
    from server.cli_flags import DEMOS_FLAGS, DESCRIPTOR_FLAGS, EVAL_FLAGS, POLICY_FLAGS, add_model_flags
    from server.schemas.job_configs import EvaluateConfig, GenerateDemosConfig

    parser = argparse.ArgumentParser(prog="vmc", description="Visuomotor Correspondence: app, workers and tools.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, func: Callable[[argparse.Namespace], int], help_: str, parent: Any = sub) -> Any:
        p = parent.add_parser(name, help=help_, description=help_)
        _add_common(p)
        p.set_defaults(func=func)
        return p

    p = add("serve", cmd_serve, "start the API, the web pages and local workers")
    p.add_argument("--host", help="bind address (VMC_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (VMC_PORT, default 8000)")
    p.add_argument("--token", dest="api_token", help="bearer token for mutating routes (VMC_API_TOKEN)")
    p.add_argument("--workers", type=int, help="local worker processes (VMC_WORKERS, default 1)")
    p.add_argument("--viser-port", type=int, help="port of the viser teleop app (VMC_VISER_PORT, default 8001)")
    p.add_argument("--no-viser", action="store_true", help="do not start the viser teleop app")

    p = add("viser", cmd_viser, "run only the viser teleop and recording app (`vmc serve` starts it too)")
    p.add_argument("--host", help="bind address (VMC_HOST, default 127.0.0.1)")
    p.add_argument("--viser-port", type=int, help="port (VMC_VISER_PORT, default 8001)")
    p.add_argument("--token", dest="api_token", help="access token clients must give (VMC_API_TOKEN)")

    p = add("worker", cmd_worker, "run queued jobs until stopped (SIGTERM releases the running job)")
    p.add_argument("--once", action="store_true", help="run at most one job, then exit")
    p.add_argument("--kind", action="append", help="only claim jobs of this kind (repeatable)")

    db = sub.add_parser("db", help="database maintenance", description="database maintenance")
    db_sub = db.add_subparsers(dest="db_command", required=True, metavar="ACTION")
    add("upgrade", cmd_db_upgrade, "apply migrations up to the newest", db_sub)

    auth = sub.add_parser("auth", help="browser sessions", description="browser sessions")
    auth_sub = auth.add_subparsers(dest="auth_command", required=True, metavar="ACTION")
    add("revoke", cmd_auth_revoke, "end every browser session (the token itself stays valid)", auth_sub)

    jobs = sub.add_parser("jobs", help="submit and inspect jobs", description="submit and inspect jobs")
    jobs_sub = jobs.add_subparsers(dest="jobs_command", required=True, metavar="ACTION")
    p = add("submit", cmd_jobs_submit, "queue a job", jobs_sub)
    p.add_argument("kind", help="job kind, e.g. count")
    p.add_argument("--config", help="config as a JSON object")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="config field (dots for nesting)")
    p.add_argument("--priority", type=int, default=0, help="higher runs first")
    p.add_argument("--max-attempts", type=int, default=3)
    p.add_argument("--depends-on", type=int, action="append", metavar="JOB_ID", help="parent job (repeatable)")
    p = add("list", cmd_jobs_list, "list jobs, newest first", jobs_sub)
    p.add_argument("--kind")
    p.add_argument("--status", choices=["queued", "running", "succeeded", "failed", "cancelled"])
    p.add_argument("--limit", type=int, default=50)
    p = add("show", cmd_jobs_show, "show one job as JSON", jobs_sub)
    p.add_argument("id", type=int)
    p = add("cancel", cmd_jobs_cancel, "cancel a job", jobs_sub)
    p.add_argument("id", type=int)

    demos = sub.add_parser("demos", help="scripted-expert demonstrations", description="expert demonstrations")
    demos_sub = demos.add_subparsers(dest="demos_command", required=True, metavar="ACTION")
    p = add("generate", cmd_demos_generate, "record expert demonstrations (episode i from seed + i)", demos_sub)
    add_model_flags(p, GenerateDemosConfig, DEMOS_FLAGS, {"resolution": ("WIDTH", "HEIGHT")})
    p.add_argument("--prefix", help="folder under episodes/<task>/ (re-using one resumes it)")
    p = add(
        "check-expert",
        cmd_demos_check_expert,
        "run the expert as a policy is evaluated (test configurations, never stopped, pushed throughout)",
        demos_sub,
    )
    add_model_flags(p, GenerateDemosConfig, {"task": None})
    add_model_flags(p, EvaluateConfig, {"rollouts": None, "seed": None, "disturbances": None})

    train = sub.add_parser("train", help="train models here, as jobs", description="train models here, as jobs")
    train_sub = train.add_subparsers(dest="train_command", required=True, metavar="WHAT")
    p = add("descriptors", cmd_train_descriptors, "train dense descriptors on recorded demonstrations", train_sub)
    add_model_flags(p, DescriptorTrainingConfig, DESCRIPTOR_FLAGS)
    p.add_argument("--config", help="the whole config as JSON")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any config field")

    p = add("policy", cmd_train_policy, "train a visuomotor policy on recorded demonstrations", train_sub)
    add_model_flags(p, PolicyTrainingConfig, POLICY_FLAGS)
    p.add_argument("--no-noise", action="store_true", help="switch noise augmentation off")
    p.add_argument(
        "--ensemble",
        type=int,
        default=1,
        metavar="K",
        help="train K policies (seeds seed..seed+K-1) and their ensemble",
    )
    p.add_argument("--config", help="the whole config as JSON")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any config field")

    p = add("ensemble", cmd_train_ensemble, "average the actions of trained policies (one policy)", train_sub)
    p.add_argument("--policy-jobs", required=True, help="comma-separated train_policy job ids (2 or more)")

    p = add("eval", cmd_eval, "roll a trained policy out on the task's test configurations")
    add_model_flags(p, EvaluateConfig, EVAL_FLAGS)

    experiment = sub.add_parser("experiment", help="method comparisons", description="method comparisons")
    experiment_sub = experiment.add_subparsers(dest="experiment_command", required=True, metavar="ACTION")
    compare_help = "demos -> descriptors -> policies -> evaluations as jobs, then a table like Table I"
    p = add("compare", cmd_experiment_compare, compare_help, experiment_sub)
    p.add_argument("--task", default="reach_tr")
    p.add_argument("--demos", type=int, default=30, help="demonstrations to record")
    p.add_argument("--demos-job", type=int, help="use this generate_demos job's episodes instead of recording")
    p.add_argument("--descriptor-job", type=int, help="use this train_descriptors job instead of training one")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument(
        "--methods",
        help="comma-separated representations (default gt_2d,dd_2d,e2e,ae), each with optional :key=value "
        "settings, e.g. dd_2d:second_camera=right",
    )
    p.add_argument("--policy", choices=["mlp", "lstm"], default="mlp")
    p.add_argument("--steps", type=int, help="policy training steps (default: the preset's)")
    p.add_argument("--ablation", choices=["noise"], help="noise: each method with and without noise augmentation")
    p.add_argument("--rollouts", type=int, default=50)
    p.add_argument("--shards", type=int, help="parallel rollout jobs per evaluation (default: VMC_WORKERS)")
    p.add_argument("--seed", type=int, default=0, help="seed of the demonstrations and the policies")
    p.add_argument("--test-seed", type=int, default=1000, help="test configuration i uses test seed + i")
    table1_help = "the paper's Table I: every (task, method, seed) cell as jobs, reusing finished ones, then a page"
    p = add("table1", cmd_experiment_table1, table1_help, experiment_sub)
    p.add_argument("--tasks", help="comma-separated tasks (default reach_t,reach_tr,push_box,push_plate)")
    p.add_argument("--methods", help="comma-separated methods (default gt_3d,gt_2d,dd_2d,dd_3d,ae,e2e)")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--seeds", type=int, default=1, help="policy seeds per cell (demo seed .. demo seed + N - 1)")
    p.add_argument("--rollouts", type=int, default=50, help="test configurations per policy")
    p.add_argument("--demos", type=int, default=50, help="demonstrations per task")
    p.add_argument("--demo-seed", type=int, default=0, help="demonstration i uses demo seed + i")
    p.add_argument("--test-seed", type=int, default=1000, help="test configuration i uses test seed + i")
    p.add_argument("--steps", type=int, help="policy training steps (default: the preset's)")
    p.add_argument("--shards", type=int, help="parallel rollout jobs per evaluation (default: VMC_WORKERS)")
    p.add_argument("--results", help="results page to write (default docs/results/<date>-table1.md)")

    p = add("bench", cmd_bench, "run a benchmark; prints a JSON object on its last line")
    p.add_argument("name", choices=["queue", "sim", "descriptors", "policy", "teleop"], help="benchmark name")
    p.add_argument("--jobs", type=int, default=500, help="jobs per run (queue)")
    p.add_argument("--task", default="push_box", help="task to simulate (sim, teleop)")
    p.add_argument("--episodes", type=int, default=2, help="expert episodes per mode (sim)")
    p.add_argument("--steps", type=int, default=10, help="training steps of each kind (descriptors)")
    p.add_argument("--policy-steps", type=int, default=200, help="dd_2d training steps (policy)")
    p.add_argument("--resnet-steps", type=int, default=10, help="e2e_resnet34 training steps (policy)")
    p.add_argument("--control-steps", type=int, default=50, help="closed-loop steps timed (policy)")
    p.add_argument("--teleop-steps", type=int, default=60, help="loop steps timed per resolution (teleop)")
    p.add_argument(
        "--store",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep the figures in the database for the dashboard's Benchmarks page",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `vmc` console script."""
    from server.errors import ServiceError

    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(name)s %(message)s"
    )
    if not args.verbose:
        logging.getLogger("alembic").setLevel(logging.WARNING)
    try:
        return int(args.func(args))
    except (ValidationError, UnsafeBindError, ServiceError) as exc:
        print(f"vmc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
