"""Hand-eye calibration on the simulated bench, the calibration file and its use."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from analysis.geometry import transform_points
from app.bench.calibration import (
    CalibrationError,
    CalibrationPlan,
    load_calibration,
    pose_errors,
    resolve_pose,
    run_calibration,
)
from hardware.sim.bench import SimBench
from hardware.sim.camera import SimCamera
from hardware.sim.noise import noise_profile
from hardware.sim.scene import load_scene

IDEAL_CAMERA = noise_profile("ideal").camera
"""The pose-recovery tests' camera: per-frame depth noise only (the scene's), so the
true pose is what a perfect calibration recovers; the evidence camera's static biases
are ``test_under_the_evidence_profile_...``'s."""

pytestmark = pytest.mark.xdist_group(
    "calibration"
)  # one worker: its tests share one calibration run


def _bench(
    camera_position=(70.0, 10.0, 350.0),
    look_at=(105.0, 110.0, 10.0),
    noise=0.7,
    camera_noise=IDEAL_CAMERA,
):
    scene = load_scene("calibration")
    camera = replace(
        scene.camera, position_mm=camera_position, look_at_mm=look_at, depth_noise_mm=noise
    )
    scene = replace(scene, camera=camera)
    bench = SimBench(scene, seed=3)
    bench.home()
    return bench, SimCamera(
        scene, tool=bench.position, clock=bench.clock, seed=3, noise=camera_noise
    )


@pytest.fixture(scope="module")
def calibrated():
    bench, camera = _bench()
    progress = []
    calibration, report = run_calibration(
        bench, camera, CalibrationPlan(frames_per_point=4), progress=progress.append
    )
    return bench, camera, calibration, report, progress


def test_the_recovered_pose_is_within_a_millimetre_and_half_a_degree(calibrated):
    _, camera, calibration, report, progress = calibrated
    stage = np.array([c.stage_mm for c in calibration.correspondences])
    errors = pose_errors(calibration.stage_from_camera, camera.stage_from_camera, stage)
    assert errors["rotation_error_deg"] < 0.5
    assert errors["translation_error_mm"] < 1.0
    assert errors["workspace_error_mm"] < 1.0
    assert abs(errors["scale_error"]) < 0.005
    heights = sorted({round(c.stage_mm[2], 1) for c in calibration.correspondences})
    assert report.n_points == 27 and heights == [5.0, 20.0, 35.0]  # the three Z levels
    assert [p.done for p in progress] == list(range(1, 28)) and progress[-1].total == 27
    assert calibration.camera_serial == camera.serial


def test_the_reported_error_is_the_error_the_depth_noise_makes(calibrated):
    _, camera, calibration, report, _ = calibrated
    truth = np.linalg.inv(camera.stage_from_camera)
    stage = np.array([c.stage_mm for c in calibration.correspondences])
    observed = np.array([c.camera_mm for c in calibration.correspondences])
    true_camera = transform_points(truth, stage)
    observation_error = np.linalg.norm(observed - true_camera, axis=1).mean()
    # the fit absorbs a little of the noise, so its residual is a bit below the truth
    assert 0.6 * observation_error < report.mean_error_mm < 1.1 * observation_error
    assert report.loo_error_mm > report.mean_error_mm

    bench, noisy = _bench(noise=3.0)
    _, noisier = run_calibration(bench, noisy, CalibrationPlan(frames_per_point=4))
    assert noisier.mean_error_mm > 2 * report.mean_error_mm


def test_under_the_evidence_profile_the_residual_hides_the_units_bias():
    """The evidence camera's static errors (disparity offset, bowl, factory intrinsics)
    move every observation alike near the small calibration grid: the fit absorbs them,
    so the residual and the leave-one-out error stay small while the recovered pose is
    millimetres from the true one. That is why the true pose error is reported beside."""
    bench, camera = _bench(noise=None, camera_noise=noise_profile().camera)
    calibration, report = run_calibration(bench, camera, CalibrationPlan(frames_per_point=4))
    stage = np.array([c.stage_mm for c in calibration.correspondences])
    errors = pose_errors(calibration.stage_from_camera, camera.stage_from_camera, stage)
    assert report.mean_error_mm < report.loo_error_mm < 1.0
    assert errors["translation_error_mm"] > 2 * report.loo_error_mm


