"""The console's wiring without a browser: jobs from the controller reach the worker and
the session; a calibration job updates the pose everywhere it is used."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from app.bench.build import build_bench
from app.bench.config import SimBenchConfig
from app.console.app import open_console, what_to_do
from app.console.control import ControlError
from app.recording.session import SessionReader
from hardware.sim.scene import load_scene


def _wait_final(app, job_id: int, timeout_s: float = 120.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = app.state.jobs[job_id].state
        if state in ("completed", "failed", "cancelled"):
            return state
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not end: {app.state.jobs[job_id]}")


def _cloud_height_error_mm(bench, stage_from_camera) -> float:
    """Median |height error| (mm) of one depth frame deprojected with the camera's
    reported intrinsics and ``stage_from_camera``, over the calibration target's area."""
    from analysis.geometry import deproject, transform_points

    frame = bench.camera.read_next()  # type: ignore[attr-defined]
    k = frame.intrinsics
    points, _ = deproject(frame.depth_mm, k.fx, k.fy, k.ppx, k.ppy, stride=4)
    stage = transform_points(np.asarray(stage_from_camera), points)
    area = (stage[:, 0] > 35) & (stage[:, 0] < 150) & (stage[:, 1] > 90) & (stage[:, 1] < 130)
    truth = bench.motion.truth.surface(stage[area, :2]).height_mm  # type: ignore[attr-defined]
    return float(np.median(np.abs(stage[area, 2] - truth)))


def test_a_calibration_job_saves_its_file_and_moves_the_camera_everywhere(tmp_path):
    bench = build_bench(SimBenchConfig(scene="calibration", seed=3))
    truth = np.asarray(bench.camera.stage_from_camera)  # type: ignore[attr-defined]
    start = truth.copy()
    start[:3, 3] += (4.0, -3.0, 5.0)  # a stale pose, millimetres off
    bench.stage_from_camera = start
    app = open_console(bench, load_scene("calibration"), tmp_path / "s", port=0, live_fps=2.0)
    try:
        frustum = app.console.nodes["/stage/camera"]
        before = np.asarray(frustum.position).copy()  # type: ignore[attr-defined]
        job = app.controller.calibrate()
        assert _wait_final(app, job) == "completed", app.state.jobs[job].message
        saved = tmp_path / "s" / f"calibration-job{job}.json"
        assert saved.is_file()
        # what the operator sees: the live cloud's heights over the calibrated area land
        # on the surfaces (the camera's own position may be off by more, along its view)
        assert _cloud_height_error_mm(bench, bench.stage_from_camera) < 1.0
        assert _cloud_height_error_mm(bench, start) > 3.0
        after = np.asarray(frustum.position)  # type: ignore[attr-defined]
        assert np.linalg.norm(after - before) > 0.003  # metres: the frustum moved
        assert app.feed is not None
        assert np.allclose(app.feed.projector.stage_from_camera, bench.stage_from_camera)
        reader = SessionReader(tmp_path / "s")
        try:
            jobs = reader.jobs()
        finally:
            reader.close()
        assert [j["state"] for j in jobs] == ["completed"]
        assert jobs[0]["spec"]["kind"] == "calibrate"
    finally:
        app.close()
        bench.close()


def test_pause_resume_cancel_need_a_running_job_and_cancel_takes_the_queue(tmp_path):
    from analysis.planning import raster
    from hardware.interfaces import ProbeSettings

    bench = build_bench(SimBenchConfig(scene="materials", realtime=True, speed=10.0))
    app = open_console(bench, load_scene("materials"), tmp_path / "s", port=0, live=False)
    try:
        with pytest.raises(ControlError, match="no job is running"):
            app.controller.pause()
        centre = bench.motion.scene.sample("tpu").center_xy_mm  # type: ignore[attr-defined]
        plan = raster(centre, n=3, m=3, step_mm=2.0)
        first = app.controller.run_scan(plan, ProbeSettings())
        other = raster(centre, n=2, m=2, step_mm=2.5)  # the same plan again is refused
        second = app.controller.run_scan(other, ProbeSettings())
        deadline = time.monotonic() + 60
        while app.state.jobs[first].done < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        app.controller.pause()
        deadline = time.monotonic() + 30
        while app.state.jobs[first].state != "paused" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert app.state.jobs[first].state == "paused"
        app.controller.resume()
        app.controller.cancel()
        assert _wait_final(app, first) == "cancelled"
        assert _wait_final(app, second) == "cancelled"
        assert app.state.jobs[first].done < plan.probe_count
        with pytest.raises(ControlError, match="label"):
            app.controller.run_scan(plan, ProbeSettings(), label="tpu; rm -rf")
    finally:
        app.close()
        bench.close()


