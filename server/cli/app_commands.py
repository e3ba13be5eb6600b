"""`vmc serve`, `viser`, `worker`, `db upgrade`, `auth revoke`: the app and its maintenance."""

from __future__ import annotations

import argparse
import logging
from typing import Any

from server.cli.common import add_group, add_verb, open_db, settings_from


def cmd_serve(args: argparse.Namespace) -> int:
    from server.supervisor import serve

    if args.no_viser:
        args.viser_port = 0
    settings = settings_from(args)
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

    return run_viser_app(settings_from(args))


def cmd_worker(args: argparse.Namespace) -> int:
    from server.jobs.catalogue import BUILTIN
    from server.queue.worker import Worker

    settings = settings_from(args)
    worker = Worker(settings, open_db(settings), BUILTIN, kinds=args.kind or None)  # the data folder checked first
    worker.install_signal_handlers()
    worker.register()
    offered = ", ".join(worker.offers) or "nothing"
    logging.getLogger("vmc").info("worker %s ready, offering %s", worker.worker_id, offered)
    try:
        if args.once:
            worker.run_one()
        else:
            worker.run_forever()
    finally:
        worker.close()
    return 0


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from server.db.engine import Database
    from server.db.migrate import current_revision
    from server.startup import ensure_database

    settings = settings_from(args)
    db = Database.from_url(settings.resolved_database_url)
    installation_id = ensure_database(settings, db)
    print(f"database {db.engine.url.render_as_string(hide_password=True)} at revision {current_revision(db.engine)}")
    print(f"installation {installation_id}, data folder {settings.data_dir.resolve()}")
    return 0


def cmd_auth_revoke(args: argparse.Namespace) -> int:
    from server.services.sessions import revoke_all

    with open_db(settings_from(args)).write() as s:
        print(f"revoked {revoke_all(s)} session(s); each browser must open a page with ?token= again")
    return 0


def _robot_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", choices=["sim", "lcm"], help="what teleop drives (VMC_ROBOT, default sim)")
    p.add_argument("--lcm-url", help="the drivers' LCM URL with --robot lcm (VMC_LCM_URL)")


def register(sub: Any) -> None:
    p = add_verb(sub, "serve", cmd_serve, "start the API, the web pages and local workers")
    p.add_argument("--host", help="bind address (VMC_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (VMC_PORT, default 8000)")
    p.add_argument("--token", dest="api_token", help="bearer token for mutating routes (VMC_API_TOKEN)")
    p.add_argument("--workers", type=int, help="local worker processes (VMC_WORKERS, default 1)")
    p.add_argument("--viser-port", type=int, help="port of the viser teleop app (VMC_VISER_PORT, default 8001)")
    p.add_argument("--no-viser", action="store_true", help="do not start the viser teleop app")
    _robot_flags(p)

    p = add_verb(sub, "viser", cmd_viser, "run only the viser teleop and recording app (`vmc serve` starts it too)")
    p.add_argument("--host", help="bind address (VMC_HOST, default 127.0.0.1)")
    p.add_argument("--viser-port", type=int, help="port (VMC_VISER_PORT, default 8001)")
    p.add_argument("--token", dest="api_token", help="access token clients must give (VMC_API_TOKEN)")
    _robot_flags(p)

    p = add_verb(sub, "worker", cmd_worker, "run queued jobs until stopped (SIGTERM releases the running job)")
    p.add_argument("--once", action="store_true", help="run at most one job, then exit")
    p.add_argument("--kind", action="append", help="only claim jobs of this kind (repeatable)")
    p.add_argument(
        "--offers",
        dest="worker_offers",
        metavar="OFFERS",
        help="what this machine offers, comma-separated: gpu, render; only jobs that need no more are claimed "
        "(VMC_WORKER_OFFERS; default: render, plus gpu when torch sees a CUDA device)",
    )

    upgrade_help = "apply migrations up to the newest"
    add_verb(add_group(sub, "db", "database maintenance"), "upgrade", cmd_db_upgrade, upgrade_help)
    revoke_help = "end every browser session (the token itself stays valid)"
    add_verb(add_group(sub, "auth", "browser sessions"), "revoke", cmd_auth_revoke, revoke_help)
