"""Who may talk to the server: the Host allow-list, the Origin check, the access token and browser sessions.

Every request must name, in `Host`, a host the server answers to (loopback names, the bind address,
`VMC_ALLOWED_HOSTS`), else 400: so a page on another site whose name resolves to this machine (DNS rebinding)
gets nothing. A browser's POST, PUT, PATCH or DELETE sent from a page of another origin gets 403.

With `VMC_API_TOKEN` unset (loopback only, the default) that is all. With it set, every `/api/v1` route
(`/health` included), the web pages and `/docs` need it. A browser user opens `http://host:port/?token=XYZ` once:
the server answers with a redirect to the same path on this site without the token and an HttpOnly,
SameSite=Strict cookie (`Secure` over HTTPS) naming a random server-side session (server/services/sessions.py);
the pages and the API accept that cookie from then on. Scripts send `Authorization: Bearer <token>`. Without
either a page gets a 401 page that says how to get in, an API route a JSON 401. Wrong tokens are counted per
client address: after `FailureLimiter.limit` in a minute the address gets 429 with a Retry-After that doubles
with each further miss.
The check runs in a middleware in front of everything (so no path trick reaches a file unchecked) and again as
the API routers' dependency (so OpenAPI shows the bearer scheme).
"""

from __future__ import annotations

import math
import re
import secrets
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from html import escape
from urllib.parse import quote, urlencode, urlsplit

from fastapi import FastAPI, Request, Response
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse
from starlette.concurrency import run_in_threadpool

from server.settings import Settings

COOKIE_NAME = "vmc_session"
COOKIE_MAX_AGE_S = 30 * 24 * 3600
API_PREFIX = "/api/"
MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
UNAUTHORIZED = "missing or wrong token: send 'Authorization: Bearer <token>' or open the page with ?token="
_HOST_NAME = re.compile(r"[a-z0-9._:-]+")


# --- which host, origin and client a request comes from ---------------------------------------------------------


def host_name(host_header: str | None) -> str | None:
    """The host of a `Host` header: lower case, without port, brackets or trailing dot; None if malformed."""
    if not host_header:
        return None
    value = host_header.strip().lower()
    if value.startswith("["):
        name, closed, rest = value[1:].partition("]")  # an IPv6 address: [::1]:8000
        if not closed or (rest and not (rest.startswith(":") and rest[1:].isdigit())):
            return None
    else:
        name, _, port = value.partition(":")
        if port and not port.isdigit():
            return None
    name = name.rstrip(".")
    return name if name and _HOST_NAME.fullmatch(name) else None


def _first_forwarded(headers: Mapping[str, str], header: str) -> str | None:
    """The first entry of an X-Forwarded-* header (the one the outermost proxy set), or None."""
    first = (headers.get(header) or "").split(",")[0].strip()
    return first or None


def public_host(headers: Mapping[str, str], trust_proxy: bool) -> str | None:
    """The host (and port) the client addressed: a trusted proxy's X-Forwarded-Host, else the Host header."""
    forwarded = _first_forwarded(headers, "x-forwarded-host") if trust_proxy else None
    return forwarded or headers.get("host")


def public_scheme(scheme: str, headers: Mapping[str, str], trust_proxy: bool) -> str:
    """`http` or `https` as the client sees it: a trusted proxy's X-Forwarded-Proto, else the connection's."""
    forwarded = _first_forwarded(headers, "x-forwarded-proto") if trust_proxy else None
    return (forwarded or scheme).lower()


def client_address(peer: str | None, headers: Mapping[str, str], trust_proxy: bool) -> str:
    """Who is asking: the peer address, or behind a trusted proxy the peer it saw (X-Forwarded-For's last entry).

    The last entry is the one the proxy itself added; earlier ones come from the client and prove nothing.
    """
    last = (headers.get("x-forwarded-for") or "").split(",")[-1].strip() if trust_proxy else ""
    return last or peer or "unknown"


def same_origin(origin: str, scheme: str, host_header: str | None) -> bool:
    """Whether a browser's `Origin` is the scheme, host and port the request was sent to (`scheme`, `Host`)."""
    if host_header is None:
        return False
    origin_parts, target = urlsplit(origin), urlsplit(f"//{host_header}")
    if origin_parts.scheme != scheme or not origin_parts.hostname or not target.hostname:
        return False  # includes `Origin: null` (sandboxed frames, file: pages)
    default_port = 443 if scheme == "https" else 80
    try:
        ports = (origin_parts.port or default_port, target.port or default_port)
    except ValueError:  # a port out of range
        return False
    return origin_parts.hostname.rstrip(".") == target.hostname.rstrip(".") and ports[0] == ports[1]


