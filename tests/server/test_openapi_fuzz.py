"""Property-based requests generated from the OpenAPI spec (schemathesis) pass all its default checks: no 5xx,
only documented status codes and content types, responses that conform to their schemas."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings

from server.api.app import create_app
from server.db.engine import Database
from server.settings import Settings
from server.startup import prepare

_tmp = Path(tempfile.mkdtemp(prefix="vmc-fuzz-"))
atexit.register(shutil.rmtree, _tmp, ignore_errors=True)
TOKEN = "fuzz-token"
# With a token, as on a shared server: every route declares it, so unauthenticated requests must get 401.
_settings = Settings(
    data_dir=_tmp / "data",
    database_url=f"sqlite:///{_tmp / 'fuzz.db'}",
    api_token=TOKEN,
    allowed_hosts=["testserver"],
)
prepare(_settings, Database.from_url(_settings.resolved_database_url))
AUTH = {"Authorization": f"Bearer {TOKEN}"}
schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(_settings, prepare_on_start=False), headers=AUTH)
# A body over the size limit is rejected before it is read (413, documented on every route).
schema.config.checks.negative_data_rejection.expected_statuses.append("413")
# A request valid by the schema can still name a row that does not exist (`task_id`, `depends_on`, an episode's
# camera) or break a rule across fields that JSON Schema cannot state (a job config's `crop_size` within its
# `image_size`): those answer 422 naming the field, as documented.
schema.config.checks.positive_data_acceptance.expected_statuses.append("422")


@schema.parametrize()
@settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck))
def test_every_answer_conforms_to_the_schema(case: schemathesis.Case) -> None:
    # Every route declares the token's header; a case made invalid by leaving it out goes without it (adding the
    # token back would turn it into a valid request, which the negative-data check then reports as accepted).
    headers = AUTH if case.headers and "Authorization" in case.headers else {}
    case.call_and_validate(headers=headers)