def test_resume_continues_a_scan_failed_by_a_disconnect_as_a_new_job_of_its_plan(tmp_path):
    from analysis.planning import raster
    from app.recording.session import SessionReader
    from hardware.interfaces import ProbeSettings

    bench = build_bench(SimBenchConfig(scene="materials"))
    app = open_console(bench, load_scene("materials"), tmp_path / "s", port=0, live=False)
    try:
        centre = bench.motion.scene.sample("tpu").center_xy_mm  # type: ignore[attr-defined]
        plan = raster(centre, n=2, m=2, step_mm=1.0)
        faults = bench.motion.faults  # type: ignore[attr-defined]
        faults.disconnect_after = 2
        first = app.controller.run_scan(plan, ProbeSettings())
        assert _wait_final(app, first) == "failed"
        assert "Resume" in what_to_do(app.state.jobs[first].message)
        faults.disconnect_after = None  # the cable is back
        second = app.controller.resume()
        assert second != first and _wait_final(app, second) == "completed"
        with pytest.raises(ControlError, match="did not fail for a device"):
            app.controller.resume()  # continued once only
    finally:
        app.close()
        bench.close()
    reader = SessionReader(tmp_path / "s")
    assert [p["index"] for p in reader.probes(first)] == [0, 1]
    assert [p["index"] for p in reader.probes(second)] == [2, 3]
    assert reader.job(second)["spec"]["continues"] == first


def test_every_failure_says_what_to_do():
    assert "Home" in what_to_do("E-stop")
    assert "force limit" in what_to_do("BenchError: force limit tripped at target 3")
    assert "USB" in what_to_do("DeviceDisconnectedError: the serial port disappeared")
    assert "kept in the session" in what_to_do("ValueError: something else")


def test_an_operator_selects_a_box_and_probes_a_single_clicked_point(tmp_path):
    """Through viser's own protocol (no browser): log in, shift-drag a rectangle for a
    box ROI with its preview, then a single probe at a clicked point."""
    from tests.viser_wire import ViserWireClient

    bench = build_bench(SimBenchConfig(scene="materials", realtime=True, speed=20.0))
    app = open_console(bench, load_scene("materials"), tmp_path / "s", port=0, live=False)
    try:
        port = app.console.server.get_port()
        with ViserWireClient(port, send_initial_camera=False) as operator:
            operator.send_camera(
                position=(0.1, 0.1, 0.3),
                wxyz=(0.0, 1.0, 0.0, 0.0),  # looking straight down
                look_at=(0.1, 0.1, 0.0),
                up_direction=(0.0, 1.0, 0.0),
                fov_rad=0.8,
            )
            deadline = time.monotonic() + 40
            while not app.console.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.05)
            operator.wait_for(lambda m: "Become operator" in str(m.data), timeout_s=20)
            operator.send_gui_update(operator.gui_id("Operator token"), {"value": app.token})
            operator.click_button(operator.gui_id("Become operator"))
            deadline = time.monotonic() + 40
            while not app.panels and time.monotonic() < deadline:
                time.sleep(0.05)
            (panel,) = app.panels.values()
            operator.scene_rect_select((0.4, 0.4), (0.6, 0.6), modifier="shift")
            deadline = time.monotonic() + 30
            while (
                panel.preview is None or panel.preview.kind != "spokes"
            ) and time.monotonic() < deadline:
                time.sleep(0.05)  # the ROI and then its preview
            assert panel.drawing.mode == "box" and panel.drawing.ready
            roi = panel.drawing.roi_xy_mm()
            assert roi.mean(axis=0) == pytest.approx((100.0, 100.0), abs=0.5)
            # the rectangle's corners through the camera: 0.2 of the half-width each side
            half_width = 300.0 * 0.2 * math.tan(0.4) * 1280 / 720
            assert np.ptp(roi[:, 0]) == pytest.approx(2 * half_width, abs=0.5)
            assert panel.preview is not None and panel.preview.kind == "spokes"

            operator.send_gui_update(
                operator.gui_id("Plan", kind="GuiDropdownMessage"), {"value": "single"}
            )
            operator.scene_click((0.1, 0.1, 0.3), (0.1, 0.0, -1.0))  # 30 mm right of centre
            deadline = time.monotonic() + 30
            while (
                panel.preview is None
                or panel.preview.probe_count != 1
                or abs(panel.preview.targets[0][0] - 130.0) > 0.5
                # Run is enabled last, once the plan is described: a browser's user
                # cannot click it before (viser drops a disabled button's click)
                or panel.run_button.disabled
            ) and time.monotonic() < deadline:
                time.sleep(0.05)
            target = panel.preview.targets[0]
            assert target == pytest.approx((130.0, 100.0), abs=0.5)
            operator.click_button(operator.gui_id("Run"))
            deadline = time.monotonic() + 30
            while not app.state.jobs and time.monotonic() < deadline:
                time.sleep(0.05)
            (job,) = app.state.jobs
            assert _wait_final(app, job) == "completed"
            (probe,) = app.state.probes
            assert (probe.x_mm, probe.y_mm) == pytest.approx((130.0, 100.0), abs=0.01)
    finally:
        app.close()
        bench.close()
