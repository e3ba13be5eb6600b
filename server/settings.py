"""Application settings: one pydantic-settings class read from `VMC_*` environment variables."""

from __future__ import annotations

import ipaddress
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

LOOPBACK_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost"}


def is_loopback(host: str) -> bool:
    """True when `host` only accepts connections from this machine."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Everything the app, the workers and the CLI read from the environment.

    Command-line flags override these by passing keyword arguments (`Settings(port=9000)`).
    """

    model_config = SettingsConfigDict(env_prefix="VMC_", extra="forbid")

    data_dir: Path = Field(default=Path("data"), description="Folder for the database file, episodes, artifacts.")
    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL; default is a SQLite file in the data folder."
    )
    host: str = Field(default="127.0.0.1", description="Address the HTTP server binds to.")
    port: int = Field(default=8000, ge=0, le=65535)
    api_token: str | None = Field(default=None, description="Bearer token required by mutating routes.")
    workers: int = Field(default=1, ge=0, le=64, description="Local worker processes `vmc serve` starts.")
    worker_lease_seconds: float = Field(default=30.0, gt=0)
    worker_heartbeat_seconds: float = Field(default=5.0, gt=0)
    worker_poll_seconds: float = Field(default=1.0, gt=0, description="Idle wait between claim attempts.")
    max_body_bytes: int = Field(default=1_048_576, gt=0, description="Larger request bodies get 413.")
    viser_port: int = Field(
        default=8001, ge=0, le=65535, description="Port of the viser teleop app `vmc serve` starts; 0 = none."
    )
    teleop_hold_after_s: float = Field(
        default=0.5, gt=0, le=10, description="The arm holds still this long after the controller's last command."
    )
    teleop_resolution: tuple[int, int] = Field(
        default=(160, 120), description="(width, height) of both cameras in the teleop app (cpu preset's size)."
    )

    @model_validator(mode="after")
    def _check_safe(self) -> Settings:
        if self.worker_heartbeat_seconds >= self.worker_lease_seconds:
            raise ValueError(
                "VMC_WORKER_HEARTBEAT_SECONDS must be smaller than VMC_WORKER_LEASE_SECONDS "
                f"(got {self.worker_heartbeat_seconds} >= {self.worker_lease_seconds}), "
                "or leases expire between heartbeats"
            )
        if self.viser_port and self.viser_port == self.port:
            raise ValueError(f"VMC_VISER_PORT must differ from VMC_PORT (both {self.port})")
        if not all(16 <= n <= 4096 for n in self.teleop_resolution):
            raise ValueError(f"VMC_TELEOP_RESOLUTION must be two sizes in 16..4096, got {self.teleop_resolution}")
        if self.api_token is not None and not self.api_token.strip():
            raise ValueError("VMC_API_TOKEN is set but empty; unset it or give a real token")
        return self

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to `<data_dir>/vmc.db`."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'vmc.db').resolve()}"

    def check_bind(self) -> None:
        """Refuse to serve on a non-loopback address without a token."""
        if not is_loopback(self.host) and not self.api_token:
            raise UnsafeBindError(
                f"refusing to bind to {self.host!r} without a token: set VMC_API_TOKEN (or --token), "
                "or bind to 127.0.0.1"
            )

    def ensure_dirs(self) -> None:
        """Create the data folder and its standard subfolders."""
        for sub in ("", "episodes", "jobs", "artifacts"):
            (self.data_dir / sub).mkdir(parents=True, exist_ok=True)


class UnsafeBindError(ValueError):
    """Raised when the server would be reachable from the network without a token."""
