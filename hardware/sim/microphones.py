"""The simulated 2-channel contact-microphone input, with a ring buffer on host time.

It implements ``hardware.interfaces.AudioInput``: ``clip(t0, t1)`` returns what both
microphones heard between two host times: the noise floor, the stepper motors while
they move, and every contact sound the bench registered. The same seed gives the
same samples for the same interval.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from hardware.interfaces import AudioClip
from hardware.sim.contact_audio import propagation_gain

BLOCK = 4096
NOISE_FLOOR_RMS = 3.0e-4
"""About -70 dBFS: a preamp at moderate gain with the bench powered."""
MOTOR_TONE_RMS = 2.5e-3
"""Stepper whine picked up through the frame, at the reference distance."""


@dataclass(frozen=True)
class _Event:
    start_index: int
    samples: npt.NDArray[np.float32]

    @property
    def end_index(self) -> int:
        return self.start_index + self.samples.shape[0]


@dataclass(frozen=True)
class _Motion:
    start_s: float
    end_s: float
    step_rate_hz: float
    gains: tuple[float, float]


class SimMicrophones:
    """Two simulated contact microphones sampled at ``rate_hz`` on the host clock."""

    def __init__(self, *, seed: int, rate_hz: float = 48_000.0, buffer_s: float = 120.0) -> None:
        self._seed = seed
        self._rate = rate_hz
        self.buffer_s = buffer_s
        self._events: list[_Event] = []
        self._motion: list[_Motion] = []
        self._latest_s = 0.0
        self._lock = threading.Lock()
        self.channel_names: tuple[str, str] = ("left", "right")

    @property
    def rate_hz(self) -> float:
        """Sample rate, Hz."""
        return self._rate

    def add_sound(self, start_s: float, samples: npt.NDArray[np.float32]) -> None:
        """Mix a (N, 2) sound into the stream from host time ``start_s``."""
        event = _Event(int(round(start_s * self._rate)), samples.astype(np.float32))
        with self._lock:
            self._events.append(event)
            self._latest_s = max(self._latest_s, event.end_index / self._rate)
            self._prune()

    def add_motion(
        self, start_s: float, end_s: float, step_rate_hz: float, distances_mm: tuple[float, float]
    ) -> None:
        """Record that a stepper ran at ``step_rate_hz`` between two host times."""
        gains = (propagation_gain(distances_mm[0]), propagation_gain(distances_mm[1]))
        with self._lock:
            self._motion.append(_Motion(start_s, end_s, step_rate_hz, gains))
            self._latest_s = max(self._latest_s, end_s)
            self._prune()

    def _prune(self) -> None:
        horizon = int((self._latest_s - self.buffer_s) * self._rate)
        self._events = [e for e in self._events if e.end_index >= horizon]
        self._motion = [m for m in self._motion if m.end_s * self._rate >= horizon]

    def clip(self, t_start_s: float, t_end_s: float) -> AudioClip:
        """Both channels between two host times (s); shape (N, 2) float32."""
        if not t_end_s > t_start_s:
            raise ValueError(f"audio clip needs t_end_s > t_start_s (got {t_start_s}, {t_end_s})")
        if t_start_s < self._latest_s - self.buffer_s:
            raise ValueError(
                f"audio before t={self._latest_s - self.buffer_s:.2f} s has left the "
                f"{self.buffer_s:g} s ring buffer"
            )
        first = int(round(t_start_s * self._rate))
        last = int(round(t_end_s * self._rate))
        n = last - first
        out = self._noise(first, n)
        with self._lock:
            events = list(self._events)
            motion = list(self._motion)
        for event in events:
            lo = max(first, event.start_index)
            hi = min(last, event.end_index)
            if lo < hi:
                out[lo - first : hi - first] += event.samples[
                    lo - event.start_index : hi - event.start_index
                ]
        times = (first + np.arange(n)) / self._rate
        t_first, t_after = first / self._rate, last / self._rate
        for segment in motion:
            if segment.end_s <= t_first or segment.start_s >= t_after:
                continue
            # the samples with start_s <= t < end_s: a slice, since times are sorted
            lo = int(np.searchsorted(times, segment.start_s, side="left"))
            hi = int(np.searchsorted(times, segment.end_s, side="left"))
            if lo >= hi:
                continue
            during = times[lo:hi]
            tone = np.zeros(hi - lo)
            for harmonic, level in ((1, 1.0), (2, 0.5), (3, 0.25)):
                frequency = segment.step_rate_hz * harmonic
                if frequency < self._rate / 2:
                    tone += level * np.sin(2 * math.pi * frequency * during)
            tone *= MOTOR_TONE_RMS * math.sqrt(2) / 1.15
            out[lo:hi, 0] += (tone * segment.gains[0]).astype(np.float32)
            out[lo:hi, 1] += (tone * segment.gains[1]).astype(np.float32)
        np.clip(out, -1.0, 1.0, out=out)
        return AudioClip(
            samples=out,
            rate_hz=self._rate,
            start_s=first / self._rate,
            channel_names=self.channel_names,
        )

    def _noise(self, first: int, n: int) -> npt.NDArray[np.float32]:
        out = np.empty((n, 2), dtype=np.float32)
        block = first // BLOCK
        position = 0
        while position < n:
            rng = np.random.default_rng([self._seed, block + (1 << 40)])
            noise = rng.standard_normal((BLOCK, 2)).astype(np.float32) * NOISE_FLOOR_RMS
            offset = (first + position) - block * BLOCK
            take = min(BLOCK - offset, n - position)
            out[position : position + take] = noise[offset : offset + take]
            position += take
            block += 1
        return out
