"""Settings of one SQLite database and data folder shared by a module's jobs, with three short demonstrations."""

from __future__ import annotations

from pathlib import Path

from server.db.engine import Database
from server.schemas.job_configs import GenerateDemosConfig
from server.services.demos import generate_demos
from server.settings import Settings
from server.startup import prepare


def settings_with_demos(root: Path) -> Settings:
    """Settings under `root` whose database holds three reach_tr demonstrations at 64x48."""
    settings = Settings(
        data_dir=root / "data",
        database_url=f"sqlite:///{root / 'vmc.db'}",
        worker_lease_seconds=10.0,
        worker_heartbeat_seconds=0.3,
        worker_poll_seconds=0.05,
    )
    db = Database.from_url(settings.resolved_database_url)
    prepare(settings, db)
    demos = GenerateDemosConfig(task="reach_tr", episodes=3, resolution=(64, 48), hold_after_done_s=0.5)
    generate_demos(db, settings.data_dir, demos, "t")
    db.engine.dispose()
    return settings
