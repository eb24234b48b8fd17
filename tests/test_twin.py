"""The hardware twin: the real firmware under simavr over the simulated world, read
through the real serial, RealSense and microphone drivers (``hardware.twin``,
``--bench twin``).

One twin serves the module (homing takes simulated seconds the harness runs at about
real time or slower), with the ideal noise profile so a contact's sound stands alone in
its clip; its last test pulls the firmware's cable."""

from __future__ import annotations

import math
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from analysis.features import audio_window, force_features
from analysis.geometry import transform_points
from app.bench.build import Bench, build_bench
from app.bench.config import ConfigError, TwinBenchConfig, parse_config
from hardware.errors import DeviceDisconnectedError, SceneError
from hardware.interfaces import ProbeSettings
from hardware.sim.bench import SimBench
from hardware.sim.noise import noise_profile
from hardware.twin.alignment import contact_timing
from hardware.twin.launch import BUILD_ENV, TwinPartError, harness_files, start_twin
from hardware.twin.world import ADC_REFERENCE_MV, SIMAVR_FULL_SCALE, TwinWorld
from tests.conftest import probe_at

pytestmark = pytest.mark.xdist_group("twin")

MATERIALS = ("pla15", "pla5", "tpu", "porcine")
FAST_SEEK = ProbeSettings(seek_feed_mm_s=10.0)
"""The console tests' probes: their seek from the 60 mm travel height takes 4 simulated
seconds instead of 10 (the recorded descent keeps its 1 mm/s)."""


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


@pytest.fixture(scope="module")
def twin(firmware_build: Path) -> Iterator[Bench]:
    previous = os.environ.get(BUILD_ENV)
    os.environ[BUILD_ENV] = str(firmware_build)
    import sounddevice

    sounddevice.query_devices()  # PortAudio has listed the devices before the twin's daemon
    bench = build_bench(TwinBenchConfig(scene="materials", seed=0, noise=noise_profile("ideal")))
    try:
        # homing 4 times faster than the firmware's defaults (5, 1 mm/s; 2 mm): the tests
        # check what homing recovers, not its repeatability, and simavr runs slower
        for name, value in (("home_feed", 20.0), ("home_slow", 4.0), ("home_pulloff", 1.0)):
            bench.motion._command("SET", name, value, timeout_s=5.0)  # type: ignore[attr-defined]
        bench.motion.home()
        yield bench
    finally:
        bench.close()
        if previous is None:
            os.environ.pop(BUILD_ENV, None)
        else:
            os.environ[BUILD_ENV] = previous


def test_the_world_answers_with_the_pure_twins_physics_and_counts():
    # simavr's ADC reads mV·1023/5000: every count the chain makes comes back whole
    for counts in range(1024):
        millivolts = math.ceil(counts * ADC_REFERENCE_MV / SIMAVR_FULL_SCALE)
        assert math.floor(millivolts * SIMAVR_FULL_SCALE / ADC_REFERENCE_MV) == counts
    world = TwinWorld("materials", seed=3, noise=noise_profile("ideal"))
    pure = SimBench("materials", seed=3, noise=noise_profile("ideal"))
    x, y = pure.scene.sample("tpu").center_xy_mm
    patch = pure.contact_patch(x, y)
    steps = (round(x * 320), round(y * 320))
    tops = [round((patch.top_mm - 0.05 * k) * 400) for k in range(8)]
    for k, z in enumerate(tops):
        world.answer(f"W {k * 0.001:.6f} {steps[0]} {steps[1]} {z}")
        expected = float(patch.force(np.array([z / 400]), 0.001)[0])
        assert world.last_force_n == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert world.last_force_n > 1.0  # 0.35 mm into TPU
    high = round((pure.scene.stage.safe_z_mm) * 400)
    world.answer(f"W 1.0 {steps[0]} {steps[1]} {high}")
    assert world.last_force_n == 0.0
    with pytest.raises(ValueError, match="not a world request"):
        world.answer("where")


