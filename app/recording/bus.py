"""Typed events and the bus that carries them from the worker to whoever listens.

The worker publishes; the session writer (critical, first), the console and live
analysis subscribe. The worker knows none of them. A critical subscriber's exception
propagates to the publisher (a probe that cannot be stored must stop the job); any
other subscriber's exception is logged and the rest still get the event.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hardware.interfaces import AudioClip, ProbeTrace, RgbdFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Event:
    """Base of every event: host time (s) and the job it belongs to."""

    time_s: float
    job_id: int


@dataclass(frozen=True)
class JobStateChanged(Event):
    state: str
    message: str = ""
    continuable: bool = False
    """A failure that left the plan sound (a device, the disk, the link): ``scan
    --resume`` runs its remaining targets as a new job of the same plan."""


@dataclass(frozen=True)
class BenchStateChanged(Event):
    """What the bench has latched, as the worker last saw it: after an E-stop, after
    each job and when the bench stops answering (``job_id``: the job it was seen in, 0
    for none). The console shows it whatever the last job's state says."""

    alarm: str = ""
    """The latched alarm in words (empty: none)."""
    homed: bool = True
    """The stage knows where it is (``False``: the next job homes it first)."""
    connected: bool = True
    """The bench answered (``False``: the cable, the power or the port is gone)."""


@dataclass(frozen=True)
class ProbeStarted(Event):
    index: int
    x_mm: float
    y_mm: float


@dataclass(frozen=True)
class ProbeCompleted(Event):
    index: int
    x_mm: float
    y_mm: float
    trace: ProbeTrace
    clip: AudioClip | None
    features: dict[str, float]
    probe_id: list[int] = field(default_factory=list)
    """Filled in by the session writer with the stored probe's id (so later events can
    refer to it)."""


@dataclass(frozen=True)
class ProbeClassified(Event):
    index: int
    probabilities: dict[str, float]
    predicted: str
    probe_id: int | None = None
    """The stored probe this classifies (when a session recorded it)."""


@dataclass(frozen=True)
class KeyframeCaptured(Event):
    frame: RgbdFrame
    transform: Any
    """4x4 ``T_stage_from_camera`` (mm) the frame was taken with."""


@dataclass(frozen=True)
class CloudFrame(Event):
    """A live, decimated point cloud (``job_id`` 0: not part of a job)."""

    frame_number: int
    points_mm: Any
    """(N, 3) float32, stage frame, mm."""
    colors: Any
    """(N, 3) uint8 RGB."""
    render_ms: float
    """Host time spent turning the frame into this cloud (deprojection, crop,
    decimation), ms."""


@dataclass(frozen=True)
class ToolMoved(Event):
    """The tool tip's live position, stage frame, mm (``job_id`` 0)."""

    x_mm: float
    y_mm: float
    z_mm: float


@dataclass(frozen=True)
class DeviceLost(Event):
    """A device stopped answering; what it was and what to do (``job_id`` 0)."""

    device: str
    message: str


@dataclass(frozen=True)
class ForceSamples(Event):
    """Force samples of the descent in progress, a few times a second (for display;
    the stored trace comes with ``ProbeCompleted``)."""

    index: int
    """Target index of the probe they belong to."""
    sample_time_s: Any
    """(K,) host time of each sample, s."""
    z_mm: Any
    """(K,) tool height, mm."""
    force_n: Any
    """(K,) force, N."""


@dataclass(frozen=True)
class Progress(Event):
    done: int
    total: int | None
    eta_s: float | None


Subscriber = Callable[[Event], Any]


@dataclass(order=True)
class _Subscription:
    priority: int
    order: int
    callback: Subscriber = field(compare=False)
    kinds: tuple[type, ...] | None = field(compare=False, default=None)
    critical: bool = field(compare=False, default=False)


class EventBus:
    """Synchronous publish/subscribe; subscribers run in priority order (high first)."""

    def __init__(self) -> None:
        self._subscriptions: list[_Subscription] = []
        self._lock = threading.Lock()
        self._counter = 0

    def subscribe(
        self,
        callback: Subscriber,
        *,
        kinds: tuple[type, ...] | None = None,
        priority: int = 0,
        critical: bool = False,
    ) -> Callable[[], None]:
        """Call ``callback(event)`` for events of ``kinds`` (all by default).

        Returns a function that unsubscribes.
        """
        with self._lock:
            self._counter += 1
            # Negative priority sorts high priorities first; order keeps insertion order.
            sub = _Subscription(-priority, self._counter, callback, kinds, critical)
            self._subscriptions.append(sub)
            self._subscriptions.sort()

        def unsubscribe() -> None:
            with self._lock:
                if sub in self._subscriptions:
                    self._subscriptions.remove(sub)

        return unsubscribe

    def publish(self, event: Event, *, views_only: bool = False) -> None:
        """Deliver ``event`` to every matching subscriber, in order. A critical
        subscriber's failure (the session could not record it) is raised at once and
        the event goes no further; ``views_only`` delivers to the others alone (a job
        state the session could not record must still reach every browser)."""
        with self._lock:
            subscriptions = list(self._subscriptions)
        for sub in subscriptions:
            if sub.kinds is not None and not isinstance(event, sub.kinds):
                continue
            if sub.critical and views_only:
                continue
            if sub.critical:
                sub.callback(event)
                continue
            try:
                sub.callback(event)
            except Exception:
                log.exception(
                    "event subscriber %r failed on %s", sub.callback, type(event).__name__
                )
