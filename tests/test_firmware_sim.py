"""The serial driver against the real firmware running under simavr.

The harness (``firmware/build/bench-sim``) runs ``bench.elf`` on a simulated
ATmega2560 at about real time, with a spring surface under the tool, limit switches
that follow the simulated axes and an E-stop input. Motions are kept short.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import serial

from analysis.features import force_features
from hardware.arduino import protocol as wire
from hardware.arduino.driver import SerialBench
from hardware.errors import AlarmError, DeviceDisconnectedError, OutOfWorkspaceError
from hardware.interfaces import ProbeSettings, StopReason

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
HARNESS = FIRMWARE / "build" / "bench-sim"


@pytest.fixture(scope="session")
def built() -> Path:
    subprocess.run(["make", "-C", str(FIRMWARE), "harness"], check=True, capture_output=True)
    return HARNESS


@dataclass
class Mega:
    process: subprocess.Popen[str]
    port: str

    def send(self, command: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()

    def where(self) -> tuple[float, float, float]:
        self.send("where")
        assert self.process.stdout is not None
        line = self.process.stdout.readline().split()
        assert line[0] == "POS", line
        return float(line[1]), float(line[2]), float(line[3])

    def sim_time(self) -> float:
        """Simulated seconds since the harness started (it can lag the wall clock)."""
        self.send("time")
        assert self.process.stdout is not None
        line = self.process.stdout.readline().split()
        assert line[0] == "TIME", line
        return float(line[1])

    def wait_sim(self, seconds: float) -> None:
        """Sleep until ``seconds`` of simulated time have passed (slow under CPU load)."""
        end = self.sim_time() + seconds
        while self.sim_time() < end:
            time.sleep(0.05)


def start_mega(built: Path, *, stiffness: float = 5.0, surface_mm: float = 70.0) -> Mega:
    process = subprocess.Popen(
        [
            str(built),
            "--stiffness",
            str(stiffness),
            "--surface-mm",
            str(surface_mm),
            "--start-x",
            "3",
            "--start-y",
            "3",
            "--start-z",
            "76",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert process.stdout is not None
    first = process.stdout.readline().split()
    assert first and first[0] == "PORT", first
    mega = Mega(process, first[1])
    mega.send("estop 0")
    return mega


def when_below(mega: Mega, z_mm: float, action: Callable[[], None]) -> threading.Thread:
    """Run ``action`` from a thread once the harness's tool is below ``z_mm`` (sim time)."""

    def watch() -> None:
        deadline = time.monotonic() + 30.0
        while mega.where()[2] > z_mm and time.monotonic() < deadline:
            time.sleep(0.02)
        action()

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def fast_homing(bench: SerialBench) -> None:
    bench._command("SET", "home_slow", 5.0, timeout_s=2.0)
    bench._command("SET", "home_pulloff", 1.0, timeout_s=2.0)
    bench._load_settings()


@pytest.fixture
def mega(built: Path) -> Iterator[Mega]:
    m = start_mega(built)
    yield m
    m.process.kill()
    m.process.wait()


@pytest.fixture
def bench(mega: Mega) -> Iterator[SerialBench]:
    b = SerialBench(mega.port, connect_timeout_s=10.0)
    fast_homing(b)
    b.home()
    yield b
    b.close()


def test_firmware_host_unit_tests_pass():
    result = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE), "host-test"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert " passed, 0 failed" in result.stdout


def test_firmware_builds_for_the_mega(built):
    elf = FIRMWARE / "build" / "bench.elf"
    assert (FIRMWARE / "build" / "bench.hex").stat().st_size > 0
    sizes = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True).stdout
    text, data, bss = (int(v) for v in sizes.splitlines()[1].split()[:3])
    assert text + data < 256 * 1024 and data + bss < 8 * 1024 - 1024  # leave stack room


def test_home_then_move_arrives_where_asked(mega, bench):
    assert bench.homed
    x, y, z = mega.where()
    assert (x, y, z) == pytest.approx((1.0, 1.0, 79.0), abs=0.01)  # pulled off the switches
    bench.move_to(6.0, 4.5, 74.0)
    assert bench.position().x_mm == pytest.approx(6.0, abs=0.01)
    assert mega.where() == pytest.approx((6.0, 4.5, 74.0), abs=0.005)


def test_a_target_outside_the_soft_limits_is_refused_and_nothing_moves(mega, bench):
    before = mega.where()
    with pytest.raises(OutOfWorkspaceError, match="nothing was moved"):
        bench.move_to(250.0, 4.0, 70.0)
    with pytest.raises(OutOfWorkspaceError):
        bench.move_to(4.0, 4.0, 95.0)
    mega.wait_sim(0.2)
    assert mega.where() == before


