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
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import viser

from app.console.access.browser_storage import ask_local_storage
from app.console.access.guard import ConsoleGuard
from app.console.access.keys import Keys
from app.console.access.roles import MAX_ATTEMPTS, LoginLimiter, masked_input_html

log = logging.getLogger(__name__)

REMEMBERED_KEY = "delineate-observer-key"
"""The browser's local-storage entry that remembers the observer key."""
ASKERS = 8
"""Remembered keys checked at once (more wait their turn; a check takes milliseconds).
No thread waits for a browser's answer."""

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
        guard.proxy_key = keys.proxy_key
        self.limiter = LoginLimiter(clock) if clock is not None else LoginLimiter()
        self.operator_login: Callable[[viser.ClientHandle, str], object] | None = None
        self._admitted_callbacks: list[ClientCallback] = []
        self._left_callbacks: list[ClientCallback] = []
        self._lock = threading.Lock()
        self._admitted: dict[int, viser.ClientHandle] = {}
        self._panels: dict[int, Any] = {}
        self._generation = 0
        """Counts the key changes: an admission checked against older keys is void."""
        self._askers = ThreadPoolExecutor(max_workers=ASKERS, thread_name_prefix="remembered-key")
        """Check the keys browsers remembered, as their answers come."""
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
        new key); a browser checked against the old keys and not yet in is not let in.
        Runs on the access file watcher's thread."""
        with self._lock:
            old, self.keys = self.keys, keys
            self.guard.proxy_key = keys.proxy_key
            if (old.observer_key, old.operator_token) == (keys.observer_key, keys.operator_token):
                log.warning("the access file's proxy key changed: reload the proxy (nginx)")
                return  # `delineate proxy` added or changed it: nobody's key is void
            self._generation += 1
            cut = set(self._admitted)
        log.warning("the access keys changed: %d browser(s) cut, they need the new key", len(cut))
        self.guard.cut(cut)

    def close(self) -> None:
        """Stop asking browsers for remembered keys."""
        self._askers.shutdown(wait=False, cancel_futures=True)

    # -- viser's callbacks --------------------------------------------------------------

    def _connected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            keys, generation = self.keys, self._generation
        if keys.observer_key is None:
            self._admit(client, keys=keys, generation=generation, remember=False)
            return
        folder = client.gui.add_folder("Access", order=-200)
        with folder:
            client.gui.add_markdown(
                "**This console is by invitation.** Enter the observer key you were "
                "given (or the operator token). This browser remembers the key."
            )
            field = client.gui.add_text("Key", initial_value="")
            client.gui.add_html(masked_input_html(field))
            button = client.gui.add_button("Enter")
        with self._lock:
            self._panels[client.client_id] = folder

        @button.on_click
        def _(_event: viser.GuiEvent) -> None:
            attempt = str(field.value)
            field.value = ""
            self._try(client, attempt)

        self._ask_remembered(client)

    def _ask_remembered(self, client: viser.ClientHandle) -> None:
        """Ask ``client``'s browser for the key it remembered, without waiting: its
        answer is checked on the askers' pool when it comes. A socket that never answers
        (a script) holds no thread; the door closes it at its deadline."""
        ask_local_storage(client, REMEMBERED_KEY, self._askers, self._remembered)

    def _remembered(self, client: viser.ClientHandle, remembered: str) -> None:
        if self.guard.is_admitted(client.client_id):
            return
        if not self._try(client, remembered, remembered_key=True):
            client.local_storage.remove_item(REMEMBERED_KEY)  # a key from before a rotation

    def _check(self, address: str, attempt: str) -> tuple[str, Keys | None, int]:
        """Check ``attempt`` from ``address`` against the keys now, under the lock the
        keys change under: (what to tell the browser, or "" if it is in; the keys it
        matched; their generation)."""
        with self._lock:
            wait, whose = self.limiter.wait_s(address)
            if wait > 0:
                who = f"from {address}" if whose == "address" else "from several addresses"
                return f"too many wrong keys {who}; try again in {math.ceil(wait):.0f} s", None, 0
            keys = self.keys
            if keys.is_operator_token(attempt) or keys.admits(attempt):
                self.limiter.succeeded(address)
                return "", keys, self._generation
            lock = self.limiter.failed(address)
            count = self.limiter.failures(address)
        log.warning("wrong observer key from %s (%d in a row from there)", address, count)
        if lock > 0:
            log.warning("keys from %s locked for %.0f s", address, lock)
            return f"wrong key; too many from {address}: try again in {lock:.0f} s", None, 0
        return f"wrong key ({max(MAX_ATTEMPTS - count, 0)} attempts left)", None, 0

    def _try(
        self, client: viser.ClientHandle, attempt: str, *, remembered_key: bool = False
    ) -> bool:
        """Admit ``client`` if ``attempt`` (typed, or what its browser remembered) is
        the key or the token; returns whether it was."""
        address = self.guard.address_of(client.client_id) or "unknown"
        refusal, keys, generation = self._check(address, attempt)
        if keys is None:
            if not remembered_key:
                client.add_notification("Not admitted", refusal, color="red")
            elif refusal.startswith("wrong key"):
                client.add_notification(
                    "Not admitted",
                    "the key this browser remembered is no longer the key (it was changed): "
                    "enter the new one",
                    color="yellow",
                )
            return False
        if not self._admit(client, keys=keys, generation=generation, remember=not remembered_key):
            return False
        if keys.is_operator_token(attempt) and self.operator_login is not None:
            self.operator_login(client, attempt)
        return True

    def _admit(
        self,
        client: viser.ClientHandle,
        *,
        keys: Keys,
        generation: int,
        remember: bool,
    ) -> bool:
        """Admit ``client``, if the keys are still the ``generation`` it was checked
        against (a rotation in between cuts it instead); returns whether it is in."""
        with self._lock:
            if client.client_id in self._admitted:
                return True
            if generation != self._generation:
                return False  # the keys changed while it was checked
            self._admitted[client.client_id] = client
            panel = self._panels.pop(client.client_id, None)
        if client.client_id not in self.server.get_clients():
            self._disconnected(client)  # it left while its key was checked
            return False
        self.guard.admit(client.client_id)
        log.info("client %d admitted", client.client_id)
        if panel is not None:
            panel.remove()
        if remember and keys.observer_key is not None:
            client.local_storage.set_item(REMEMBERED_KEY, keys.observer_key)
        for callback in self._admitted_callbacks:
            callback(client)
        if client.client_id not in self.server.get_clients():
            # viser runs this and the disconnect callback on its thread pool: if the
            # browser left meanwhile, its disconnect may have been handled already
            self._disconnected(client)
        return True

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
