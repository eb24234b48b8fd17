"""The simulated contact microphones: distances, contact speed, junctions, ring buffer.

The physics (distances, speed, junctions) is checked on a quiet bench: the ideal noise
profile with only its white floor, whose power is known and taken out. The noise
sources themselves are ``test_sim_noise.py``'s.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from analysis.features import audio_features, audio_window, mfcc_names
from app.experiments.material_rasters import fixture_rasters, fixture_xy_mm
from hardware.interfaces import ProbeSettings
from hardware.sim.bench import SimBench
from hardware.sim.contact_audio import propagation_gain
from hardware.sim.noise import amplitude, noise_profile
from tests.conftest import probe_at

EVIDENCE = noise_profile()
QUIET = dataclasses.replace(
    noise_profile("ideal"),
    audio=dataclasses.replace(noise_profile("ideal").audio, floor_db=EVIDENCE.audio.floor_db),
)
FLOOR_RMS = amplitude(EVIDENCE.audio.floor_db)


def _quiet(scene: str) -> SimBench:
    bench = SimBench(scene, seed=0, noise=QUIET)
    bench.home()
    return bench


@pytest.fixture
def quiet_materials() -> SimBench:
    return _quiet("materials")


@pytest.fixture
def quiet_concentric() -> SimBench:
    return _quiet("concentric")


def _contact_energy(bench: SimBench, trace) -> np.ndarray:
    """Energy per channel in the contact window above the noise floor."""
    t0, t1 = audio_window(trace)
    clip = bench.audio.clip(t0, t1)
    power = np.mean(clip.samples.astype(np.float64) ** 2, axis=0)
    return power - FLOOR_RMS**2


def test_the_two_microphones_differ_as_their_distances_say(quiet_materials):
    bench = quiet_materials
    mics = [np.array(m.position_mm) for m in bench.scene.microphones]
    for name in ("pla15", "pla5"):
        x, y = bench.scene.sample(name).center_xy_mm
        trace = probe_at(bench, x, y)
        top = bench.truth.surface(np.array([[x, y]])).height_mm[0]
        distances = [float(np.linalg.norm(np.array([x, y, top]) - m)) for m in mics]
        energy = _contact_energy(bench, trace)
        closer = int(np.argmin(distances))
        assert energy[closer] > energy[1 - closer]
        expected = propagation_gain(distances[0]) / propagation_gain(distances[1])
        measured = np.sqrt(energy[0] / energy[1])
        # level follows 1/(1 + d/d0); high frequencies fade a little more with distance
        assert measured == pytest.approx(expected, rel=0.2)


def test_slow_contact_is_weaker_than_fast_contact(quiet_materials):
    bench = quiet_materials
    x, y = bench.scene.sample("pla5").center_xy_mm
    # the sound of one contact varies with where the tip lands: four of each
    slow = sum(
        _contact_energy(bench, probe_at(bench, x + dx, y, ProbeSettings(feed_mm_s=0.5))).sum()
        for dx in (0.0, 1.0, 2.0, 3.0)
    )
    fast = sum(
        _contact_energy(bench, probe_at(bench, x + dx, y + 1, ProbeSettings(feed_mm_s=4.0))).sum()
        for dx in (0.0, 1.0, 2.0, 3.0)
    )
    assert fast > 2 * slow


def _mfcc(bench: SimBench, x: float, y: float) -> np.ndarray:
    trace = probe_at(bench, x, y)
    window = audio_window(trace)
    clip = bench.audio.clip(window[0] - 0.05, window[1] + 0.05)
    features = audio_features(clip, window)
    names = mfcc_names("left") + mfcc_names("right")
    return np.array([features[n] for n in names])


def test_a_probe_near_a_tpu_pla_junction_sounds_between_the_two(quiet_concentric):
    bench = quiet_concentric
    cx, cy = bench.scene.sample("top").center_xy_mm
    r_tpu = bench.scene.sample("top").radius_mm
    assert r_tpu is not None
    tpu = np.mean([_mfcc(bench, cx + dx, cy + dy) for dx, dy in ((0, 0), (-3, 2), (2, -3))], axis=0)
    pla = np.mean(
        [
            _mfcc(bench, cx + r_tpu + 7, cy),
            _mfcc(bench, cx, cy - r_tpu - 7),
            _mfcc(bench, cx - r_tpu - 7, cy),
        ],
        axis=0,
    )
    near = _mfcc(bench, cx + r_tpu - 1.0, cy)  # 1 mm inside the TPU edge
    axis = pla - tpu
    t = float(np.dot(near - tpu, axis) / np.dot(axis, axis))
    assert 0.1 < t < 0.9, t
    assert np.linalg.norm(near - tpu) < np.linalg.norm(pla - tpu)
    assert np.linalg.norm(near - pla) < np.linalg.norm(pla - tpu)


def test_audio_features_have_12_mfccs_per_microphone(materials_bench):
    bench = materials_bench
    x, y = bench.scene.sample("tpu").center_xy_mm
    trace = probe_at(bench, x, y)
    window = audio_window(trace)
    features = audio_features(bench.audio.clip(*window), window)
    assert sorted(features) == sorted(mfcc_names("left") + mfcc_names("right"))
    assert all(np.isfinite(v) for v in features.values())


def test_motor_noise_is_heard_while_moving_and_not_at_rest(materials_bench):
    bench = materials_bench
    t0 = bench.clock.now()
    target = (150.0, 150.0, 40.0)
    bench.move_to(*target)
    t1 = bench.clock.now()
    bench.clock.advance(1.0)
    moving = np.mean(bench.audio.clip(t0, t1).samples.astype(np.float64) ** 2, axis=0)
    resting = np.mean(bench.audio.clip(t1 + 0.1, t1 + 0.9).samples.astype(np.float64) ** 2, axis=0)
    # at rest: the floor, the hum and the table's vibration of the default profile
    audio = EVIDENCE.audio
    hum = amplitude(audio.hum_db) ** 2 * bench.audio._hum_gains**2  # each lead its own
    idle = hum + amplitude(audio.floor_db) ** 2 + amplitude(audio.vibration_db) ** 2
    assert resting == pytest.approx(idle, rel=0.15)
    # moving adds the stepper's tones and broadband at both microphones (through the
    # frame), at the profile's level within its move-to-move spread (1.5 dB: ±40 %)
    motor = amplitude(audio.motor_tone_db) ** 2 + amplitude(audio.motor_noise_db) ** 2
    excess = moving - resting
    assert excess[0] == pytest.approx(excess[1], rel=0.1)
    assert 0.5 * motor < excess.mean() < 2.0 * motor


def test_audio_older_than_the_ring_buffer_is_refused(materials_bench):
    bench = materials_bench
    bench.audio.buffer_s = 5.0
    bench.move_to(150.0, 150.0, 40.0)
    bench.clock.advance(10.0)
    bench.move_to(140.0, 150.0, 40.0)
    with pytest.raises(ValueError, match="ring buffer"):
        bench.audio.clip(0.0, 1.0)


def _left_minus_right_db(bench: SimBench, trace) -> float:
    energy = _contact_energy(bench, trace)
    return float(10.0 * np.log10(energy[0] / energy[1]))


def test_side_by_side_each_material_has_its_own_level_signature(quiet_materials):
    bench = quiet_materials
    gaps = {}
    for name in ("pla15", "pla5"):
        x, y = bench.scene.sample(name).center_xy_mm
        gaps[name] = _left_minus_right_db(bench, probe_at(bench, x, y))
    # PLA 15 % lies near the left microphone and PLA 5 % near the right: the layout alone
    # tells them apart by ear, which is why the report probes them in one fixture
    assert gaps["pla15"] - gaps["pla5"] > 8.0


def test_in_one_fixture_every_material_is_heard_from_the_same_place(quiet_materials):
    bench = quiet_materials
    microphones, hum = bench.audio, bench.audio._hum_gains.copy()
    gaps = {}
    for probe in fixture_rasters(bench, ("pla15", "pla5", "tpu"), 1, 1.0):
        gaps[probe.material] = _left_minus_right_db(bench, probe.trace)
        assert bench.truth.material_at(np.array([fixture_xy_mm(bench)]))[0] == probe.material
    assert set(gaps) == {"pla15", "pla5", "tpu"}
    # the same distances to both microphones; what differs is the material's spectrum,
    # which distance filters a little differently
    assert max(gaps.values()) - min(gaps.values()) < 1.0
    # one session throughout: the same microphones, with the same leads' hum
    assert bench.audio is microphones
    np.testing.assert_array_equal(bench.audio._hum_gains, hum)


def test_a_sample_swap_is_refused_with_the_tool_down_or_an_unknown_material(quiet_materials):
    bench = quiet_materials
    pla5 = bench.scene.sample("pla5")
    x, y = bench.scene.sample("pla15").center_xy_mm
    bench.move_to(x, y, bench.scene.sample("pla15").top_z_mm + 3.0)
    with pytest.raises(ValueError, match="too low to swap in"):
        bench.swap_sample(bench.scene.sample("porcine").moved_to((x, y)))
    with pytest.raises(ValueError, match="which the scene does not know"):
        bench.swap_sample(dataclasses.replace(pla5, material="granite"))
    assert [s.name for s in bench.scene.samples] == ["pla15", "pla5", "tpu", "porcine"]
    assert bench.truth.material_at(np.array([[x, y]]))[0] == "pla15"
    bench.swap_sample(pla5.moved_to((x, y)))  # 13 mm clears PLA 5 %'s 10 mm top
    assert [s.name for s in bench.scene.samples] == ["pla5"]
    assert bench.truth.material_at(np.array([[x, y]]))[0] == "pla5"
    assert bench.truth.material_at(np.array(pla5.center_xy_mm)[None])[0] == "table"