def test_a_part_that_cannot_start_names_itself_and_the_fix(tmp_path, firmware_build, monkeypatch):
    import hardware.twin.launch as launch

    with pytest.raises(TwinPartError, match=r"simavr harness .*make -C firmware harness"):
        harness_files(tmp_path)
    with pytest.raises(SceneError, match="no bundled scene 'no-such-scene'"):
        start_twin("no-such-scene", build=firmware_build)
    before = set(Path(tempfile.gettempdir()).glob("delineate-twin-*"))
    monkeypatch.setattr(launch.sys, "executable", "/bin/false")  # a Python that will not run
    with pytest.raises(
        TwinPartError, match=r"world process exited \(exit code 1\) before it was ready"
    ):
        start_twin("materials", build=firmware_build)
    assert set(Path(tempfile.gettempdir()).glob("delineate-twin-*")) == before  # nothing left
    config = parse_config({"bench": {"kind": "twin", "seed": 4, "camera": False}})
    assert isinstance(config.bench, TwinBenchConfig) and config.bench.seed == 4
    with pytest.raises(ConfigError, match=r"bench\.kind: must be 'sim', 'twin' or 'serial'"):
        parse_config({"bench": {"kind": "lab"}})


def test_the_camera_streams_through_the_realsense_driver_with_the_tool_where_it_is(twin):
    camera = twin.camera
    assert camera is not None and type(camera).__name__ == "RealSenseCamera"
    pose = np.asarray(camera.stage_from_camera)  # type: ignore[attr-defined]
    sample = twin.world.sample("pla5")
    x, y = sample.center_xy_mm

    def tool_points(frame) -> int:
        v, u = np.nonzero(frame.depth_mm > 0)
        z = frame.depth_mm[v, u].astype(np.float64)
        k = frame.intrinsics
        rays = np.stack([(u - k.ppx) / k.fx * z, (v - k.ppy) / k.fy * z, z], axis=1)
        stage = transform_points(pose, rays)
        near = np.hypot(stage[:, 0] - x, stage[:, 1] - y) < 3.0
        return int(np.sum(near & (stage[:, 2] > sample.top_z_mm + 2.0)))

    twin.motion.move_to(10.0, 10.0, twin.safe_z_mm)
    time.sleep(0.5)
    assert tool_points(camera.read_latest()) == 0
    assert float(np.mean(camera.read_latest().depth_mm > 0)) > 0.85
    twin.motion.move_to(x, y, sample.top_z_mm + 4.0)
    _wait(lambda: tool_points(camera.read_latest()) > 20, 10.0, "the tool in the picture")
    from app.bench.options import attach_pose

    assert "nominal camera pose" in attach_pose(twin, None)  # the twin knows its camera
    # The other tests need no pictures: rendering 15 frames a second would only slow
    # the firmware's harness on a 2-core machine.
    feed = twin.services.pop()
    camera.close()
    feed.stop()
    twin.camera = None


def test_the_real_firmware_measures_the_simulated_materials(twin):
    pure = SimBench("materials", seed=0)
    pure.home()
    for name in MATERIALS:
        sample = twin.world.sample(name)
        cx, cy = sample.center_xy_mm
        twin.motion.move_to(cx, cy, sample.top_z_mm + 3.0)
        trace = twin.motion.probe(ProbeSettings())
        twin.motion.retract(sample.top_z_mm + 3.0)
        measured = force_features(trace).stiffness_n_per_mm
        around = [(cx + dx, cy + dy) for dx in (-0.5, 0.5) for dy in (-0.5, 0.5)]
        expected = [force_features(probe_at(pure, x, y)).stiffness_n_per_mm for x, y in around]
        # the same physics through two probe protocols and two noise streams
        assert measured == pytest.approx(np.mean(expected), rel=0.05), name


def test_the_microphones_hear_each_contact_where_the_force_trace_has_it(twin):
    """The truth is the world's: the host time of the query that first saw the contact.
    The host reads and hears that moment ``delay_s`` later (the twin's sound can only
    play once it happened, and its link is made as late)."""
    parts = twin.services[0]
    sample = twin.world.sample("pla15")
    cx, cy = sample.center_xy_mm
    measured = []
    for dx in (0.0, 1.0):
        twin.motion.move_to(cx + dx, cy, sample.top_z_mm + 3.0)
        trace = twin.motion.probe(ProbeSettings())
        twin.motion.retract(sample.top_z_mm + 3.0)
        assert twin.audio is not None
        clip = twin.audio.clip(*audio_window(trace))
        measured.append(contact_timing(trace, clip, parts.onsets_path, parts.delay_s))
        # before the fit of the firmware's clock, the samples were 0.4 s off by the end
        assert trace.meta["clock_rate"] > 1.05  # simavr runs slower than real time
    for timing in measured:
        assert -0.005 < timing.serial_s < 0.015, measured  # the pty's own latency: 2-4 ms
        # the null sink's monitor hands a sound to its capture 8-18 ms before PortAudio
        # expects it to play (hardware.twin.sound); a USB interface's ADC has no such lead
        assert -0.03 < timing.audio_s < 0.01, measured
        assert abs(timing.audio_minus_force_s) < 0.03, measured


