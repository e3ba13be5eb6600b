"""`episodes`: one recorded demonstration or rollout; its arrays live in the episode store at `store_path`."""

from __future__ import annotations

from sqlalchemy import Enum, Float, ForeignKey, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from server.db.base import NEVER_REUSE_IDS, Base, TimestampMixin
from server.db.models.enums import EpisodeSource, EpisodeSplit, EpisodeStatus


class Episode(TimestampMixin, Base):
    __tablename__ = "episodes"
    __table_args__ = NEVER_REUSE_IDS

    id: Mapped[int] = mapped_column(primary_key=True)
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id", ondelete="RESTRICT"), index=True)
    status: Mapped[EpisodeStatus] = mapped_column(
        Enum(EpisodeStatus, native_enum=False, length=32), default=EpisodeStatus.recording, index=True
    )
    source: Mapped[EpisodeSource] = mapped_column(Enum(EpisodeSource, native_enum=False, length=32))
    split: Mapped[EpisodeSplit] = mapped_column(
        Enum(EpisodeSplit, native_enum=False, length=32), default=EpisodeSplit.train
    )
    success: Mapped[bool | None] = mapped_column(default=None)
    frame_count: Mapped[int] = mapped_column(Integer, default=0)
    duration_s: Mapped[float] = mapped_column(Float, default=0.0)
    store_path: Mapped[str] = mapped_column(String(500), unique=True)
    object_x: Mapped[float | None] = mapped_column(default=None)
    object_y: Mapped[float | None] = mapped_column(default=None)
    object_yaw_deg: Mapped[float | None] = mapped_column(default=None)
    seed: Mapped[int | None] = mapped_column(default=None)
