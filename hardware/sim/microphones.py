"""The simulated 2-channel contact-microphone input, with a ring buffer on host time.

It implements ``hardware.interfaces.AudioInput``: ``clip(t0, t1)`` returns what both
microphones heard between two host times: the noise floor, mains hum, the table's
vibration, the stepper motors while they move (tones and broadband) and every contact
sound the bench registered, at the levels of the bench's noise profile
(``hardware.sim.noise``). The same seed gives the same samples for the same interval.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import fft as sp_fft
from scipy.signal import firwin

from hardware.interfaces import AudioClip
from hardware.sim.noise import AudioNoise, amplitude, noise_profile

BLOCK = 4096
"""Noise is drawn in blocks of this many samples, each from a generator seeded by its
index, so any interval always gives the same samples."""
BAND_TAPS = 4095
"""Length of the FIR filters that shape the band-limited noises (12 Hz transitions at
48 kHz); shorter than a block, so one block before is all a block's filter needs."""
FFT_LENGTH = sp_fft.next_fast_len(2 * BLOCK + BAND_TAPS - 1, True)
"""Length of the FFTs that filter a block with its predecessor (a full linear
convolution, as ``scipy.signal.fftconvolve`` would take it)."""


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
    gain: float
    """This move's level relative to the profile's (``motor_level_sd_db``)."""
    move: int | None = None


