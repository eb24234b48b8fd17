"""Jobs on the simulated bench: the state machine, controls, faults, durable-first events."""

from __future__ import annotations

import sqlite3
import threading
import time

import numpy as np
import pytest

from analysis.planning import PlanError, Workspace, raster
from app.bench.build import Bench
from app.recording.bus import EventBus, JobStateChanged, ProbeCompleted, Progress
from app.recording.jobs import Job, JobSpec, JobState, SessionWriter, Worker
from app.recording.scan import start_scan
from app.recording.session import Session, SessionError, SessionReader
from hardware.sim.bench import SimBench
from tests.conftest import probe_at


def setup(tmp_path, *, n=3, realtime=False):
    bench = SimBench("materials", seed=0, realtime=realtime)
    plan = raster(bench.scene.sample("tpu").center_xy_mm, n, n, 1.0)
    session = Session.create(tmp_path / "s", {"scene": "materials"})
    spec = JobSpec(plan=plan.to_dict())
    job_id = session.add_job("scan", spec.to_dict())
    bus = EventBus()
    writer = SessionWriter(session, bus)
    events: list = []
    bus.subscribe(events.append)
    worker = Worker(bench, bench.audio, bus)
    return bench, plan, session, spec, job_id, bus, writer, events, worker


def test_a_job_runs_to_completion_and_everything_is_stored(tmp_path):
    bench, _plan, session, spec, job_id, _bus, _writer, events, worker = setup(tmp_path)
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(120) == JobState.COMPLETED
    worker.shutdown()
    states = [e.state for e in events if isinstance(e, JobStateChanged)]
    assert states == ["queued", "running", "completed"]
    # the first says what the whole job should take (the preview's estimate)
    assert [e.done for e in events if isinstance(e, Progress)] == list(range(0, 10))
    reader = SessionReader(session.directory)
    probes = reader.probes(job_id)
    assert [p["index"] for p in probes] == list(range(9))
    assert all(p["features"]["stiffness_n_per_mm"] > 5 for p in probes)
    assert reader.job(job_id)["state"] == "completed"
    assert bench.position().z_mm == pytest.approx(bench.params.safe_z_mm)  # retracted


def test_the_session_has_the_probe_before_any_other_subscriber_hears_of_it(tmp_path):
    _bench, _plan, session, spec, job_id, bus, _writer, _events, worker = setup(tmp_path, n=2)
    seen_in_db: list[int] = []

    def check(event):
        if isinstance(event, ProbeCompleted):
            reader = SessionReader(session.directory)
            seen_in_db.append(len(reader.probes(job_id)))
            reader.close()

    bus.subscribe(check, kinds=(ProbeCompleted,), priority=5)
    worker.submit(Job(id=job_id, spec=spec)).wait(60)
    worker.shutdown()
    assert seen_in_db == [1, 2, 3, 4]


def test_pause_resume_and_cancel(tmp_path):
    _bench, _plan, _session, spec, job_id, bus, _writer, events, worker = setup(tmp_path, n=4)
    paused = threading.Event()

    def on_progress(event):
        if isinstance(event, Progress) and event.done == 2:
            worker.pause(job_id)
        if isinstance(event, JobStateChanged) and event.state == "paused":
            paused.set()

    bus.subscribe(on_progress)
    job = worker.submit(Job(id=job_id, spec=spec))
    assert paused.wait(60)
    done_while_paused = job.probes_done
    assert done_while_paused == 2
    worker.resume(job_id)
    worker.cancel(job_id)
    assert job.wait(60) == JobState.CANCELLED
    worker.shutdown()
    assert 2 <= job.probes_done < 16
    states = [e.state for e in events if isinstance(e, JobStateChanged)]
    assert "paused" in states and states[-1] == "cancelled"


def test_estop_bypasses_the_queue_and_fails_the_job(tmp_path):
    bench, _plan, session, spec, job_id, bus, _writer, _events, worker = setup(tmp_path, n=4)

    def on_progress(event):
        if isinstance(event, Progress) and event.done == 3:
            worker.estop()

    bus.subscribe(on_progress)
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(60) == JobState.FAILED
    worker.shutdown()
    assert job.message == "E-stop"
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "estop"
    assert len(SessionReader(session.directory).probes(job_id)) == 3  # kept


