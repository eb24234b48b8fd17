"""The simulated bench's noise profile: each source at its documented level, measured from
simulated recordings, the ``ideal`` profile silent, and the profile chosen by a bench file.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from app.bench.build import build_bench
from app.bench.config import ConfigError, SimBenchConfig, parse_config
from hardware.sim.bench import SimBench
from hardware.sim.camera import SimCamera, SimCameraParams
from hardware.sim.force_sensor import ForceChainParams, ForceSensorChain
from hardware.sim.microphones import SimMicrophones
from hardware.sim.noise import (
    BASELINE_MM,
    DEPTH_FOCAL_PX,
    AudioNoise,
    amplitude,
    dbfs,
    noise_profile,
)
from hardware.sim.scene import load_scene

EVIDENCE = noise_profile("evidence")
IDEAL = noise_profile("ideal")
RATE = 48_000.0


def _only(**levels) -> AudioNoise:
    """The ideal profile's audio with just ``levels`` switched on."""
    return dataclasses.replace(IDEAL.audio, **levels)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x, dtype=np.float64) ** 2)))


def _band_rms(x: np.ndarray, low_hz: float, high_hz: float) -> float:
    """RMS of ``x`` (N,) between two frequencies (a rectangular FFT band)."""
    spectrum = np.fft.rfft(x.astype(np.float64))
    frequencies = np.fft.rfftfreq(x.size, 1.0 / RATE)
    keep = (frequencies >= low_hz) & (frequencies <= high_hz)
    return float(np.sqrt(2 * np.sum(np.abs(spectrum[keep]) ** 2)) / x.size)


def _idle(noise: AudioNoise, seconds: float = 4.0, seed: int = 3) -> np.ndarray:
    return SimMicrophones(seed=seed, noise=noise).clip(10.0, 10.0 + seconds).samples


def test_the_default_is_the_evidence_profile_and_ideal_turns_every_source_off():
    assert SimBench("materials").noise == EVIDENCE == SimBenchConfig().noise
    assert _rms(_idle(IDEAL.audio)) == 0.0
    chain = ForceSensorChain(ForceChainParams(), np.random.default_rng(0), 1000.0, IDEAL.force)
    assert np.ptp(chain.measure(np.zeros(5000))) == 0  # one count, no noise at all
    camera = SimCamera(load_scene("calibration"), noise=IDEAL.camera)
    assert camera.intrinsics == camera._intrinsics
    depths = np.stack([camera.render(k, None).depth_mm for k in range(3)])
    seen = np.all(depths > 0, axis=0)  # pixels drop out at random: the rest is exact
    assert seen.mean() > 0.9
    assert np.all(depths[0][seen] == depths[1][seen]) and np.all(depths[1][seen] == depths[2][seen])


def test_the_noise_floor_is_white_at_its_level():
    samples = _idle(_only(floor_db=EVIDENCE.audio.floor_db))
    for channel in (0, 1):
        assert dbfs(_rms(samples[:, channel])) == pytest.approx(EVIDENCE.audio.floor_db, abs=0.2)
        low = _band_rms(samples[:, channel], 20, 2000)
        high = _band_rms(samples[:, channel], 12_000, 13_980)
        assert low == pytest.approx(high, rel=0.1)  # equal bands, equal power
    assert abs(np.corrcoef(samples.T)[0, 1]) < 0.05  # two independent channels


def test_the_mains_hum_is_at_60_hz_and_its_harmonics_at_its_level():
    audio = EVIDENCE.audio
    samples = _idle(_only(hum_db=audio.hum_db, hum_harmonics=audio.hum_harmonics))
    left = samples[:, 0]
    spectrum = np.abs(np.fft.rfft(left.astype(np.float64)))
    frequencies = np.fft.rfftfreq(left.size, 1.0 / RATE)
    assert frequencies[np.argmax(spectrum)] == pytest.approx(audio.mains_hz, abs=0.5)
    second = _band_rms(left, 119, 121) / _band_rms(left, 59, 61)
    assert second == pytest.approx(audio.hum_harmonics[1], rel=0.05)
    # the leads pick it up alike but not equally (within a few dB of the level)
    for channel in (0, 1):
        assert dbfs(_rms(samples[:, channel])) == pytest.approx(audio.hum_db, abs=4.0)
    assert _band_rms(left, 400, 24_000) < 1e-3 * _rms(left)


