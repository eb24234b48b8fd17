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
    """A websocket whose ``send`` counts its bytes and pings after each message."""

    def __init__(self, websocket: Any, meter: LinkMeter) -> None:
        self._websocket = websocket
        self.meter = meter

    async def send(self, data: Any) -> None:
        started = self.meter.clock()
        await self._websocket.send(data)
        mark = self.meter.wrote(len(data))
        try:
            waiter = await self._websocket.ping()
        except Exception:  # closing: the producer's next send raises for viser to handle
            return
        pinged = self.meter.clock()

        def answered(future: asyncio.Future[Any]) -> None:
            if not future.cancelled() and future.exception() is None:
                self.meter.confirmed(mark, started, pinged)

        waiter.add_done_callback(answered)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> Any:
        return getattr(self._websocket, name)