def test_collinear_points_and_a_spot_never_found_are_specific_errors():
    bench, camera = _bench()
    line = CalibrationPlan(points_xy_mm=tuple((40.0, 80.0 + 10 * i) for i in range(6)))
    with pytest.raises(CalibrationError, match="collinear"):
        run_calibration(bench, camera, replace(line, frames_per_point=2))
    dark = SimCamera(camera.scene, tool=bench.position, clock=bench.clock)
    dark.params = replace(dark.params, laser=False)
    with pytest.raises(CalibrationError, match="no laser spot"):
        run_calibration(bench, dark, CalibrationPlan(frames_per_point=2))


def test_a_depth_hole_at_the_spot_is_named():
    bench, camera = _bench()
    holey = SimCamera(camera.scene, tool=bench.position, clock=bench.clock)
    holey.params = replace(holey.params, dropout=0.9)
    with pytest.raises(CalibrationError, match="depth hole"):
        run_calibration(bench, holey, CalibrationPlan(frames_per_point=2))


def test_the_file_round_trips_and_refuses_another_camera(calibrated, tmp_path):
    _, camera, calibration, _, _ = calibrated
    path = calibration.save(tmp_path / "calibration.json")
    loaded = load_calibration(path)
    assert np.allclose(loaded.stage_from_camera, calibration.stage_from_camera)
    assert loaded.intrinsics == camera.intrinsics
    assert loaded.statistics == pytest.approx(calibration.statistics)
    assert len(loaded.correspondences) == 27
    loaded.check_camera(camera.serial)
    with pytest.raises(CalibrationError, match="made for camera SIM-D435I-0001"):
        loaded.check_camera("123456789012")
    pose, source = resolve_pose(path, camera_serial=camera.serial, nominal=None, simulated=False)
    assert pose is not None and np.allclose(pose, calibration.stage_from_camera)
    assert "mean error" in source


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "invalid JSON"),
        ('{"format": "something-else"}', "not a delineate calibration"),
        ('{"format": "delineate-calibration", "version": 99}', "version 99"),
        ('{"format": "delineate-calibration", "version": 1}', "missing or malformed"),
    ],
)
def test_a_corrupt_calibration_file_is_refused_clearly(tmp_path, content, message):
    path = tmp_path / "calibration.json"
    path.write_text(content)
    with pytest.raises(CalibrationError, match=message):
        load_calibration(path)


def test_a_non_similarity_matrix_is_refused(calibrated, tmp_path):
    path = calibrated[2].save(tmp_path / "c.json")
    data = json.loads(path.read_text())
    data["stage_from_camera"][0][0] *= 1.5  # shear: not a rotation and scale
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match="not a similarity"):
        load_calibration(path)


def test_a_pose_no_camera_could_have_is_refused(calibrated, tmp_path):
    path = calibrated[2].save(tmp_path / "c.json")
    data = json.loads(path.read_text())
    far = json.loads(json.dumps(data))
    far["stage_from_camera"][0][3] = 1e300  # the camera 1e300 mm away
    path.write_text(json.dumps(far))
    with pytest.raises(CalibrationError, match=r"camera 1e\+300 mm from the stage"):
        load_calibration(path)
    metres = json.loads(json.dumps(data))
    metres["stage_from_camera"] = [
        [v * 1000 if j < 3 else v for j, v in enumerate(row)] if i < 3 else row
        for i, row in enumerate(data["stage_from_camera"])
    ]
    path.write_text(json.dumps(metres))
    with pytest.raises(CalibrationError, match="scales camera millimetres by 1000"):
        load_calibration(path)
    for factor, refused in ((1.06, True), (1.03, False)):
        scaled = json.loads(json.dumps(data))
        scaled["stage_from_camera"] = [
            [v * factor if j < 3 else v for j, v in enumerate(row)] if i < 3 else row
            for i, row in enumerate(data["stage_from_camera"])
        ]
        path.write_text(json.dumps(scaled))
        if refused:
            with pytest.raises(CalibrationError, match=r"within 0\.95-1\.05"):
                load_calibration(path)
        else:
            load_calibration(path)


def test_without_a_file_the_sim_uses_the_nominal_pose_and_hardware_warns(caplog):
    nominal = load_scene("calibration").camera.camera_to_stage()
    pose, source = resolve_pose(None, camera_serial=None, nominal=nominal, simulated=True)
    assert pose is not None and np.allclose(pose, nominal) and "nominal" in source
    with caplog.at_level(logging.WARNING):
        pose, source = resolve_pose(None, camera_serial="1", nominal=None, simulated=False)
    assert pose is None and "not registered" in caplog.text


