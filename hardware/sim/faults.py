"""Fault injection for the simulated bench (reliability tests and demos).

Faults are armed on ``SimBench.faults`` and fire on the device's own schedule:

* ``no_contact``: the force sensor reads nothing (a broken wire): descents end at the
  depth limit with ``no_contact``.
* ``force_spike``: one probe sees a spike of ``magnitude_n`` in its force signal.
* ``stalled_axis``: moves along ``axis`` do not arrive (``StallError``).
* ``disconnect``: the bench disappears (``DeviceDisconnectedError``) from the next
  operation on, as a USB cable pulled mid-scan would.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class FaultPlan:
    """Armed faults. ``after_probes`` counts completed probes before the fault fires."""

    no_contact_after: int | None = None
    spike_at_probe: int | None = None
    spike_magnitude_n: float = 6.0
    stalled_axis: str | None = None
    disconnect_after: int | None = None
    fired: list[str] = field(default_factory=list)

    def clear(self) -> None:
        """Disarm every fault."""
        self.no_contact_after = None
        self.spike_at_probe = None
        self.stalled_axis = None
        self.disconnect_after = None