def refusal(
    headers: Mapping[str, str], settings: Settings, *, scheme: str, check_origin: bool
) -> tuple[int, str] | None:
    """Why a request is refused before anything else (400: a host not served; 403: another origin), or None.

    `scheme`: what the request came over. `check_origin` for requests a foreign page must not send: mutating API
    calls, websocket handshakes. A request without `Origin` does not come from a page's script (browsers send it
    on those), so it passes.
    """
    host_header = public_host(headers, settings.trust_proxy)
    name = host_name(host_header)
    if name is None or not settings.answers_to(name):
        shown = (host_header or "")[:100]
        return 400, f"this server does not answer to host {shown!r}: add the name to VMC_ALLOWED_HOSTS"
    origin = headers.get("origin")
    scheme = public_scheme(scheme, headers, settings.trust_proxy)
    if check_origin and origin is not None and not same_origin(origin, scheme, host_header):
        return 403, (
            f"cross-origin request refused: Origin {origin[:100]!r} is not this server ({scheme}://{host_header}); "
            "behind an HTTPS proxy, set VMC_TRUST_PROXY=true"
        )
    return None


# --- wrong tokens: counted per address, refused with growing back-off -----------------------------------------


@dataclass
class _Misses:
    recent: deque[float] = field(default_factory=deque)  # times of the misses within the window
    strikes: int = 0  # lockouts so far; each further miss doubles the next one
    locked_until: float = 0.0
    last_miss: float = 0.0