def test_the_tables_vibration_is_low_and_reaches_both_microphones():
    audio = EVIDENCE.audio
    samples = _idle(_only(vibration_db=audio.vibration_db), seconds=8.0)
    high = audio.vibration_band_hz[1]
    assert dbfs(_rms(samples[:, 0])) == pytest.approx(audio.vibration_db, abs=0.5)
    assert _band_rms(samples[:, 0], high + 50, 24_000) < 0.05 * _rms(samples[:, 0])
    assert np.allclose(samples[:, 0], samples[:, 1])


def test_noise_is_the_same_whatever_the_clips_boundaries():
    microphones = SimMicrophones(seed=5, noise=EVIDENCE.audio)
    microphones.add_motion(3.2, 4.5, 800.0)  # the stepper's band noise too
    whole = microphones.clip(3.0, 4.0).samples
    parts = np.concatenate(
        [microphones.clip(3.0, 3.37).samples, microphones.clip(3.37, 4.0).samples]
    )
    np.testing.assert_array_equal(whole, parts)


def test_a_moving_stepper_sounds_at_its_step_rate_and_level():
    audio = _only(
        motor_tone_db=EVIDENCE.audio.motor_tone_db, motor_noise_db=EVIDENCE.audio.motor_noise_db
    )
    microphones = SimMicrophones(seed=2, noise=audio)
    microphones.add_motion(1.0, 3.0, 400.0)
    quiet = microphones.clip(0.2, 0.9).samples
    moving = microphones.clip(1.2, 2.8).samples
    assert _rms(quiet) == 0.0
    spectrum = np.abs(np.fft.rfft(moving[:, 0].astype(np.float64)))
    frequencies = np.fft.rfftfreq(moving.shape[0], 1.0 / RATE)
    assert frequencies[np.argmax(spectrum)] == pytest.approx(400.0, abs=1.0)
    # through the frame: at both microphones at the profile's level
    expected = math.hypot(amplitude(audio.motor_tone_db), amplitude(audio.motor_noise_db))
    assert [_rms(moving[:, 0]), _rms(moving[:, 1])] == pytest.approx([expected] * 2, rel=0.1)


def test_each_move_of_a_stepper_has_its_own_level():
    audio = _only(motor_tone_db=EVIDENCE.audio.motor_tone_db, motor_level_sd_db=1.5)
    microphones = SimMicrophones(seed=2, noise=audio)
    levels = []
    for k in range(60):
        start = 1.0 + 0.2 * k
        microphones.add_motion(start, start + 0.1, 400.0)
        levels.append(dbfs(_rms(microphones.clip(start + 0.01, start + 0.09).samples[:, 0])))
    assert np.mean(levels) == pytest.approx(audio.motor_tone_db, abs=0.6)
    assert np.std(levels) == pytest.approx(1.5, rel=0.3)
    again = SimMicrophones(seed=2, noise=audio)
    again.add_motion(1.0, 1.1, 400.0)
    assert dbfs(_rms(again.clip(1.01, 1.09).samples[:, 0])) == pytest.approx(levels[0])


def test_contact_sounds_vary_from_probe_to_probe_by_the_coupling_spread():
    bench = SimBench("materials", seed=4)
    unit = np.ones((10, 2), dtype=np.float32)
    levels = np.array([20 * np.log10(bench._coupled(unit)[0]) for _ in range(4000)])
    assert levels.std(axis=0) == pytest.approx([EVIDENCE.audio.coupling_sd_db] * 2, rel=0.05)
    assert abs(np.corrcoef(levels.T)[0, 1]) < 0.06  # each microphone's own coupling
    speeds = np.array([bench._contact_speed(1.0) for _ in range(4000)])
    ripple = EVIDENCE.audio.contact_speed_ripple
    assert speeds.min() >= 1 - ripple and speeds.max() <= 1 + ripple
    assert speeds.std() == pytest.approx(ripple / math.sqrt(3), rel=0.05)