class SimMicrophones:
    """Two simulated contact microphones sampled at ``rate_hz`` on the host clock."""

    def __init__(
        self,
        *,
        seed: int,
        rate_hz: float = 48_000.0,
        buffer_s: float = 120.0,
        noise: AudioNoise | None = None,
    ) -> None:
        self._seed = seed
        self._rate = rate_hz
        self.noise = noise or noise_profile().audio
        """What the microphones hear besides contacts (``hardware.sim.noise``)."""
        setup = np.random.default_rng([seed, 1 << 41])
        self._hum_phases = setup.uniform(0, 2 * math.pi, len(self.noise.hum_harmonics))
        self._hum_gains = 10.0 ** (setup.normal(0.0, self.noise.hum_lead_sd_db, 2) / 20.0)
        self._filter_spectra = {
            "vibration": _band_spectrum(self.noise.vibration_band_hz, rate_hz),
            "motor": _band_spectrum(self.noise.motor_noise_band_hz, rate_hz),
        }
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
        self, start_s: float, end_s: float, step_rate_hz: float, *, move: int | None = None
    ) -> None:
        """Record that a stepper ran at ``step_rate_hz`` between two host times (s). Its
        sound reaches both microphones through the frame, wherever the stages are; each
        move's level varies by ``noise.motor_level_sd_db`` (seeded by its start, or by
        ``move``: the pieces of one move given as they happen share its level)."""
        key = int(round(start_s * self._rate)) if move is None else (1 << 50) + move
        spread = np.random.default_rng([self._seed, 1 << 42, key])
        gain = 10.0 ** (spread.normal(0.0, self.noise.motor_level_sd_db) / 20.0)
        with self._lock:
            last = self._motion[-1] if self._motion else None
            if (
                move is not None
                and last is not None
                and last.move == move
                and abs(last.end_s - start_s) < 1e-6
                and abs(last.step_rate_hz - step_rate_hz) <= 0.005 * step_rate_hz
            ):  # the same move at the same speed: one segment, one phase
                self._motion[-1] = _Motion(last.start_s, end_s, last.step_rate_hz, last.gain, move)
            else:
                self._motion.append(_Motion(start_s, end_s, step_rate_hz, float(gain), move))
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
            motion = list(self._motion)
        out += self._contact_samples(first, last)
        times = (first + np.arange(n)) / self._rate
        self._add_hum(out, times)
        vibration = amplitude(self.noise.vibration_db)
        if vibration > 0:  # the table's vibration reaches both microphones alike
            out += vibration * self._band_noise("vibration", first, n, 1, channels=1)
        t_first, t_after = first / self._rate, last / self._rate
        motor_noise = None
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
            tone *= amplitude(self.noise.motor_tone_db) * math.sqrt(2) / 1.15
            broadband = amplitude(self.noise.motor_noise_db)
            if broadband > 0 and motor_noise is None:
                motor_noise = broadband * self._band_noise("motor", first, n, 2)
            for channel in (0, 1):
                sound = tone if motor_noise is None else tone + motor_noise[lo:hi, channel]
                out[lo:hi, channel] += (sound * segment.gain).astype(np.float32)
        np.clip(out, -1.0, 1.0, out=out)
        return AudioClip(
            samples=out,
            rate_hz=self._rate,
            start_s=first / self._rate,
            channel_names=self.channel_names,
        )

    def contact_sounds(self, t_start_s: float, t_end_s: float) -> npt.NDArray[np.float32]:
        """Only the contact sounds the bench registered between two host times (s), as
        ``clip`` mixes them in (N, 2): what a simulation can separate and a lab cannot,
        to measure the signal-to-noise ratio of a recording exactly."""
        return self._contact_samples(
            int(round(t_start_s * self._rate)), int(round(t_end_s * self._rate))
        )

    def _contact_samples(self, first: int, last: int) -> npt.NDArray[np.float32]:
        out = np.zeros((last - first, 2), dtype=np.float32)
        with self._lock:
            events = list(self._events)
        for event in events:
            lo = max(first, event.start_index)
            hi = min(last, event.end_index)
            if lo < hi:
                out[lo - first : hi - first] += event.samples[
                    lo - event.start_index : hi - event.start_index
                ]
        return out

    def _white(self, block: int, stream: int) -> npt.NDArray[np.float64]:
        """Unit white noise (BLOCK, 2) of block ``block`` of noise stream ``stream``."""
        rng = np.random.default_rng([self._seed, block + (1 << 40), stream])
        return rng.standard_normal((BLOCK, 2))

    def _blocks(self, first: int, n: int, make) -> npt.NDArray[np.float64]:
        """Samples ``first``..``first + n`` of a stream whose block ``b`` is ``make(b)``."""
        out = np.empty((n, 2), dtype=np.float64)
        block = first // BLOCK
        position = 0
        while position < n:
            samples = make(block)
            offset = (first + position) - block * BLOCK
            take = min(BLOCK - offset, n - position)
            out[position : position + take] = samples[offset : offset + take]
            position += take
            block += 1
        return out

    def _noise(self, first: int, n: int) -> npt.NDArray[np.float32]:
        level = amplitude(self.noise.floor_db)
        white = self._blocks(first, n, lambda b: self._white(b, 0))
        return (white * level).astype(np.float32)

    def _band_noise(
        self, which: str, first: int, n: int, stream: int, channels: int = 2
    ) -> npt.NDArray[np.float64]:
        """Unit-RMS noise (n, ``channels``) in the band of filter ``which``: white noise of
        stream ``stream`` (its first ``channels`` columns) through the band's FIR filter,
        the previous block its filter's history. Each block's white noise is drawn once,
        and each block is filtered alone, so any interval gives the same samples."""
        spectrum = self._filter_spectra[which][:, None]
        first_block, last_block = first // BLOCK, (first + n - 1) // BLOCK
        white = [
            self._white(b, stream)[:, :channels] for b in range(first_block - 1, last_block + 1)
        ]
        shaped = np.empty(((last_block - first_block + 1) * BLOCK, channels))
        for k in range(last_block - first_block + 1):
            pair = np.concatenate([white[k], white[k + 1]])
            filtered = np.asarray(sp_fft.rfft(pair, FFT_LENGTH, axis=0)) * spectrum
            full = np.asarray(sp_fft.irfft(filtered, FFT_LENGTH, axis=0))
            shaped[k * BLOCK : (k + 1) * BLOCK] = full[BLOCK : 2 * BLOCK]
        offset = first - first_block * BLOCK
        return shaped[offset : offset + n]

    def _add_hum(self, out: npt.NDArray[np.float32], times: npt.NDArray[np.float64]) -> None:
        level = amplitude(self.noise.hum_db)
        if level <= 0:
            return
        harmonics = np.asarray(self.noise.hum_harmonics)
        scale = level * math.sqrt(2) / math.sqrt(float(np.sum(harmonics**2)))
        hum = np.zeros(times.shape[0])
        for k, (weight, phase) in enumerate(zip(harmonics, self._hum_phases), start=1):
            if weight > 0 and k * self.noise.mains_hz < self._rate / 2:
                hum += weight * np.sin(2 * math.pi * k * self.noise.mains_hz * times + phase)
        out += (scale * hum[:, None] * self._hum_gains[None, :]).astype(np.float32)


def _band_filter(band_hz: tuple[float, float], rate_hz: float) -> npt.NDArray[np.float64]:
    """FIR taps (BAND_TAPS,) passing ``band_hz``, scaled so white noise leaves at unit RMS."""
    taps = np.asarray(firwin(BAND_TAPS, list(band_hz), pass_zero=False, fs=rate_hz), float)
    return taps / math.sqrt(float(np.sum(taps**2)))


def _band_spectrum(band_hz: tuple[float, float], rate_hz: float) -> npt.NDArray[np.complex128]:
    """The real FFT (FFT_LENGTH // 2 + 1,) of ``_band_filter(band_hz, rate_hz)``."""
    return np.asarray(sp_fft.rfft(_band_filter(band_hz, rate_hz), FFT_LENGTH))
