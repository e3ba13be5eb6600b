"""`sessions`: browser sessions opened with `/?token=`; the cookie is random and only its digest is stored."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import String
from sqlalchemy.orm import Mapped, mapped_column

from server.db.base import NEVER_REUSE_IDS, Base, utcnow


class BrowserSession(Base):
    """One browser's session: valid while not revoked, not expired and issued for the token the server has now."""

    __tablename__ = "sessions"
    __table_args__ = (NEVER_REUSE_IDS,)

    id: Mapped[int] = mapped_column(primary_key=True)
    cookie_digest: Mapped[str] = mapped_column(String(64), unique=True)  # SHA-256 of the cookie value, hex
    token_digest: Mapped[str] = mapped_column(String(64))  # of the token it was issued for: a new token ends it
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_seen: Mapped[datetime] = mapped_column(default=utcnow)
    revoked: Mapped[bool] = mapped_column(default=False)
