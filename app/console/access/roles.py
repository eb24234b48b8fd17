"""Who may do what in the console: one operator (with the token ``serve`` printed),
everyone else an observer.

viser has no roles: every client sees the shared scene and any shared control (and a
disabled shared control still fires). So nothing that commands the bench is ever shared:
operator controls are built in the operator's own ``client.gui`` after the token is
checked on the server, and torn down when that client leaves.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import viser

from app.console.access.browser_storage import ask_local_storage

log = logging.getLogger(__name__)

MAX_ATTEMPTS = 5
"""Wrong tokens an address may send before its logins are locked."""
FIRST_LOCK_S = 30.0
"""How long an address is locked after its ``MAX_ATTEMPTS``-th wrong token, s; each
further wrong token (after the lock ran out) doubles it."""
LONGEST_LOCK_S = 3600.0
"""The longest lock of one address, s."""
GLOBAL_WINDOW_S = 60.0
"""The window of the limit on wrong tokens from all addresses together, s."""
GLOBAL_MAX_FAILURES = 30
"""Wrong tokens from all addresses together in ``GLOBAL_WINDOW_S`` before every address
that has itself sent a wrong one waits (a guesser with many addresses gets at most this
many guesses a minute). An address that has not failed is never held back by it, so
guessers, however many, cannot lock the operator out."""
FORGET_AFTER_S = 24 * 3600.0
"""An address's wrong tokens are forgotten after this long without another, s."""
MAX_ADDRESSES = 10_000
"""Addresses the limiter remembers at most (the stalest are forgotten first)."""
PASS_KEY = "delineate-operator-pass"
"""The operator's browser's local-storage entry that keeps it the operator over a reload
or a lost link (``Roles.issue_pass``)."""
PASS_GRACE_S = 600.0
"""How long after the operator's browser left its pass still makes it the operator, s."""
PASS_PENDING_S = 60.0
"""How long a pass waits for the browser it replaces to be seen leaving, s: a reload's
new socket may arrive before the old one's close is handled, and a link that dropped
without a close is noticed only when its pings go unanswered (viser's socket: a ping
every 20 s, 20 s to answer)."""


def limit_key(address: str) -> str:
    """What the limiter counts by: the IPv4 address, or an IPv6 address's /64 (one
    host's share of a network; it can change the rest at will)."""
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return address
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.ip_network(f"{ip}/64", strict=False))
    return str(ip)


def new_token() -> str:
    """A fresh operator token (128 bits, URL-safe)."""
    return secrets.token_urlsafe(16)


