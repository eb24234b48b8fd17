"""How far behind one browser's socket is, measured by the socket itself.

Every websocket message the console writes to a browser is followed by a ping. A
browser answers a ping only after it has read everything written before it (TCP keeps
the order, and browsers answer pings themselves), so the answered pings say which
bytes have reached it. What is written but not yet answered is the socket's backlog:
bytes in the server's kernel buffer, on the network and in the browser's. The
console's streams wait while it is large instead of queueing more behind it.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from typing import Any


class LinkMeter:
    """The bytes written to one socket and the bytes its browser has confirmed.

    Updated on viser's event loop; read from any thread. ``listeners`` are called on
    the event loop after each confirmation.
    """

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self.clock = clock
        self.sent_bytes = 0
        """Bytes written to the socket (whole websocket messages)."""
        self.acked_bytes = 0
        """Bytes the browser has confirmed having read."""
        self.delivered_send_start_s = -1.0
        """The start (``clock``) of the newest write the browser has confirmed: every
        message queued before it has reached the browser."""
        self.last_ack_s = -1.0
        """When the newest confirmation came (``clock``)."""
        self.round_trip_s: float | None = None
        """The newest ping's round trip, s."""
        self.listeners: list[Callable[[], None]] = []
        self._lock = threading.Lock()

    @property
    def unacked_bytes(self) -> int:
        """Bytes written and not yet confirmed."""
        return self.sent_bytes - self.acked_bytes

    def wrote(self, nbytes: int) -> int:
        """Count a written message; returns the running total (the ping's mark)."""
        with self._lock:
            self.sent_bytes += nbytes
            return self.sent_bytes

    def confirmed(self, mark: int, send_start_s: float, pinged_s: float) -> None:
        """The browser answered the ping that followed the write ending at ``mark``."""
        now = self.clock()
        with self._lock:
            if mark > self.acked_bytes:
                self.acked_bytes = mark
            if send_start_s > self.delivered_send_start_s:
                self.delivered_send_start_s = send_start_s
            self.last_ack_s = now
            self.round_trip_s = now - pinged_s
        for listener in list(self.listeners):
            listener()


class MeteredSocket:
    """A websocket whose ``send`` counts its bytes and pings after them.

    A ping follows a message at once when ``ping_bytes`` were written since the last
    ping or ``ping_interval_s`` has passed; otherwise one is sent when the interval
    ends. Every message is therefore confirmed within about ``ping_interval_s`` plus the
    link's delay, at about one ping per frame rather than one per message.
    """

    def __init__(
        self,
        websocket: Any,
        meter: LinkMeter,
        *,
        ping_bytes: int = 16_384,
        ping_interval_s: float = 0.05,
    ) -> None:
        self.inner = websocket
        """The websocket itself."""
        self.meter = meter
        self.ping_bytes = ping_bytes
        self.ping_interval_s = ping_interval_s
        self._last_ping_s = -1e9
        self._last_ping_mark = 0
        self._unpinged_start_s: float | None = None
        """The start of the newest write no ping has followed yet (``None``: none)."""
        self._deferred: asyncio.TimerHandle | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    async def send(self, data: Any) -> None:
        started = self.meter.clock()
        await self.inner.send(data)
        mark = self.meter.wrote(len(data))
        self._unpinged_start_s = started
        now = self.meter.clock()
        due = now - self._last_ping_s >= self.ping_interval_s
        if due or mark - self._last_ping_mark >= self.ping_bytes:
            await self._ping()
        elif self._deferred is None:
            wait = self.ping_interval_s - (now - self._last_ping_s)
            self._deferred = asyncio.get_running_loop().call_later(wait, self._ping_later)

    def _ping_later(self) -> None:
        self._deferred = None
        if self._unpinged_start_s is not None:
            task = asyncio.ensure_future(self._ping())
            self._tasks.add(task)  # the loop keeps only weak references to tasks
            task.add_done_callback(self._tasks.discard)

    async def _ping(self) -> None:
        if self._deferred is not None:
            self._deferred.cancel()
            self._deferred = None
        mark, started = self.meter.sent_bytes, self._unpinged_start_s
        if started is None:
            return
        self._unpinged_start_s = None
        try:
            waiter = await self.inner.ping()
        except Exception:  # closing: the producer's next send raises for viser to handle
            return
        pinged = self.meter.clock()
        self._last_ping_s, self._last_ping_mark = pinged, mark

        def answered(future: asyncio.Future[Any]) -> None:
            if not future.cancelled() and future.exception() is None:
                self.meter.confirmed(mark, started, pinged)

        waiter.add_done_callback(answered)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)
