"""Feature definitions on traces whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.features import (
    FeatureError,
    audio_features,
    banded_slope,
    force_features,
    mfcc_names,
    probe_features,
)
from hardware.interfaces import AudioClip, ProbeSettings, ProbeTrace, StopReason
from hardware.sim.contact import loading_slope


def synthetic_trace(stiffness: float, *, noise: float = 0.0, contact_at: int = 200) -> ProbeTrace:
    """Descent at 1 mm/s sampled at 1 kHz onto a linear spring touched at z = 10 mm."""
    n = 1200
    t = np.arange(n) / 1000.0
    z = 10.2 - t * 1.0
    force = np.clip(10.0 - z, 0.0, None) * stiffness
    force += np.random.default_rng(0).normal(0.0, noise, n) if noise else 0.0
    contact = int(np.argmax(force >= 0.05))
    stop = int(np.argmax(force >= 1.0)) if force.max() >= 1.0 else n - 1
    return ProbeTrace(
        x_mm=1.0,
        y_mm=2.0,
        time_s=t,
        tool_z_mm=z,
        force_n=force,
        adc_counts=np.zeros(n, dtype=np.int32),
        contact_index=contact if contact_at else None,
        stop_index=stop,
        stop_reason=StopReason.THRESHOLD,
        settings=ProbeSettings(),
    )


@pytest.mark.parametrize("stiffness", [0.33, 7.9, 30.4])
def test_stiffness_of_a_linear_spring_is_its_slope(stiffness):
    features = force_features(synthetic_trace(stiffness))
    assert features.stiffness_n_per_mm == pytest.approx(stiffness, rel=1e-6)


def test_indentation_is_travel_from_contact_to_the_lowest_point():
    trace = synthetic_trace(2.0)
    features = force_features(trace)
    contact_z = trace.tool_z_mm[trace.contact_index]
    assert features.indentation_mm == pytest.approx(contact_z - trace.tool_z_mm.min())


def test_smoothness_drops_for_a_rough_curve():
    smooth = force_features(synthetic_trace(2.0)).smoothness
    rough = force_features(synthetic_trace(2.0, noise=0.03)).smoothness
    assert smooth == pytest.approx(1.0, abs=1e-9)
    assert rough < smooth - 0.01


def test_no_contact_has_no_force_features():
    trace = synthetic_trace(2.0, contact_at=0)
    with pytest.raises(FeatureError, match="never made contact"):
        force_features(trace)


def test_the_simulator_calibrates_with_the_same_stiffness_definition():
    rng = np.random.default_rng(1)
    d = np.sort(rng.uniform(0, 3, 500))
    f = 0.2 * d**1.5 + rng.normal(0, 0.002, d.size)
    assert loading_slope(d, f) == pytest.approx(banded_slope(d, f), rel=1e-12)


def test_audio_features_need_the_window_inside_the_clip():
    clip = AudioClip(samples=np.zeros((4800, 2), dtype=np.float32), rate_hz=48000.0, start_s=10.0)
    with pytest.raises(FeatureError, match="does not cover the feature window"):
        audio_features(clip, (9.0, 10.05))


def test_mfccs_of_a_tone_and_of_noise_differ_and_are_named():
    rate = 48000.0
    t = np.arange(int(rate * 0.5)) / rate
    tone = (0.1 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)
    noise = (0.1 * np.random.default_rng(0).standard_normal(t.size)).astype(np.float32)
    clip = AudioClip(samples=np.stack([tone, noise], axis=1), rate_hz=rate, start_s=0.0)
    features = audio_features(clip)
    left = np.array([features[n] for n in mfcc_names("left")])
    right = np.array([features[n] for n in mfcc_names("right")])
    assert left.shape == right.shape == (12,)
    assert np.linalg.norm(left - right) > 10


def test_probe_features_combine_force_and_audio():
    trace = synthetic_trace(5.0)
    clip = AudioClip(
        samples=np.random.default_rng(0).normal(0, 1e-3, (48000 * 2, 2)).astype(np.float32),
        rate_hz=48000.0,
        start_s=-0.5,
    )
    features = probe_features(trace, clip)
    assert {"stiffness_n_per_mm", "indentation_mm", "smoothness"} <= set(features)
    assert set(mfcc_names("left")) <= set(features)
