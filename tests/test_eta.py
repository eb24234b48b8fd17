"""The scan's time estimate: the model of a job as the worker runs it, against the
simulated bench it predicts, headless and in real time at a speed factor."""

from __future__ import annotations

import math
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from analysis.planning import MotionModel, PlanError, ProbeCycle, raster, spokes
from app.bench.build import Bench, build_bench
from app.bench.config import SimBenchConfig
from app.recording.bus import EventBus, JobStateChanged, Progress
from app.recording.jobs import Job, JobSpec, JobState, SessionWriter, Worker
from app.recording.scan import motion_model_of
from app.recording.session import Session
from hardware.interfaces import ProbeSettings
from hardware.sim.bench import SimBench
from hardware.sim.clock import SimClock

# -- the model on its own -----------------------------------------------------------------


def test_one_probe_cycle_is_seek_backoff_recorded_descent_dwell():
    cycle = ProbeCycle(stop_lag_s=0.0, contact_threshold_n=1e-9)
    # from 5 mm above a surface at 10 mm of 10 N/mm: seek 5 mm + the stop's deceleration
    # at 4 mm/s, back off 1.04 mm at 10 mm/s, descend 1.1 mm at 1 mm/s, decelerate, dwell
    overshoot = 4.0**2 / (2 * 200.0)
    seek = (5.0 + overshoot) / 4.0 + 4.0 / 200.0
    backoff = (1.0 + overshoot) / 10.0 + 10.0 / 200.0
    descent = (1.0 + 0.1) / 1.0 + 0.5 / 200.0 + 1.0 / 200.0 + 0.2
    assert cycle.probe_s(15.0, 10.0, 10.0) == pytest.approx(seek + backoff + descent)


def test_each_probes_end_adds_up_to_the_job_and_the_time_left_follows_the_probes():
    from app.recording.jobs import TimeLeft

    targets = raster((50.0, 50.0), 3, 3, 2.0).targets
    for cycle in (None, ProbeCycle(surface_z_mm=10.0)):
        model = MotionModel(cycle=cycle, setup_s=20.0, park_xy_mm=(0.0, 0.0), host_s=0.1)
        ends = model.probe_end_times_s(targets)
        setup = 20.0 if cycle is not None else 0.0  # (the constant model has no homing)
        assert ends.shape == (9,) and np.all(np.diff(ends) > 0) and ends[0] > setup
        park = replace(model, park_xy_mm=None)
        lift = park.plan_duration_s(targets) - ends[-1]  # the last lift to the safe height
        assert 0.0 <= lift < 6.0
        # before any probe the time left is the preview's; probes twice as slow as the
        # model double what is left once they outweigh the model's own figure
        left = TimeLeft(model, targets)
        assert left.left_s(9) == pytest.approx(model.plan_duration_s(targets))
        steps = np.diff(np.concatenate([[setup], ends]))
        for k in range(6):
            left.probe_done(2.0 * steps[k])
        expected_left = model.plan_duration_s(targets) - ends[5]
        assert 1.5 * expected_left < left.left_s(3) < 2.0 * expected_left


def test_feed_depth_limit_and_dwell_change_the_cycle():
    base = ProbeCycle()
    steady = base.steady_s()
    assert replace(base, feed_mm_s=0.5).steady_s() > steady + 1.0  # 1.1 mm at half the feed
    assert replace(base, dwell_s=1.2).steady_s() == pytest.approx(steady + 1.0)
    # a soft sample: the threshold is 5 mm down, unless the depth limit stops it first
    soft = replace(base, stiffness_n_per_mm=0.2)
    assert soft.steady_s() > steady + 3.5
    assert replace(soft, depth_limit_mm=2.0).steady_s() < soft.steady_s() - 2.5
    # a stiff one reaches the threshold long before the depth limit: the limit does nothing
    assert replace(base, depth_limit_mm=2.0).steady_s() == pytest.approx(steady)
    with pytest.raises(PlanError, match="feed_mm_s must be a positive number"):
        ProbeCycle(feed_mm_s=0.0)


