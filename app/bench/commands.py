"""The commands that drive the bench itself: ``scenes``, ``probe``, ``calibrate`` and
``devices``."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from app.bench.options import attach_pose, bench_config_of, config_of, probe_settings_of
from hardware.errors import BenchError
from hardware.sim.scene import bundled_scene_names, load_scene


def scenes(json_output: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """List the bundled simulated scenes and their samples."""
    rows = []
    for name in bundled_scene_names():
        scene = load_scene(name)
        rows.append(
            {
                "name": name,
                "description": scene.description,
                "samples": {s.name: s.material for s in scene.samples},
            }
        )
    if json_output:
        print(json.dumps(rows, indent=2))
        return
    for row in rows:
        samples = ", ".join(f"{k} ({v})" for k, v in row["samples"].items())
        print(f"{row['name']:<12} {row['description']}\n{'':<12} samples: {samples}")


def probe(
    bench: Literal["sim", "twin", "serial"] | None = None,
    port: str | None = None,
    scene: str = "materials",
    sample: str | None = None,
    x: float | None = None,
    y: float | None = None,
    seed: int = 0,
    force_threshold_n: float | None = None,
    feed_mm_s: float | None = None,
    bench_file: Path | None = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    plot: Path | None = None,
    calibration: Path | None = None,
) -> None:
    """Palpate one point (a sample's centre, or --x/--y in mm) and print its features.

    Args:
        bench: Which bench: the simulated twin (default) or the real one over serial.
        port: Serial port of the real bench (default from the bench file, else /dev/ttyACM0).
        scene: Bundled scene name or path to a scene file (simulated bench).
        sample: Sample whose centre to probe (default: the scene's first sample).
        x: Stage X of the probe point, mm.
        y: Stage Y of the probe point, mm.
        seed: Simulator seed.
        force_threshold_n: Stop the descent at this force, N.
        feed_mm_s: Descent feed while recording, mm/s.
        bench_file: TOML bench file (bench, probe settings, console).
        json_output: Print one JSON object instead of a summary.
        plot: Save force-displacement and both spectrograms to this PNG.
        calibration: Camera calibration file (from `delineate calibrate`).
    """
    from app.bench.probing import probe_once, resolve_target, result_summary

    bench_config = bench_config_of(bench, port, scene, seed, bench_file)
    settings = probe_settings_of(config_of(bench_file), force_threshold_n, feed_mm_s)
    from app.bench.build import build_bench

    device = build_bench(bench_config, source=bench_file)
    try:
        attach_pose(device, calibration)
        tx, ty, sample_name = resolve_target(device, sample, x, y)
        result = probe_once(device, tx, ty, settings, sample=sample_name)
    finally:
        device.close()
    summary = result_summary(result, device.scene or device.kind)
    if plot is not None:
        from app.bench.plots import plot_probe

        summary["plot"] = str(plot_probe(result, plot))
    if json_output:
        print(json.dumps(summary))
        return
    print(
        f"probe at ({summary['x_mm']:.2f}, {summary['y_mm']:.2f}) mm on {summary['scene']}"
        + (f" / {sample_name}" if sample_name else "")
    )
    print(f"  stop reason   {summary['stop_reason']}")
    if summary.get("stiffness_n_per_mm") is not None:
        print(f"  stiffness     {summary['stiffness_n_per_mm']:.4f} N/mm")
        print(f"  indentation   {summary['indentation_mm']:.4f} mm")
        print(f"  smoothness    {summary['smoothness']:.5f}")
    print(f"  peak force    {summary['peak_force_n']:.4f} N")
    if plot is not None:
        print(f"  plot          {summary['plot']}")


def calibrate(
    out: Path,
    bench: Literal["sim", "twin", "serial"] | None = None,
    port: str | None = None,
    scene: str = "calibration",
    seed: int = 0,
    grid: int | None = None,
    spacing_mm: float = 10.0,
    center_mm: tuple[float, float] | None = None,
    frames: int = 10,
    frame_spacing_s: float = 1.0,
    capture_height_mm: float = 45.0,
    bench_file: Path | None = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    force: bool = False,
) -> None:
    """Hand-eye calibration camera -> stage from the tool's laser spot.

    Args:
        out: Calibration file to write (JSON): the similarity transform fitted by SVD,
            with outlier rejection, to where the camera saw the laser spot after the tool
            touched off each grid point and lifted.
        bench: The simulated twin (default) or the real bench over serial.
        port: Serial port of the real bench.
        scene: Simulated scene (default: the stepped calibration target).
        seed: Simulator seed.
        grid: Use an N x N grid instead of the default 3 x 3 points on each step of the
            calibration target (the paper's three Z levels).
        spacing_mm: Grid spacing, mm.
        center_mm: Grid centre (x, y), mm (default: the middle of the travel).
        frames: Frames averaged per point.
        frame_spacing_s: Time between a point's frames, s, so that they meet several of
            the depth image's modes (each holds for seconds); 0 takes consecutive frames.
        capture_height_mm: Tool height above the touched surface while looking, mm.
        bench_file: TOML bench file.
        json_output: Print the statistics as one JSON object.
        force: Replace a calibration file an earlier calibrate wrote (nothing else is
            ever replaced).
    """
    from app.bench.calibration import CalibrationPlan, pose_errors, run_calibration
    from app.bench.outputs import check_output, is_calibration_file
    from app.bench.targeting import simulated_targeting

    if not 0 <= frame_spacing_s <= 30:
        raise ValueError(f"--frame-spacing-s must be 0 to 30 s, got {frame_spacing_s}")
    out = check_output(out, what="calibration", is_own=is_calibration_file, force=force)
    bench_config = bench_config_of(bench, port, scene, seed, bench_file)
    from app.bench.build import build_bench

    device = build_bench(bench_config, source=bench_file)
    try:
        if device.camera is None:
            raise BenchError("this bench has no camera to calibrate (is the RealSense plugged in?)")
        kwargs = {
            "frames_per_point": frames,
            "capture_height_mm": capture_height_mm,
            "frame_spacing_s": frame_spacing_s,
        }
        if grid is not None:
            travel = getattr(device.motion, "params", None)
            middle = center_mm or (
                (travel.x.travel_mm / 2, travel.y.travel_mm / 2) if travel else (100.0, 100.0)
            )
            plan = CalibrationPlan.grid(middle, grid, spacing_mm, **kwargs)
        else:
            plan = CalibrationPlan(**kwargs)
        if not device.motion.homed:
            device.motion.home()

        on_terminal = sys.stdout.isatty()

        def show(progress) -> None:
            """One line redrawn in place on a terminal; into a log or a pipe, a line per
            point (no carriage returns piling up on one line)."""
            if json_output:
                return
            bar = "#" * round(30 * progress.done / progress.total)
            line = f"  [{bar:<30}] {progress.done}/{progress.total}  {progress.message[:60]}"
            if on_terminal:
                print(f"\r{line:<100}", end="", flush=True)
            else:
                print(line, flush=True)

        calibration, report = run_calibration(device.motion, device.camera, plan, progress=show)
        if not json_output and on_terminal:
            print()
        if device.kind == "sim":
            calibration.statistics.update(
                simulated_targeting(device.camera, device.motion, calibration.stage_from_camera)
            )
        path = calibration.save(out)
        figures: dict[str, object] = {k: round(v, 4) for k, v in calibration.statistics.items()}
        figures["n_points"] = report.n_points
        figures["out"] = str(path)
        figures["camera_serial"] = calibration.camera_serial
        truth = getattr(device.camera, "stage_from_camera", None)
        if device.kind == "sim" and truth is not None:
            corners = np.array([c.stage_mm for c in calibration.correspondences], dtype=np.float64)
            errors = pose_errors(calibration.stage_from_camera, truth, corners)
            figures.update({k: round(v, 4) for k, v in errors.items()})
    finally:
        device.close()
    if json_output:
        print(json.dumps(figures))
        return
    print(
        f"calibration written to {path}: mean error {figures['mean_error_mm']:.3f} ± "
        f"{figures['std_error_mm']:.3f} mm over {report.n_points} points "
        f"(leave-one-out {figures['loo_error_mm']:.3f} mm; the paper: 1.04 ± 0.45 mm)"
    )
    if "targeting_sample_p95_mm" in figures:
        print(
            "  targeting, a click on the cloud to where the tip lands (the simulator's truth): "
            f"on the samples {figures['targeting_sample_p50_mm']:.2f} mm median, "
            f"{figures['targeting_sample_p95_mm']:.2f} mm at the 95th percentile, "
            f"{figures['targeting_sample_max_mm']:.2f} mm at most; over the travel in view "
            f"{figures['targeting_travel_p95_mm']:.2f} mm p95, "
            f"{figures['targeting_travel_max_mm']:.2f} mm at most"
        )
    elif device.kind != "sim":
        print(
            "  targeting: probe marks of known position to measure where a click sends the "
            "tip (docs/HARDWARE.md, Calibration)"
        )
    if "rotation_error_deg" in figures:
        print(
            "  the fitted pose against the simulator's true one (the fit also takes up the "
            "camera's own depth and intrinsics errors, so it is off by more than a click): "
            f"rotation {figures['rotation_error_deg']:.3f}°, "
            f"translation {figures['translation_error_mm']:.3f} mm"
        )


def devices(json_output: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """List the devices a real bench could use: cameras, audio inputs and serial ports."""
    from hardware.arduino.driver import list_serial_ports
    from hardware.audio import list_audio_inputs
    from hardware.realsense import list_cameras

    found: dict[str, list] = {"cameras": [], "audio_inputs": [], "serial": []}
    problems: dict[str, str] = {}
    for key, lister in (
        ("cameras", list_cameras),
        ("audio_inputs", list_audio_inputs),
        ("serial", list_serial_ports),
    ):
        try:
            found[key] = lister()
        except (BenchError, OSError) as error:
            problems[key] = str(error)
    if json_output:
        print(json.dumps({**found, "problems": problems}, indent=2))
        return
    if not found["cameras"]:
        print(problems.get("cameras", "cameras: no RealSense found (it needs a USB 3 port)"))
    for c in found["cameras"]:
        print(
            f"camera  {c['serial']:<16} {c['name']}  firmware {c['firmware']}  USB {c['usb_type']}"
        )
    if not found["audio_inputs"]:
        print(problems.get("audio_inputs", "audio inputs: none found"))
    for a in found["audio_inputs"]:
        print(
            f"audio   {a['index']:<16} {a['name']} ({a['hostapi']}, "
            f"{a['max_input_channels']} inputs, {a['default_samplerate_hz']:g} Hz)"
        )
    if not found["serial"]:
        print(
            problems.get(
                "serial",
                "serial ports: none found (is the Mega plugged in? on Linux it shows as "
                "/dev/ttyACM*)",
            )
        )
    for p in found["serial"]:
        print(f"serial  {p['device']:<16} {p['description']}  {p['hwid']}")
