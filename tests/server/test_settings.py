"""Settings come from VMC_* variables, flags override them, unsafe combinations are refused."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from server.settings import Settings, UnsafeBindError


def test_environment_variables_are_read(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("VMC_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("VMC_PORT", "9123")
    monkeypatch.setenv("VMC_WORKERS", "0")
    monkeypatch.setenv("VMC_WORKER_LEASE_SECONDS", "12")
    settings = Settings()
    assert settings.data_dir == tmp_path
    assert settings.port == 9123
    assert settings.workers == 0
    assert settings.worker_lease_seconds == 12
    assert settings.resolved_database_url == f"sqlite:///{(tmp_path / 'vmc.db').resolve()}"


def test_keyword_overrides_beat_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VMC_PORT", "9123")
    assert Settings(port=8080).port == 8080


def test_public_bind_without_token_is_refused() -> None:
    with pytest.raises(UnsafeBindError, match="VMC_API_TOKEN"):
        Settings(host="0.0.0.0").check_bind()
    Settings(host="0.0.0.0", api_token="s3cret").check_bind()
    Settings(host="127.0.0.1").check_bind()
    Settings(host="::1").check_bind()


def test_heartbeat_must_be_shorter_than_lease() -> None:
    with pytest.raises(ValidationError, match="HEARTBEAT"):
        Settings(worker_lease_seconds=5, worker_heartbeat_seconds=5)


def test_unknown_variable_value_names_the_field(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VMC_PORT", "not-a-port")
    with pytest.raises(ValidationError, match="port"):
        Settings()


def test_serve_refuses_public_bind_without_token(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--host", "0.0.0.0", "--data-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    )
    assert proc.returncode == 2
    assert "refusing to bind to '0.0.0.0' without a token" in proc.stderr
    assert not (tmp_path / "vmc.db").exists()


def test_allowed_hosts_are_a_comma_list_of_names_and_refuse_ports_and_a_tokenless_wildcard(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("VMC_ALLOWED_HOSTS", " Lab.Example., [fd00::5],10.0.0.7 ")
    monkeypatch.setenv("VMC_TRUST_PROXY", "true")
    settings = Settings()
    assert settings.allowed_hosts == ["lab.example", "fd00::5", "10.0.0.7"] and settings.trust_proxy
    assert settings.answers_to("lab.example") and settings.answers_to("localhost") and settings.answers_to("::1")
    assert not settings.answers_to("evil.example")
    monkeypatch.setenv("VMC_ALLOWED_HOSTS", "")
    assert Settings().allowed_hosts == [] and not Settings().answers_to("lab.example")
    for bad in ("lab.example:8000", "http://lab.example"):
        monkeypatch.setenv("VMC_ALLOWED_HOSTS", bad)
        with pytest.raises(ValidationError, match="VMC_ALLOWED_HOSTS takes host names"):
            Settings()
    monkeypatch.setenv("VMC_ALLOWED_HOSTS", "*")
    with pytest.raises(ValidationError, match="VMC_ALLOWED_HOSTS=\\* needs VMC_API_TOKEN"):
        Settings()
    assert Settings(api_token="s3cret").answers_to("anything.example")


def test_the_viser_child_gets_the_allowed_hosts_and_the_proxy_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    from server.viser_app.process import viser_env

    given = Settings(api_token="s3cret", allowed_hosts=["lab.example", "10.0.0.7"], trust_proxy=True)
    for key, value in viser_env(given).items():
        monkeypatch.setenv(key, value)
    child = Settings()
    assert (child.allowed_hosts, child.trust_proxy) == (given.allowed_hosts, True)
