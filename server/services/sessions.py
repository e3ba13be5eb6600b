"""Browser sessions: opened by giving the token once, checked on each request with the cookie, revoked together.

The cookie is random; the database keeps its SHA-256 digest (a leaked database opens no session) and a digest of
the token it was issued for, so restarting with another token ends every session, in every process at once.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from datetime import timedelta
from functools import lru_cache

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from server.db.base import utcnow
from server.db.engine import Database
from server.db.models import BrowserSession

MAX_AGE = timedelta(days=30)
# last_seen is refreshed at most this often: a write on every request would compete with the job queue's.
LAST_SEEN_EVERY = timedelta(minutes=1)
_TOKEN_SALT = b"vmc-session-token-v1"
_TOKEN_ROUNDS = 100_000


@lru_cache(maxsize=8)
def token_digest(token: str) -> str:
    """A slow digest of the token, what a session is bound to (slow: the database must not give the token away)."""
    return hashlib.pbkdf2_hmac("sha256", token.encode(), _TOKEN_SALT, _TOKEN_ROUNDS).hex()


def cookie_digest(cookie: str) -> str:
    """What the database keeps of a cookie (the cookie is 256 random bits: a fast digest is enough)."""
    return hashlib.sha256(cookie.encode()).hexdigest()


def open_session(session: Session, token: str) -> str:
    """Start a session for a browser that gave `token`; returns the cookie value, which is stored nowhere."""
    now = utcnow()
    session.execute(delete(BrowserSession).where(BrowserSession.created_at < now - MAX_AGE))
    cookie = secrets.token_urlsafe(32)
    session.add(
        BrowserSession(
            cookie_digest=cookie_digest(cookie), token_digest=token_digest(token), created_at=now, last_seen=now
        )
    )
    return cookie


def session_valid(db: Database, cookie: str, token: str) -> bool:
    """Whether `cookie` is a live session (not revoked, not expired) issued for `token`; notes that it was seen."""
    now = utcnow()
    with db.read() as s:
        row = s.scalars(select(BrowserSession).where(BrowserSession.cookie_digest == cookie_digest(cookie))).first()
    if row is None or row.revoked or row.created_at < now - MAX_AGE:
        return False
    if not hmac.compare_digest(row.token_digest, token_digest(token)):
        return False
    if now - row.last_seen > LAST_SEEN_EVERY:
        with db.write() as s:
            s.execute(update(BrowserSession).where(BrowserSession.id == row.id).values(last_seen=now))
    return True


def revoke_all(session: Session) -> int:
    """Revoke every live session (each browser must give the token again); returns how many were live."""
    live = BrowserSession.revoked.is_(False)
    count = session.scalar(select(func.count()).select_from(BrowserSession).where(live)) or 0
    session.execute(update(BrowserSession).where(live).values(revoked=True))
    return int(count)
