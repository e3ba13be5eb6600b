"""Setting a viser GUI input from the server, as a user's change in the browser would."""

from __future__ import annotations

from typing import Any


def set_value(handle: Any, value: object) -> None:
    """Set a GUI input's value from the server (viser's stubs type `value` read-only; it is assignable)."""
    handle.value = value