def test_the_job_starts_from_the_safe_height_and_then_travels_above_the_highest_contact():
    cycle = ProbeCycle(safe_z_mm=60.0, surface_z_mm=10.0, travel_clearance_mm=5.0)
    model = MotionModel(cycle=cycle)
    one = model.bench_duration_s([(50.0, 50.0)])
    # the first probe seeks down from 60 mm, then lifts back to 60 mm
    assert one > cycle.probe_s(60.0, 10.0, 10.0) + cycle.z_move_s(50.0)
    two = model.bench_duration_s([(50.0, 50.0), (51.0, 50.0)])
    # the second: down from 60 to 15 mm during the 1 mm move, probe, retract to 15 mm
    # (the retract to the safe height is at the end of the job, after the last probe)
    assert two - one == pytest.approx(
        cycle.z_move_s(45.0)
        + cycle.probe_s(15.0, 10.0, 10.0)
        + cycle.z_move_s(15.0 - 9.9)
        + cycle.z_move_s(45.0),
        rel=0.02,
    )
    # a target over the bare table (below the lowest tool height) ends the seek there
    assert MotionModel(cycle=replace(cycle, surface_z_mm=0.0)).bench_duration_s(
        [(50.0, 50.0)]
    ) == pytest.approx(cycle.z_feed_s(59.5, 4.0) + cycle.z_move_s(59.5))


def test_a_surface_lookup_prices_every_target_on_its_own():
    def tiers(xy):
        return np.where(np.asarray(xy)[:, 0] < 50.0, 17.0, 8.0)  # a step down at x = 50

    targets = np.array([[40.0, 50.0], [45.0, 50.0], [55.0, 50.0], [60.0, 50.0]])
    stepped = MotionModel(cycle=ProbeCycle(surface_z_mm=tiers))
    flat = MotionModel(cycle=ProbeCycle(surface_z_mm=17.0))
    # after the 17 mm tier the tool travels at 22 mm: over the 8 mm tier it seeks 14 mm
    assert stepped.bench_duration_s(targets) - flat.bench_duration_s(targets) == pytest.approx(
        2 * (9.0 / 4.0 + 9.0 / 10.0), rel=0.05
    )
    with pytest.raises(PlanError, match="lookup returned 1 values for 4 targets"):
        MotionModel(cycle=ProbeCycle(surface_z_mm=lambda xy: np.zeros(1))).bench_duration_s(targets)


def test_homing_the_first_move_and_the_park_are_part_of_the_job():
    model = MotionModel(cycle=ProbeCycle())
    targets = [(100.0, 100.0), (101.0, 100.0)]
    base = model.bench_duration_s(targets)
    moved = replace(model, setup_s=8.0, start_xy_mm=(0.0, 0.0), park_xy_mm=(195.0, 195.0))
    assert moved.bench_duration_s(targets) == pytest.approx(
        base
        + 8.0
        + model.move_time_s((0.0, 0.0), (100.0, 100.0))
        + model.move_time_s((101.0, 100.0), (195.0, 195.0))
    )


def test_wall_time_is_bench_time_over_the_speed_plus_the_hosts_share():
    targets = raster((100.0, 100.0), 4, 4, 2.0).targets
    model = MotionModel(cycle=ProbeCycle(), host_s=0.0)
    fast = replace(model, speed=10.0)
    assert fast.plan_duration_s(targets) == pytest.approx(model.plan_duration_s(targets) / 10.0)
    assert fast.bench_duration_s(targets) == model.bench_duration_s(targets)
    hosted = replace(fast, host_s=0.1)
    assert hosted.plan_duration_s(targets) == pytest.approx(fast.plan_duration_s(targets) + 1.6)
    # and per second of recorded descent: 16 traces of the same cycle after the first
    cycle = ProbeCycle()
    travel = 10.0 - cycle.contact_threshold_n / 10.0 + cycle.travel_clearance_mm
    recorded = cycle.recorded_s(60.0, 10.0, 10.0) + 15 * cycle.recorded_s(travel, 10.0, 10.0)
    assert 16 * 1.0 < recorded < 16 * 1.5  # 1.1 mm at 1 mm/s and the 0.2 s dwell
    per_trace = replace(fast, host_s_per_recorded_s=0.5)
    assert per_trace.plan_duration_s(targets) == pytest.approx(
        fast.plan_duration_s(targets) + 0.5 * recorded
    )
    with pytest.raises(PlanError, match="speed must be a positive number"):
        MotionModel(speed=0.0)
    with pytest.raises(PlanError, match="moves_s must be 15 non-negative move times"):
        model.plan_duration_s(targets, moves_s=[1.0])


