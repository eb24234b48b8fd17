"""What a socket may cost before it is admitted: caps, deadlines, and the proxy rule.

A socket that has not given the observer key yet costs the console a key panel, a
thread of viser's pool to build it and a remembered-key question; thousands of them (one
script, one address) used to be free to open and to keep. The door answers each
websocket upgrade at the HTTP handshake, before viser makes anything for it:

* at most ``per_address`` sockets waiting for admission from one address (the
  browser's, through a trusted proxy): more are answered 503 with ``Retry-After``;
* at most ``total`` waiting from everyone: above it the longest-waiting one is closed
  to make room, so a script holding sockets cannot keep a real browser out;
* a waiting socket that has not registered (a browser sends its camera at once) within
  ``silent_s``, or has not been admitted within ``deadline_s`` (a person typing the key),
  is closed; the page reconnects by itself and shows the key panel again;
* with ``--public-url`` the console is reached only through its https proxy: an upgrade
  from another machine (plain ws://, the key in clear), or from a local process without
  the proxy key (when the access file has one), is answered 403.

Admitted sockets (observers, the operator) are never counted or closed here. Every
refusal is one log line with the address and the reason, at most one per address per
``LOG_INTERVAL_S``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any, Protocol


class GuardedServer(Protocol):
    """What the door asks of the guard of its server (``guard.ConsoleGuard``)."""

    admission: bool

    @property
    def port(self) -> int: ...
    def is_proxy(self, peer: str, headers: Any) -> bool: ...
    def address_from(self, peer: str, headers: Any) -> str: ...
    def has_registered(self, websocket: Any) -> bool: ...
    def is_admitted_socket(self, websocket: Any) -> bool: ...


log = logging.getLogger(__name__)

PER_ADDRESS = 8
"""Sockets one address may have waiting for admission (a lab PC with a few tabs open)."""
TOTAL = 64
"""Sockets all addresses together may have waiting for admission."""
SILENT_S = 30.0
"""How long a waiting socket may go without registering, s (a browser registers within
a second, and answers the question for its remembered key as quickly)."""
DEADLINE_S = 120.0
"""How long a registered socket may wait for admission, s: long enough to type a key."""
RETRY_AFTER_S = 5
"""What a refused upgrade is told to wait, s."""
LOG_INTERVAL_S = 60.0
"""At most one refusal line per address in this time, s."""


@dataclass
class _Waiting:
    address: str
    """The browser's address, as its login limits count it (an IPv6 host by its /64)."""
    since_s: float
    timers: list[asyncio.TimerHandle]