def test_cli_calibrate_into_a_log_writes_one_progress_line_per_point(tmp_path):
    """Into a pipe or a log (not a terminal), progress is a line per point, never
    carriage returns piling up on one line."""
    exe = Path(sys.executable).with_name("delineate")
    result = subprocess.run(
        [str(exe), "calibrate", "--out", str(tmp_path / "c.json"), "--frames", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "\r" not in result.stdout
    progress = [line for line in result.stdout.splitlines() if "/27  point" in line]
    assert len(progress) == 27 and progress[-1].lstrip().startswith("[" + "#" * 30 + "]")
    assert "calibration written to" in result.stdout


def test_cli_calibrate_prints_the_figures_and_writes_the_file(tmp_path):
    out = tmp_path / "calibration.json"
    exe = Path(sys.executable).with_name("delineate")
    result = subprocess.run(
        [str(exe), "calibrate", "--out", str(out), "--frames", "2", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    for key in ("mean_error_mm", "std_error_mm", "loo_error_mm", "n_points"):
        assert key in figures
    assert figures["n_points"] == 27
    assert figures["loo_error_mm"] < 1.0  # the default (evidence) camera
    assert figures["translation_error_mm"] > 0 and figures["rotation_error_deg"] > 0
    # end to end: a click on the cloud lands the tip within the goal (95 % of clicks on
    # the samples within 1.5 mm), and the figures are kept with the calibration
    assert 0 < figures["targeting_sample_p50_mm"] < figures["targeting_sample_p95_mm"] < 1.5
    assert figures["targeting_sample_clicks"] > 1000
    assert figures["targeting_travel_p95_mm"] >= figures["targeting_sample_p95_mm"] * 0.8
    saved = load_calibration(out)
    assert saved.statistics["targeting_sample_p95_mm"] == pytest.approx(
        figures["targeting_sample_p95_mm"], abs=1e-4
    )
    assert load_calibration(out).camera_serial == "SIM-D435I-0001"
    other = tmp_path / "other.json"
    data = json.loads(out.read_text())
    data["camera_serial"] = "123456789012"
    other.write_text(json.dumps(data))
    refused = subprocess.run(
        [str(exe), "probe", "--calibration", str(other)], capture_output=True, text=True
    )
    assert refused.returncode == 2 and "made for camera 123456789012" in refused.stderr


def test_targeting_is_zero_with_the_truth_and_follows_a_shifted_pose():
    from app.bench.targeting import click_frames, targeting_errors
    from tests.conftest import ideal_camera

    bench = SimBench("calibration", seed=1)
    camera = ideal_camera(bench, seed=1)
    scene = bench.scene
    frames = click_frames(camera.fps, 1.0, frames=3)
    exact = targeting_errors(camera, camera.stage_from_camera, scene, frames)
    assert exact.sample_clicks > 1000 and exact.travel_clicks > exact.sample_clicks
    assert exact.sample_p95_mm < 0.15  # only the depth's 1 mm quantisation and noise
    shifted = np.array(camera.stage_from_camera, dtype=np.float64)
    shifted[:3, 3] += (1.5, -2.0, 0.0)  # a pose 2.5 mm off in XY
    off = targeting_errors(camera, shifted, scene, frames)
    assert off.sample_p50_mm == pytest.approx(2.5, abs=0.15)
    assert off.travel_max_mm == pytest.approx(2.5, abs=0.3)


def test_a_points_frames_are_spread_over_the_depth_modes():
    from app.bench.calibration import _FrameSource

    bench = SimBench("calibration", seed=0)
    camera = SimCamera(bench.scene, tool=bench.position, clock=bench.clock, seed=0)
    times = [f.time_s for f in _FrameSource(camera).frames(5, 1.0)]
    gaps = np.diff(times)  # the next frame after each second's wait
    assert len(gaps) == 4 and np.all((gaps >= 1.0) & (gaps <= 1.0 + 1.0 / camera.fps + 1e-9))
    consecutive = [f.time_s for f in _FrameSource(camera).frames(3, 0.0)]
    assert np.diff(consecutive) == pytest.approx([1.0 / camera.fps] * 2)


def test_a_frame_spacing_out_of_range_is_refused_before_the_bench_moves(tmp_path):
    exe = Path(sys.executable).with_name("delineate")
    out = tmp_path / "calibration.json"
    result = subprocess.run(
        [str(exe), "calibrate", "--out", str(out), "--frame-spacing-s", "-1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert "--frame-spacing-s must be 0 to 30 s, got -1.0" in result.stderr
    assert not out.exists()