def test_the_console_scans_on_the_twin_and_recovers_from_an_estop(twin, tmp_path):
    from analysis.planning import raster
    from app.console.app import open_console

    twin.park = None  # no trip to the far corner after the scan: minutes of harness time
    app = open_console(twin, twin.world, tmp_path / "session", port=0)
    try:
        sample = twin.world.sample("tpu")
        plan = raster(sample.center_xy_mm, n=1, m=1, step_mm=2.0)
        job = app.controller.run_scan(plan, FAST_SEEK)
        _wait(lambda: app.state.jobs[job].state in ("completed", "failed"), 180, "the scan")
        assert app.state.jobs[job].state == "completed", app.state.jobs[job]
        probes, _ = app.state.snapshot()
        assert len(probes) == 1 and all(p.stop_reason == "threshold" for p in probes)
        assert all(p.features["stiffness_n_per_mm"] == pytest.approx(7.9, rel=0.1) for p in probes)
        twin.motion.move_to(8.0, 8.0, twin.safe_z_mm)  # homing from here is short
        app.controller.estop()
        # the firmware stops at once; its report reaches the host over the link's latency
        _wait(lambda: twin.motion.alarm() is not None, 5.0, "the firmware's alarm report")
        home = app.controller.home()
        _wait(lambda: app.state.jobs[home].state in ("completed", "failed"), 180, "homing")
        assert app.state.jobs[home].state == "completed", app.state.jobs[home]
        assert twin.motion.alarm() is None
    finally:
        app.close()


def test_microphones_unplugged_mid_scan_end_the_job_and_keep_the_probe_in_hand(twin, tmp_path):
    from analysis.planning import raster
    from app.console.app import open_console
    from app.recording.session import SessionReader

    parts = twin.services[0]
    app = open_console(twin, twin.world, tmp_path / "session", port=0)
    try:
        sample = twin.world.sample("pla5")
        plan = raster(sample.center_xy_mm, n=1, m=1, step_mm=1.5)
        job = app.controller.run_scan(plan, FAST_SEEK)

        def descending() -> bool:
            live = app.state.live_force
            return live is not None and live[0] == (job, 0)

        _wait(descending, 180, "the probe's descent")
        parts.unplug_audio()  # the audio interface's cable, while the tool presses
        _wait(lambda: app.state.jobs[job].state in ("completed", "failed"), 180, "the end")
        state = app.state.jobs[job]
        assert state.state == "failed", state
        assert "\n" not in state.message and "audio input" in state.message, state.message
    finally:
        app.close()
    reader = SessionReader(tmp_path / "session")
    try:
        (probe,) = reader.probes(job)  # the probe whose sound was lost is stored all the same
        assert reader.clip(probe["id"]) is None
        assert reader.trace(probe["id"]).force_n.size > 100
    finally:
        reader.close()
    assert twin.audio is not None
    twin.audio.close()
    twin.audio = None  # the bench goes on force-only, as after a restart without it


def test_a_cable_pulled_mid_scan_ends_the_job_in_one_line_and_keeps_its_probes(twin, tmp_path):
    from analysis.planning import raster
    from app.console.app import open_console
    from app.recording.session import SessionReader

    parts = twin.services[0]
    app = open_console(twin, twin.world, tmp_path / "session", port=0)
    try:
        sample = twin.world.sample("pla5")
        plan = raster(sample.center_xy_mm, n=3, m=2, step_mm=1.5)
        job = app.controller.run_scan(plan, FAST_SEEK)
        _wait(lambda: len(app.state.snapshot()[0]) >= 1, 180, "the first probe")
        threading.Timer(0.8, parts.pull_cable).start()  # mid-way through the next probe
        _wait(lambda: app.state.jobs[job].state in ("completed", "failed"), 120, "the end")
        state = app.state.jobs[job]
        assert state.state == "failed"
        message = state.message
        assert "\n" not in message and "Traceback" not in message
        assert "disconnect" in message.lower() or "cable" in message.lower(), message
        kept = len(app.state.snapshot()[0])
    finally:
        app.close()
    reader = SessionReader(tmp_path / "session")
    try:
        assert len(reader.probes(job)) == kept >= 1
    finally:
        reader.close()
    with pytest.raises(DeviceDisconnectedError):
        twin.motion.move_to(20.0, 20.0, twin.safe_z_mm)
