"""The access token: `Authorization: Bearer <token>` or the session cookie set by opening a page with `?token=`.

With `VMC_API_TOKEN` unset (loopback only, the default) everything is open. With it set, every `/api/v1` route
(`/health` included), the web pages and `/docs` need it. A browser user opens `http://host:port/?token=XYZ` once:
the server answers with a redirect to the same page without the token in the address and an HttpOnly,
SameSite=Strict cookie holding a digest of the token (never the token itself); the pages and the API accept that
cookie from then on. Without it a page gets a 401 page that says how to get in, an API route a JSON 401.
The check runs in a middleware in front of everything (so no path trick reaches a file unchecked) and again as
the API routers' dependency (so OpenAPI shows the bearer scheme).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Awaitable, Callable
from html import escape
from urllib.parse import urlencode

from fastapi import Request, Response
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse

COOKIE_NAME = "vmc_session"
COOKIE_MAX_AGE_S = 30 * 24 * 3600
API_PREFIX = "/api/"


def cookie_value(token: str) -> str:
    """What the session cookie holds for `token`: a keyed digest, so the cookie never carries the token."""
    return hmac.new(token.encode(), b"vmc-session-cookie-v1", hashlib.sha256).hexdigest()


def bearer_ok(header: str | None, token: str) -> bool:
    """Whether an `Authorization` header carries `Bearer <token>`."""
    if not header:
        return False
    scheme, _, credentials = header.partition(" ")
    return scheme.lower() == "bearer" and secrets.compare_digest(credentials.strip().encode(), token.encode())


def cookie_ok(cookie: str | None, token: str) -> bool:
    """Whether the session cookie matches `token`."""
    return cookie is not None and secrets.compare_digest(cookie.encode(), cookie_value(token).encode())


def request_authorized(request: Request, token: str) -> bool:
    """The request carries the token as a bearer header or as the session cookie."""
    return bearer_ok(request.headers.get("authorization"), token) or cookie_ok(request.cookies.get(COOKIE_NAME), token)


def unauthorized_json() -> JSONResponse:
    return JSONResponse(
        {"detail": "missing or wrong token: send 'Authorization: Bearer <token>' or open the page with ?token="},
        status_code=401,
        headers={"WWW-Authenticate": "Bearer"},
    )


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


def _without_token(request: Request) -> str:
    query = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
    return request.url.path + (f"?{urlencode(query)}" if query else "")


Next = Callable[[Request], Awaitable[Response]]


def token_middleware(get_token: Callable[[], str | None]) -> Callable[[Request, Next], Awaitable[Response]]:
    """HTTP middleware: every path needs the token (API routes answer JSON, pages the 401 page)."""

    async def guard(request: Request, call_next: Next) -> Response:
        token = get_token()
        if token is None:
            return await call_next(request)
        if request.url.path.startswith(API_PREFIX):
            return await call_next(request) if request_authorized(request, token) else unauthorized_json()
        offered = request.query_params.get("token")
        if offered is not None:
            if not secrets.compare_digest(offered.encode(), token.encode()):
                return token_required_page(wrong=True)
            response = RedirectResponse(_without_token(request), status_code=303)
            response.set_cookie(
                COOKIE_NAME,
                cookie_value(token),
                max_age=COOKIE_MAX_AGE_S,
                httponly=True,
                samesite="strict",
                secure=request.url.scheme == "https",
            )
            return response
        if not request_authorized(request, token):
            return token_required_page(wrong=False)
        return await call_next(request)

    return guard