def test_without_a_cycle_the_model_is_the_old_constant_per_probe():
    legacy = MotionModel()
    assert legacy.probe_s == 3.7 and legacy.cycle is None
    with_cycle = MotionModel(cycle=ProbeCycle(), probe_s=99.0)
    assert with_cycle.probe_s == pytest.approx(ProbeCycle().steady_s())  # derived, not given
    assert replace(with_cycle, speed=2.0).probe_s == with_cycle.probe_s


# -- against the simulated bench ------------------------------------------------------------


def _run_job(sim: SimBench, bench: Bench, plan, probe: ProbeSettings, tmp_path) -> JobState:
    """Run ``plan`` on ``sim`` through a worker wired as the console and the CLI wire it."""
    session = Session.create(tmp_path / "s", {})
    spec = JobSpec(plan=plan.to_dict(), probe=probe)
    job_id = session.add_job("scan", spec.to_dict())
    bus = EventBus()
    writer = SessionWriter(session, bus)
    worker = Worker(sim, sim.audio, bus, park_xy_mm=bench.park_position())
    try:
        job = worker.submit(Job(id=job_id, spec=spec))
        return job.wait(600)
    finally:
        worker.shutdown()
        writer.close()
        session.close()


@pytest.mark.parametrize(
    ("scene", "plan", "probe"),
    [
        # tiers at 8, 13 and 17 mm and the table beyond the base (no contact there)
        (
            "concentric",
            spokes([(60, 60), (140, 60), (140, 140), (60, 140)], 8, 10.0, 6.0),
            ProbeSettings(),
        ),
        # porcine muscle: 3 mm indentations, at a slower feed
        ("materials", raster((145.0, 145.0), 4, 4, 3.0), ProbeSettings(feed_mm_s=0.7)),
    ],
    ids=["concentric-spokes", "porcine-raster"],
)
def test_the_estimate_matches_a_headless_scan_in_simulated_time(tmp_path, scene, plan, probe):
    sim = SimBench(scene, seed=0)
    bench = Bench(sim, sim.audio, "sim", scene, park="auto")
    predicted = plan.estimated_duration_s(motion_model_of(bench, probe))
    started = sim.clock.now()
    assert _run_job(sim, bench, plan, probe, tmp_path) == JobState.COMPLETED
    actual = sim.clock.now() - started
    assert abs(actual - predicted) / actual < 0.15, (predicted, actual)
    assert (sim.position().x_mm, sim.position().y_mm) == bench.park_position()


