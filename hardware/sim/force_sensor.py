"""The force measurement chain: FSS005WNSB bridge, instrumentation amplifier,
42.2 Hz low-pass, 10-bit ADC.

Numbers and sources (see docs/SIMULATION.md):

* FSS005WNSB: 0–5 N, 7.2 mV/V/N at 5 V excitation = 36 mV/N; null offset up to
  ±15 mV (Honeywell FSS datasheet figures via the hardware research notes).
* Amplifier: gain 20 with the reference pin at 0.5 V (INA125-class on a 5 V single
  supply); its output swings only 0.3–4.1 V, which is where the chain saturates.
* Low-pass: first order at 42.2 Hz (the paper).
* ADC: 10 bits over AVCC = 5 V (Arduino Mega ``analogRead``), so one count is
  1 / (1024 · 0.0072 · 20) ≈ 6.8 mN.

Its noise (amplifier noise, drift, mains pickup, ADC conversion noise) comes from the
bench's noise profile (``hardware.sim.noise``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from hardware.sim.noise import HYSTERESIS_SCALE, ForceNoise, noise_profile


@dataclass(frozen=True)
class ForceChainParams:
    """Parameters of the force chain (volts, newtons, hertz)."""

    range_n: float = 5.0
    sensitivity_v_per_n: float = 0.036
    null_offset_v: float = 0.004
    amplifier_gain: float = 20.0
    reference_v: float = 0.5
    swing_low_v: float = 0.3
    swing_high_v: float = 4.1
    cutoff_hz: float = 42.2
    adc_bits: int = 10
    adc_reference_v: float = 5.0

    @property
    def volts_per_count(self) -> float:
        """ADC resolution, V."""
        return self.adc_reference_v / (1 << self.adc_bits)

    @property
    def newtons_per_count(self) -> float:
        """Force per ADC count, N (ratiometric, supply-independent)."""
        return self.volts_per_count / (self.sensitivity_v_per_n * self.amplifier_gain)

    @property
    def zero_counts(self) -> float:
        """Nominal ADC reading with no load (before drift and tare)."""
        volts = self.reference_v + self.amplifier_gain * self.null_offset_v
        return volts / self.volts_per_count


class ForceSensorChain:
    """Turns the true contact force into ADC counts, sample by sample, with state.

    Call :meth:`measure` with consecutive chunks; the filter, drift, hysteresis and mains
    phase carry over, so chunking does not change the result. ``noise`` is the chain's
    noise (``hardware.sim.noise``; the default profile's without it). ``span_factor`` is
    the chain's true sensitivity over the one it was calibrated at (the lab's temperature
    that session, ``ForceNoise.span_tempco_per_c``): the host converts counts with the
    calibrated one, so every force it reads is off by this factor.
    """

    def __init__(
        self,
        params: ForceChainParams,
        rng: np.random.Generator,
        rate_hz: float,
        noise: ForceNoise | None = None,
        span_factor: float = 1.0,
    ) -> None:
        self.params = params
        self.noise = noise or noise_profile().force
        self.span_factor = span_factor
        self._hysteresis_n = self.noise.hysteresis_fraction * params.range_n
        self._hysteresis_state_n = 0.0
        self._last_force_n = 0.0
        self._last_direction = 1.0
        self.rate_hz = rate_hz
        self._rng = rng
        self._samples = 0
        # Bilinear discretisation of the first-order RC low-pass.
        k = math.tan(math.pi * params.cutoff_hz / rate_hz)
        self._b = np.array([k / (1 + k), k / (1 + k)])
        self._a = np.array([1.0, (k - 1) / (1 + k)])
        rest = params.reference_v + params.amplifier_gain * params.null_offset_v
        self._zi: npt.NDArray[np.floating] | None = None
        self._drift_v = 0.0
        self._rest_v = rest

    def state(self) -> tuple:
        """Everything :meth:`measure` carries from one chunk to the next except the
        random generator (the caller's), for :meth:`restore`."""
        return (
            None if self._zi is None else self._zi.copy(),
            self._drift_v,
            self._samples,
            self._hysteresis_state_n,
            self._last_force_n,
            self._last_direction,
        )

    def restore(self, state: tuple) -> None:
        """Return to a :meth:`state`: the next chunk is measured as if the chunks since
        had not been."""
        zi, self._drift_v, self._samples, *hysteresis = state
        self._zi = None if zi is None else zi.copy()
        self._hysteresis_state_n, self._last_force_n, self._last_direction = hysteresis

    def reset_filter(self) -> None:
        """Forget the filter state (the next chunk starts settled at rest)."""
        self._zi = None

    def _hysteresis(self, force_n: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
        """What the sensing element reports for the true forces (N,): each run of rising
        (falling) force pulls the reading towards the lower (upper) branch, ``h`` below
        (above) the truth, over ``HYSTERESIS_SCALE`` of the range."""
        h = self._hysteresis_n
        if h == 0 or force_n.size == 0:
            return force_n
        scale = HYSTERESIS_SCALE * self.params.range_n
        # Per sample, as measure_one: the true force reverses direction every sample or
        # two (200 runs in 256 samples), so a loop over runs cost numpy's call overhead
        # per run; this is the same recurrence, e_i = -s h + (e_(i-1) + s h) exp(-|df|/S).
        state, last, direction = self._hysteresis_state_n, self._last_force_n, self._last_direction
        error: list[float] = []
        exp = math.exp
        for value in force_n.tolist():
            step = value - last
            if step > 0:
                direction = 1.0
            elif step < 0:
                direction = -1.0
                step = -step
            state = -direction * h + (state + direction * h) * exp(-step / scale)
            error.append(state)
            last = value
        self._hysteresis_state_n = state
        self._last_force_n = last
        self._last_direction = direction
        return force_n + np.asarray(error)

    def measure_one(self, force_n: float) -> int:
        """ADC counts for one true force sample, N: ``measure([force_n])[0]`` (the same
        draws in the same order) without numpy's per-call cost, for a caller that gets
        one sample at a time (the hardware twin's world answers the firmware's tick)."""
        p, noise = self.params, self.noise
        h = self._hysteresis_n
        if h > 0:
            step = force_n - self._last_force_n
            direction = (1.0 if step > 0 else -1.0) if step != 0 else self._last_direction
            scale = HYSTERESIS_SCALE * p.range_n
            self._hysteresis_state_n = -direction * h + (
                self._hysteresis_state_n + direction * h
            ) * math.exp(-abs(step) / scale)
            self._last_force_n, self._last_direction = force_n, direction
            force_n = force_n + self._hysteresis_state_n
        self._drift_v += float(
            self._rng.normal(0.0, noise.drift_v_per_sqrt_s / math.sqrt(self.rate_hz))
        )
        bridge_v = p.sensitivity_v_per_n * self.span_factor * force_n
        amp_v = self._rest_v + self._drift_v + p.amplifier_gain * bridge_v
        amp_v += float(self._rng.normal(0.0, noise.amplifier_noise_v_rms))
        if noise.mains_pickup_v > 0:
            t = self._samples / self.rate_hz
            amp_v += noise.mains_pickup_v * math.sin(2 * math.pi * noise.mains_hz * t)
        self._samples += 1
        amp_v = min(max(amp_v, p.swing_low_v), p.swing_high_v)
        b0, b1 = float(self._b[0]), float(self._b[1])
        state = amp_v * (1 - b0) if self._zi is None else float(self._zi[0])
        filtered = b0 * amp_v + state
        self._zi = np.array([b1 * amp_v - float(self._a[1]) * filtered])
        adc_noise = float(self._rng.normal(0.0, noise.adc_noise_counts_rms))
        counts = math.floor(filtered / p.volts_per_count + adc_noise)
        return min(max(counts, 0), (1 << p.adc_bits) - 1)

    def measure(self, force_n: npt.NDArray[np.floating]) -> npt.NDArray[np.int32]:
        """ADC counts (N,) for true compressive forces ``force_n`` (N,) sampled at ``rate_hz``."""
        p, noise = self.params, self.noise
        n = force_n.shape[0]
        force_n = self._hysteresis(np.asarray(force_n, dtype=np.float64))
        steps = self._rng.normal(0.0, noise.drift_v_per_sqrt_s / math.sqrt(self.rate_hz), n)
        drift = self._drift_v + np.cumsum(steps)
        self._drift_v = float(drift[-1]) if n else self._drift_v
        bridge_v = p.sensitivity_v_per_n * self.span_factor * force_n
        amp_v = self._rest_v + drift + p.amplifier_gain * bridge_v
        amp_v = amp_v + self._rng.normal(0.0, noise.amplifier_noise_v_rms, n)
        if noise.mains_pickup_v > 0:
            t = (self._samples + np.arange(n)) / self.rate_hz
            amp_v = amp_v + noise.mains_pickup_v * np.sin(2 * math.pi * noise.mains_hz * t)
        self._samples += n
        amp_v = np.clip(amp_v, p.swing_low_v, p.swing_high_v)
        if self._zi is None:
            self._zi = np.array([amp_v[0] * (1 - self._b[0])]) if n else None
        if n == 0:
            return np.zeros(0, dtype=np.int32)
        filtered, self._zi = lfilter(self._b, self._a, amp_v, zi=self._zi)
        adc_noise = self._rng.normal(0.0, noise.adc_noise_counts_rms, n)
        counts = np.floor(filtered / p.volts_per_count + adc_noise)
        return np.clip(counts, 0, (1 << p.adc_bits) - 1).astype(np.int32)
