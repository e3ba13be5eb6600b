"""Property-based requests generated from the OpenAPI spec (schemathesis) never get a 5xx."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from server.api.app import create_app
from server.db.engine import Database
from server.settings import Settings
from server.startup import prepare

_tmp = Path(tempfile.mkdtemp(prefix="vmc-fuzz-"))
atexit.register(shutil.rmtree, _tmp, ignore_errors=True)
_settings = Settings(data_dir=_tmp / "data", database_url=f"sqlite:///{_tmp / 'fuzz.db'}")
prepare(_settings, Database.from_url(_settings.resolved_database_url))
schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(_settings, prepare_on_start=False))


@schema.parametrize()
@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_request_gets_a_server_error(case: schemathesis.Case) -> None:
    case.call_and_validate(checks=[not_a_server_error])