def test_the_force_chain_has_adc_noise_and_mains_pickup_at_their_levels():
    force = EVIDENCE.force
    only_adc = dataclasses.replace(IDEAL.force, adc_noise_counts_rms=force.adc_noise_counts_rms)
    chain = ForceSensorChain(ForceChainParams(), np.random.default_rng(1), 1000.0, only_adc)
    counts = chain.measure(np.zeros(20_000)).astype(float)
    # conversion noise before the floor; the floor adds a uniform 1/12 count²
    assert counts.std() == pytest.approx(math.sqrt(force.adc_noise_counts_rms**2 + 1 / 12), rel=0.1)
    loud = dataclasses.replace(IDEAL.force, mains_pickup_v=0.05)  # well above a count
    chain = ForceSensorChain(ForceChainParams(), np.random.default_rng(1), 1000.0, loud)
    first, second = chain.measure(np.zeros(3000)), chain.measure(np.zeros(3000))
    counts = np.concatenate([first, second]).astype(float)
    spectrum = np.abs(np.fft.rfft(counts - counts.mean()))
    frequencies = np.fft.rfftfreq(counts.size, 1e-3)
    assert frequencies[np.argmax(spectrum)] == pytest.approx(force.mains_hz, abs=0.5)
    # 50 mV through the 42.2 Hz first-order low-pass, in counts of 5 V / 1024
    gain = 1 / math.hypot(1, force.mains_hz / 42.2)
    amplitude_counts = np.abs(spectrum).max() * 2 / counts.size
    assert amplitude_counts == pytest.approx(0.05 * gain / (5 / 1024), rel=0.1)


def _flat_window(camera: SimCamera) -> tuple[slice, slice]:
    """A window of the calibration scene's image that sees only the table."""
    return slice(20, 60), slice(20, 60)


def _depth(camera: SimCamera, frame: int, rows: slice, cols: slice) -> np.ndarray:
    """A frame's depth in the window, mm; NaN where a pixel dropped out."""
    depth = camera.render(frame, None).depth_mm[rows, cols].astype(float)
    return np.where(depth > 0, depth, np.nan)


def test_depth_noise_at_340_mm_over_30_frames():
    scene = load_scene("calibration")
    noise = dataclasses.replace(IDEAL.camera, depth_noise_mm=EVIDENCE.camera.depth_noise_mm)
    camera = SimCamera(scene, noise=noise, params=None)
    rows, cols = _flat_window(camera)
    frames = np.stack([_depth(camera, k, rows, cols) for k in range(30)])
    z = float(np.nanmedian(frames))
    assert 320 < z < 400, z
    sigma = EVIDENCE.camera.depth_noise_mm * (z / 400) ** 2
    # temporal SD per pixel, of depth rounded to the 1 mm z16 unit
    measured = float(np.sqrt(np.nanmean(np.nanvar(frames, axis=0))))
    assert measured == pytest.approx(math.sqrt(sigma**2 + 1 / 12), rel=0.15)


def test_each_camera_has_its_own_static_depth_bias_and_factory_intrinsics():
    scene = load_scene("calibration")
    static = dataclasses.replace(
        IDEAL.camera,
        disparity_offset_px=EVIDENCE.camera.disparity_offset_px,
        focal_error=EVIDENCE.camera.focal_error,
        principal_point_error_px=EVIDENCE.camera.principal_point_error_px,
    )
    truth = SimCamera(scene, noise=IDEAL.camera)
    rows, cols = _flat_window(truth)
    z = _depth(truth, 0, rows, cols)
    biases, focal, centre = [], [], []
    for seed in range(40):
        camera = SimCamera(scene, noise=static, seed=seed)
        k, true = camera.intrinsics, camera._intrinsics
        focal.append(k.fx / true.fx - 1)
        centre.append(k.ppx - true.ppx)
        biases.append(camera._disparity_mm * float(np.nanmean(z)) ** 2)
    expected = (
        float(np.nanmean(z)) ** 2 * static.disparity_offset_px / (DEPTH_FOCAL_PX * BASELINE_MM)
    )
    assert np.std(biases) == pytest.approx(expected, rel=0.35)
    assert np.std(focal) == pytest.approx(static.focal_error, rel=0.35)
    assert np.std(centre) == pytest.approx(static.principal_point_error_px, rel=0.35)
    # the bias is in the images: one camera's mean depth against the truth
    camera = SimCamera(scene, noise=static, seed=7)
    seen = _depth(camera, 0, rows, cols)
    bias = camera._disparity_mm * z**2
    assert np.nanmean(seen - z) == pytest.approx(np.nanmean(bias), abs=0.3)


