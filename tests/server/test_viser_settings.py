"""Settings of the viser app and where the API says it is."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from server.api.app import create_app
from server.settings import Settings
from server.viser_app.process import ViserPortBusyError, check_port_free, viser_env
from tests.server.test_serve import free_port


def test_viser_defaults_to_the_port_after_the_api_and_can_be_switched_off(monkeypatch: pytest.MonkeyPatch) -> None:
    assert Settings().viser_port == 8001
    monkeypatch.setenv("VMC_VISER_PORT", "0")
    assert Settings().viser_port == 0
    monkeypatch.setenv("VMC_TELEOP_RESOLUTION", "[640, 480]")
    assert Settings().teleop_resolution == (640, 480)
    with pytest.raises(ValidationError, match="VMC_VISER_PORT must differ"):
        Settings(port=8001, viser_port=8001)


def test_health_names_the_viser_app_or_null(settings: Settings) -> None:
    with TestClient(create_app(settings.model_copy(update={"viser_port": 8123}))) as c:
        assert c.get("/api/v1/health").json()["viser_url"] == "http://testserver:8123/"
    with TestClient(create_app(settings.model_copy(update={"viser_port": 0}))) as c:
        assert c.get("/api/v1/health").json()["viser_url"] is None


def test_the_child_gets_the_settings_given_on_the_command_line(monkeypatch: pytest.MonkeyPatch) -> None:
    given = Settings(api_token="s3cret", port=9000, viser_port=9001, teleop_resolution=(320, 240))
    for key, value in viser_env(given).items():
        monkeypatch.setenv(key, value)
    child = Settings()
    for field in ("api_token", "port", "viser_port", "teleop_resolution", "teleop_hold_after_s", "host"):
        assert getattr(child, field) == getattr(given, field), field
    assert child.resolved_database_url == given.resolved_database_url


def test_a_taken_port_is_refused_rather_than_moved() -> None:
    import socket

    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        with pytest.raises(ViserPortBusyError, match=str(port)):
            check_port_free("127.0.0.1", port)
    check_port_free("127.0.0.1", port)
