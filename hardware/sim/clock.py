"""The simulated clock: as fast as possible headless, real time when someone watches."""

from __future__ import annotations

import threading
import time


class SimClock:
    """Host-time source for the simulated bench, in seconds.

    Headless (``realtime=False``) time jumps forward as the devices simulate work, so a
    100-probe raster takes seconds of wall time. In real time, :meth:`advance` sleeps
    until the wall clock has caught up, so an observer sees the scan at its true pace.
    """

    def __init__(self, *, realtime: bool = False, start_s: float = 0.0, speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"the simulated clock's speed must be > 0, got {speed}")
        self.realtime = realtime
        self.speed = speed
        """In real time, simulated seconds per wall second (1: the bench's own pace)."""
        self._lock = threading.Lock()
        self._now = start_s
        self._advanced = 0.0
        self._wall_origin = time.monotonic() - start_s / speed

    def set_speed(self, speed: float) -> None:
        """Run real time at ``speed`` simulated seconds per wall second from now on (the
        simulated time goes on from where it is, without a jump)."""
        if not speed > 0:
            raise ValueError(f"the simulated clock's speed must be > 0, got {speed}")
        with self._lock:
            if self.realtime:
                self._now = max(self._now, self._wall_now())
            self.speed = speed
            self._wall_origin = time.monotonic() - self._now / speed

    def _wall_now(self) -> float:
        return (time.monotonic() - self._wall_origin) * self.speed

    def now(self) -> float:
        """Current simulated host time, s."""
        with self._lock:
            if self.realtime:
                self._now = max(self._now, self._wall_now())
            return self._now

    @property
    def advanced_s(self) -> float:
        """Simulated time the devices have let pass (``advance``) since the clock was
        made, s: the bench's own working time. Headless it is how far ``now()`` has
        moved; in real time ``now()`` also moves while the host computes between
        advances (it follows the wall clock), and this does not, whatever the load."""
        with self._lock:
            return self._advanced

    def advance(self, dt_s: float) -> float:
        """Let ``dt_s`` seconds pass (sleeping in real-time mode); returns the new time."""
        if dt_s < 0:
            raise ValueError(f"cannot advance the clock by a negative time ({dt_s} s)")
        with self._lock:
            target = self._now + dt_s
            self._now = target
            self._advanced += dt_s
        if self.realtime:
            delay = target - self._wall_now()
            if delay > 0:
                time.sleep(delay / self.speed)
        return target
