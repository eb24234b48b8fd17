"""The console's red notifications of a stop (an E-stop, a failed job, a device lost).

Each closes by itself after ``ALARM_TOAST_S``; a browser shows at most
``MAX_PER_BROWSER`` of them (a new one closes its oldest); all of them close when the
bench recovers (it answers with no alarm latched, as after Home). The status panel keeps
saying what the bench has latched, so nothing is lost when a notification goes.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import viser

ALARM_TOAST_S = 60.0
"""How long a stop's notification stays, s (the status panel says it for as long)."""
MAX_PER_BROWSER = 3


class AlarmToasts:
    """The stop notifications shown in every browser, to close together."""

    def __init__(self) -> None:
        self._shown: dict[int, deque[Any]] = {}
        self._lock = threading.Lock()

    def show(self, client: viser.ClientHandle, title: str, body: str) -> None:
        """A red notification in ``client``'s browser."""
        handle = client.add_notification(title, body, color="red", auto_close_seconds=ALARM_TOAST_S)
        with self._lock:
            shown = self._shown.setdefault(client.client_id, deque())
            shown.append(handle)
            oldest = [shown.popleft() for _ in range(len(shown) - MAX_PER_BROWSER)]
        _close(oldest)

    def clear(self) -> None:
        """Close every browser's stop notifications (the bench recovered)."""
        with self._lock:
            handles = [h for shown in self._shown.values() for h in shown]
            self._shown.clear()
        _close(handles)

    def count(self, client_id: int) -> int:
        """How many of them ``client_id``'s browser may still show."""
        with self._lock:
            return len(self._shown.get(client_id, ()))

    def forget(self, client_id: int) -> None:
        """``client_id`` left."""
        with self._lock:
            self._shown.pop(client_id, None)


def _close(handles: list[Any]) -> None:
    for handle in handles:
        try:
            handle.remove()
        except Exception:  # closed already, or its browser left
            pass
