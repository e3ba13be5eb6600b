"""Application settings: one pydantic-settings class read from `VMC_*` environment variables."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from ml.device import DeviceSpec
from server.queue import offers
from sim.lcm.driver_rules import DEFAULT_LCM_URL

LOOPBACK_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost"}


def is_loopback(host: str) -> bool:
    """True when `host` only accepts connections from this machine."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def is_wildcard(host: str) -> bool:
    """True when binding to `host` listens on every address of the machine (0.0.0.0, ::)."""
    try:
        return ipaddress.ip_address(host.strip("[]")).is_unspecified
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
    port: int = Field(default=8000, ge=0, le=65535, description="Port the HTTP server (API and pages) listens on.")
    api_token: str | None = Field(
        default=None, description="Access token every page, API route and the viser app require; unset: loopback only."
    )
    workers: int = Field(default=1, ge=0, le=64, description="Local worker processes `vmc serve` starts.")
    worker_lease_seconds: float = Field(
        default=30.0, gt=0, description="A running job's lease; a job whose worker stops heartbeating is retried after."
    )
    worker_heartbeat_seconds: float = Field(
        default=5.0, gt=0, description="Heartbeat period (shorter than the lease); a worker whose parent is gone stops."
    )
    worker_poll_seconds: float = Field(default=1.0, gt=0, description="Idle wait between claim attempts.")
    worker_offers: Annotated[list[str] | None, NoDecode] = Field(
        default=None,
        description="What this machine's workers offer (comma-separated: gpu, render; empty: neither): they claim only "
        "jobs that need no more. Unset: render, plus gpu when torch sees a CUDA device.",
    )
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
    calibration_file: Path | None = Field(
        default=None,
        description="The cameras' calibration (YAML: K, distortion, X_WC per camera), written by "
        "`vmc calibrate cameras`; unset: calibration.yaml in the data folder.",
    )
    lcm_url: str = Field(
        default=DEFAULT_LCM_URL,
        pattern=r"^(udpm://[0-9.]+:[0-9]+(\?ttl=[0-9]+)?|memq://)$",
        description="LCM bus of the real arm's drivers (Drake's default: multicast that stays on this host, ttl=0).",
    )
    lcm_channel_suffix: str = Field(
        default="",
        pattern=r"^[A-Za-z0-9_]*$",
        max_length=40,
        description="Appended to the drivers' channel names (IIWA_STATUS, IIWA_COMMAND), e.g. _LEFT.",
    )
    iiwa_speed_fraction: float = Field(
        default=0.5, gt=0, le=1, description="Each joint moves at most this fraction of its velocity limit."
    )
    robot: Literal["sim", "lcm"] = Field(
        default="sim",
        description="What the viser app's teleop drives: the Drake simulation, or the real arm and gripper through "
        "Drake's LCM drivers on VMC_LCM_URL (`vmc robot sim-driver` stands in for them).",
    )
    cameras: Literal["sim", "lcm", "realsense", "none"] | None = Field(
        default=None,
        description="Where the station's images come from: the simulation's cameras (sim), realsense2-lcm-driver's "
        "channels on VMC_LCM_URL (lcm; `vmc robot sim-cameras` stands in for it), RealSense cameras on this "
        "machine through pyrealsense2 (realsense: the `realsense` extra), or none. Unset: the robot's own (sim "
        "for VMC_ROBOT=sim, lcm for lcm). A real rig's cameras are those of the calibration file, by serial.",
    )
    device: DeviceSpec = Field(
        default="auto",
        description="Where training, evaluation and heatmaps run their networks: auto (CUDA when present, else the "
        "CPU), cpu, cuda or cuda:N. A job config's `device` overrides it; a device not on this machine is refused "
        "when a job or command starts.",
    )

    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Host names (comma-separated, no ports) the API and the viser app answer to besides loopback "
        "names and the bind address; requests naming another host in `Host` get 400. `*`: any (needs a token).",
    )
    trust_proxy: bool = Field(
        default=False,
        description="Behind a reverse proxy: trust its X-Forwarded-Proto (HTTPS, `Secure` cookies), "
        "X-Forwarded-Host and X-Forwarded-For (client addresses). Leave off when clients reach the server directly.",
    )

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, value: Any) -> Any:
        if isinstance(value, str):
            value = value.split(",")
        if isinstance(value, list | tuple):
            return [_host_entry(str(v)) for v in value if str(v).strip()]
        return value

    @field_validator("worker_offers", mode="before")
    @classmethod
    def _split_offers(cls, value: Any) -> Any:
        return None if value is None else list(offers.parse(value))

    @model_validator(mode="after")
    def _check_safe(self) -> Settings:
        if self.worker_heartbeat_seconds >= self.worker_lease_seconds:
            raise ValueError(
                "VMC_WORKER_HEARTBEAT_SECONDS must be smaller than VMC_WORKER_LEASE_SECONDS "
                f"(got {self.worker_heartbeat_seconds} >= {self.worker_lease_seconds}), "
                "or leases expire between heartbeats"
            )
        if self.robot == "sim" and self.cameras not in (None, "sim"):
            raise ValueError(f"VMC_CAMERAS={self.cameras} needs VMC_ROBOT=lcm: the simulation renders its own cameras")
        if self.robot == "lcm" and self.cameras == "sim":
            raise ValueError(
                "VMC_CAMERAS=sim draws a simulation, which VMC_ROBOT=lcm has none of: use lcm, realsense or none"
            )
        if self.viser_port and self.viser_port == self.port:
            raise ValueError(f"VMC_VISER_PORT must differ from VMC_PORT (both {self.port})")
        if not all(16 <= n <= 4096 for n in self.teleop_resolution):
            raise ValueError(f"VMC_TELEOP_RESOLUTION must be two sizes in 16..4096, got {self.teleop_resolution}")
        if self.api_token is not None and not self.api_token.strip():
            raise ValueError("VMC_API_TOKEN is set but empty; unset it or give a real token")
        if "*" in self.allowed_hosts and self.api_token is None:
            # Without a token, the Host check is what keeps a web page on another site (DNS rebinding) out.
            raise ValueError("VMC_ALLOWED_HOSTS=* needs VMC_API_TOKEN: without a token only named hosts are answered")
        return self

    def answers_to(self, host: str) -> bool:
        """Whether a request that names `host` (a lower-case name or address, no port) is served."""
        return (
            is_loopback(host)
            or "*" in self.allowed_hosts
            or host in self.allowed_hosts
            or (not is_wildcard(self.host) and host == self.host.strip("[]").lower())
        )

    @property
    def resolved_cameras(self) -> str:
        """VMC_CAMERAS, or the robot's own cameras when unset."""
        return self.cameras or ("sim" if self.robot == "sim" else "lcm")

    @property
    def resolved_calibration_file(self) -> Path:
        """VMC_CALIBRATION_FILE, defaulting to calibration.yaml in the data folder."""
        return self.calibration_file or self.data_dir / "calibration.yaml"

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


def _host_entry(raw: str) -> str:
    """One VMC_ALLOWED_HOSTS entry, normalized (lower case, no brackets or trailing dot); refuses ports and URLs."""
    host = raw.strip().lower().rstrip(".")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host == "*":
        return host
    if "/" in host or " " in host or (host.count(":") == 1) or not host:
        raise ValueError(f"VMC_ALLOWED_HOSTS takes host names or addresses without scheme or port, got {raw!r}")
    return host


class UnsafeBindError(ValueError):
    """Raised when the server would be reachable from the network without a token."""
