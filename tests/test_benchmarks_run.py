"""The benchmark scripts run and print one JSON line with their figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parent / "benchmarks"


def one_json_line(script: str, *args: str, timeout_s: float = 300) -> dict:
    """Run a benchmark script with ``--quick`` from the repository root; its one JSON line."""
    done = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), "--quick", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=BENCHMARKS.parents[1],
    )
    assert done.returncode == 0, f"{script} exited {done.returncode}:\n{done.stderr[-3000:]}"
    out = done.stdout.strip().splitlines()
    assert len(out) == 1, out
    return json.loads(out[0])


def test_bench_sim_prints_one_json_line():
    figures = one_json_line("bench_sim.py")
    assert figures["probes"] == 100
    assert figures["probes_per_s"] > 0 and figures["realtime_factor"] > 0
    assert set(figures["probes_per_s_by_material"]) == {"pla15", "pla5", "tpu", "porcine"}


def test_bench_serial_prints_one_json_line(firmware_build):
    figures = one_json_line("bench_serial.py", "--build", str(firmware_build))
    assert figures["round_trip_ms_median"] > 0
    assert figures["sample_rate_hz"] > 500
    assert figures["uart_limit_lines_per_s"] > figures["sample_rate_hz"]


def test_bench_twin_probe_prints_one_json_line(firmware_build):
    figures = one_json_line("bench_twin_probe.py", "--build", str(firmware_build))
    assert figures["probes"] == 2 and figures["exchanges_per_probe"] >= 3
    assert 0 < figures["host_overhead_ms_median"] < figures["beyond_motion_ms_median"]
    assert len(figures["audio_minus_force_ms"]) == 2
    assert all(rate > 1.0 for rate in figures["firmware_clock_rate"])  # simavr is slower


def test_bench_scan_prints_one_json_line():
    figures = one_json_line("bench_scan.py")
    assert figures["overhead_ms_median"] > figures["classify_ms_median"] > 0
    assert figures["raster_exit_status"] == "completed"
    assert figures["raster25_wall_s"] > 0


@pytest.mark.xdist_group("quick_report")  # with test_report.py: one report for both
def test_bench_report_prints_one_json_line(quick_report):
    figures, _ = quick_report
    assert figures["quick_s"] > 0 and figures["quick_cpu_s"] > 0
    assert figures["quick_probes"] > 100  # four rasters, the spokes and the polyline
    assert "full_s" not in figures and figures["goal_quick_s"] == 120


def test_bench_pointcloud_prints_one_json_line():
    figures = one_json_line("bench_pointcloud.py")
    assert figures["resolution"] == "640x480"
    assert min(figures["ours_ms"], figures["rs_pointcloud_ms"], figures["open3d_ms"]) > 0
    assert figures["max_disagreement_with_rs_mm"] < 1e-3  # the same points as librealsense
    assert figures["sim_camera_fps"] > 0
    assert figures["tool_mask_ms"] > 0 and figures["tool_points_removed_median"] > 100
    assert figures["tool_mask_full_frame_ms"] > 0 and figures["tool_crop_feed_ms"] > 0


def test_bench_eta_prints_one_json_line():
    figures = one_json_line("bench_eta.py")
    headless = figures["headless_concentric_spokes"]
    assert headless["state"] == "completed" and headless["bench_actual_s"] > 0
    console = figures["console_10x"]
    assert console["state"] == "completed" and console["speed"] == 10.0
    assert console["wall_actual_s"] > 0 and console["live_frames"] > 0
    assert figures["goal_abs_error"] == 0.15


def test_bench_console_prints_one_json_line():
    figures = one_json_line("bench_console.py")
    assert figures["goal_hz"] == 15 and figures["goal_delay_ms"] == 66
    assert set(figures["meets_goal"]) == {"clients_1", "clients_10"}
    assert figures["machine"]["cpu_count"] >= 1
    for name in ("clients_1", "clients_10"):
        phase = figures[name]
        for key in (
            "server_cpu_ms_per_frame",
            "bytes_per_frame_per_client",
            "frame_to_wire_ms_median",
            "frame_to_wire_ms_p90",
            "min_client_hz",
        ):
            assert phase[key] is not None and phase[key] > 0, (name, key)
        assert phase["min_client_hz"] > 0
        assert phase["frame_to_wire_ms_median"] <= phase["frame_to_wire_ms_p90"]


def test_bench_remote_prints_one_json_line():
    figures = one_json_line("bench_remote.py")
    assert figures["clients"] == 10 and figures["goal"]["min_rate_share"] == 0.9
    for phase in ("direct", "proxy"):
        assert figures[phase]["min_client_hz"] > 0, phase
        assert figures[phase]["frame_to_wire_ms_p90"] > 0, phase
    # the same frames went both ways: TLS and the proxy add no bytes to the payload.
    # Not to the byte: each browser is sent the tiles it lacks, so one that found its
    # link busy for a frame gets two frames' changes in the next (a few % either way)
    assert figures["proxy"]["bytes_per_frame_per_client"] == pytest.approx(
        figures["direct"]["bytes_per_frame_per_client"], rel=0.2
    )
    assert figures["nginx_cpu_ms_per_frame"] > 0
    assert "nginx" in figures["machine"]["nginx"]


def test_bench_review_prints_one_json_line():
    figures = one_json_line("bench_review.py")
    assert figures["probes"] == 200
    assert figures["open_s"] > 0 and figures["jump_ms_median"] > 0
    assert isinstance(figures["meets_goal"], bool)


def test_bench_export_prints_one_json_line(concentric_model_path):
    figures = one_json_line(
        "bench_export.py", "--probes", "12", "--model", str(concentric_model_path)
    )
    assert figures["probes"] == 12
    assert figures["export_s"] > 0 and figures["recording_bench_s"] > figures["recording_wall_s"]
    assert figures["messages"]["/probe/trace"] == 12
    assert figures["mcap_bytes"] > 0 and isinstance(figures["meets_goal"], bool)


def test_bench_cli_prints_one_json_line():
    figures = one_json_line("bench_cli.py")
    assert figures["runs"] == 2 and figures["goal_s"] == 1.0
    assert 0 < figures["anchor_python_pass_s"] < figures["help_s"]
    assert 0 < figures["anchor_python_pass_s"] < figures["scenes_s"]
    assert figures["import_app_cli_s"] > 0 and isinstance(figures["meets_goal"], bool)
    assert "serve_cold_s" not in figures  # only with --serve


def test_bench_delineation_prints_one_json_line_per_scene(tmp_path):
    out = (
        subprocess.run(
            [
                sys.executable,
                str(BENCHMARKS / "bench_delineation.py"),
                "--quick",
                "--smoke",
                "--out",
                str(tmp_path / "sweep"),
            ],
            capture_output=True,
            text=True,
            check=True,
            timeout=600,
            cwd=BENCHMARKS.parents[1],
        )
        .stdout.strip()
        .splitlines()
    )
    assert len(out) == 1  # one line per scene: the smoke spec has one
    for line in out:
        figures = json.loads(line)
        assert figures["scene"] == "concentric"
        raster = figures["raster"]
        assert raster["probes"] > 40 and 0 < raster["mean_mm"] < 2.0
        assert raster["hausdorff_mm"] >= raster["mean_mm"]
        assert [s["n_spokes"] for s in figures["spokes"]] == [4, 8]
        counts = [a["probes"] for a in figures["active"]]
        assert counts == sorted(counts) and max(counts) < raster["probes"]
        assert all(np.isfinite(a["mean_mm"]) for a in figures["active"])
        assert "probe_ratio_raster_over_active" in figures
        assert set(figures["probes_to_reach_raster"]) == {"spokes", "active"}
        assert isinstance(figures["goal_met"], bool)
        assert Path(figures["plot"]).stat().st_size > 10_000
        assert figures["ray_start_s"] > 0 and figures["workers"] == 2


def test_bench_network_prints_one_json_line():
    figures = one_json_line("bench_network.py", "--shaped-s", "3", "--stalled-s", "2")
    static = figures["static"]
    assert 0 < static["bytes_per_s_per_observer"] < static["whole_cloud_bytes_per_s"]
    assert 0 < static["within_voxel_share"] <= 1 and 0 < static["within_voxel_share_raw"] <= 1
    shaped = figures["shaped"]
    for client in ("operator", "observer_10mbit"):
        assert shaped[client]["hz"] > 0 and shaped[client]["age_ms_p90"] > 0, client
    assert figures["observers_many"]["min_client_hz"] > 0
    assert figures["stalled"]["catch_up_s"] is not None
    assert set(figures["meets_goal"]) >= {"static_bytes", "shaped_age", "many_observers"}


def test_bench_door_prints_one_json_line():
    figures = one_json_line("bench_door.py", "--quick", "--seconds", "2", "--sockets", "60")
    assert figures["baseline_hz"] > 0 and figures["during_attack_hz"] > 0
    # the door held 8 of one address's keyless sockets and refused the rest at once
    assert figures["attack"] == {"refused": 52, "taken": 8, "failed": 0}
    assert figures["newcomer_admitted_s"] is not None  # (its 2 s goal: BENCHMARKS.md)
    assert figures["operator_after_guessers"] == "operator"
