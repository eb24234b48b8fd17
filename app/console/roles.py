"""Who may do what in the console: one operator (with the token ``serve`` printed),
everyone else an observer.

viser has no roles: every client sees the shared scene and any shared control (and a
disabled shared control still fires). So nothing that commands the bench is ever shared:
operator controls are built in the operator's own ``client.gui`` after the token is
checked on the server, and torn down when that client leaves.
"""

from __future__ import annotations

import hmac
import logging
import secrets
import threading
from collections.abc import Callable
from typing import Any

import viser

log = logging.getLogger(__name__)

MAX_ATTEMPTS = 5
"""Wrong tokens a browser may send before its login is locked."""


def new_token() -> str:
    """A fresh operator token (128 bits, URL-safe)."""
    return secrets.token_urlsafe(16)


class Roles:
    """The role bookkeeping, without viser: one operator at a time, locked after
    ``MAX_ATTEMPTS`` wrong tokens."""

    def __init__(self, token: str) -> None:
        if len(token) < 12:
            raise ValueError("the operator token must be at least 12 characters")
        self._token = token.encode()
        self._lock = threading.Lock()
        self.operator: int | None = None
        self._failures: dict[int, int] = {}

    def login(self, client_id: int, attempt: str) -> str:
        """Try ``attempt`` for ``client_id``: returns ``"operator"`` or says why not."""
        with self._lock:
            if self._failures.get(client_id, 0) >= MAX_ATTEMPTS:
                return "locked: too many wrong tokens from this browser; reload to try again"
            if not hmac.compare_digest(attempt.strip().encode(), self._token):
                self._failures[client_id] = self._failures.get(client_id, 0) + 1
                left = MAX_ATTEMPTS - self._failures[client_id]
                return f"wrong token ({left} attempts left)"
            if self.operator is not None and self.operator != client_id:
                return "another browser is the operator; it must leave first"
            self.operator = client_id
            self._failures.pop(client_id, None)
            return "operator"

    def is_operator(self, client_id: int) -> bool:
        with self._lock:
            return self.operator == client_id

    def leave(self, client_id: int) -> bool:
        """Forget ``client_id``; returns whether it was the operator."""
        with self._lock:
            self._failures.pop(client_id, None)
            if self.operator == client_id:
                self.operator = None
                return True
            return False


class OperatorGate:
    """Per-client login panel; ``build_operator(client)`` makes the operator's controls
    (in ``client.gui``) and returns their handles, removed when the operator leaves."""

    def __init__(
        self,
        server: viser.ViserServer,
        token: str,
        build_operator: Callable[[viser.ClientHandle], list[Any]],
    ) -> None:
        self.server = server
        self.roles = Roles(token)
        self._build_operator = build_operator
        self._panels: dict[int, list[Any]] = {}
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)

    def _connected(self, client: viser.ClientHandle) -> None:
        folder = client.gui.add_folder("Role", order=-100)  # the login comes first
        with folder:
            status = client.gui.add_markdown("**observer**: you can watch; nothing here moves")
            field = client.gui.add_text("Operator token", initial_value="")
            button = client.gui.add_button("Become operator")

        @button.on_click
        def _(_event: viser.GuiEvent) -> None:
            outcome = self.roles.login(client.client_id, field.value)
            field.value = ""
            if outcome != "operator":
                client.add_notification("Not the operator", outcome, color="red")
                return
            log.info("client %d is the operator", client.client_id)
            status.content = "**operator**: the bench is yours"
            field.remove()
            button.remove()
            self._panels[client.client_id] = self._build_operator(client)
            if client.client_id not in self.server.get_clients():
                # viser runs this and the disconnect callback on its thread pool: if the
                # browser left meanwhile, its disconnect may have been handled already
                self._disconnected(client)

    def _disconnected(self, client: viser.ClientHandle) -> None:
        if self.roles.leave(client.client_id):
            log.info("the operator (client %d) left", client.client_id)
        for handle in self._panels.pop(client.client_id, []):
            try:
                handle.remove()
            except Exception:  # the client is gone; its handles may be too
                pass


def estop_panel(estop: Callable[[], None]) -> Callable[[viser.ClientHandle], list[Any]]:
    """The operator's bench controls (this version: the E-stop), built in their own GUI."""

    def build(client: viser.ClientHandle) -> list[Any]:
        folder = client.gui.add_folder("Bench", order=-10)
        with folder:
            button = client.gui.add_button("E-STOP", color="red", hint="stops the bench at once")

        @button.on_click
        def _(_event: viser.GuiEvent) -> None:
            estop()
            client.add_notification(
                "E-stop",
                "The bench stopped and latched an alarm. Check the sample and the tool, "
                "then unlock and home before going on.",
                color="red",
            )

        return [folder]  # removing the folder removes what is in it

    return build