def test_estop_from_another_thread_stops_the_probe_in_flight_and_the_queue_waits(tmp_path):
    from app.recording.bus import ForceSamples
    from hardware.sim.clock import SimClock

    bench = SimBench("materials", seed=0, clock=SimClock(realtime=True, speed=8.0))
    session = Session.create(tmp_path / "s", {"scene": "materials"})
    plan = raster(bench.scene.sample("tpu").center_xy_mm, 3, 3, 1.0)
    spec = JobSpec(plan=plan.to_dict())
    first, second = (session.add_job("scan", spec.to_dict()) for _ in range(2))
    bus = EventBus()
    writer = SessionWriter(session, bus)
    second_descent = threading.Event()  # the second probe is pressing on the sample
    bus.subscribe(
        lambda e: e.index == 1 and second_descent.set(), kinds=(ForceSamples,), priority=-1
    )
    worker = Worker(bench, bench.audio, bus)
    try:
        running = worker.submit(Job(id=first, spec=spec))
        queued = worker.submit(Job(id=second, spec=spec))
        assert second_descent.wait(60)
        pressed = time.monotonic()
        worker.estop()  # the operator's thread: not through the queue, not after the probe
        assert time.monotonic() - pressed < 0.05
        assert bench.alarm() is not None and bench.alarm().code == "estop"
        assert running.wait(10) == JobState.FAILED and running.message == "E-stop"
        assert time.monotonic() - pressed < 1.0  # not after the rest of the descent
        assert queued.wait(10) == JobState.FAILED  # the latched alarm stops it before it moves
        assert "estop" in queued.message
    finally:
        worker.shutdown()
        writer.close()
    reader = SessionReader(session.directory)
    probes = reader.probes(first)
    assert [p["index"] for p in probes] == [0, 1]  # the first, and the one cut short
    assert probes[1]["stop_reason"] == "aborted"
    assert reader.probes(second) == []
    assert reader.job(first)["state"] == "failed"


def test_a_full_session_directory_is_refused_before_the_bench_moves(tmp_path, monkeypatch):
    import app.recording.session as session_module
    from app.recording.session import SessionError

    monkeypatch.setattr(session_module, "MIN_FREE_BYTES", 1 << 62)
    bench = SimBench("materials", seed=0)
    plan = raster(bench.scene.sample("tpu").center_xy_mm, 2, 2, 1.0)
    with pytest.raises(SessionError, match="MB free"):
        start_scan(
            Bench(bench, bench.audio, "sim", "materials"),
            plan,
            JobSpec(plan=plan.to_dict()),
            tmp_path / "s",
            {},
            progress=False,
        )
    assert not bench.homed and bench.position().z_mm == pytest.approx(bench.params.safe_z_mm)


def test_a_device_that_disappears_mid_scan_fails_the_job_and_keeps_the_probes(tmp_path):
    bench, _plan, session, spec, job_id, _bus, _writer, _events, worker = setup(tmp_path, n=3)
    bench.faults.disconnect_after = 4
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(60) == JobState.FAILED
    worker.shutdown()
    assert "disconnected" in job.message and not job.message.startswith("DeviceDisconnected")
    assert [p["index"] for p in SessionReader(session.directory).probes(job_id)] == [0, 1, 2, 3]


def test_a_queued_job_that_is_cancelled_never_starts(tmp_path):
    _bench, _plan, session, spec, job_id, _bus, _writer, _events, worker = setup(tmp_path, n=3)
    second = session.add_job("scan", spec.to_dict())
    first_job = worker.submit(Job(id=job_id, spec=spec))
    second_job = worker.submit(Job(id=second, spec=spec))
    worker.cancel(second)
    assert first_job.wait(60) == JobState.COMPLETED
    assert second_job.wait(60) == JobState.CANCELLED
    worker.shutdown()
    assert SessionReader(session.directory).probes(second) == []


def test_an_invalid_plan_never_reaches_the_bench(tmp_path):
    bench = SimBench("materials", seed=0)
    # built for a wider workspace than this bench has
    plan = raster((199.5, 100.0), 10, 10, 1.0, workspace=Workspace(x_mm=(0, 300)))
    spec = JobSpec(plan=plan.to_dict())
    with pytest.raises(PlanError, match="outside the workspace"):
        start_scan(Bench(bench, bench.audio, "sim", "materials"), plan, spec, tmp_path / "s", {})
    assert not bench.homed and not (tmp_path / "s").exists()


