"""The door of the console: a browser is shown nothing of the scan until it gave the
observer key (or the operator token).

A browser that connects gets only its own key panel (the guard withholds the shared
scene, see ``guard.py``). The key it enters, or one it remembered from an earlier
visit (in the browser's local storage, under ``REMEMBERED_KEY``), admits it: the
guard starts sending the scene and the console's per-browser parts are built
(``on_admitted``). The operator token admits too and makes the browser the operator
at once. Wrong keys are limited by address like wrong tokens (``LoginLimiter``).
When the keys change (``delineate access rotate``), every admitted browser is cut;
it comes back to the key panel, since what it remembered is no longer the key.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any

import viser

from app.access import Keys
from app.console.guard import ConsoleGuard
from app.console.roles import MAX_ATTEMPTS, LoginLimiter

log = logging.getLogger(__name__)

REMEMBERED_KEY = "delineate-observer-key"
"""The browser's local-storage entry that remembers the observer key."""
REMEMBERED_TIMEOUT_S = 10.0
"""How long the console waits for a browser to say what key it remembered, s."""

ClientCallback = Callable[[viser.ClientHandle], None]


class AccessGate:
    """Admits browsers to one viser server. With ``keys.observer_key`` ``None`` every
    browser is admitted at once (a bench PC where the operator is alone)."""

    def __init__(
        self,
        server: viser.ViserServer,
        guard: ConsoleGuard,
        keys: Keys,
        *,
        clock: Callable[[], float] | None = None,
    ) -> None:
        """``operator_login(client, token)``, set by the console, makes an admitted
        client the operator (``None``: this server has no operator; the token admits
        like the key)."""
        self.server = server
        self.guard = guard
        self.keys = keys
        self.limiter = LoginLimiter(clock) if clock is not None else LoginLimiter()
        self.operator_login: Callable[[viser.ClientHandle, str], object] | None = None
        self._admitted_callbacks: list[ClientCallback] = []
        self._left_callbacks: list[ClientCallback] = []
        self._lock = threading.Lock()
        self._admitted: dict[int, viser.ClientHandle] = {}
        self._panels: dict[int, Any] = {}
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)

    # -- what the console hangs on it ---------------------------------------------------

    def on_admitted(self, callback: ClientCallback) -> ClientCallback:
        """Run ``callback(client)`` when a browser is admitted (instead of viser's
        ``on_client_connect``, which also sees browsers that never are)."""
        self._admitted_callbacks.append(callback)
        return callback

    def on_left(self, callback: ClientCallback) -> ClientCallback:
        """Run ``callback(client)`` when an admitted browser leaves."""
        self._left_callbacks.append(callback)
        return callback

    def clients(self) -> dict[int, viser.ClientHandle]:
        """The admitted browsers still connected, by client id (what notifications
        about the scan go to)."""
        connected = self.server.get_clients()
        with self._lock:
            return {i: c for i, c in self._admitted.items() if i in connected}

    def set_keys(self, keys: Keys) -> None:
        """Use ``keys`` from now on and cut every admitted browser (they must give the
        new key). Runs on the access file watcher's thread."""
        with self._lock:
            self.keys = keys
            cut = set(self._admitted)
        log.warning("the access keys changed: %d browser(s) cut, they need the new key", len(cut))
        self.guard.cut(cut)

    # -- viser's callbacks --------------------------------------------------------------

    def _connected(self, client: viser.ClientHandle) -> None:
        if self.keys.observer_key is None:
            self._admit(client, remember=False)
            return
        folder = client.gui.add_folder("Access", order=-200)
        with folder:
            client.gui.add_markdown(
                "**This console is by invitation.** Enter the observer key you were "
                "given (or the operator token). This browser remembers the key."
            )
            field = client.gui.add_text("Key", initial_value="")
            button = client.gui.add_button("Enter")
        with self._lock:
            self._panels[client.client_id] = folder

        @button.on_click
        def _(_event: viser.GuiEvent) -> None:
            attempt = str(field.value)
            field.value = ""
            self._try(client, attempt)

        threading.Thread(
            target=self._ask_remembered, args=(client,), name="remembered-key", daemon=True
        ).start()

    def _ask_remembered(self, client: viser.ClientHandle) -> None:
        try:
            remembered = client.local_storage.get_item(REMEMBERED_KEY, timeout=REMEMBERED_TIMEOUT_S)
        except (RuntimeError, TimeoutError):
            return  # gone, or a browser without local storage: the panel stays
        if not remembered or self.guard.is_admitted(client.client_id):
            return
        if self.keys.admits(remembered):
            self._admit(client, remember=False)
        else:
            client.local_storage.remove_item(REMEMBERED_KEY)  # a key from before a rotation

    def _try(self, client: viser.ClientHandle, attempt: str) -> None:
        address = self.guard.address_of(client.client_id) or "unknown"
        wait, whose = self.limiter.wait_s(address)
        if wait > 0:
            who = f"from {address}" if whose == "address" else "from several addresses"
            client.add_notification(
                "Not admitted",
                f"too many wrong keys {who}; try again in {math.ceil(wait):.0f} s",
                color="red",
            )
            return
        keys = self.keys
        is_token = keys.is_operator_token(attempt)
        if not (is_token or keys.admits(attempt)):
            lock = self.limiter.failed(address)
            count = self.limiter.failures(address)
            log.warning("wrong observer key from %s (%d in a row from there)", address, count)
            if lock > 0:
                log.warning("keys from %s locked for %.0f s", address, lock)
                text = f"wrong key; too many from {address}: try again in {lock:.0f} s"
            else:
                text = f"wrong key ({max(MAX_ATTEMPTS - count, 0)} attempts left)"
            client.add_notification("Not admitted", text, color="red")
            return
        self.limiter.succeeded(address)
        self._admit(client, remember=True)
        if is_token and self.operator_login is not None:
            self.operator_login(client, attempt)

    def _admit(self, client: viser.ClientHandle, *, remember: bool) -> None:
        with self._lock:
            if client.client_id in self._admitted:
                return
            self._admitted[client.client_id] = client
            panel = self._panels.pop(client.client_id, None)
        if client.client_id not in self.server.get_clients():
            self._disconnected(client)  # it left while its key was checked
            return
        self.guard.admit(client.client_id)
        log.info("client %d admitted", client.client_id)
        if panel is not None:
            panel.remove()
        if remember and self.keys.observer_key is not None:
            client.local_storage.set_item(REMEMBERED_KEY, self.keys.observer_key)
        for callback in self._admitted_callbacks:
            callback(client)
        if client.client_id not in self.server.get_clients():
            # viser runs this and the disconnect callback on its thread pool: if the
            # browser left meanwhile, its disconnect may have been handled already
            self._disconnected(client)

    def _disconnected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._panels.pop(client.client_id, None)
            was_admitted = self._admitted.pop(client.client_id, None) is not None
        if was_admitted:
            for callback in self._left_callbacks:
                try:
                    callback(client)
                except Exception:  # one part's teardown must not keep the others'
                    log.exception("tearing down client %d", client.client_id)
