"""The serial driver against the real firmware running under simavr.

The harness (``bench-sim``, built once per run by the ``firmware_build`` fixture) runs
``bench.elf`` on a simulated ATmega2560 at about real time, with a spring surface under
the tool, limit switches that follow the simulated axes and an E-stop input. Motions are kept short.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import serial

from analysis.features import force_features
from hardware.arduino import protocol as wire
from hardware.arduino.driver import MOTION_GRACE_S, SerialBench
from hardware.errors import (
    AlarmError,
    BenchError,
    DeviceDisconnectedError,
    NotHomedError,
    OutOfWorkspaceError,
)
from hardware.interfaces import LiveForce, Motion, ProbeSettings, StopReason
from tests.test_serial_protocol import ScriptedFirmware, transcripts

WATCHDOG_S = (2048 << 6) / 128_000  # WDTO_1S: 128 k cycles of the 128 kHz watchdog clock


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

    def steps_at(self) -> tuple[tuple[int, int, int], float]:
        """The harness's step counts of X, Y, Z and the simulated time they were read at, s."""
        self.send("where")
        assert self.process.stdout is not None
        line = self.process.stdout.readline().split()
        assert line[0] == "POS" and line[-1].startswith("T="), line
        return (int(line[4]), int(line[5]), int(line[6])), float(line[-1][2:])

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

    def _ask(self, command: str, answer: str) -> list[str]:
        self.send(command)
        assert self.process.stdout is not None
        line = self.process.stdout.readline().split()
        assert line and line[0] == answer, (command, line)
        return line

    def link(self) -> dict[str, int]:
        """The harness's serial link counters (bytes): SENT to the pty, QUEUED for it,
        DISCARDED while no host had the port open, DROPPED (a full 1 MiB buffer), and
        RECEIVED from the host."""
        line = self._ask("link", "LINK")
        return {k: int(v) for k, v in (f.split("=") for f in line[1:-1])}

    def wait_link_drained(self, timeout_s: float = 60.0) -> None:
        """Wait until everything the firmware sent has been handed to the pty."""
        deadline = time.monotonic() + timeout_s
        while self.link()["QUEUED"]:
            assert time.monotonic() < deadline, f"the link did not drain: {self.link()}"
            time.sleep(0.02)

    def drivers_disabled(self) -> bool:
        """The level of the drivers' EN pin: HIGH (True) leaves the motors unpowered."""
        return self._ask("where", "POS")[7] == "EN=1"

    def hang(self, *, interrupts: bool = False) -> tuple[int, float]:
        """Hang the firmware as a bug would: at avr-libc's ``cli; rjmp .`` (nothing runs any
        more), or with ``interrupts`` at its ``rjmp .`` alone (loop() is stuck, the ISRs run
        on). Returns the address of the self-loop and the simulated time of the hang, s."""
        line = self._ask("hang loop" if interrupts else "hang", "HANG")
        assert line[2] == f"I={int(interrupts)}", line
        return int(line[1], 16), float(line[-1][2:])

    def cpu(self) -> dict[str, str]:
        """The harness's ``cpu`` report: PC, I, HUNG, RESETS, CAUSE, AT (last reset), T."""
        return dict(field.split("=", 1) for field in self._ask("cpu", "CPU")[1:])

    def wait_reset(self, after_s: float, within_s: float = 3.0) -> tuple[float, str]:
        """Wait, in simulated time, for a reset later than ``after_s``; its time and cause."""
        while True:
            cpu = self.cpu()
            if int(cpu["RESETS"]) > 0 and float(cpu["AT"]) > after_s:
                return float(cpu["AT"]), cpu["CAUSE"]
            assert float(cpu["T"]) < after_s + within_s, f"no reset within {within_s} s: {cpu}"
            time.sleep(0.02)