def test_each_unit_has_a_static_bowl_and_fine_pattern_that_averaging_keeps():
    scene = load_scene("calibration")
    camera = SimCamera(
        scene, noise=dataclasses.replace(IDEAL.camera, depth_bowl_mm=1.0, depth_pattern_mm=0.3)
    )
    field = camera._flatness.reshape(camera.intrinsics.height, camera.intrinsics.width)
    at_400 = field * 400.0**2  # mm of depth error at 400 mm
    corners = at_400[[0, 0, -1, -1], [0, -1, 0, -1]]
    centre = at_400[230:250, 310:330]
    # the bowl: about 1 mm at the corners (plus the pattern), nothing at the centre
    assert np.abs(corners).mean() == pytest.approx(1.0, abs=0.4)
    assert np.abs(np.median(centre)) < 0.3
    # the pattern: 0.3 mm RMS over a few pixels (what is left after the bowl is removed)
    v, u = np.mgrid[0 : field.shape[0], 0 : field.shape[1]]
    design = np.column_stack(
        [np.ones(u.size), u.ravel(), v.ravel(), u.ravel() ** 2, v.ravel() ** 2, (u * v).ravel()]
    )
    fit, *_ = np.linalg.lstsq(design, at_400.ravel(), rcond=None)
    residual = at_400.ravel() - design @ fit
    assert residual.std() == pytest.approx(0.3, rel=0.2)
    # static: every frame carries it, z² times the field (depth noise off, 1 µm units)
    params = SimCameraParams(dropout=0.0, color_noise=0.0, depth_unit_mm=0.001)
    quiet = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, depth_noise_mm=0.0))
    biased = SimCamera(quiet, noise=camera.noise, params=params)
    truth = SimCamera(quiet, noise=IDEAL.camera, params=params).render(0, None).depth_mm
    first, later = biased.render(0, None).depth_mm, biased.render(9, None).depth_mm
    np.testing.assert_array_equal(first, later)
    seen = first > 0
    expected = (truth * (1.0 + field * truth))[seen]
    assert np.abs(first[seen] - expected).max() < 0.01


def test_the_depth_drifts_slowly():
    scene = load_scene("calibration")
    noise = dataclasses.replace(IDEAL.camera, depth_wobble_mm=EVIDENCE.camera.depth_wobble_mm)
    camera = SimCamera(scene, noise=noise, seed=2)
    tau = noise.depth_wobble_time_s
    hours = np.array([camera._wobble.at(t) for t in np.linspace(0, 200 * tau, 4000)])
    assert hours.std() * 400 == pytest.approx(noise.depth_wobble_mm, rel=0.35)
    minute = np.array([camera._wobble.at(t) for t in np.linspace(0, 60, 100)])
    assert np.ptp(minute) < 0.2 * np.ptp(hours)  # a calibration's minutes see little of it