def test_guarded_probe_measures_the_harness_spring(mega, bench):
    bench.move_to(5.0, 5.0, 71.5)
    trace = bench.probe(ProbeSettings(dwell_s=0.1))
    assert trace.stop_reason == StopReason.THRESHOLD
    stiffness = force_features(trace).stiffness_n_per_mm
    assert stiffness == pytest.approx(5.0, rel=0.05)
    assert trace.meta["dropped_samples"] == 0
    rate = (trace.time_s.size - 1) / (trace.time_s[-1] - trace.time_s[0])
    assert rate > 500  # the sample stream: >= 500 Hz (1 kHz nominal)
    # contact where the harness put the surface (70 mm), stop at 1 N on a 5 N/mm spring
    assert trace.tool_z_mm[trace.stop_index] == pytest.approx(70.0 - 1.0 / 5.0, abs=0.02)
    assert trace.stop_index < trace.time_s.size - 50  # the dwell samples follow the stop


def test_overforce_latches_an_alarm_that_unlock_clears(mega, bench):
    bench.move_to(5.0, 5.0, 71.0)
    # 6 N for 40 ms while descending, before the tool reaches the surface at 70 mm
    spiker = when_below(mega, 70.9, lambda: mega.send("spike 6 40"))
    trace = bench.probe(ProbeSettings(seek_feed_mm_s=0.5))
    spiker.join()
    assert trace.stop_reason == StopReason.FORCE_LIMIT
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "force_limit"
    with pytest.raises(AlarmError, match="force_limit"):
        bench.move_to(5.0, 5.0, 74.0)
    assert trace.force_n.max() >= 4.5  # the sample that tripped the limit is recorded
    mega.wait_sim(0.3)  # let the 40 ms spike pass
    bench.unlock()
    assert bench.alarm() is None
    bench.move_to(5.0, 5.0, 74.0)  # the force limit keeps the position: no re-homing


def test_losing_the_heartbeat_mid_move_stops_motion(mega, bench):
    port = bench.port
    bench.close()
    raw = serial.Serial(port, wire.BAUD, timeout=0.2)
    raw.write(wire.frame(100, "MOVE", 60.0, 5.0, 74.0))  # ~2.5 s of motion, no heartbeat
    mega.wait_sim(1.5)
    x1 = mega.where()[0]
    mega.wait_sim(0.5)
    x2 = mega.where()[0]
    lines = raw.read(4096).decode()
    raw.close()
    assert x1 == x2 and x1 < 40.0  # stopped part-way, ~0.5 s after the last byte
    assert "ALARM:5 heartbeat" in lines
    assert "error:5 N100 alarm" in lines


def test_estop_pin_mid_move_stops_within_one_sample_period(mega, bench):
    errors: list[Exception] = []

    def move() -> None:
        try:
            bench.move_to(60.0, 5.0, 74.0)
        except AlarmError as error:
            errors.append(error)

    worker = threading.Thread(target=move)
    worker.start()
    mega.wait_sim(1.0)
    mega.send("estop 1")
    at_press = mega.where()
    mega.wait_sim(0.3)
    after = mega.where()
    worker.join(timeout=5)
    assert not worker.is_alive() and errors and "estop_pin" in str(errors[0])
    # 25 mm/s on X: one 1 ms sample period is 0.025 mm; allow one period plus a step
    assert abs(after[0] - at_press[0]) <= 0.025 + 1 / 320
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "estop_pin"
    with pytest.raises(AlarmError, match="E-stop"):
        bench.unlock()  # refused while the input is still pressed
    mega.send("estop 0")
    bench.unlock()
    assert not bench.homed  # an E-stop loses the position: home again
    bench.home()
    assert bench.homed


def test_host_estop_bypasses_the_command_in_flight(mega, bench):
    errors: list[Exception] = []

    def move() -> None:
        try:
            bench.move_to(60.0, 5.0, 74.0)
        except AlarmError as error:
            errors.append(error)

    worker = threading.Thread(target=move)
    worker.start()
    mega.wait_sim(0.8)
    bench.estop()  # from another thread, while move_to waits for its reply
    worker.join(timeout=5)
    assert errors and "host_estop" in str(errors[0])
    first = mega.where()
    mega.wait_sim(0.3)
    assert mega.where() == first


