"""`rollouts`: one closed-loop rollout of an evaluation: configuration, outcome, final errors."""

from __future__ import annotations

from sqlalchemy import Float, ForeignKey, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from server.db.base import NEVER_REUSE_IDS, Base, TimestampMixin


class Rollout(TimestampMixin, Base):
    __tablename__ = "rollouts"
    __table_args__ = NEVER_REUSE_IDS

    id: Mapped[int] = mapped_column(primary_key=True)
    evaluation_id: Mapped[int] = mapped_column(ForeignKey("evaluations.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    object_x: Mapped[float] = mapped_column(Float)
    object_y: Mapped[float] = mapped_column(Float)
    object_yaw_deg: Mapped[float] = mapped_column(Float)
    success: Mapped[bool]
    translation_error_m: Mapped[float | None] = mapped_column(Float, default=None)
    rotation_error_deg: Mapped[float | None] = mapped_column(Float, default=None)
    termination: Mapped[str] = mapped_column(String(64), default="")
    episode_id: Mapped[int | None] = mapped_column(ForeignKey("episodes.id", ondelete="SET NULL"))
