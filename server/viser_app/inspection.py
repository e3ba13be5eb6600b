"""The viser app's inspection tools: the correspondence explorer (with descriptor-set picking) and rollout replay.

`process.py` adds `inspection_tools(settings)` to the app's tools, after teleop.
"""

from __future__ import annotations

from server.db.engine import Database
from server.settings import Settings
from server.viser_app.app import Tool


def inspection_tools(settings: Settings, db: Database | None = None) -> list[Tool]:
    """The explorer and replay tools on the database and data folder of `settings` (or on `db`)."""
    from server.viser_app.explorer_tool import ExplorerTool
    from server.viser_app.replay_tool import ReplayTool

    database = db if db is not None else Database.from_url(settings.resolved_database_url)
    return [ExplorerTool(database, settings.data_dir, settings.device), ReplayTool(database, settings.data_dir)]