def test_garbage_truncated_and_bad_checksum_lines_give_errors_and_no_motion(mega, bench):
    port = bench.port
    bench.close()
    before = mega.where()
    raw = serial.Serial(port, wire.BAUD, timeout=0.3)
    good = wire.frame(7, "MOVE", 30.0, 5.0, 74.0).decode().strip()
    raw.write(b"\x01\x02garbage\n")
    raw.write(good[: len(good) // 2].encode() + b"\n")  # truncated
    raw.write(good[:-2].encode() + b"00\n")  # wrong checksum
    raw.write(good.replace("30", "39").encode() + b"\n")  # a corrupted digit
    mega.wait_sim(0.3)
    raw.write(b"N8 " + b"A" * 120 + b"\n")  # overflow
    mega.wait_sim(0.5)
    lines = raw.read(4096).decode().splitlines()
    raw.close()
    errors = [line for line in lines if line.startswith("error:")]
    assert errors[:4] == [
        "error:1 N? checksum",
        "error:1 N7 checksum",
        "error:1 N7 checksum",
        "error:1 N7 checksum",
    ]
    assert errors[4].startswith("error:8")
    assert mega.where() == before


def test_a_port_that_disappears_mid_probe_gives_a_clear_error_and_recovers(mega, bench):
    bench.move_to(5.0, 5.0, 71.5)
    killer = when_below(mega, 71.3, bench._serial.close)  # the cable is pulled mid-probe
    with pytest.raises(DeviceDisconnectedError, match="went away"):
        bench.probe(ProbeSettings(seek_feed_mm_s=0.5))
    killer.join()
    mega.wait_sim(1.0)  # the firmware stops on the lost heartbeat (500 ms)
    bench.reconnect()
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "heartbeat"
    bench.unlock()
    bench.move_to(5.0, 5.0, 71.5)  # the position is kept
    trace = bench.probe()
    assert trace.stop_reason == StopReason.THRESHOLD


def test_reconnecting_before_the_heartbeat_runs_out_stops_the_orphaned_probe(mega, bench):
    bench._command("SET", "heartbeat_ms", 5000, timeout_s=2.0)  # outlives the reconnect
    bench.move_to(5.0, 5.0, 71.5)
    killer = when_below(mega, 71.4, bench._serial.close)
    with pytest.raises(DeviceDisconnectedError):
        bench.probe(ProbeSettings(seek_feed_mm_s=0.5))
    killer.join()
    bench.reconnect()  # at once: this connection's traffic would keep the old probe alive
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "host_estop"
    stopped = mega.where()
    mega.wait_sim(0.5)
    assert mega.where() == stopped
    assert stopped[2] > 70.0  # it never reached the surface


def test_cli_probe_on_the_serial_bench(built):
    import json
    import sys

    mega = start_mega(built, stiffness=8.0, surface_mm=74.0)
    try:
        exe = Path(sys.executable).with_name("delineate")
        result = subprocess.run(
            [
                str(exe),
                "probe",
                "--bench",
                "serial",
                "--port",
                mega.port,
                "--x",
                "4",
                "--y",
                "4",
                "--json",
            ],
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert result.returncode == 0, result.stderr
        summary = json.loads(result.stdout)
        assert summary["stop_reason"] == "threshold"
        assert summary["stiffness_n_per_mm"] == pytest.approx(8.0, rel=0.05)
        assert summary["contact_z_mm"] == pytest.approx(74.0, abs=0.05)
    finally:
        mega.process.kill()
        mega.process.wait()


def test_a_limit_switch_outside_homing_latches_hard_limit_and_loses_position(mega, bench):
    mega.send("limit y 1")  # a switch opens (or its wire breaks) while idle
    mega.wait_sim(0.2)
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "hard_limit"
    mega.send("limit y auto")
    mega.wait_sim(0.1)
    bench.unlock()
    assert not bench.homed
    with pytest.raises(Exception, match="home"):
        bench.move_to(5.0, 5.0, 74.0)


def test_retract_never_moves_down_and_lifts_off_after_a_force_limit(mega, bench):
    bench.move_to(5.0, 5.0, 72.0)
    before = mega.where()
    with pytest.raises(Exception, match="bad_value"):
        bench.retract(71.0)  # below the tool: refused
    assert mega.where() == before
    # press into the 5 N/mm surface at 70 mm with a plain move: the force limit trips
    with pytest.raises(AlarmError, match="force_limit"):
        bench.move_to(5.0, 5.0, 68.5)
    bench.unlock()
    bench.retract(74.0)  # lifting off is allowed although the force is still over the limit
    assert mega.where()[2] == pytest.approx(74.0, abs=0.01)
    assert bench.alarm() is None


def test_an_estop_byte_followed_by_unlock_in_one_write_is_still_reported(mega, bench):
    port = bench.port
    bench.close()
    raw = serial.Serial(port, wire.BAUD, timeout=0.2)
    raw.write(wire.frame(200, "MOVE", 60.0, 5.0, 74.0))
    mega.wait_sim(0.4)
    raw.write(wire.ESTOP + wire.frame(201, "UNLOCK"))
    mega.wait_sim(0.5)
    first = mega.where()
    mega.wait_sim(0.3)
    lines = raw.read(4096).decode()
    raw.close()
    assert "ALARM:4 host_estop" in lines
    assert "error:5 N200 alarm" in lines
    assert mega.where() == first  # the move stayed stopped


def test_changing_the_axis_scale_requires_homing_again(mega, bench):
    assert bench.homed
    bench._command("SET", "home_feed", 6.0, timeout_s=2.0)
    assert bench.homed  # a homing speed does not change what positions mean
    bench._command("SET", "steps_x", 640.0, timeout_s=2.0)
    assert not bench.homed
    with pytest.raises(Exception, match="home"):
        bench.move_to(5.0, 5.0, 74.0)


def test_the_console_runs_a_scan_on_the_serial_bench(mega, bench, tmp_path):
    """The console over the real firmware: no samples drawn (it knows none), the stage's
    own travel, a raster job through the same worker, an E-stop that fails the next job."""
    from analysis.planning import raster
    from app.benches import Bench
    from app.console.app import open_console
    from hardware.interfaces import ProbeSettings

    device = Bench(motion=bench, audio=None, kind="serial")
    app = open_console(device, None, tmp_path / "session", port=0, travel_mm=(200, 200, 80))
    try:
        assert not any(name.startswith("/stage/samples") for name in app.console.nodes)
        assert app.controller.workspace.x_mm[1] == pytest.approx(bench.settings["travel_x"])
        plan = raster((6.0, 6.0), n=2, m=1, step_mm=2.0)
        settings = ProbeSettings(force_threshold_n=1.0, depth_limit_mm=3.0)
        job = app.controller.run_scan(plan, settings)
        deadline = time.monotonic() + 120
        while (
            app.state.jobs[job].state not in ("completed", "failed") and time.monotonic() < deadline
        ):
            time.sleep(0.2)
        assert app.state.jobs[job].state == "completed", app.state.jobs[job]
        probes, _ = app.state.snapshot()
        assert len(probes) == 2
        assert all(m.stop_reason == "threshold" for m in probes)
        assert probes[0].z_mm == pytest.approx(70.0, abs=0.1)  # the harness's surface
        assert probes[0].features["stiffness_n_per_mm"] == pytest.approx(5.0, rel=0.05)
        live = app.state.live_force  # streamed while the firmware descended
        assert live is not None and live[0] == (job, 1)
        assert live[2].max() == pytest.approx(1.0, abs=0.15)  # up to the threshold
        app.controller.estop()
        assert bench.alarm() is not None
        home = app.controller.home()
        deadline = time.monotonic() + 120
        while (
            app.state.jobs[home].state not in ("completed", "failed")
            and time.monotonic() < deadline
        ):
            time.sleep(0.2)
        assert app.state.jobs[home].state == "completed", app.state.jobs[home]
        assert bench.alarm() is None
    finally:
        app.close()


def test_serve_on_the_serial_bench_prints_the_url_and_token_and_stops_on_ctrl_c(built, tmp_path):
    import signal
    import sys

    mega = start_mega(built)
    exe = Path(sys.executable).with_name("delineate")
    process = subprocess.Popen(
        [
            str(exe),
            "serve",
            "--bench",
            "serial",
            "--serial-port",
            mega.port,
            "--port",
            "0",
            "--session",
            str(tmp_path / "session"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any("session:" in line for line in lines):
            line = process.stdout.readline()
            if not line:
                break
            lines.append(line)
        text = "".join(lines)
        assert "delineate console: http://127.0.0.1:" in text, text + (
            process.stderr.read() if process.poll() is not None else ""
        )
        assert "operator token:" in text and "serial bench" in text
        assert "classifier: none" in text
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 0
        assert (tmp_path / "session").is_dir()
    finally:
        if process.poll() is None:
            process.kill()
        mega.process.kill()
        mega.process.wait()
