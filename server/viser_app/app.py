"""The viser app: one ViserServer, a token gate per client, and tools that each add a tab.

Every scene node and GUI element is client-scoped, so that a client that has not passed the gate sees nothing.
Before the gate, the websocket handshake itself is checked like an API request (server/api/auth.py): a `Host` the
server does not answer to gets 400, an `Origin` of another site 403, so a page elsewhere cannot drive the arm.
Wrong tokens at the gate are counted per client address, as on the API. A browser that opened a session on the
dashboard (its cookie, sent to this port as to any other of the host) passes the gate without typing the token.
A tool (teleop today; the correspondence explorer, rollout replay and job launcher later) implements `Tool`:
`attach` builds its tab for a client that passed the gate, `detach` forgets a client that left.
"""

from __future__ import annotations

import http.cookies
import logging
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol

import viser
import websockets.asyncio.server
from websockets.asyncio.server import ServerConnection
from websockets.http11 import Request, Response

from server.api.auth import COOKIE_NAME, FailureLimiter, check_token, client_address, refusal
from server.settings import Settings

log = logging.getLogger("vmc.viser")

TITLE = "Visuomotor Correspondence"


class Tool(Protocol):
    """A part of the viser app with its own tab."""

    title: str

    def attach(self, client: viser.ClientHandle, tab: viser.GuiTabHandle) -> None:
        """Build this tool's controls (inside `tab`) and scene for `client`."""

    def detach(self, client_id: int) -> None:
        """`client_id` disconnected."""

    def close(self) -> None:
        """Stop background work."""


Handshake = Callable[[ServerConnection, Request], Response | None]


@contextmanager
def handshake_check(check: Handshake) -> Iterator[list[bool]]:
    """While a ViserServer starts inside this block, its websockets server runs `check` first on every request.

    viser offers no hook for the opening handshake: it calls `websockets.asyncio.server.serve` itself, passing its
    own `process_request` (which serves its static files). For as long as the server takes to start, that name
    is a wrapper that chains `check` in front of viser's hook; the server keeps the chained hook for its life.
    `check` answers a Response to refuse the request, None to let viser handle it. The list yielded is non-empty
    once the wrapper was used (a viser that starts its server another way must be refused, not trusted).
    """
    original = websockets.asyncio.server.serve
    installed: list[bool] = []

    def serve(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        installed.append(True)

        def chained(connection: ServerConnection, request: Request) -> Any:
            refused = check(connection, request)
            if refused is not None or process_request is None:
                return refused
            return process_request(connection, request)

        return original(*args, process_request=chained, **kwargs)

    setattr(websockets.asyncio.server, "serve", serve)  # noqa: B010  (mypy: a class is not assignable)
    try:
        yield installed
    finally:
        setattr(websockets.asyncio.server, "serve", original)  # noqa: B010


class ViserApp:
    """The ViserServer and the tools it shows to clients that passed the token gate."""

    def __init__(
        self,
        settings: Settings,
        tools: list[Tool],
        port: int | None = None,
        session_valid: Callable[[str], bool] | None = None,
    ) -> None:
        """`session_valid`: whether a dashboard session cookie is live (without it, only the token opens the gate)."""
        self.settings = settings
        self._session_valid = session_valid
        self.tools = tools
        self._token = settings.api_token
        self._lock = threading.Lock()
        self._admitted: set[int] = set()
        self._limiter = FailureLimiter()
        with handshake_check(self._handshake) as installed:
            self.server = viser.ViserServer(
                host=settings.host, port=settings.viser_port if port is None else port, label=TITLE, verbose=False
            )
        if not installed:
            self.server.stop()
            raise RuntimeError(
                f"viser {viser.__version__} did not start its server through websockets.asyncio.server.serve, so "
                "its handshake cannot be checked (Host, Origin): use the viser version the project pins"
            )
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def _handshake(self, connection: ServerConnection, request: Request) -> Response | None:
        """Refuse a request naming a host this server does not answer to, or a websocket opened by another site."""
        upgrade = request.headers.get("Upgrade", "").lower() == "websocket"
        refused = refusal(request.headers, self.settings, scheme="http", check_origin=upgrade)  # viser: plain HTTP
        if refused is None:
            return None
        log.warning("viser refused a %s: %s", "websocket" if upgrade else "request", refused[1])
        return connection.respond(refused[0], refused[1] + "\n")

    def _connection(self, client: viser.ClientHandle) -> ServerConnection | None:
        """`client`'s websocket (viser keeps the connections privately, by client id)."""
        connection: ServerConnection | None = self.server._websock_server._live_connections.get(client.client_id)
        return connection

    def _client_address(self, client: viser.ClientHandle) -> str:
        """The address of `client`'s websocket peer."""
        connection = self._connection(client)
        if connection is None:
            return "unknown"  # shared by every client it happens to: stricter, never looser
        peer = connection.remote_address[0] if connection.remote_address else None
        return client_address(peer, connection.request.headers if connection.request else {}, self.settings.trust_proxy)

    def _has_session(self, client: viser.ClientHandle) -> bool:
        """Whether `client`'s handshake carried a live dashboard session cookie."""
        connection = self._connection(client)
        if self._session_valid is None or connection is None or connection.request is None:
            return False
        jar = http.cookies.SimpleCookie()
        try:
            jar.load(connection.request.headers.get("Cookie", ""))
        except http.cookies.CookieError:
            return False
        morsel = jar.get(COOKIE_NAME)
        # A cookie is 256 random bits: a stale one (revoked, old token) is not a guess, so it is not counted.
        return morsel is not None and self._session_valid(morsel.value)

    def _connect(self, client: viser.ClientHandle) -> None:
        if self._token is None or self._has_session(client):
            self._admit(client)
        else:
            self._gate(client)

    def _gate(self, client: viser.ClientHandle) -> None:
        """Ask for the token before anything else is sent to this client."""
        notice = client.gui.add_markdown("This app needs the access token (`VMC_API_TOKEN`).")
        field = client.gui.add_text("access token", initial_value="")
        unlock = client.gui.add_button("unlock")

        @unlock.on_click
        def _(_event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
            assert self._token is not None
            verdict = check_token(self._limiter, self._client_address(client), field.value, self._token)
            if verdict.ok:
                for handle in (notice, field, unlock):
                    handle.remove()
                self._admit(client)
            elif verdict.retry_after_s is not None:
                wait = f"too many wrong tokens: try again in {verdict.retry_after_s:.0f} s"
                log.warning("viser client %d is locked out after wrong tokens (%s)", client.client_id, wait)
                client.add_notification(wait, "", color="red", auto_close_seconds=4.0)
            else:
                log.warning("viser client %d gave a wrong token", client.client_id)
                client.add_notification("wrong token", "", color="red", auto_close_seconds=4.0)

    def _admit(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._admitted.add(client.client_id)
        tabs = client.gui.add_tab_group()
        for tool in self.tools:
            try:
                tool.attach(client, tabs.add_tab(tool.title))
            except Exception:
                log.exception("tool %s failed to attach client %d", tool.title, client.client_id)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            admitted = client.client_id in self._admitted
            self._admitted.discard(client.client_id)
        if admitted:
            for tool in self.tools:
                tool.detach(client.client_id)

    def close(self) -> None:
        for tool in self.tools:
            tool.close()
        self.server.stop()
