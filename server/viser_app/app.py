"""The viser app: one ViserServer, a token gate per client, and tools that each add a tab.

Every scene node and GUI element is client-scoped, so that a client that has not passed the gate sees nothing.
A tool (teleop today; the correspondence explorer, rollout replay and job launcher later) implements `Tool`:
`attach` builds its tab for a client that passed the gate, `detach` forgets a client that left.
"""

from __future__ import annotations

import logging
import secrets
import threading
from typing import Protocol

import viser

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


class ViserApp:
    """The ViserServer and the tools it shows to clients that passed the token gate."""

    def __init__(self, settings: Settings, tools: list[Tool], port: int | None = None) -> None:
        self.settings = settings
        self.tools = tools
        self._token = settings.api_token
        self._lock = threading.Lock()
        self._admitted: set[int] = set()
        self.server = viser.ViserServer(
            host=settings.host, port=settings.viser_port if port is None else port, label=TITLE, verbose=False
        )
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def _connect(self, client: viser.ClientHandle) -> None:
        if self._token is None:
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
            if secrets.compare_digest(field.value.encode(), self._token.encode()):
                for handle in (notice, field, unlock):
                    handle.remove()
                self._admit(client)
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