def start_mega(built: Path, *, stiffness: float = 5.0, surface_mm: float = 70.0) -> Mega:
    process = subprocess.Popen(
        [
            str(built),
            "--stiffness",
            str(stiffness),
            "--surface-mm",
            str(surface_mm),
            "--start-x",
            "1",
            "--start-y",
            "1",
            "--start-z",
            "79",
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
    """Homing in about 1 s of simulated time instead of 4 (the Mega starts 1 mm from
    its switches): the fastest seek and approach the firmware accepts for Z, the
    shortest pull-off."""
    bench._command("SET", "home_feed", 10.0, timeout_s=2.0)
    bench._command("SET", "home_slow", 10.0, timeout_s=2.0)
    bench._command("SET", "home_pulloff", 0.5, timeout_s=2.0)
    bench._load_settings()


def test_firmware_host_unit_tests_pass(firmware_build):
    result = subprocess.run([str(firmware_build / "host-test")], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert " passed, 0 failed" in result.stdout


def test_firmware_builds_for_the_mega(firmware_build):
    elf = firmware_build / "bench.elf"
    assert (firmware_build / "bench.hex").stat().st_size > 0
    sizes = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True).stdout
    text, data, bss = (int(v) for v in sizes.splitlines()[1].split()[:3])
    assert text + data < 256 * 1024 and data + bss < 8 * 1024 - 1024  # leave stack room


class _RawLink:
    """The firmware's serial port without the driver: bytes out, lines in."""

    def __init__(self, port: str) -> None:
        self.serial = serial.Serial(port, wire.BAUD, timeout=0.05)
        self._buffer = b""
        self._skip_boot()

    def _skip_boot(self, timeout_s: float = 30.0) -> None:
        """Drop the boot lines, whole or cut (opening the port flushes what is buffered,
        possibly mid-banner): everything before the answer to a first ``?``, which the
        firmware can only send once its setup has printed them."""
        deadline = time.monotonic() + timeout_s
        beat = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() - beat >= 0.2:
                self.serial.write(wire.STATUS)
                beat = time.monotonic()
            self._buffer += self.serial.read(self.serial.in_waiting or 1)
            while b"\n" in self._buffer:
                text, self._buffer = self._buffer.split(b"\n", 1)
                if text.startswith(b"<"):
                    return
        raise AssertionError(f"the firmware sent no status report within {timeout_s} s")

    def replay(self, line: str, timeout_s: float, *, statuses: bool = False) -> list[str]:
        """Send one framed line as bytes and return the firmware's lines up to its reply.

        A ``?`` goes out every 0.1 s as the heartbeat of a motion command; the status
        reports it brings (unless ``statuses``) and ``[MSG:...]`` lines are left out.
        """
        self.serial.write(line.encode() + b"\n")
        return self.collect(line.split(" ", 1)[0], timeout_s, statuses=statuses)

    def collect(self, seq: str, timeout_s: float, *, statuses: bool = False) -> list[str]:
        """The firmware's lines up to its reply to the command ``seq`` (``"N8"``), with a
        heartbeat ``?`` every 0.1 s; the lines left out are those :meth:`replay` leaves out."""
        got: list[str] = []
        deadline = time.monotonic() + timeout_s
        beat = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() - beat >= 0.1:
                self.serial.write(wire.STATUS)
                beat = time.monotonic()
            # split once per read: a backlog of thousands of lines (the firmware ran on
            # while this host stalled) costs linear time, and the beat keeps its pace
            *lines, self._buffer = (
                self._buffer + self.serial.read(self.serial.in_waiting or 1)
            ).split(b"\n")
            for k, text in enumerate(lines):
                reply = text.decode().rstrip("\r")
                if not reply or reply.startswith("[MSG:") or (reply[0] == "<" and not statuses):
                    continue
                got.append(reply)
                if reply == f"ok {seq}" or (reply.startswith("error:") and f" {seq} " in reply):
                    self._buffer = b"\n".join([*lines[k + 1 :], self._buffer])
                    return got
        raise AssertionError(f"no reply to {seq} within {timeout_s} s; got {got}")

    def status(self, timeout_s: float = 5.0) -> str:
        """Send ``?`` and return the next status report (lines before it are dropped)."""
        self.serial.write(wire.STATUS)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._buffer += self.serial.read(self.serial.in_waiting or 1)
            while b"\n" in self._buffer:
                text, self._buffer = self._buffer.split(b"\n", 1)
                if text.startswith(b"<"):
                    return text.decode().rstrip("\r")
        raise AssertionError(f"no status report within {timeout_s} s")


def test_the_firmware_answers_the_protocol_md_transcripts(built):
    """Every transcript of PROTOCOL.md, in the file's order, against the real firmware.

    Lines are compared byte for byte, except that the firmware streams as many ``S``
    samples as its descent takes (the transcript shows two): their count must match
    the ``[PRB ...]`` line, whose reason and tare must be the transcript's and its
    height within two Z steps. The surface (57.7 mm, 5 N/mm) puts the 1 N stop at the
    transcript's 57.5 mm.
    """
    steps: list[tuple[str, str, list[str]]] = []  # (transcript, host line, replies)
    for title, lines in transcripts().items():
        for direction, line in lines:
            if direction == ">":
                steps.append((title, line, []))
            else:
                steps[-1][2].append(line)
    mega = start_mega(built, stiffness=5.0, surface_mm=57.7)
    try:
        link = _RawLink(mega.port)
        for title, line, expected in steps:
            got = link.replay(line, timeout_s=120.0)
            samples = [g for g in got if g.startswith("S ")]
            assert bool(samples) == any(e.startswith("S ") for e in expected), (title, got)
            for sample in samples:
                assert isinstance(wire.parse_line(sample), wire.Sample), sample
            plain = [g for g in got if not g.startswith(("S ", "[PRB"))]
            assert plain == [e for e in expected if not e.startswith(("S ", "[PRB"))], title
            want_end = [wire.parse_line(e) for e in expected if e.startswith("[PRB")]
            ends = [wire.parse_line(g) for g in got if g.startswith("[PRB")]
            assert len(ends) == len(want_end), (title, got)
            for end, want in zip(ends, want_end):
                assert isinstance(end, wire.ProbeEnd) and isinstance(want, wire.ProbeEnd)
                assert (end.reason, end.tare) == (want.reason, want.tare), got
                assert end.z_mm == pytest.approx(want.z_mm, abs=2 / 400)
                assert end.n == len(samples)
                # counters rise from 0; a sample lost to a full buffer leaves a gap
                seqs = [int(s.split()[1], 16) for s in samples]
                assert seqs == sorted(set(seqs)), title
                assert 0 <= end.stop_seq <= seqs[-1]
        link.serial.close()
    finally:
        mega.process.kill()
        mega.process.wait()


def test_the_step_generator_reaches_10_000_steps_per_second(mega, bench):
    # 60 mm/s on X asks 19 200 steps/s; the generator caps it at its own limit
    bench._command("SET", "rate_x", 60.0, timeout_s=2.0)
    bench._load_settings()
    worker = threading.Thread(target=bench.move_to, args=(61.0, 1.0))
    worker.start()
    (x0, _, _), t0 = mega.steps_at()
    while x0 < 8 * 320 and worker.is_alive():  # past the acceleration ramp (2.4 mm)
        time.sleep(0.02)
        (x0, _, _), t0 = mega.steps_at()
    mega.wait_sim(0.8)
    (x1, _, _), t1 = mega.steps_at()
    worker.join(timeout=60)
    assert x1 < 58 * 320  # still cruising, not braking yet
    rate = (x1 - x0) / (t1 - t0)
    assert rate == pytest.approx(10_000, rel=0.01)
    assert bench.position().x_mm == pytest.approx(61.0, abs=0.01)


def test_feed_hold_decelerates_and_holds_and_resume_finishes_the_move(mega, bench):
    """A hold longer than the move's own timeout (the operator paused it) does not fail
    the move: it finishes once resumed."""
    finished = threading.Event()
    timeout_s = bench._move_timeout((60.0, 1.0, bench.position().z_mm))

    def move() -> None:
        bench.move_to(60.0, 1.0)
        finished.set()

    started = time.monotonic()
    worker = threading.Thread(target=move)
    worker.start()
    while mega.where()[0] < 10.0 and worker.is_alive():
        time.sleep(0.02)
    bench.stop()  # "!": decelerate at 200 mm/s² (25 mm/s stops in 1.6 mm) and hold
    mega.wait_sim(0.25)
    held = mega.where()
    while time.monotonic() < started + timeout_s + 2 * MOTION_GRACE_S:  # past its timeout
        time.sleep(0.1)
    assert mega.where() == held
    assert 10.0 < held[0] < 20.0
    assert bench._refresh_status().state == "Hold" and not finished.is_set()
    assert bench.alarm() is None  # a feed hold is not an alarm
    bench.resume()  # "~"
    worker.join(timeout=30)
    assert finished.is_set()
    assert mega.where()[0] == pytest.approx(60.0, abs=0.005)


def test_feed_hold_ends_a_probe_as_aborted_without_an_alarm(mega, bench):
    bench.move_to(5.0, 5.0, 73.0)
    stopper = when_below(mega, 72.5, bench.stop)
    trace = bench.probe(ProbeSettings(seek_feed_mm_s=1.0))
    stopper.join()
    assert trace.stop_reason == StopReason.ABORTED
    assert bench.alarm() is None
    stopped = mega.where()
    assert 71.0 < stopped[2] <= 72.5  # held where it was asked: well above the surface at 70 mm
    mega.wait_sim(0.2)
    assert mega.where() == stopped
    assert bench.probe().stop_reason == StopReason.THRESHOLD  # the next probe runs


def test_a_descent_into_the_air_stops_at_its_depth_limit(mega, bench):
    bench.move_to(5.0, 5.0, 74.0)  # the surface is at 70 mm
    run = bench._run_probe(1.0, 1.0, 0.5, 0.0)  # PROBE 1 mm/s, 1 N, 0.5 mm deep
    assert run.end.reason == "depth_limit"
    assert run.end.z_mm == pytest.approx(73.5, abs=0.005)
    assert mega.where()[2] == pytest.approx(73.5, abs=0.005)
    assert len({s.z_steps for _, s in run.samples}) > 100  # it streamed the whole descent


def test_home_then_move_arrives_where_asked(mega, bench):
    assert isinstance(bench, Motion) and isinstance(bench, LiveForce)  # as the sim bench
    assert bench.homed
    x, y, z = mega.where()
    pulloff = bench.settings["home_pulloff"]
    assert (x, y, z) == pytest.approx(
        (pulloff, pulloff, 80 - pulloff), abs=0.01
    )  # off the switches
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
    # the sample stream: >= 500 Hz (1 kHz nominal) of the firmware's own time; in host time
    # it is that over clock_rate (simavr runs slower than real time, more so under load)
    assert rate * trace.meta["clock_rate"] > 500
    # the force is sampled by the firmware's 1 kHz timer: 1 ms between firmware stamps,
    # which last ``clock_rate`` host seconds each under simavr (slower than real time)
    firmware_span = (trace.time_s[-1] - trace.time_s[0]) / trace.meta["clock_rate"]
    assert firmware_span / (trace.time_s.size - 1) == pytest.approx(0.001, rel=0.1)
    assert np.all(np.diff(trace.time_s) >= 0)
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


def test_an_alarm_that_ends_a_probe_reaches_the_host_before_the_probe_reply(mega, bench):
    """The driver reads a force-limited probe's alarm right after the probe's reply: the
    ALARM line must come first, and no status report after it may show the bench clear
    (an alarm raised just before the [PRB] line used to be latched one loop pass later,
    so a heartbeat status answered in between reported A:0 and cleared the host's alarm)."""
    bench.move_to(5.0, 5.0, 71.0)
    port = bench.port
    bench.close()
    link = _RawLink(port)
    spiker = when_below(mega, 70.9, lambda: mega.send("spike 6 40"))
    probe = wire.frame(7, "PROBE", 0.5, 1.0, 3.0).decode().rstrip("\n")
    got = link.replay(probe, timeout_s=60.0, statuses=True)
    spiker.join()
    lines = [g for g in got if not g.startswith("S ")]
    assert lines[-1] == "error:5 N7 alarm", lines
    ends = [i for i, g in enumerate(lines) if g.startswith("[PRB")]
    assert len(ends) == 1 and "reason=force_limit" in lines[ends[0]], lines
    raised = lines.index("ALARM:2 force_limit")
    assert raised < ends[0]
    assert all(g.endswith("|A:2>") for g in lines[raised:] if g.startswith("<")), lines
    assert link.status().endswith("|A:2>")
    link.serial.close()


def test_a_host_that_stalls_and_catches_up_costs_the_sample_stream_nothing(mega, bench):
    """A host that stops reading and writing for a while (a loaded machine, a busy USB
    hub) sends its queued heartbeat ``?`` in one burst. The firmware answers a burst with
    one status report, so the 1 kHz stream loses nothing (one report per ``?`` cost about
    2.4 ms of the stream's time each, and a burst overflowed the 128-sample buffer)."""
    bench.move_to(5.0, 5.0, 71.5)
    # This test's own host is a Python loop on a machine that may be loaded, and a
    # second-long stall of it (seen on a 2-core VM) would trip the 500 ms heartbeat,
    # which is not what is tested here (the heartbeat has tests of its own).
    bench._command("SET", "heartbeat_ms", 3000.0, timeout_s=2.0)
    port = bench.port
    bench.close()
    link = _RawLink(port)
    link.serial.write(wire.frame(8, "PROBE", 0.5, 1.0, 3.0))  # 1.5 mm to the surface: 3 s
    started = mega.sim_time()
    while mega.sim_time() < started + 0.5:  # into the descent, with the heartbeat going
        link.serial.write(wire.STATUS)
        time.sleep(0.05)
    os.kill(mega.process.pid, signal.SIGSTOP)
    try:
        link.serial.write(wire.STATUS * 200)  # queued while the bench is stalled
    finally:
        os.kill(mega.process.pid, signal.SIGCONT)
    got = link.collect("N8", timeout_s=60.0, statuses=True)
    samples = [int(g.split()[1], 16) for g in got if g.startswith("S ")]
    assert got[-1] == "ok N8", " | ".join(got[-6:])
    assert samples == list(range(len(samples))), "samples were lost"
    link.serial.close()


def test_a_host_that_reads_late_loses_no_byte_of_the_sample_stream(mega, bench):
    """A host that keeps its heartbeat going but reads nothing for a while during a
    descent (a loaded machine), until 8 kB more than the pty holds wait for it: the
    firmware's lines wait, as in a host's tty buffer behind a real USB serial port, and
    arrive whole and in order, none lost."""
    bench.move_to(5.0, 5.0, 71.5)
    # This test's own host is a Python loop on a machine that may be loaded, and a
    # second-long stall of it (seen on a 2-core VM) would trip the 500 ms heartbeat,
    # which is not what is tested here (the heartbeat has tests of its own).
    bench._command("SET", "heartbeat_ms", 3000.0, timeout_s=2.0)
    port = bench.port
    bench.close()
    link = _RawLink(port)
    link.serial.write(wire.frame(8, "PROBE", 0.5, 1.0, 3.0))  # 1.5 mm to the surface: 3 s
    deadline = time.monotonic() + 60.0
    while mega.link()["QUEUED"] < 8192:  # the pty is full and 300 samples more wait
        assert time.monotonic() < deadline, mega.link()
        link.serial.write(wire.STATUS)  # the heartbeat goes on; nothing is read
        time.sleep(0.1)
    got = link.collect("N8", timeout_s=60.0)
    samples = [wire.parse_line(g) for g in got if g.startswith("S ")]
    assert [s.seq for s in samples] == list(range(len(samples))), "samples were lost"
    assert all(isinstance(wire.parse_line(g), wire.Message) for g in got)  # none cut
    assert got[-2].startswith("[PRB ") and "reason=threshold" in got[-2], got[-3:]
    assert mega.link()["DROPPED"] == 0
    link.serial.close()


def test_status_requests_read_together_get_one_report(mega):
    link = _RawLink(mega.port)
    os.kill(mega.process.pid, signal.SIGSTOP)
    try:
        link.serial.write(wire.STATUS * 200)
    finally:
        os.kill(mega.process.pid, signal.SIGCONT)
    mega.wait_sim(0.3)
    mega.wait_link_drained()
    reports = link.serial.read(link.serial.in_waiting).count(b"<Idle|")
    assert 1 <= reports <= 8, reports  # one per loop pass that found ? waiting, not 200
    assert link.status().startswith("<Idle|")  # and the next ? is answered as ever
    link.serial.close()


def test_losing_the_heartbeat_mid_move_stops_motion(mega, bench):
    bench._command("SET", "heartbeat_ms", 500.0, timeout_s=2.0)  # the firmware's own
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


def test_a_contact_threshold_below_the_stored_one_is_refused_by_host_and_firmware(mega, bench):
    assert bench.settings["contact_threshold"] == pytest.approx(0.05)
    before = mega.where()
    with pytest.raises(ValueError, match="below the bench's contact_threshold"):
        bench.probe(ProbeSettings(contact_threshold_n=0.02))  # the host refuses first
    port = bench.port
    bench.close()
    raw = serial.Serial(port, wire.BAUD, timeout=0.3)
    raw.write(wire.frame(40, "PROBE", 1.0, 0.02, 0.1))  # and so does the firmware
    mega.wait_sim(0.3)
    assert mega.where() == before
    raw.write(wire.frame(41, "PROBE", 1.0, 0.05, 0.1))  # the stored value itself is fine
    mega.wait_sim(0.6)
    lines = raw.read(65536).decode(errors="replace").splitlines()
    raw.close()
    assert "error:3 N40 bad_value" in lines
    assert any(line.startswith("[PRB") and "depth" in line for line in lines)
    assert "ok N41" in lines
    assert mega.where()[2] == pytest.approx(before[2] - 0.1, abs=0.005)


def test_a_port_that_disappears_mid_probe_gives_a_clear_error_and_recovers(mega, bench):
    bench._command("SET", "heartbeat_ms", 500.0, timeout_s=2.0)  # the firmware's own
    bench.move_to(5.0, 5.0, 71.5)
    killer = when_below(mega, 71.3, bench._serial.close)  # the cable is pulled mid-probe
    with pytest.raises(DeviceDisconnectedError, match="was disconnected during"):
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
        with SerialBench(mega.port, connect_timeout_s=10.0) as setup:
            fast_homing(setup)  # kept in the Mega's EEPROM: the command homes in 1 s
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
    start_x = mega.where()[0]
    while mega.where()[0] == start_x:  # moving: well inside its 500 ms without a heartbeat
        time.sleep(0.01)
    raw.write(wire.ESTOP + wire.frame(201, "UNLOCK"))
    mega.wait_sim(0.5)
    first = mega.where()
    mega.wait_sim(0.3)
    lines = raw.read(4096).decode()
    raw.close()
    assert "ALARM:4 host_estop" in lines
    assert "error:5 N200 alarm" in lines
    assert mega.where() == first  # the move stayed stopped


def stop_program_address(built: Path) -> int:
    """Where avr-libc's ``__stop_program`` (``rjmp .``, after ``_exit``'s ``cli``) is in
    the ``bench.elf`` beside the harness ``built``."""
    elf = built.with_name("bench.elf")
    listing = subprocess.run(["avr-nm", str(elf)], capture_output=True, text=True, check=True)
    for line in listing.stdout.splitlines():
        fields = line.split()
        if fields[-1] == "__stop_program":
            return int(fields[0], 16)
    raise AssertionError(f"no __stop_program in {elf}")


def test_a_firmware_hung_mid_probe_is_reset_by_the_watchdog_and_stays_in_alarm(built, mega, bench):
    """A hang with the interrupts off (``cli; rjmp .``): the descent stops at once, the
    watchdog resets the Mega 1.024 s later, and the driver fails the probe at once with
    the ``watchdog`` alarm, which holds off motion until UNLOCK and HOME."""
    bench.move_to(5.0, 5.0, 73.0)
    outcome: list[Exception] = []

    def probe() -> None:
        try:
            bench.probe(ProbeSettings(seek_feed_mm_s=0.5))
        except Exception as error:
            outcome.append(error)

    worker = threading.Thread(target=probe)
    worker.start()
    while mega.where()[2] > 72.8 and worker.is_alive():
        time.sleep(0.02)
    loop_at, hung_at = mega.hang()
    assert loop_at == stop_program_address(built)
    frozen, _ = mega.steps_at()
    mega.wait_sim(0.6)
    steps, now = mega.steps_at()
    assert steps == frozen and 70 * 400 < frozen[2] < 73 * 400  # hung mid-descent: stopped
    assert mega.cpu()["HUNG"] == "1" and now - hung_at < WATCHDOG_S
    assert worker.is_alive()  # the driver is still waiting for the probe's end

    reset_at, cause = mega.wait_reset(hung_at)
    assert cause == "watchdog"
    assert reset_at - hung_at == pytest.approx(WATCHDOG_S, abs=0.01)
    worker.join(timeout=20)  # well before the probe's own timeout (150 s)
    assert not worker.is_alive() and len(outcome) == 1
    error = outcome[0]
    assert isinstance(error, AlarmError) and error.code == "watchdog", repr(error)
    assert "PROBE: the bench rebooted while running it" in str(error)
    assert "watchdog reset the firmware" in str(error) and "home()" in str(error)
    assert bench.reboots == 1
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "watchdog"
    assert "position is lost" in alarm.message
    assert mega.drivers_disabled()  # the rebooted firmware starts with the motors off
    assert not bench.homed
    assert bench.settings["home_slow"] == 10.0  # reloaded from the rebooted bench's EEPROM

    with pytest.raises(AlarmError, match="alarm 'watchdog'"):
        bench.move_to(5.0, 5.0, 74.0)
    with pytest.raises(AlarmError, match="alarm 'watchdog'"):
        bench.probe()
    with pytest.raises(AlarmError, match="alarm 'watchdog'"):
        bench.retract(75.0)
    assert mega.steps_at()[0] == frozen  # nothing moved since the hang
    bench.unlock()
    assert bench.alarm() is None
    with pytest.raises(NotHomedError):
        bench.move_to(5.0, 5.0, 74.0)  # the position was lost with the reset
    bench.home()
    bench.move_to(5.0, 5.0, 74.0)
    assert mega.where() == pytest.approx((5.0, 5.0, 74.0), abs=0.005)
    assert mega.cpu()["RESETS"] == "1"  # the watchdog is on and kept fed again


class _Terminal:
    """A host on the raw port: a ``?`` heartbeat every 0.1 s, every line kept."""

    def __init__(self, port: str) -> None:
        self.serial = serial.Serial(port, wire.BAUD, timeout=0.02)
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        buffer = b""
        beat = 0.0
        while not self._stop.is_set():
            if time.monotonic() - beat >= 0.1:
                self.serial.write(wire.STATUS)
                beat = time.monotonic()
            buffer += self.serial.read(self.serial.in_waiting or 1)
            *complete, buffer = buffer.split(b"\n")
            with self._lock:
                self.lines += [line.decode(errors="replace").rstrip("\r") for line in complete]

    def write(self, data: bytes) -> None:
        self.serial.write(data)

    def wait_for(self, line: str, timeout_s: float = 30.0) -> list[str]:
        """Every line so far, once ``line`` is among them."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if line in self.lines:
                    return list(self.lines)
            time.sleep(0.02)
        raise AssertionError(f"no {line!r} within {timeout_s} s; got {self.lines[-20:]}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.serial.close()


def test_a_main_loop_stuck_with_interrupts_on_is_stopped_by_the_heartbeat_then_reset(mega, bench):
    """``hang loop``: loop() never returns but the ISRs run on, so the step generator keeps
    the move going until the 1 kHz ISR sees the heartbeat run out (loop() no longer reads
    the host's bytes, although the host keeps sending them); then the watchdog resets the
    Mega. What the host sees, line by line, and the latched alarm over the wire."""
    bench._command("SET", "heartbeat_ms", 500.0, timeout_s=2.0)  # the firmware's own
    port = bench.port
    bench.close()
    host = _Terminal(port)
    try:
        host.write(wire.frame(300, "MOVE", 60.0, 5.0, 74.0))
        while mega.where()[0] < 10.0:
            time.sleep(0.02)
        _, hung_at = mega.hang(interrupts=True)
        (x0, _, _), _ = mega.steps_at()
        mega.wait_sim(0.2)
        (x1, _, _), t1 = mega.steps_at()
        assert t1 - hung_at < 0.4 and x1 > x0  # the step ISR runs on, loop() does not
        mega.wait_sim(0.7 - (t1 - hung_at))
        (x2, _, _), t2 = mega.steps_at()
        assert t2 - hung_at > 0.55  # past the 500 ms heartbeat
        mega.wait_sim(0.2)
        (x3, _, _), t3 = mega.steps_at()
        assert t3 - hung_at < WATCHDOG_S and mega.cpu()["RESETS"] == "0"
        assert x3 == x2  # stopped by the heartbeat, before the watchdog
        assert (x2 - x0) / 320 <= 25.0 * 0.5 + 0.1  # <= 0.5 s at 25 mm/s after the hang

        reset_at, cause = mega.wait_reset(hung_at)
        assert (cause, reset_at - hung_at) == ("watchdog", pytest.approx(WATCHDOG_S, abs=0.01))
        lines = host.wait_for("ALARM:6 watchdog")
        banner = lines.index("[MSG:bench 2.0.0 ready]")
        assert lines[banner + 1] == "ALARM:6 watchdog"
        assert "[MSG:settings reset to defaults]" not in lines  # the EEPROM kept them
        # the reboot starts with a line break: the banner never sticks to a line cut short
        cut = lines[banner - 1]  # "" or the status report being sent when the reset hit
        assert cut == "" or (cut.startswith("<") and not cut.endswith(">")), cut
        before = lines[: banner - 1]
        if before and not before[0].startswith("<"):
            before = before[1:]  # the terminal opened in the middle of the last host's report
        assert before and all(line.startswith(("<Idle|", "<Run|")) for line in before), before
        assert before[-1].startswith("<Run|")  # reports while it moved, then nothing
        assert not any("N300" in line for line in lines)  # the move never ends: no reply
        status = host.wait_for("<Alarm|MPos:0.000,0.000,0.000|F:118|H:0|A:6>")
        assert status  # the position is lost, the alarm latched

        host.write(wire.frame(301, "MOVE", 5.0, 5.0, 74.0))
        host.write(wire.frame(302, "PROBE", 1.0, 1.0, 5.0))
        host.write(wire.frame(303, "RETRACT", 79.0))
        host.wait_for("error:5 N303 alarm")
        host.write(wire.frame(304, "UNLOCK"))
        host.write(wire.frame(305, "MOVE", 5.0, 5.0, 74.0))
        lines = host.wait_for("error:7 N305 not_homed")
        replies = [line for line in lines if line.startswith(("ok", "error"))]
        assert replies == [
            "error:5 N301 alarm",
            "error:5 N302 alarm",
            "error:5 N303 alarm",
            "ok N304",
            "error:7 N305 not_homed",
        ]
        assert mega.steps_at()[0][0] == x3  # nothing moved
    finally:
        host.close()


class _RebootingFirmware(ScriptedFirmware):
    """test_serial_protocol's scripted firmware, which reboots in the middle of a MOVE."""

    def __init__(self, *, watchdog: bool) -> None:
        self.watchdog = watchdog
        self.alarm = 0
        super().__init__()

    def send(self, text: str) -> None:
        if text.startswith("<") and self.alarm:
            text = text.replace("<Idle", "<Alarm").replace("|A:0>", f"|A:{self.alarm}>")
        super().send(text)

    def _line(self, line: str) -> None:
        if " MOVE " not in line or not self.homed:
            return super()._line(line)
        self.received.append(line)
        self.homed = False
        os.write(self.master, b"<Run|MPos:12.3")  # the line the reset cut short
        if self.watchdog:  # a garbled banner, then the alarm (a board flashed by ISP)
            self.alarm = 6
            self.send("[MSG:bench 2.0.0 ready]")
            self.send("ALARM:6 watchdog")
        else:  # a stock bootloader clears the reset cause: a plain boot, no alarm
            self.send("")
            self.send("[MSG:bench 2.0.0 ready]")


@pytest.mark.parametrize("watchdog", [False, True], ids=["banner only", "alarm only"])
def test_the_driver_fails_a_command_that_a_reboot_cut_short_at_once(watchdog):
    """The command in flight when the Mega rebooted is never answered: the driver fails it
    when the boot shows (its banner, or its ALARM:6 if the banner was garbled), rather
    than at the command's timeout, and says what happened."""
    peer = _RebootingFirmware(watchdog=watchdog)
    try:
        with SerialBench(peer.path, connect_timeout_s=3.0) as bench:
            bench.home()
            assert bench.reboots == 0  # the banner of a boot the port opening caused is not one
            started = time.monotonic()
            with pytest.raises(BenchError, match="MOVE: the bench rebooted while running it") as e:
                bench.move_to(190.0, 20.0, 78.0)  # its timeout: 180 mm at 25 mm/s, 13.8 s
            assert time.monotonic() - started < 5.0
            assert bench.reboots == 1 and not bench.homed
            assert "position is lost" in str(e.value) and "home()" in str(e.value)
            alarm = bench.alarm()
            if watchdog:
                assert isinstance(e.value, AlarmError) and e.value.code == "watchdog"
                assert alarm is not None and alarm.code == "watchdog"
            else:
                assert not isinstance(e.value, AlarmError) and alarm is None
                assert "watchdog reset whose cause" in str(e.value)
            assert bench.malformed_lines == 1  # the line the reset cut short
    finally:
        peer.close()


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
    from app.bench.build import Bench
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


@pytest.mark.parametrize("stop", ["SIGINT", "SIGTERM"])
def test_serve_on_the_serial_bench_prints_the_url_and_token_and_stops_on_ctrl_c(
    built, tmp_path, stop
):
    import signal
    import sys

    mega = start_mega(built)
    exe = Path(sys.executable).with_name("delineate")
    # Ctrl-C as a terminal sends it: to a process whose SIGINT is not ignored. A suite
    # started in the background by a shell (`.ci/run &`) ignores SIGINT, and every
    # process it starts inherits that (Python then installs no KeyboardInterrupt), so
    # the disposition is put back to the default before delineate starts.
    default_sigint = "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    default_sigint += "os.execv(sys.argv[1], sys.argv[1:])"
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            default_sigint,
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
        # a serve that does not stop is made to print every thread's stack (SIGABRT)
        env={**os.environ, "PYTHONFAULTHANDLER": "1"},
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
        process.send_signal(getattr(signal, stop))
        try:
            code = process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.send_signal(signal.SIGABRT)
            _, stderr = process.communicate(timeout=30)
            pytest.fail(f"serve did not stop within 60 s of Ctrl-C; its threads:\n{stderr}")
        assert code == 0
        assert (tmp_path / "session").is_dir()
    finally:
        if process.poll() is None:
            process.kill()
        mega.process.kill()
        mega.process.wait()