def test_the_consoles_estimate_at_speed_10_matches_a_real_time_scan(tmp_path):
    """The console's preview (``Controller.describe``) against the job it runs: a simulated
    bench in real time at 10x, measured on the bench's own clock (the simulated time its
    devices let pass), so a loaded machine cannot move it."""
    from app.console.app import open_console
    from hardware.sim.scene import load_scene

    device = build_bench(SimBenchConfig(scene="materials", realtime=True, speed=10.0))
    sim = device.motion
    assert isinstance(sim, SimBench)
    app = open_console(device, load_scene("materials"), tmp_path / "s", port=0, live=False)
    try:
        plan = raster(sim.scene.sample("tpu").center_xy_mm, 3, 3, 2.0)
        probe = ProbeSettings(depth_limit_mm=6.0)
        model = app.controller.model_for(probe)
        predicted_wall = plan.estimated_duration_s(model)
        assert f"{plan.probe_count} probes" in app.controller.describe(plan, probe)
        # the speed factor: the same bench at 1x predicts exactly 10 times the bench's time
        # (the host's share, in wall seconds, is the same at any speed)
        slow = replace(model, speed=1.0)
        assert model.bench_duration_s(plan.targets) == slow.bench_duration_s(plan.targets)
        no_host = {"host_s": 0.0, "host_s_per_recorded_s": 0.0}
        assert replace(model, **no_host).plan_duration_s(plan.targets) == pytest.approx(
            replace(slow, **no_host).plan_duration_s(plan.targets) / 10.0, rel=1e-12
        )
        host = predicted_wall - replace(model, **no_host).plan_duration_s(plan.targets)
        assert host == pytest.approx(
            slow.plan_duration_s(plan.targets)
            - replace(slow, **no_host).plan_duration_s(plan.targets)
        )
        predicted = model.bench_duration_s(plan.targets)

        ended = threading.Event()

        running_at: list[float] = []

        def on_state(event: JobStateChanged) -> None:
            if event.state == "running":
                running_at.append(time.monotonic())
            if event.state in ("completed", "failed", "cancelled"):
                ended.set()

        progress: list[tuple[float, int, float | None]] = []
        app.bus.subscribe(
            lambda e: progress.append((time.monotonic(), e.done, e.eta_s)), kinds=(Progress,)
        )
        app.bus.subscribe(on_state, kinds=(JobStateChanged,))
        started = sim.clock.advanced_s
        job_id = app.controller.run_scan(plan, probe)
        assert ended.wait(120), "the scan did not end"
        wall_started = running_at[0]
        wall = time.monotonic() - wall_started
        actual = sim.clock.advanced_s - started
        # the job's time left is the preview's to begin with, and after the first 10 % of
        # the probes within 20 % of the time the job took
        assert progress[0][1] == 0 and progress[0][2] == pytest.approx(predicted_wall, rel=0.02)
        judged = [(t, done, eta) for t, done, eta in progress if done >= 0.1 * plan.probe_count]
        assert judged and all(eta is not None for _, _, eta in judged)
        errors = []
        for t, done, eta in judged:
            whole = t - wall_started + (eta or 0.0)
            errors.append(abs(whole - wall) / wall)
            assert errors[-1] <= 0.2, (done, whole, wall, progress)
        print(
            f"job {wall:.2f} s, preview {predicted_wall:.2f} s; worst time-left error "
            f"after 10 % of the probes {max(errors):.1%}"
        )
        assert app.state.jobs[job_id].state == "completed", app.state.jobs[job_id]
        assert abs(actual - predicted) / actual < 0.15, (predicted, actual)
        park = device.park_position()
        assert park is not None
        assert (sim.position().x_mm, sim.position().y_mm) == pytest.approx(park, abs=0.01)
    finally:
        app.close()
        device.close()


def test_a_headless_simulator_is_timed_in_simulated_seconds_and_a_real_time_one_by_its_speed():
    clock = SimClock(realtime=True, speed=10.0)
    sim = SimBench("materials", seed=0, clock=clock)
    bench = Bench(sim, sim.audio, "sim", "materials")
    assert motion_model_of(bench).speed == 10.0
    clock.set_speed(3.0)
    assert motion_model_of(bench).speed == 3.0
    headless = SimBench("materials", seed=0)
    model = motion_model_of(Bench(headless, headless.audio, "sim", "materials"))
    assert model.speed == 1.0 and model.setup_s > 0 and model.start_xy_mm == (0.0, 0.0)
    headless.home()
    homed = motion_model_of(Bench(headless, headless.audio, "sim", "materials"))
    assert homed.setup_s == 0.0
    # the scene says what the tool meets: TPU at 10 mm, the table (no contact) between
    cycle = homed.cycle
    assert cycle is not None and callable(cycle.surface_z_mm)
    heights = cycle.surface_z_mm(np.array([[55.0, 145.0], [100.0, 100.0]]))
    assert heights == pytest.approx([10.0, 0.0])
    assert math.isclose(cycle.safe_z_mm, headless.safe_z_mm)