def test_a_stalled_axis_fails_the_job_cleanly(tmp_path):
    bench, _plan, session, spec, job_id, bus, _writer, _events, worker = setup(tmp_path, n=3)

    def stall(event):
        if isinstance(event, Progress) and event.done == 2:
            bench.faults.stalled_axis = "x"

    bus.subscribe(stall)
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(60) == JobState.FAILED
    worker.shutdown()
    assert job.message.startswith("X axis did not reach") and "check the motor" in job.message
    assert len(SessionReader(session.directory).probes(job_id)) == 2
    assert SessionReader(session.directory).job(job_id)["state"] == "failed"


def test_home_and_calibrate_are_jobs_with_states_progress_and_a_result(tmp_path):
    from app.recording.jobs import CalibrationFinished
    from tests.conftest import ideal_camera

    bench = SimBench("calibration", seed=3)
    camera = ideal_camera(bench, seed=3)  # the job's pose: the true one within the noise
    bus = EventBus()
    events = []
    bus.subscribe(events.append)
    worker = Worker(bench, bench.audio, bus, camera=camera)
    try:
        bench.estop()
        assert bench.alarm() is not None
        home = worker.submit(Job(id=1, spec=JobSpec(plan={}, kind="home")))
        assert home.wait(30) == JobState.COMPLETED
        assert bench.alarm() is None and bench.homed  # the latched alarm was cleared
        plan = {"frames_per_point": 2}
        calibrate = worker.submit(Job(id=2, spec=JobSpec(plan=plan, kind="calibrate")))
        assert calibrate.wait(120) == JobState.COMPLETED, calibrate.message
        finished = [e for e in events if isinstance(e, CalibrationFinished)]
        assert len(finished) == 1
        pose = np.asarray(finished[0].calibration.stage_from_camera)
        truth = camera.stage_from_camera
        stage = np.array([[60.0, 100.0, 10.0, 1.0], [140.0, 120.0, 30.0, 1.0]])
        seen = stage @ np.linalg.inv(truth).T  # where the camera sees these stage points
        assert np.abs((seen @ pose.T - stage)[:, :3]).max() < 1.5  # mm, over the workspace
        assert "mm mean error" in calibrate.message
        # the simulator knows what each pixel shows: the console is told where clicks land
        assert "a click on the samples lands within" in calibrate.message
        assert finished[0].calibration.statistics["targeting_sample_p95_mm"] < 1.5
        steps = [e for e in events if isinstance(e, Progress) and e.job_id == 2]
        assert steps[-1].done == steps[-1].total == 27
        assert bench.position().z_mm == pytest.approx(bench.safe_z_mm, abs=0.5)
    finally:
        worker.shutdown()


def test_a_calibration_without_a_camera_fails_and_a_job_kind_is_checked(tmp_path):
    bench = SimBench("calibration", seed=3)
    worker = Worker(bench, bench.audio, EventBus())
    try:
        job = worker.submit(Job(id=1, spec=JobSpec(plan={}, kind="calibrate")))
        assert job.wait(30) == JobState.FAILED
        assert "needs a camera" in job.message
    finally:
        worker.shutdown()
    with pytest.raises(ValueError, match="unknown job kind"):
        JobSpec(plan={}, kind="dance")
    spec = JobSpec(plan={}, kind="home")
    assert JobSpec.from_dict(spec.to_dict()) == spec
    assert JobSpec.from_dict({"plan": {}, "probe": {}}).kind == "scan"  # older sessions


def test_the_simulated_clock_can_run_faster_than_the_bench():
    import time as _time

    from hardware.sim.clock import SimClock

    clock = SimClock(realtime=True, speed=20.0)
    started = _time.monotonic()
    clock.advance(2.0)
    wall = _time.monotonic() - started
    assert 0.05 < wall < 1.5  # 2 simulated seconds in about 0.1 s
    assert clock.now() == pytest.approx(2.0, abs=0.5)
    with pytest.raises(ValueError, match="speed"):
        SimClock(realtime=True, speed=0.0)