def test_the_whole_depth_image_jumps_between_three_modes_and_holds_each_for_seconds():
    """The disparity step (noise.toml [JUMP]): depth off its centre mode by ± z² · jump /
    (focal · baseline) (± 1 mm at 340 mm) for the profile's share of the time, the whole
    image at once, each mode held for a hold time: 10 frames at one calibration point see
    one mode, points seconds apart independent ones."""
    scene = load_scene("calibration")
    evidence = EVIDENCE.camera
    noise = dataclasses.replace(
        IDEAL.camera,
        disparity_jump_px=evidence.disparity_jump_px,
        disparity_jump_share=evidence.disparity_jump_share,
        disparity_jump_hold_s=evidence.disparity_jump_hold_s,
    )
    camera = SimCamera(scene, noise=noise, seed=4)
    hold = noise.disparity_jump_hold_s
    steps = np.array([camera._jumps.at(t) for t in np.arange(0.0, 3000 * hold, hold / 3)])
    levels = np.unique(steps)
    assert len(levels) == 3 and levels[1] == 0.0 and levels[0] == -levels[2]
    assert np.mean(steps != 0) == pytest.approx(noise.disparity_jump_share, abs=0.03)
    assert np.mean(np.diff(steps) != 0) <= 1 / 3 + 1e-9  # changes only where a hold ends
    assert np.mean(steps[:-3] == steps[3:]) < 0.7  # one hold apart: a fresh draw
    # rendered: the table moves by the step, everywhere alike
    rows, cols = _flat_window(camera)
    times = np.arange(0.0, 40 * hold, hold)
    up = next(t for t in times if camera._jumps.at(t) > 0)
    centre = next(t for t in times if camera._jumps.at(t) == 0)
    high = _depth(camera, int(up * camera.fps), rows, cols)
    low = _depth(camera, int(centre * camera.fps), rows, cols)
    z = float(np.nanmedian(low))
    per_depth2 = noise.disparity_jump_px / (DEPTH_FOCAL_PX * BASELINE_MM)
    assert 0.8 < 340.0**2 * per_depth2 < 1.2  # the paper's "± 1 mm over time" at 340 mm
    expected = z**2 * per_depth2
    assert float(np.nanmean(high - low)) == pytest.approx(expected, abs=0.15)


def test_the_laser_spot_centroid_moves_with_the_surface_patch_not_the_frame():
    scene = load_scene("calibration")
    noise = dataclasses.replace(IDEAL.camera, spot_centroid_mm=EVIDENCE.camera.spot_centroid_mm)
    camera = SimCamera(scene, noise=noise, seed=1)
    spots = [np.array([x, y, 0.0]) for x in np.arange(50, 150, 2.0) for y in (80.0, 120.0)]
    offsets = np.array([camera._spot_offset(s)[:2] for s in spots])
    assert np.sqrt(np.mean(np.sum(offsets**2, axis=1))) == pytest.approx(
        noise.spot_centroid_mm, rel=0.25
    )
    again = camera._spot_offset(spots[3] + np.array([0.1, 0.1, 0.0]))
    np.testing.assert_array_equal(again, camera._spot_offset(spots[3]))  # same patch


def test_a_bench_file_chooses_the_profile_and_replaces_values_by_name():
    config = parse_config({"bench": {"noise": {"profile": "ideal"}}})
    bench = build_bench(config.bench)
    try:
        assert bench.motion.noise.name == "ideal"  # type: ignore[attr-defined]
        assert bench.camera.noise == IDEAL.camera  # type: ignore[attr-defined]
        assert bench.audio.noise == IDEAL.audio  # type: ignore[attr-defined]
    finally:
        bench.close()
    louder = parse_config({"bench": {"noise": {"audio": {"hum_db": -40.0, "floor_db": "off"}}}})
    assert louder.bench.noise.audio.hum_db == -40.0  # type: ignore[union-attr]
    assert louder.bench.noise.audio.floor_db is None  # type: ignore[union-attr]
    assert louder.bench.noise.camera == EVIDENCE.camera  # type: ignore[union-attr]
    for table, words in (
        ({"noise": {"profile": "loud"}}, "no profile 'loud'"),
        ({"noise": {"audio": {"hum_db": 6}}}, "bench.noise.audio.hum_db: must be <= 0"),
        (
            {"noise": {"camera": {"disparity_jump_hold_s": -3}}},
            r"bench\.toml: bench\.noise\.camera\.disparity_jump_hold_s: must be > 0 and <= 3600 "
            r"\(got -3\)",
        ),
        (
            {"noise": {"camera": {"disparity_jump_share": 1.5}}},
            r"disparity_jump_share: must be in 0 to 1 \(got 1\.5\)",
        ),
        ({"noise": {"audio": {"hum": -40}}}, "bench.noise.audio.hum: unknown field"),
        ({"noise": {"sound": {}}}, "bench.noise.sound: unknown table"),
        ({"kind": "serial", "noise": {"profile": "ideal"}}, "only a simulated bench"),
    ):
        with pytest.raises(ConfigError, match=words):
            parse_config({"bench": table}, source="bench.toml")
