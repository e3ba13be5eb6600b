"""What runs before the app serves: data folders, migrations, the paper's tasks, episode recovery."""

from __future__ import annotations

import logging

from sqlalchemy import select

from server import installation
from server.db.engine import Database
from server.db.migrate import upgrade
from server.db.models import Episode, EpisodeStatus
from server.services.tasks import seed_paper_tasks
from server.settings import Settings
from sim.episode_format import EpisodeBusyError
from sim.episode_recovery import find_partials, recover_partial

log = logging.getLogger("vmc.startup")

PARTIAL_SUFFIX = ".partial"


def prepare(settings: Settings, db: Database) -> None:
    """Make the data folder and database ready and recover crashed recordings; safe to run any number of times."""
    ensure_database(settings, db)
    recover_episodes(settings, db)


def ensure_database(settings: Settings, db: Database) -> str:
    """Migrations up to the newest, the data folder checked to be the database's (`server.installation`: its
    marker written on first use), its subfolders, the paper's four tasks; returns the installation id."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)  # the SQLite file may live there
    upgrade(db.engine)
    installation_id = installation.check(db, settings.data_dir)
    settings.ensure_dirs()
    with db.write() as session:
        created = seed_paper_tasks(session)
    if created:
        log.info("created the paper's tasks: %s", ", ".join(created))
    return installation_id


def recover_episodes(settings: Settings, db: Database) -> list[str]:
    """Recover episodes whose writer crashed: truncate to whole frames, mark their rows `recovered`."""
    data_dir = settings.data_dir.resolve()
    done = []
    for partial in find_partials(data_dir / "episodes"):
        try:
            outcome = recover_partial(partial)
        except EpisodeBusyError:
            log.info("episode store %s is still being written; left alone", partial)
            continue
        final_rel = str(partial.resolve().relative_to(data_dir))[: -len(PARTIAL_SUFFIX)]
        with db.write() as session:
            episode = session.scalars(select(Episode).where(Episode.store_path == final_rel)).first()
            if episode is not None and outcome.status == "recovered":
                episode.status = EpisodeStatus.recovered
                episode.frame_count = outcome.frame_count
            elif episode is not None:
                episode.status = EpisodeStatus.discarded
        log.warning("episode store %s: %s (%s)", final_rel, outcome.status, outcome.reason)
        done.append(final_rel)
    return done