def test_the_worker_forwards_live_force_during_each_descent(tmp_path):
    from app.recording.bus import ForceSamples
    from hardware.sim.clock import SimClock

    # real time at 3x: the 14 s probe spans about 45 of the forwarder's 0.1 s (wall)
    # periods however fast the machine is
    bench = SimBench("materials", seed=0, clock=SimClock(realtime=True, speed=3.0))
    bus = EventBus()
    live, done = [], []
    bus.subscribe(live.append, kinds=(ForceSamples,))
    bus.subscribe(done.append, kinds=(ProbeCompleted,))
    worker = Worker(bench, bench.audio, bus)
    try:
        centre = bench.scene.sample("tpu").center_xy_mm
        plan = raster(centre, n=1, m=1, step_mm=1.0)
        job = worker.submit(Job(id=1, spec=JobSpec(plan=plan.to_dict())))
        assert job.wait(300) == JobState.COMPLETED, job.message
    finally:
        worker.shutdown()
    assert len(live) >= 3  # several batches while the descent ran, not one at the end
    forces = np.concatenate([e.force_n for e in live])
    trace = done[0].trace
    assert forces.size == trace.force_n.size
    np.testing.assert_allclose(forces, trace.force_n)
    assert all(e.index == 0 and e.job_id == 1 for e in live)


def test_resume_continues_the_interrupted_job_then_the_ones_queued_behind_it(tmp_path):
    from app.bench.build import build_bench
    from app.bench.config import SimBenchConfig
    from app.recording.scan import resume_scan

    bench, plan, session, _spec, first, _bus, _writer, _events, _worker = setup(tmp_path)
    bench.home()
    second = session.add_job(
        "scan", JobSpec(plan=raster((30.0, 30.0), 2, 2, 1.0).to_dict()).to_dict()
    )
    # the first job dies after 4 of its 9 probes; the second never started
    for index, (x, y) in enumerate(plan.targets[:4]):
        trace = probe_at(bench, float(x), float(y))
        session.record_probe(first, index, trace, None, {})
    session.set_job_state(first, "running")
    session._db.close()
    session._writer_lock.close()

    device = build_bench(SimBenchConfig(scene="materials", seed=0))
    result = resume_scan(device, tmp_path / "s", progress=False)
    assert result.job_id == second and result.state == "completed"
    reader = SessionReader(tmp_path / "s")
    assert [p["index"] for p in reader.probes(first)] == list(range(9))
    assert [p["index"] for p in reader.probes(second)] == list(range(4))
    assert reader.job(first)["state"] == reader.job(second)["state"] == "completed"
    reader.close()


# -- parking after a scan -----------------------------------------------------------------

PARK = (190.0, 12.0)


def parked_setup(tmp_path, *, n=3, bench=None):
    bench = bench or SimBench("materials", seed=0)
    plan = raster(bench.scene.sample("tpu").center_xy_mm, n, n, 1.0)
    session = Session.create(tmp_path / "s", {"scene": "materials"})
    spec = JobSpec(plan=plan.to_dict())
    job_id = session.add_job("scan", spec.to_dict())
    bus = EventBus()
    writer = SessionWriter(session, bus)
    events: list = []
    bus.subscribe(events.append)
    worker = Worker(bench, bench.audio, bus, park_xy_mm=PARK)
    return bench, plan, session, spec, job_id, bus, writer, events, worker


def test_after_a_scan_the_tool_parks_at_the_safe_height_and_the_job_completes(tmp_path):
    bench, plan, session, spec, job_id, _bus, _writer, events, worker = parked_setup(tmp_path)
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(120) == JobState.COMPLETED, job.message
    worker.shutdown()
    here = bench.position()
    assert (here.x_mm, here.y_mm) == pytest.approx(PARK, abs=0.01)
    assert here.z_mm == pytest.approx(bench.safe_z_mm)
    # nothing but the scan's own events: no extra probe, the completion last and clean
    assert [e.state for e in events if isinstance(e, JobStateChanged)] == [
        "queued",
        "running",
        "completed",
    ]
    assert job.message == ""
    assert sum(isinstance(e, ProbeCompleted) for e in events) == plan.probe_count
    reader = SessionReader(session.directory)
    assert [p["index"] for p in reader.probes(job_id)] == list(range(plan.probe_count))
    assert reader.job(job_id)["state"] == "completed"