class FailureLimiter:
    """Wrong tokens per client address: `limit` within `window_s` lock the address out for `lock_s`, doubled
    with each further miss (up to `max_lock_s`). A right token, or `max_lock_s` without a miss, forgets it.

    In-process: each process (API, viser app) counts its own; `max_clients` bounds the memory a flood can take.
    """

    def __init__(
        self,
        limit: int = 5,
        window_s: float = 60.0,
        lock_s: float = 30.0,
        max_lock_s: float = 3600.0,
        max_clients: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.limit, self.window_s, self.lock_s, self.max_lock_s = limit, window_s, lock_s, max_lock_s
        self.max_clients = max_clients
        self._clock = clock
        self._misses: OrderedDict[str, _Misses] = OrderedDict()
        self._lock = threading.Lock()

    def retry_after(self, client: str) -> float | None:
        """Seconds until `client` may try a token again; None when it may now."""
        with self._lock:
            record = self._misses.get(client)
            left = record.locked_until - self._clock() if record is not None else 0.0
            return left if left > 0 else None

    def failed(self, client: str) -> None:
        """`client` gave a wrong token."""
        now = self._clock()
        with self._lock:
            record = self._misses.pop(client, None)
            if record is None or now - max(record.locked_until, record.last_miss) > self.max_lock_s:
                record = _Misses()  # never seen, or quiet for long since its last lockout: a fresh start
            self._misses[client] = record  # the newest at the end: a full table drops the longest quiet
            while record.recent and now - record.recent[0] > self.window_s:
                record.recent.popleft()
            record.recent.append(now)
            record.last_miss = now
            if record.strikes or len(record.recent) >= self.limit:
                record.locked_until = now + min(self.lock_s * 2**record.strikes, self.max_lock_s)
                record.strikes += 1
            while len(self._misses) > self.max_clients:
                self._misses.popitem(last=False)

    def succeeded(self, client: str) -> None:
        """`client` gave the right token."""
        with self._lock:
            self._misses.pop(client, None)


# --- the token and the session cookie --------------------------------------------------------------------------


@dataclass(frozen=True)
class Verdict:
    """The outcome of checking a request's credentials."""

    ok: bool
    retry_after_s: float | None = None  # set: refused for too many wrong tokens from this address
    wrong_token: bool = False


def check_token(limiter: FailureLimiter, client: str, offered: str, token: str) -> Verdict:
    """Compare a token a client gave with the server's, unless the client is locked out for earlier misses."""
    wait = limiter.retry_after(client)
    if wait is not None:
        return Verdict(False, retry_after_s=wait)
    if secrets.compare_digest(offered.encode(), token.encode()):
        limiter.succeeded(client)
        return Verdict(True)
    limiter.failed(client)
    return Verdict(False, wrong_token=True)


def request_client(request: Request, settings: Settings) -> str:
    """The address wrong tokens are counted against."""
    return client_address(request.client.host if request.client else None, request.headers, settings.trust_proxy)


def _check_request_token(request: Request, settings: Settings, offered: str) -> Verdict:
    assert settings.api_token is not None
    return check_token(request.app.state.auth_limiter, request_client(request, settings), offered, settings.api_token)


def authenticate(request: Request) -> Verdict:
    """A bearer header (checked, counted when wrong) or the session cookie; blocking (database), so not in the loop."""
    from server.services.sessions import session_valid

    settings: Settings = request.app.state.settings
    assert settings.api_token is not None
    header = request.headers.get("authorization")
    if header is not None:
        scheme, _, credentials = header.partition(" ")
        offered = credentials.strip() if scheme.lower() == "bearer" else ""
        return _check_request_token(request, settings, offered)
    cookie = request.cookies.get(COOKIE_NAME)
    # A cookie is 256 random bits: guessing one is hopeless, so a stale one (revoked, old token) is not a miss.
    return Verdict(cookie is not None and session_valid(request.app.state.db, cookie, settings.api_token))


def open_browser_session(request: Request) -> str:
    """A new session for a browser that gave the right token; returns the cookie value."""
    from server.services.sessions import open_session

    settings: Settings = request.app.state.settings
    assert settings.api_token is not None
    with request.app.state.db.write() as session:
        return open_session(session, settings.api_token)


def unauthorized_json() -> JSONResponse:
    return JSONResponse({"detail": UNAUTHORIZED}, status_code=401, headers={"WWW-Authenticate": "Bearer"})


def too_many_attempts(retry_after_s: float) -> tuple[str, dict[str, str]]:
    """The detail and headers of the 429 an address locked out after wrong tokens gets."""
    seconds = math.ceil(retry_after_s)
    return f"too many wrong tokens from this address: try again in {seconds} s", {"Retry-After": str(seconds)}


def token_required_page(wrong: bool) -> HTMLResponse:
    """The 401 page a browser gets without the token."""
    reason = "That token is wrong." if wrong else "This server requires an access token."
    body = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Token required · Visuomotor Correspondence</title>
<style>body{{font-family:system-ui,sans-serif;max-width:40em;margin:4em auto;color:#222}}
code{{background:#f4f4f6;padding:0.1em 0.3em}}</style></head>
<body><h1 id="token-required">Token required</h1>
<p>{escape(reason)} Open this page once with the token in the address, e.g.
<code>http://&lt;host&gt;:&lt;port&gt;/?token=&lt;VMC_API_TOKEN&gt;</code>; the browser then keeps a session
cookie. Scripts send <code>Authorization: Bearer &lt;token&gt;</code>.</p></body></html>
"""
    return HTMLResponse(body, status_code=401, headers={"WWW-Authenticate": "Bearer"})


def same_site_path(request: Request) -> str:
    """Where to send a browser after it gave the token: this path on this site, without the token.

    Path-only with exactly one leading slash, re-quoted: `//evil.example/`, `/\\evil.example` or `/%09/evil.example`
    (a tab browsers drop) would otherwise be read by the browser as another site.
    """
    decoded: str = request.scope["path"]  # `request.url.path` is re-encoded, and drops tabs as browsers do
    path = "/" + quote(decoded.lstrip("/\\"), safe="/")
    query = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
    return path + (f"?{urlencode(query)}" if query else "")


Next = Callable[[Request], Awaitable[Response]]


async def _token_gate(request: Request, call_next: Next, settings: Settings) -> Response:
    """Let the request through if it carries the token or a live session; a page given `?token=` gets a cookie."""
    api = request.scope["path"].startswith(API_PREFIX)  # the decoded path, the one the router matches
    offered = None if api else request.query_params.get("token")
    if offered is not None:
        verdict = _check_request_token(request, settings, offered)
        if verdict.ok:
            response = RedirectResponse(same_site_path(request), status_code=303)
            response.set_cookie(
                COOKIE_NAME,
                await run_in_threadpool(open_browser_session, request),
                max_age=COOKIE_MAX_AGE_S,
                httponly=True,
                samesite="strict",
                secure=public_scheme(request.url.scheme, request.headers, settings.trust_proxy) == "https",
            )
            return response
    else:
        verdict = await run_in_threadpool(authenticate, request)
    if verdict.retry_after_s is not None:
        detail, headers = too_many_attempts(verdict.retry_after_s)
        return JSONResponse({"detail": detail}, status_code=429, headers=headers)
    if not verdict.ok:
        return unauthorized_json() if api else token_required_page(wrong=verdict.wrong_token)
    request.state.authenticated = True  # the routers' dependency need not check again
    return await call_next(request)


def access_middleware(app: FastAPI) -> Callable[[Request, Next], Awaitable[Response]]:
    """HTTP middleware: the host and origin checks, then (with a token) the token or session check."""

    async def guard(request: Request, call_next: Next) -> Response:
        settings: Settings = app.state.settings
        mutating = request.method in MUTATING_METHODS
        refused = refusal(request.headers, settings, scheme=request.url.scheme, check_origin=mutating)
        if refused is not None:
            return JSONResponse({"detail": refused[1]}, status_code=refused[0])
        if settings.api_token is None:
            return await call_next(request)
        return await _token_gate(request, call_next, settings)

    return guard
