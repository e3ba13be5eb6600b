"""The FastAPI application: `/api/v1` routers, OpenAPI at `/docs`, the web pages at `/`."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI
from fastapi.staticfiles import StaticFiles

from server.api.auth import FailureLimiter, access_middleware
from server.api.deps import require_token
from server.api.errors import BodySizeLimit, install_error_handlers
from server.api.routes import artifacts, bench, episodes, evaluations, health, heatmaps, jobs, tasks, workers
from server.db.engine import Database
from server.jobs.catalogue import BUILTIN
from server.queue.kinds import JobCatalogue
from server.settings import Settings
from server.startup import prepare

WEB_DIR = Path(__file__).resolve().parents[1] / "web"


def create_app(settings: Settings, *, prepare_on_start: bool = True, catalogue: JobCatalogue = BUILTIN) -> FastAPI:
    """Build the app; with `prepare_on_start` it migrates, seeds and recovers episodes at start-up. `catalogue`: the
    job kinds it accepts."""
    db = Database.from_url(settings.resolved_database_url)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        if prepare_on_start:
            prepare(settings, db)
        yield

    app = FastAPI(
        title="Visuomotor Correspondence",
        version="0.1.0",
        description="Demonstrations, dense correspondence, visuomotor policies and their evaluation.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.db = db
    app.state.catalogue = catalogue
    install_error_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.state.auth_limiter = FailureLimiter()  # wrong tokens per client address, for this process
    app.middleware("http")(access_middleware(app))  # outermost: host, origin, token before anything else

    api = APIRouter(prefix="/api/v1", dependencies=[Depends(require_token)])
    for module in (health, tasks, episodes, jobs, evaluations, artifacts, heatmaps, bench, workers):
        api.include_router(module.router)
    app.include_router(api)
    if WEB_DIR.is_dir():
        app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
    return app