class LoginLimiter:
    """Wrong-token bookkeeping by remote address (what a browser cannot renew by
    reconnecting) and for all addresses together. Times in s from ``clock``."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._failures: dict[str, int] = {}
        self._last_failure: dict[str, float] = {}
        self._locked_until: dict[str, float] = {}
        self._trusted: set[str] = set()
        self._recent: deque[float] = deque()

    def failures(self, address: str) -> int:
        """Wrong tokens from ``address`` since its last right one."""
        key = limit_key(address)
        if self.clock() - self._last_failure.get(key, -math.inf) > FORGET_AFTER_S:
            return 0
        return self._failures.get(key, 0)

    def wait_s(self, address: str) -> tuple[float, str]:
        """How long ``address`` must wait before its next attempt (0: it may try now),
        and whose lock it is (``"address"`` or ``"everyone"``)."""
        now = self.clock()
        key = limit_key(address)
        own = self._locked_until.get(key, 0.0) - now
        while self._recent and now - self._recent[0] >= GLOBAL_WINDOW_S:
            self._recent.popleft()
        shared = 0.0
        if (
            len(self._recent) >= GLOBAL_MAX_FAILURES
            and key not in self._trusted
            and self.failures(address) > 0
        ):
            shared = self._recent[0] + GLOBAL_WINDOW_S - now
        if own <= 0 and shared <= 0:
            return 0.0, ""
        return (own, "address") if own >= shared else (shared, "everyone")

    def failed(self, address: str) -> float:
        """Count a wrong token from ``address``; returns the lock it now has, s (0: none)."""
        now = self.clock()
        key = limit_key(address)
        count = self._failures[key] = self.failures(address) + 1
        self._last_failure[key] = now
        self._recent.append(now)
        if len(self._failures) > MAX_ADDRESSES:
            self._forget_stalest()
        if count < MAX_ATTEMPTS:
            return 0.0
        doublings = min(count - MAX_ATTEMPTS, 32)
        lock = min(FIRST_LOCK_S * 2.0**doublings, LONGEST_LOCK_S)
        self._locked_until[key] = now + lock
        return lock

    def _forget_stalest(self) -> None:
        stalest = sorted(self._last_failure, key=self._last_failure.__getitem__)
        for key in stalest[: len(stalest) - MAX_ADDRESSES // 2]:
            for table in (self._failures, self._last_failure, self._locked_until):
                table.pop(key, None)

    def succeeded(self, address: str) -> None:
        """Forget ``address``'s wrong tokens (the right one came from there); from now
        on the limit for all addresses together does not hold it back."""
        key = limit_key(address)
        for table in (self._failures, self._last_failure, self._locked_until):
            table.pop(key, None)
        if len(self._trusted) < MAX_ADDRESSES:
            self._trusted.add(key)


class Roles:
    """The role bookkeeping, without viser: one operator at a time; logins limited by
    address (``LoginLimiter``)."""

    def __init__(self, token: str, *, clock: Callable[[], float] = time.monotonic) -> None:
        if len(token) < 12:
            raise ValueError("the operator token must be at least 12 characters")
        self._token = token.encode()
        self._lock = threading.Lock()
        self.operator: int | None = None
        self.limiter = LoginLimiter(clock)
        self._clock = clock
        self._pass: bytes | None = None
        self._pass_holder: int | None = None
        self._pass_left_s: float | None = None

    def login(self, client_id: int, attempt: str, address: str = "unknown") -> str:
        """Try ``attempt`` for ``client_id`` from the IP ``address``: returns
        ``"operator"`` or says why not (a lock says how long to wait)."""
        with self._lock:
            wait, whose = self.limiter.wait_s(address)
            if wait > 0:
                who = f"from {address}" if whose == "address" else "from several addresses"
                return f"locked: too many wrong tokens {who}; try again in {math.ceil(wait):.0f} s"
            if not hmac.compare_digest(attempt.strip().encode(), self._token):
                lock = self.limiter.failed(address)
                count = self.limiter.failures(address)
                log.warning(
                    "wrong operator token from %s (client %d; %d in a row from there)",
                    address,
                    client_id,
                    count,
                )
                if lock > 0:
                    log.warning(
                        "operator logins from %s locked for %.0f s after %d wrong tokens",
                        address,
                        lock,
                        count,
                    )
                    return f"wrong token; too many from {address}: try again in {lock:.0f} s"
                _, whose = self.limiter.wait_s(address)
                if whose == "everyone":
                    log.warning(
                        "operator logins locked for every address that guessed: "
                        "%d wrong tokens in %.0f s",
                        GLOBAL_MAX_FAILURES,
                        GLOBAL_WINDOW_S,
                    )
                left = MAX_ATTEMPTS - count
                return f"wrong token ({left} attempts left)"
            if self.operator is not None and self.operator != client_id:
                return "another browser is the operator; it must leave first"
            self.operator = client_id
            self.limiter.succeeded(address)
            return "operator"

    def set_token(self, token: str) -> None:
        """Take ``token`` from now on; the operator (if any) stays until it leaves, and
        its pass is void (a reload needs the new token)."""
        if len(token) < 12:
            raise ValueError("the operator token must be at least 12 characters")
        with self._lock:
            self._token = token.encode()
            self._pass = None

    def issue_pass(self, client_id: int) -> str:
        """A new pass for the operator ``client_id`` (256 random bits; any earlier one
        is void): its browser keeps it, and shows it on its next connection within
        ``PASS_GRACE_S`` of leaving to be the operator again without the token."""
        value = secrets.token_urlsafe(32)
        with self._lock:
            if self.operator != client_id:
                raise ValueError(f"client {client_id} is not the operator")
            self._pass, self._pass_holder, self._pass_left_s = value.encode(), client_id, None
        return value

    def resume(self, client_id: int, value: str) -> str:
        """Make ``client_id`` the operator with the pass ``value`` its browser kept:
        returns ``"operator"`` (the pass is used up: issue a new one), ``"busy"`` (the
        pass is good but its browser has not been seen leaving) or why not."""
        with self._lock:
            if self._pass is None or not hmac.compare_digest(value.encode(), self._pass):
                return "this browser's operator pass is no longer valid: enter the token"
            left = self._pass_left_s
            if left is not None and self._clock() - left > PASS_GRACE_S:
                self._pass = None
                return (
                    f"the operator left more than {PASS_GRACE_S / 60:.0f} min ago: enter the token"
                )
            if self.operator is not None and self.operator != client_id:
                return "busy"
            self.operator, self._pass = client_id, None
            self._pass_holder, self._pass_left_s = client_id, None
            return "operator"

    def is_operator(self, client_id: int) -> bool:
        with self._lock:
            return self.operator == client_id

    def leave(self, client_id: int) -> bool:
        """Forget ``client_id``; returns whether it was the operator. (Its address's
        wrong tokens are kept: a reload does not clear them.)"""
        with self._lock:
            if self._pass_holder == client_id:
                self._pass_left_s = self._clock()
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
        *,
        address_of: Callable[[int], str | None] = lambda _client_id: None,
        on_connect: Callable[[Callable[[viser.ClientHandle], None]], Any] | None = None,
        on_disconnect: Callable[[Callable[[viser.ClientHandle], None]], Any] | None = None,
    ) -> None:
        """``address_of(client_id)`` is the client's remote IP address (``None``:
        unknown), which the login limiter keys by. ``on_connect`` / ``on_disconnect``
        register its callbacks (default: viser's; the console passes its
        ``AccessGate``'s, so only admitted browsers get a login panel)."""
        self.server = server
        self.roles = Roles(token)
        self._address_of = address_of
        self._build_operator = build_operator
        self._panels: dict[int, list[Any]] = {}
        self._logins: dict[int, tuple[Any, Any, Any]] = {}
        self._refusals: dict[int, list[Any]] = {}
        self._pending: dict[int, tuple[viser.ClientHandle, str, float]] = {}
        """Browsers with a good pass whose predecessor has not been seen leaving."""
        self._lock = threading.Lock()
        self._resumers = ThreadPoolExecutor(max_workers=2, thread_name_prefix="operator-pass")
        (on_connect or server.on_client_connect)(self._connected)
        (on_disconnect or server.on_client_disconnect)(self._disconnected)

    def set_token(self, token: str) -> None:
        """Take ``token`` as the operator token from now on (after a rotation)."""
        self.roles.set_token(token)

    def close(self) -> None:
        """Stop taking passes."""
        self._resumers.shutdown(wait=False, cancel_futures=True)

    def _connected(self, client: viser.ClientHandle) -> None:
        folder = client.gui.add_folder("Role", order=-100)  # the login comes first
        with folder:
            status = client.gui.add_markdown("**observer**: you can watch; nothing here moves")
            field = client.gui.add_text("Operator token", initial_value="")
            client.gui.add_html(masked_input_html(field))
            button = client.gui.add_button("Become operator")
        self._logins[client.client_id] = (status, field, button)

        @button.on_click
        def _(_event: viser.GuiEvent) -> None:
            attempt = str(field.value)
            field.value = ""
            self.login(client, attempt)

        ask_local_storage(client, PASS_KEY, self._resumers, self._resume)

    def _resume(self, client: viser.ClientHandle, value: str) -> None:
        """``client``'s browser showed the pass it kept: make it the operator again."""
        if client.client_id not in self._logins:
            return  # the operator already, or gone
        outcome = self.roles.resume(client.client_id, value)
        if outcome == "busy":
            with self._lock:
                self._pending[client.client_id] = (client, value, time.monotonic())
            return
        if outcome != "operator":
            log.info("client %d's operator pass refused: %s", client.client_id, outcome)
            client.local_storage.remove_item(PASS_KEY)
            client.add_notification("Observer", outcome, color="yellow", auto_close_seconds=10.0)
            return
        log.info("client %d is the operator again (its pass)", client.client_id)
        self._become_operator(client)

    def login(self, client: viser.ClientHandle, attempt: str) -> bool:
        """Try ``attempt`` as ``client``'s operator token (its login panel's button, or
        the token given at the door); returns whether it is the operator now."""
        address = self._address_of(client.client_id) or "unknown"
        outcome = self.roles.login(client.client_id, attempt, address)
        if outcome != "operator":
            refusal = client.add_notification(
                "Not the operator", outcome, color="red", auto_close_seconds=15.0
            )
            self._refusals.setdefault(client.client_id, []).append(refusal)
            return False
        log.info("client %d is the operator", client.client_id)
        self._become_operator(client)
        return True

    def _become_operator(self, client: viser.ClientHandle) -> None:
        """``client`` is the operator now: its controls, and a pass for its next visit."""
        for refusal in self._refusals.pop(client.client_id, []):
            try:  # an earlier wrong token's message would contradict the login
                refusal.remove()
            except Exception:
                pass
        login = self._logins.pop(client.client_id, None)
        if login is not None:  # (None: it was the operator already)
            status, field, button = login
            status.content = "**operator**: the bench is yours (a reload keeps it)"
            field.remove()
            button.remove()
            self._panels[client.client_id] = self._build_operator(client)
            try:
                client.local_storage.set_item(PASS_KEY, self.roles.issue_pass(client.client_id))
            except ValueError:  # it left, and another became the operator meanwhile
                pass
        if client.client_id not in self.server.get_clients():
            # viser runs this and the disconnect callback on its thread pool: if the
            # browser left meanwhile, its disconnect may have been handled already
            self._disconnected(client)

    def _disconnected(self, client: viser.ClientHandle) -> None:
        self._logins.pop(client.client_id, None)
        self._refusals.pop(client.client_id, None)
        with self._lock:
            self._pending.pop(client.client_id, None)
            left = self.roles.leave(client.client_id)
        if left:
            log.info("the operator (client %d) left", client.client_id)
            self._take_pending()
        for handle in self._panels.pop(client.client_id, []):
            try:
                handle.remove()
            except Exception:  # the client is gone; its handles may be too
                pass

    def _take_pending(self) -> None:
        """The operator left: a browser that showed a good pass meanwhile takes over."""
        now = time.monotonic()
        with self._lock:
            waiting = [w for w in self._pending.values() if now - w[2] <= PASS_PENDING_S]
            self._pending.clear()
        for client, value, _ in waiting:
            try:
                self._resumers.submit(self._resume, client, value)
            except RuntimeError:
                return


def masked_input_html(field: Any) -> str:
    """A style sheet that shows the text ``field``'s characters as dots (viser's text
    input has no password type; Chromium and Safari honour this property)."""
    uuid = field._impl.uuid  # pyright: ignore[reportPrivateUsage]
    row = f'div:has(> div > p > label[for="{uuid}"])'  # viser's row: label, then input
    return f"<style>{row} > div:last-child input {{ -webkit-text-security: disc; }}</style>"