def test_a_cancelled_scan_parks_too(tmp_path):
    bench, plan, _session, spec, job_id, bus, _writer, _events, worker = parked_setup(tmp_path)
    bus.subscribe(lambda e: e.done == 2 and worker.cancel(job_id), kinds=(Progress,), priority=-1)
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(120) == JobState.CANCELLED
    worker.shutdown()
    assert job.probes_done < plan.probe_count
    assert (bench.position().x_mm, bench.position().y_mm) == pytest.approx(PARK, abs=0.01)


def test_an_estopped_scan_leaves_the_tool_where_it_stopped(tmp_path):
    bench, _plan, _session, spec, job_id, bus, _writer, _events, worker = parked_setup(tmp_path)
    stopped: list = []

    def estop(event):
        if event.done == 3:
            worker.estop()
            stopped.append(bench.position())

    bus.subscribe(estop, kinds=(Progress,))
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(120) == JobState.FAILED and job.message == "E-stop"
    worker.shutdown()
    assert bench.position() == stopped[0]  # no retract, no park


def test_a_force_limit_alarm_leaves_the_tool_in_the_sample(tmp_path):
    bench, plan, _session, spec, job_id, _bus, _writer, _events, worker = parked_setup(tmp_path)
    bench.faults.spike_at_probe = 2
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(120) == JobState.FAILED and "force limit" in job.message
    worker.shutdown()
    here = bench.position()
    assert (here.x_mm, here.y_mm) == pytest.approx(tuple(plan.targets[2]), abs=0.01)
    assert here.z_mm < bench.safe_z_mm - 30  # still down at the sample, as it stopped


def test_an_estop_while_parking_fails_the_job_and_the_tool_stays(tmp_path):
    class EstopAtPark(SimBench):
        worker: Worker | None = None

        def move_to(self, x_mm, y_mm, z_mm=None):
            if (x_mm, y_mm) == PARK and self.worker is not None:
                self.worker.estop()  # the operator presses it as the tool sets off
            return super().move_to(x_mm, y_mm, z_mm)

    bench = EstopAtPark("materials", seed=0)
    bench, _plan, _session, spec, job_id, _bus, _writer, _events, worker = parked_setup(
        tmp_path, n=2, bench=bench
    )
    bench.worker = worker
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(120) == JobState.FAILED and job.message == "E-stop"
    worker.shutdown()
    assert (bench.position().x_mm, bench.position().y_mm) != pytest.approx(PARK, abs=1.0)
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "estop"


def test_the_park_position_comes_from_the_bench_file_and_is_checked_against_the_travel():
    from app.bench.build import auto_park_xy_mm, build_bench
    from app.bench.config import ConfigError, SimBenchConfig

    # the corner farthest from the samples; of the corners as far, the one behind them
    # as the camera sees them (materials: samples round (100, 100), camera at y = 15)
    assert build_bench(SimBenchConfig(scene="materials")).park_position() == (195.0, 195.0)
    assert auto_park_xy_mm((0.0, 200.0), (0.0, 200.0), (150.0, 150.0)) == (5.0, 5.0)
    assert auto_park_xy_mm((0.0, 200.0), (0.0, 200.0), (100.0, 100.0), (180.0, 20.0)) == (
        5.0,
        195.0,
    )
    assert build_bench(SimBenchConfig(park_xy_mm=(10.0, 180.0))).park_position() == (10.0, 180.0)
    assert build_bench(SimBenchConfig(park_xy_mm=None)).park_position() is None
    with pytest.raises(ConfigError, match=r"bench.park_xy_mm: \(250, 10\) mm is outside"):
        build_bench(SimBenchConfig(park_xy_mm=(250.0, 10.0)))


def _sim(bench: SimBench) -> Bench:
    return Bench(bench, bench.audio, "sim", "materials")


def _scan(tmp_path, bench: SimBench, plan, **kw):
    return start_scan(
        _sim(bench),
        plan,
        JobSpec(plan=plan.to_dict()),
        tmp_path / "s",
        {"scene": "materials"},
        progress=False,
        **kw,
    )