class Door:
    """The pre-admission limits of one guarded server (``guard``). ``check_upgrade`` is
    called by the page-serving hook for every websocket upgrade; the guard reports
    admissions and closes."""

    def __init__(
        self,
        guard: GuardedServer,
        *,
        per_address: int = PER_ADDRESS,
        total: int = TOTAL,
        silent_s: float = SILENT_S,
        deadline_s: float = DEADLINE_S,
        proxy_only: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``proxy_only``: upgrades are taken only from loopback (the console runs
        behind its https proxy: ``--public-url``)."""
        self.guard = guard
        self.per_address = per_address
        self.total = total
        self.silent_s = silent_s
        self.deadline_s = deadline_s
        self.proxy_only = proxy_only
        self.clock = clock
        self._waiting: weakref.WeakKeyDictionary[Any, _Waiting] = weakref.WeakKeyDictionary()
        self._lock = threading.Lock()
        self._logged: dict[str, float] = {}
        self.refused: dict[str, int] = {}
        """Upgrades refused or sockets closed, by reason (for tests and post-mortems)."""

    # -- the handshake -----------------------------------------------------------------

    def check_upgrade(self, connection: Any, request: Any) -> Any:
        """``None`` to let the upgrade of ``connection`` proceed, else the HTTP response
        that refuses it (on the server's event loop)."""
        peer = _peer_host(connection)
        if self.proxy_only and not self.guard.is_proxy(peer, request.headers):
            return self._refuse(
                connection,
                peer,
                "not through the proxy",
                HTTPStatus.FORBIDDEN,
                "This console is reached through its https address only.\n",
            )
        if not self.guard.admission:
            return None  # every browser is admitted at once: none waits
        from app.console.access.roles import limit_key

        address = self.guard.address_from(peer, request.headers)
        counted_as = limit_key(address)
        now = self.clock()
        loop = asyncio.get_running_loop()
        with self._lock:
            for gone in [c for c in self._waiting if _closed(c)]:
                self._forget(gone)
            waiting = list(self._waiting.items())
            mine = sum(1 for _, w in waiting if w.address == counted_as)
            refuse = mine >= self.per_address
            oldest = None
            if not refuse:
                if len(waiting) >= self.total:
                    # make room: a socket that never registered first, else the longest-waiting
                    oldest = min(
                        waiting,
                        key=lambda item: (self.guard.has_registered(item[0]), item[1].since_s),
                    )[0]
                    self._forget(oldest)
                held = weakref.ref(connection)
                self._waiting[connection] = _Waiting(
                    counted_as,
                    now,
                    [
                        loop.call_later(self.silent_s, self._expire, held, "registered"),
                        loop.call_later(self.deadline_s, self._expire, held, "admitted"),
                    ],
                )
        if refuse:
            return self._refuse(
                connection,
                address,
                f"{self.per_address} sockets from there already wait for a key",
                HTTPStatus.SERVICE_UNAVAILABLE,
                "Too many connections waiting for a key from this address; try again.\n",
            )
        if oldest is not None:
            self._note(address, f"{self.total} sockets wait for a key: the longest-waiting closed")
            self._abort(oldest)
        return None

    def _forget(self, connection: Any) -> None:
        """Stop counting ``connection`` and cancel its deadlines (lock held)."""
        entry = self._waiting.pop(connection, None)
        if entry is not None:
            for timer in entry.timers:
                timer.cancel()

    def _refuse(
        self, connection: Any, address: str, reason: str, status: HTTPStatus, text: str
    ) -> Any:
        self._note(address, reason)
        response = connection.respond(status, text)
        response.headers["Retry-After"] = str(RETRY_AFTER_S)
        return response

    # -- what the guard reports --------------------------------------------------------

    def admitted(self, connection: Any) -> None:
        """``connection``'s browser gave the key: it no longer waits."""
        with self._lock:
            self._forget(connection)

    def closed(self, connection: Any) -> None:
        """``connection`` is gone."""
        with self._lock:
            self._forget(connection)

    def waiting(self) -> int:
        """Sockets waiting for admission now."""
        with self._lock:
            return sum(1 for c in self._waiting if not _closed(c))

    # -- deadlines ---------------------------------------------------------------------

    def _expire(self, held: weakref.ref[Any], needed: str) -> None:
        connection = held()
        if connection is None:
            return
        after_s = self.silent_s if needed == "registered" else self.deadline_s
        with self._lock:
            entry = self._waiting.get(connection)
            if entry is None:
                return
            if _closed(connection):
                self._forget(connection)
                return
            if needed == "registered" and self.guard.has_registered(connection):
                return
            self._forget(connection)
        if self.guard.is_admitted_socket(connection):
            return  # admitted in the meantime
        self._note(entry.address, f"not {needed} within {after_s:g} s: closed")
        self._abort(connection)

    def _abort(self, connection: Any) -> None:
        transport = getattr(connection, "transport", None)
        if transport is not None:
            transport.abort()

    def _note(self, address: str, reason: str) -> None:
        category = reason.split(":")[0]
        now = self.clock()
        with self._lock:
            self.refused[category] = self.refused.get(category, 0) + 1
            if now - self._logged.get(address, -math.inf) < LOG_INTERVAL_S:
                return
            self._logged[address] = now
            if len(self._logged) > 10_000:
                self._logged.clear()
        log.warning("refused a socket from %s: %s", address, reason)


_DOORS: weakref.WeakSet[Door] = weakref.WeakSet()


def register(door: Door) -> Door:
    """Make ``door`` answer the upgrades of its guard's server."""
    _DOORS.add(door)
    return door


def check_upgrade(connection: Any, request: Any) -> Any:
    """The response refusing this upgrade, from the door of the server it reached (by
    its local port), or ``None``."""
    port = _local_port(connection)
    for door in list(_DOORS):
        if door.guard.port == port:
            return door.check_upgrade(connection, request)
    return None


def _local_port(connection: Any) -> int | None:
    address = getattr(connection, "local_address", None)
    if isinstance(address, (tuple, list)) and len(address) >= 2:
        return int(address[1])
    return None


def _peer_host(connection: Any) -> str:
    address = getattr(connection, "remote_address", None)
    if isinstance(address, (tuple, list)) and address:
        return str(address[0])
    return str(address)


def _closed(connection: Any) -> bool:
    from websockets.protocol import State

    return getattr(connection, "state", State.OPEN) is State.CLOSED
