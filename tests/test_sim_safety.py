"""Safety and faults of the simulated bench: refusals change nothing, alarms latch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hardware.errors import (
    AlarmError,
    DeviceDisconnectedError,
    NotHomedError,
    OutOfWorkspaceError,
    StallError,
)
from hardware.interfaces import Motion, ProbeSettings, ProbeTrace, StopReason
from hardware.sim.bench import SimBench
from tests.conftest import probe_at


def test_sim_bench_implements_the_motion_interface():
    assert isinstance(SimBench("materials"), Motion)


def test_moves_before_homing_are_refused():
    bench = SimBench("materials")
    with pytest.raises(NotHomedError, match="home"):
        bench.move_to(10.0, 10.0)


@pytest.mark.parametrize(
    ("target", "axis"),
    [
        ((-1.0, 10.0, 30.0), "X"),
        ((10.0, 250.0, 30.0), "Y"),
        ((10.0, 10.0, 90.0), "Z"),
        ((float("nan"), 10.0, 30.0), "X"),
    ],
)
def test_out_of_workspace_targets_are_refused_and_nothing_moves(materials_bench, target, axis):
    bench = materials_bench
    before = bench.position()
    with pytest.raises(OutOfWorkspaceError, match=f"target {axis}="):
        bench.move_to(*target)
    assert bench.position() == before


def test_a_target_below_the_lowest_tool_height_is_refused(materials_bench):
    with pytest.raises(OutOfWorkspaceError, match="below the lowest tool height"):
        materials_bench.move_to(10.0, 10.0, 0.1)


def test_estop_latches_until_unlock_and_requires_homing(materials_bench):
    bench = materials_bench
    bench.estop()
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "estop"
    with pytest.raises(AlarmError) as info:
        bench.move_to(20.0, 20.0)
    assert info.value.code == "estop"
    bench.unlock()
    with pytest.raises(NotHomedError):
        bench.move_to(20.0, 20.0)
    bench.home()
    assert bench.move_to(20.0, 20.0).x_mm == 20.0


def test_a_force_spike_trips_the_force_limit_and_latches(materials_bench):
    bench = materials_bench
    bench.faults.spike_at_probe = 0
    x, y = bench.scene.sample("tpu").center_xy_mm
    trace = probe_at(bench, x, y)
    assert trace.stop_reason == StopReason.FORCE_LIMIT
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "force_limit"
    with pytest.raises(AlarmError):
        bench.probe()


def test_relieve_lifts_the_tool_straight_out_in_alarm_and_a_home_job_uses_it(materials_bench):
    from app.recording.bus import EventBus
    from app.recording.jobs import Job, JobSpec, JobState, Worker

    bench = materials_bench
    bench.faults.spike_at_probe = 0
    x, y = bench.scene.sample("tpu").center_xy_mm
    probe_at(bench, x, y)
    assert bench.alarm() is not None and bench.alarm().code == "force_limit"  # type: ignore[union-attr]
    outcome = bench.last_outcome
    assert outcome is not None and outcome.true_contact_z_mm is not None
    stopped = bench.position()
    lifted = bench.relieve()  # in alarm
    assert (lifted.x_mm, lifted.y_mm) == (stopped.x_mm, stopped.y_mm)
    assert lifted.z_mm == pytest.approx(
        max(stopped.z_mm, outcome.true_contact_z_mm) + 2.0, abs=0.01
    )
    assert bench.alarm() is not None  # still latched
    assert bench.relieve().z_mm == pytest.approx(lifted.z_mm + 2.0, abs=0.01)  # in the air: up

    worker = Worker(bench, bench.audio, EventBus())
    try:
        home = worker.submit(Job(id=1, spec=JobSpec(plan={}, kind="home")))
        assert home.wait(30) == JobState.COMPLETED, home.message
        assert home.message == "lifted the tool out of the sample, then homed"
        assert bench.alarm() is None and bench.homed
    finally:
        worker.shutdown()


def test_a_dead_force_sensor_ends_in_no_contact_at_the_depth_limit(materials_bench):
    bench = materials_bench
    bench.faults.no_contact_after = 0
    x, y = bench.scene.sample("porcine").center_xy_mm
    trace = probe_at(bench, x, y)
    assert trace.stop_reason == StopReason.NO_CONTACT
    assert trace.contact_index is None


def test_no_sample_under_the_tip_stops_at_the_soft_limit_above_the_table(materials_bench):
    from hardware.sim.bench import Z_MIN_MM

    bench = materials_bench
    trace = probe_at(bench, 100.0, 100.0)  # bare table between the samples
    assert trace.stop_reason == StopReason.NO_CONTACT
    assert trace.tool_z_mm.min() >= Z_MIN_MM


def test_depth_limit_stops_a_descent_into_soft_tissue(materials_bench):
    bench = materials_bench
    x, y = bench.scene.sample("porcine").center_xy_mm
    trace = probe_at(bench, x, y, ProbeSettings(force_threshold_n=4.0, depth_limit_mm=2.0))
    assert trace.stop_reason == StopReason.DEPTH_LIMIT
    assert trace.contact_index is not None
    assert trace.tool_z_mm[trace.contact_index] - trace.tool_z_mm.min() <= 2.0 + 0.1


def test_a_stalled_axis_raises_and_the_position_is_kept(materials_bench):
    bench = materials_bench
    bench.faults.stalled_axis = "y"
    before = bench.position()
    with pytest.raises(StallError, match="Y axis did not reach"):
        bench.move_to(before.x_mm, 50.0)
    assert bench.position() == before


def test_a_disconnect_mid_scan_raises_a_named_error_and_keeps_earlier_traces(materials_bench):
    bench = materials_bench
    bench.faults.disconnect_after = 2
    x, y = bench.scene.sample("tpu").center_xy_mm
    kept = []
    with pytest.raises(DeviceDisconnectedError, match="disconnected"):
        for i in range(5):
            bench.move_to(x + i, y, 13.0)
            kept.append(bench.probe())
            bench.retract(13.0)
    assert len(kept) == 2
    assert all(t.stop_reason == StopReason.THRESHOLD for t in kept)


def test_probe_settings_out_of_range_are_refused(materials_bench):
    with pytest.raises(ValueError, match="force_threshold_n must be below the force limit"):
        materials_bench.probe(ProbeSettings(force_threshold_n=6.0))
    with pytest.raises(ValueError, match="feed_mm_s"):
        materials_bench.probe(ProbeSettings(feed_mm_s=0.0))


def test_ground_truth_never_leaks_into_a_probe_record(materials_bench):
    bench = materials_bench
    x, y = bench.scene.sample("pla15").center_xy_mm
    trace = probe_at(bench, x, y)
    material_names = set(bench.scene.materials) | {s.name for s in bench.scene.samples}
    fields = {f.name for f in dataclasses.fields(ProbeTrace)}
    assert fields == {
        "x_mm",
        "y_mm",
        "time_s",
        "tool_z_mm",
        "force_n",
        "adc_counts",
        "contact_index",
        "stop_index",
        "stop_reason",
        "settings",
        "meta",
    }
    for value in trace.meta.values():
        assert str(value) not in material_names
    assert set(trace.meta) <= {
        "newtons_per_count",
        "tare_counts",
        "sample_rate_hz",
        "z_steps_per_mm",
        "bench",
    }


def test_stop_during_a_realtime_probe_ends_it_as_aborted():
    import threading

    bench = SimBench("materials", seed=0, realtime=True)
    bench.home()
    x, y = bench.scene.sample("porcine").center_xy_mm
    top = float(bench.truth.surface(np.array([[x, y]])).height_mm[0])
    bench.move_to(x, y, top + 1.0)
    timer = threading.Timer(1.5, bench.stop)
    timer.start()
    trace = bench.probe(ProbeSettings(seek_feed_mm_s=4.0))
    timer.cancel()
    assert trace.stop_reason == StopReason.ABORTED
    assert trace.duration_s < 3.0