def test_a_scan_failed_by_a_disconnect_is_continued_by_resume_as_a_new_job_of_its_plan(
    tmp_path,
):
    from app.recording.scan import resume_scan

    bench = SimBench("materials", seed=0)
    plan = raster(bench.scene.sample("tpu").center_xy_mm, 3, 3, 1.0)
    bench.faults.disconnect_after = 4  # the cable: gone after 4 probes
    failed = _scan(tmp_path, bench, plan)
    assert failed.state == "failed" and "disconnected" in failed.message
    again = SimBench("materials", seed=0)  # plugged back in
    result = resume_scan(
        Bench(again, again.audio, "sim", "materials"), tmp_path / "s", progress=False
    )
    assert result.state == "completed", result.message
    reader = SessionReader(tmp_path / "s")
    jobs = reader.jobs()
    assert [j["state"] for j in jobs] == ["failed", "completed"]
    assert (
        jobs[1]["spec"]["continues"] == jobs[0]["id"] and jobs[1]["spec"]["plan"] == plan.to_dict()
    )
    first = [p["index"] for p in reader.probes(jobs[0]["id"])]
    rest = [p["index"] for p in reader.probes(jobs[1]["id"])]
    assert first == [0, 1, 2, 3] and rest == list(range(4, 9))  # every target once
    with pytest.raises(SessionError, match="no interrupted scan to resume"):
        resume_scan(_sim(again), tmp_path / "s", progress=False)


def test_the_full_disk_advice_works_once_space_is_freed(tmp_path, monkeypatch):
    import app.recording.session as session_module
    from app.recording.scan import resume_scan

    bench = SimBench("materials", seed=0)
    plan = raster(bench.scene.sample("pla5").center_xy_mm, 2, 3, 1.0)
    real_record = Session.record_probe
    calls = {"n": 0}

    def record_until_full(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise sqlite3.OperationalError("database or disk is full")
        return real_record(self, *args, **kwargs)

    monkeypatch.setattr(session_module.Session, "record_probe", record_until_full)
    failed = _scan(tmp_path, bench, plan)
    assert failed.state == "failed" and "free some space" in failed.message
    advice = failed.message.split("then `", 1)[1].rstrip("`")
    assert advice == f"delineate scan --resume {tmp_path / 's'}"
    monkeypatch.setattr(session_module.Session, "record_probe", real_record)  # space freed
    result = resume_scan(
        Bench(bench, bench.audio, "sim", "materials"), tmp_path / "s", progress=False
    )
    assert result.state == "completed", result.message
    reader = SessionReader(tmp_path / "s")
    indices = sorted(p["index"] for j in reader.jobs() for p in reader.probes(j["id"]))
    assert indices == list(range(6))


def test_a_duplicate_write_is_reported_as_one_not_as_a_disk_fault(tmp_path, monkeypatch):
    """A probe row another program already wrote (what a second writer bypassing the lock
    does) fails the job with a message saying so, not "check the disk"; the probes
    committed before are kept."""
    import app.recording.session as session_module

    bench = SimBench("materials", seed=0)
    plan = raster(bench.scene.sample("pla5").center_xy_mm, 2, 2, 1.0)
    real_record = Session.record_probe

    def someone_else_wrote_probe_2(self, job_id, index, *args, **kwargs):
        if index == 2:
            with sqlite3.connect(self.directory / "session.sqlite") as other:
                other.execute(
                    "INSERT INTO probes (job_id, idx, x_mm, y_mm, started_s, ended_s, "
                    "stop_reason, features) VALUES (?, ?, 0, 0, 0, 0, '', '{}')",
                    (job_id, index),
                )
        return real_record(self, job_id, index, *args, **kwargs)

    monkeypatch.setattr(session_module.Session, "record_probe", someone_else_wrote_probe_2)
    failed = _scan(tmp_path, bench, plan)
    assert failed.state == "failed"
    assert "refused a write as a duplicate" in failed.message
    assert "UNIQUE" in failed.message and "check the disk" not in failed.message
    reader = SessionReader(tmp_path / "s")
    (job,) = reader.jobs()
    assert [p["index"] for p in reader.probes(job["id"])][:2] == [0, 1]


def test_a_scan_stopped_by_its_force_limit_is_not_continued(tmp_path):
    from app.recording.scan import resume_scan

    bench = SimBench("materials", seed=0)
    plan = raster(bench.scene.sample("tpu").center_xy_mm, 2, 2, 1.0)
    bench.faults.spike_at_probe = 1
    failed = _scan(tmp_path, bench, plan)
    assert failed.state == "failed"
    bench.unlock()
    with pytest.raises(SessionError, match=r"cannot simply continue.*start a new scan"):
        resume_scan(_sim(bench), tmp_path / "s", progress=False)
