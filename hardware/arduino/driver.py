"""The real bench over USB serial: the Arduino Mega 2560 running ``firmware/``.

``SerialBench`` implements ``hardware.interfaces.Motion`` like the simulated bench, so
the worker cannot tell them apart. One reader thread parses every line the firmware
sends; commands go out one at a time with a sequence number and checksum and are
resent when the firmware reports a checksum error; a heartbeat (``?``) runs while a
motion command is in flight; ``estop()`` writes the realtime byte at once, without
waiting behind a command.

A Mega that reboots under an open connection (its watchdog reset a hung firmware, a
reset button, a power dip) announces itself with its boot banner mid-session: the
command in flight is failed at once instead of waiting for a reply that will never
come, and a watchdog reset surfaces as the latched alarm ``watchdog``.

One module because the reader thread, the command queue, the resends and the
heartbeat share one connection's state and its locks.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from hardware.arduino import protocol as wire
from hardware.arduino.sample_clock import sample_host_times
from hardware.errors import (
    AlarmError,
    BenchError,
    BenchSettingsError,
    BenchTimeoutError,
    DeviceDisconnectedError,
    DeviceMissingError,
    NotHomedError,
    OutOfWorkspaceError,
    ProtocolError,
)
from hardware.interfaces import (
    AlarmState,
    ForceListener,
    ProbeSettings,
    ProbeTrace,
    StagePosition,
    StopReason,
)

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 0.1
SOFT_MARGIN_MM = 0.5
STEP_RATE_LIMIT_HZ = 10_000.0
"""The firmware's fastest step rate on any axis: half its 20 kHz step tick, steps/s."""
MOTION_GRACE_S = 1.0
"""After its timeout, a motion command may wait this long past the last status report
that showed the axes moving (they are still on their way), s."""
MOTION_TIMEOUT_STRETCH = 4.0
"""A motion command fails after at most this many times its timeout, moving or not."""
IDLE_GRACE_S = 5.0
"""A motion command fails when, this long after it was sent, the bench still reports
Idle (not Run, Home, Probe or Hold), nothing has moved and it has not answered, s: it
never took the command (a HOME unanswered so waited its whole 4 x 60 s before)."""
STATUS_SILENCE_S = 3.0
"""A motion command fails when the bench has sent nothing that parses for this long while
the heartbeat asked for status, s: the firmware answers ``?`` on every pass of its loop
(30 heartbeats unanswered), and streams a probe's samples at 1 kHz."""
FIRMWARE_SAMPLE_RING = 128
"""Samples the firmware buffers before it must drop some (``SAMPLE_RING`` in config.h)."""
PROBE_SAMPLE_RATE_HZ = 1000.0
"""The firmware streams one force sample per millisecond of a probe's descent and dwell."""
_MOVING_STATES = frozenset({"Run", "Hold", "Home", "Probe"})
_BOOT_BANNER = re.compile(r"bench \S+ ready")  # [MSG:bench <version> ready], sent by setup()
_WATCHDOG = 6  # alarm code the firmware latches at boot after a watchdog reset
_POSITIVE_SETTINGS = frozenset(
    {f"{kind}_{axis}" for kind in ("steps", "rate", "accel", "travel") for axis in "xyz"}
    | {"force_n_per_count", "force_limit", "heartbeat_ms", "home_feed", "home_slow"}
)
"""Settings that only make sense above 0 (a 0 steps/mm makes every height NaN)."""
_ALARM_HINTS = {
    "watchdog": "the bench's watchdog reset the firmware (it hung for over 1 s): motion "
    "stopped and the position is lost; unlock() and home() before moving",
}

_REASONS = {
    "threshold": StopReason.THRESHOLD,
    "depth_limit": StopReason.DEPTH_LIMIT,
    "soft_limit": StopReason.SOFT_LIMIT,
    "force_limit": StopReason.FORCE_LIMIT,
    "aborted": StopReason.ABORTED,
}


@dataclass
class _Pending:
    seq: int
    name: str = ""
    max_samples: int = 0
    """A PROBE's most samples (its longest descent and dwell at 1 kHz); 0: none expected."""
    done: threading.Event = field(default_factory=threading.Event)
    reply: wire.Ok | wire.Error | None = None
    collected: list[wire.Message] = field(default_factory=list)
    samples: list[tuple[float, wire.Sample]] = field(default_factory=list)
    last_count: int = -1  # the last accepted sample's counter, unwrapped
    stray_samples: int = 0
    stray_replies: list[str] = field(default_factory=list)
    malformed: list[str] = field(default_factory=list)
    disconnected: bool = False
    rebooted: bool = False
    runaway: bool = False


class _ChecksumRefused(ProtocolError):
    """The bench refused a frame's check every time it was sent."""


@dataclass(frozen=True)
class _ProbeRun:
    samples: list[tuple[float, wire.Sample]]
    end: wire.ProbeEnd


def _alarm_state(code: str, received_s: float) -> AlarmState:
    return AlarmState(code, _ALARM_HINTS.get(code, f"bench alarm {code}"), received_s)


def list_serial_ports() -> list[dict[str, str]]:
    """Serial ports on this machine: ``device``, ``description``, ``hwid``."""
    from serial.tools import list_ports

    return [
        {"device": p.device, "description": p.description or "", "hwid": p.hwid or ""}
        for p in sorted(list_ports.comports(), key=lambda p: p.device)
    ]


def reachable_rate_mm_s(settings: Mapping[str, float], axis: str, default: float = 5.0) -> float:
    """The speed a move along ``axis`` (``x``, ``y`` or ``z``) really reaches, mm/s: the
    firmware's ``rate_<axis>`` setting, capped by its step-rate limit at ``steps_<axis>``
    steps/mm (e.g. 31.25 mm/s on X at 320 steps/mm, whatever the rate setting says)."""
    rate = float(settings.get(f"rate_{axis}", default))
    steps_per_mm = float(settings.get(f"steps_{axis}", 0.0))
    return min(rate, STEP_RATE_LIMIT_HZ / steps_per_mm) if steps_per_mm > 0 else rate


class SerialBench:
    """The bench firmware behind a serial port (implements ``Motion``)."""

    def __init__(
        self,
        port: str,
        *,
        baud: int = wire.BAUD,
        connect_timeout_s: float = 8.0,
        clock: Callable[[], float] = time.monotonic,
        status_silence_s: float = STATUS_SILENCE_S,
    ) -> None:
        """``status_silence_s``: how long a motion command waits without a line from the
        bench before it gives the link up, s (``STATUS_SILENCE_S``; longer for a bench
        that runs behind real time, as the firmware does under a loaded simulator)."""
        if not status_silence_s > 0:
            raise ValueError(f"status_silence_s must be > 0 s, got {status_silence_s}")
        self.port = port
        self.baud = baud
        self.connect_timeout_s = connect_timeout_s
        self.status_silence_s = float(status_silence_s)
        self.clock = clock
        self.malformed_lines = 0
        self.stray_samples = 0
        """Sample lines that belonged to no PROBE in flight, or broke its counter's rise."""
        self.reboots = 0
        """Reboots of the bench seen mid-session (its boot banner after the handshake)."""
        self.firmware_version = ""
        self.settings: dict[str, float] = {}
        self._serial = None
        self._reader: threading.Thread | None = None
        self._write_lock = threading.Lock()
        self._command_lock = threading.RLock()  # re-entered to reload settings after a reboot
        self._pending: _Pending | None = None
        self._force_listener: ForceListener | None = None
        self._seq = 0
        self._status: wire.Status | None = None
        self._status_event = threading.Event()
        self._moved_s = -math.inf  # time.monotonic() of the last report with a new position
        self._idle_from = math.inf  # since when every status report has said Idle
        self._status_s = -math.inf  # time.monotonic() of the last status report
        self._heard_s = -math.inf  # time.monotonic() of the last line that parsed
        self._held_s = 0.0  # seconds the bench has reported a feed hold, in all
        self._alarm: AlarmState | None = None
        self._connected = False
        self._closing = False
        self._session = False  # handshake done: a boot banner from now on is a reboot
        self._booting = False  # a boot banner was the last line (its ALARM:6 may follow)
        self._heartbeat_stop = threading.Event()
        self._connect()

    # -- connection ----------------------------------------------------------------------

    def _connect(self) -> None:
        import serial

        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=0.05, write_timeout=2.0)
        except (serial.SerialException, OSError) as error:
            raise DeviceMissingError(
                f"cannot open the bench on {self.port}: {error}. Check the USB cable; "
                "`delineate devices` lists the serial ports"
            ) from None
        self._connected = True
        self._closing = False
        self._session = False
        self._reader = threading.Thread(target=self._read_loop, name="bench-serial", daemon=True)
        self._reader.start()
        self._handshake()
        self._session = True  # the banner of the boot that opening the port caused is past
        self._load_settings()
        self._refresh_status()

    def _handshake(self) -> None:
        # The Mega resets when the port opens and its banner may be lost: ask until it answers.
        deadline = time.monotonic() + self.connect_timeout_s
        last: Exception | None = None
        refusals = 0
        while time.monotonic() < deadline:
            try:
                messages = self._command("VER", timeout_s=0.6, retries=1)
            except _ChecksumRefused as error:
                last = error
                refusals += 1
                if refusals >= 2:  # a firmware that refuses every frame: an older protocol?
                    self._refuse_legacy_firmware()
                continue
            except (TimeoutError, ProtocolError) as error:
                last = error
                continue
            versions = [m for m in messages if isinstance(m, wire.Version)]
            if not versions:
                raise ProtocolError("the bench answered VER without a version line")
            if versions[0].protocol != wire.PROTOCOL_VERSION:
                raise ProtocolError(
                    f"bench firmware speaks protocol {versions[0].protocol}, this host "
                    f"speaks {wire.PROTOCOL_VERSION}: flash the firmware of this version "
                    "(make -C firmware upload PORT=...)"
                )
            self.firmware_version = versions[0].firmware
            return
        self.close()
        raise DeviceMissingError(
            f"no bench firmware answered on {self.port} within {self.connect_timeout_s:g} s "
            f"({last}); is it flashed (make -C firmware upload) and is the baud {self.baud}?"
        )

    def _refuse_legacy_firmware(self) -> None:
        """Ask ``VER`` as protocol 1 framed it; a firmware that answers is named and refused
        (``ProtocolError``). Returns when none answers (the refusals were line noise)."""
        self._seq = (self._seq + 1) % 65536
        pending = _Pending(self._seq, "VER")
        self._pending = pending
        try:
            self._write(wire.legacy_version_query(pending.seq))
            pending.done.wait(0.6)
        finally:
            self._pending = None
        for message in pending.collected:
            if isinstance(message, wire.Version) and message.protocol != wire.PROTOCOL_VERSION:
                self.close()
                raise ProtocolError(
                    f"the bench on {self.port} runs firmware {message.firmware}, which speaks "
                    f"protocol {message.protocol}: its frames are checked by an XOR that misses "
                    f"swapped digits, and this host speaks protocol {wire.PROTOCOL_VERSION} "
                    "(CRC-32). Flash the firmware of this version (make -C firmware upload "
                    "PORT=...)"
                )

    def _load_settings(self) -> None:
        messages = self._command("SETTINGS", timeout_s=2.0)
        settings = {m.name: m.value for m in messages if isinstance(m, wire.Setting)}
        missing = {"steps_z", "force_n_per_count", "travel_z", "home_pulloff"} - set(settings)
        if missing:
            raise ProtocolError(f"bench settings lack {', '.join(sorted(missing))}")
        unusable = [
            f"{name}={value:g}"
            for name, value in sorted(settings.items())
            if name in _POSITIVE_SETTINGS and not (math.isfinite(value) and value > 0)
        ]
        if unusable:
            raise BenchSettingsError(
                f"the bench on {self.port} has settings it cannot move with: "
                f"{', '.join(unusable)} (each must be a number above 0). Set them with "
                "`SET <name> <value>` from a serial terminal, or `DEFAULTS`; nothing was moved"
            )
        self.settings = settings

    def reconnect(self) -> None:
        """Close and reopen the port (after it went away); the bench keeps its alarm state.

        A motion still running from before the loss (the firmware's heartbeat had not yet
        run out, and this connection's traffic would keep it alive) has lost its owner: it
        is E-stopped, so the bench is left with a latched alarm rather than moving.
        """
        self.close()
        self._connect()
        status = self._status
        if status is not None and status.state in _MOVING_STATES:
            log.warning(
                "the bench on %s was still in %s from the lost connection: E-stopping it",
                self.port,
                status.state,
            )
            self.estop()
            deadline = time.monotonic() + 2.0
            while self._refresh_status().state in _MOVING_STATES:
                if time.monotonic() > deadline:
                    raise BenchError(f"the bench on {self.port} did not stop after an E-stop")
                time.sleep(0.02)

    def close(self) -> None:
        """Stop the reader thread and close the port."""
        self._closing = True
        self._heartbeat_stop.set()
        serial_port = self._serial
        if serial_port is not None:
            try:
                serial_port.close()
            except OSError:
                pass
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        self._connected = False

    def __enter__(self) -> SerialBench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reading ---------------------------------------------------------------------------

    def _read_loop(self) -> None:
        import serial

        buffer = b""
        port = self._serial
        assert port is not None
        while not self._closing:
            try:
                chunk = port.read(port.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError, AttributeError):
                if not self._closing:
                    log.error("bench serial port %s went away", self.port)
                self._lost()
                return
            if not chunk:
                continue
            buffer += chunk
            while b"\n" in buffer:
                raw, buffer = buffer.split(b"\n", 1)
                self._dispatch(raw.decode("ascii", errors="replace"), self.clock())

    def _rebooted(self) -> None:
        """The bench booted while this session was open: fail the command in flight."""
        if not self._session:
            return  # the boot that opening the port caused (the handshake waits it out)
        self.reboots += 1
        log.error(
            "the bench on %s rebooted mid-session: motion stopped and the position is lost",
            self.port,
        )
        pending = self._pending
        if pending is not None:
            pending.rebooted = True
            pending.done.set()

    def _lost(self) -> None:
        self._connected = False
        pending = self._pending
        if pending is not None:
            pending.disconnected = True
            pending.done.set()
        self._status_event.set()

    def _dispatch(self, line: str, received_s: float) -> None:
        if not line.strip():
            return
        try:
            message = wire.parse_line(line)
        except ProtocolError as error:
            self.malformed_lines += 1
            log.warning("%s", error)
            pending = self._pending
            if pending is not None:
                pending.malformed.append(line[:60])
            return
        self._heard_s = time.monotonic()
        pending = self._pending
        booting, self._booting = self._booting, False
        if isinstance(message, wire.Sample):
            self._take_sample(pending, received_s, message)
            return
        if isinstance(message, wire.Status):
            now = time.monotonic()
            if self._status is not None and self._status.state == "Hold":
                self._held_s += now - self._status_s
            moved = self._status is not None and message.position_mm != self._status.position_mm
            if moved or message.state == "Hold":  # a hold is the operator's pause
                self._moved_s = now
            if message.state != "Idle":
                self._idle_from = math.inf
            elif self._idle_from == math.inf:
                self._idle_from = now
            self._status, self._status_s = message, now
            if message.alarm == 0:
                self._alarm = None
            else:
                name = wire.ALARMS.get(message.alarm, str(message.alarm))
                if self._alarm is None or self._alarm.code != name:
                    self._alarm = _alarm_state(name, received_s)
            self._status_event.set()
            return
        if isinstance(message, wire.Alarm):
            name = wire.ALARMS.get(message.code, message.text)
            self._alarm = _alarm_state(name, received_s)
            log.warning("bench alarm %s: %s", name, self._alarm.message)
            if message.code == _WATCHDOG and not booting:
                self._rebooted()  # only sent at boot: its banner was lost or garbled
            return
        if isinstance(message, wire.Info):
            log.info("bench: %s", message.text)
            if _BOOT_BANNER.fullmatch(message.text):
                self._rebooted()
                booting = True
            self._booting = booting  # the boot's other [MSG:...] lines come before its alarm
            return
        if isinstance(message, (wire.Ok, wire.Error)):
            if pending is None:
                log.warning("reply %r with no command waiting", line)
                return
            if message.seq is not None and message.seq != pending.seq:
                log.warning("reply %r to another command (waiting for N%d)", line, pending.seq)
                pending.stray_replies.append(line[:60])
                return
            pending.reply = message
            pending.done.set()
            return
        if pending is not None:
            pending.collected.append(message)

    def _take_sample(
        self, pending: _Pending | None, received_s: float, sample: wire.Sample
    ) -> None:
        """Keep a force sample for the PROBE in flight, if it belongs to it: its counter
        must rise (from near 0: the firmware counts from 0 at each PROBE). Others are
        strays (a PROBE that ended before, line noise) and are counted, not kept."""
        if pending is None or pending.name != "PROBE":
            self.stray_samples += 1
            return
        if pending.last_count < 0:
            count = sample.seq if sample.seq < FIRMWARE_SAMPLE_RING else -1
        else:
            step = (sample.seq - pending.last_count) % 65536
            count = pending.last_count + step if 0 < step < 32768 else -1
        if count < 0:
            pending.stray_samples += 1
            self.stray_samples += 1
            return
        pending.last_count = count
        pending.samples.append((received_s, sample))
        self._report_sample(pending, received_s, sample)
        self._moved_s = received_s  # a probe's stream is its progress, dwell included
        if len(pending.samples) > pending.max_samples:
            pending.runaway = True
            pending.done.set()

    # -- writing ---------------------------------------------------------------------------

    def _write(self, data: bytes) -> None:
        import serial

        if not self._connected or self._serial is None:
            raise DeviceDisconnectedError(
                f"the bench on {self.port} is disconnected: check its USB cable and power, "
                "then start again (the console: restart it; Python: SerialBench.reconnect())"
            )
        with self._write_lock:
            try:
                self._serial.write(data)
                self._serial.flush()
            except (serial.SerialException, OSError, TypeError, AttributeError) as error:
                # (pyserial raises the last two when the port was closed under the write)
                self._lost()
                raise DeviceDisconnectedError(f"writing to {self.port} failed: {error}") from None

    def _heartbeat(self) -> None:
        while not self._heartbeat_stop.wait(HEARTBEAT_PERIOD_S):
            try:
                self._write(wire.STATUS)
            except DeviceDisconnectedError:
                return

    def _command(
        self,
        name: str,
        *args: float | str,
        timeout_s: float,
        motion: bool = False,
        retries: int = 3,
        samples: list[tuple[float, wire.Sample]] | None = None,
        sink: list[wire.Message] | None = None,
        max_samples: int = 0,
    ) -> list[wire.Message]:
        """Send one command and wait for its ``ok``; returns the lines it produced.

        Every way the link can fail ends in a ``BenchError`` that says what was seen:
        ``BenchTimeoutError`` when no reply came within the command's bound (``timeout_s``,
        stretched while a motion's axes are seen moving), when a motion's heartbeat went
        unanswered for ``STATUS_SILENCE_S``, or when a ``PROBE`` streamed more than
        ``max_samples``; a motion command given up on is E-stopped, so that the bench does
        not go on moving unwatched.
        """
        with self._command_lock:
            heartbeat: threading.Thread | None = None
            try:
                for attempt in range(retries):
                    self._seq = (self._seq + 1) % 65536
                    pending = _Pending(self._seq, name, max_samples)
                    self._pending = pending
                    if motion and heartbeat is None:
                        self._heartbeat_stop.clear()
                        heartbeat = threading.Thread(target=self._heartbeat, daemon=True)
                        heartbeat.start()
                    self._write(wire.frame(pending.seq, name, *args))
                    sent_s = time.monotonic()
                    outcome = self._await_reply(pending, timeout_s, motion)
                    if pending.disconnected:
                        raise DeviceDisconnectedError(
                            f"the bench on {self.port} was disconnected during {name} (its "
                            "USB cable or its power); recorded data is kept. Reconnect it, "
                            "then unlock and home before going on"
                        )
                    if pending.rebooted:
                        raise self._reboot_error(name)
                    if outcome != "replied":
                        raise self._link_fault(name, pending, outcome, timeout_s, sent_s, motion)
                    if samples is not None:
                        samples.extend(pending.samples)
                    if sink is not None:
                        sink.extend(pending.collected)
                    reply = pending.reply
                    if isinstance(reply, wire.Error) and reply.code == 1 and attempt + 1 < retries:
                        log.warning("checksum error on %s, resending", name)
                        continue
                    if isinstance(reply, wire.Error):
                        raise self._error(name, reply, pending.collected)
                    return pending.collected
                raise ProtocolError(f"{name} was refused {retries} times")
            finally:
                self._pending = None
                if heartbeat is not None:
                    self._heartbeat_stop.set()
                    heartbeat.join(timeout=1.0)

    def _await_reply(self, pending: _Pending, timeout_s: float, motion: bool) -> str:
        """Wait for ``pending``'s reply: ``timeout_s``, and for a motion command also while
        the heartbeat's status reports show the axes still moving, or a probe's samples
        still stream (a slower bench than its settings promise, or a simulated Mega behind
        real time), up to ``MOTION_TIMEOUT_STRETCH`` times ``timeout_s``. Time the bench
        spends in a feed hold (``stop()`` until ``resume()``) does not count: a motion
        waits as long as the operator holds it.

        Returns ``"replied"`` (or the reader's verdict: a disconnect, a reboot), or why it
        gave up: ``"timeout"``, ``"silent"`` (a motion whose heartbeat went unanswered)
        or ``"runaway"`` (a probe that streamed past its longest run)."""
        start = time.monotonic()
        held_before = self._held_s
        deadline = start + timeout_s
        while True:
            wait = max(0.0, deadline - time.monotonic())
            if motion:
                wait = min(wait, 0.25)  # look at the heartbeat's answers as they come
            if pending.done.wait(wait):
                return "runaway" if pending.runaway else "replied"
            now = time.monotonic()
            if motion and now - max(self._heard_s, start) > self.status_silence_s:
                return "silent"
            idle_s = now - max(self._idle_from, start)
            # it answers status, says Idle and never took the command: a long bound (a
            # HOME's minutes) is cut short; a short one is its own answer, soon enough
            if (
                motion
                and timeout_s > 2 * IDLE_GRACE_S
                and self._moved_s < start
                and idle_s > IDLE_GRACE_S
            ):
                return "idle"
            if now < deadline:
                continue
            limit = start + timeout_s * MOTION_TIMEOUT_STRETCH + (self._held_s - held_before)
            if not motion or now >= limit or now - self._moved_s > MOTION_GRACE_S:
                return "timeout"
            deadline = min(self._moved_s + MOTION_GRACE_S, limit)

    def _link_fault(
        self,
        name: str,
        pending: _Pending,
        outcome: str,
        timeout_s: float,
        sent_s: float,
        motion: bool,
    ) -> BenchError:
        """The error for a command the link failed: what was (not) seen, and what to do."""
        waited_s = time.monotonic() - sent_s
        stopped = ""
        if motion:
            try:
                self._write(wire.ESTOP)
                stopped = " It was E-stopped so that it does not go on moving unwatched."
            except DeviceDisconnectedError:
                stopped = " It could not be E-stopped: the port is gone."
        seen = []
        if pending.stray_replies:
            seen.append(
                f"{len(pending.stray_replies)} reply(s) to another command "
                f"({pending.stray_replies[-1]!r} while N{pending.seq} waited)"
            )
        if pending.malformed:
            seen.append(
                f"{len(pending.malformed)} line(s) that did not parse (last: "
                f"{pending.malformed[-1]!r})"
            )
        if pending.stray_samples:
            seen.append(f"{pending.stray_samples} sample line(s) out of sequence")
        what = "; it sent " + " and ".join(seen) if seen else ""
        advice = (
            " The link is corrupting lines: check the USB cable and its shielding, then "
            "unlock and home."
            if pending.malformed or pending.stray_replies
            else " Check that the bench is powered and its firmware runs (its USB cable, "
            "`delineate devices`), then unlock and home."
        )
        if outcome == "silent":
            return BenchTimeoutError(
                f"{name}: the bench on {self.port} stopped answering status requests (not a "
                f"line for {self.status_silence_s:g} s, after {waited_s:.1f} s of {name}){what}."
                + stopped
                + advice
            )
        if outcome == "idle":
            return BenchTimeoutError(
                f"{name}: the bench on {self.port} never answered it and has reported Idle "
                f"for {IDLE_GRACE_S:g} s since it was sent (after {waited_s:.1f} s){what}: "
                "it did not take the command." + stopped + advice
            )
        if outcome == "runaway":
            return BenchTimeoutError(
                f"{name}: the bench kept streaming force samples past the longest this probe "
                f"can run ({pending.max_samples} samples, {waited_s:.1f} s): its firmware did "
                "not end the probe." + stopped + " Power-cycle the bench and home it."
            )
        moving = (
            f" (waited {waited_s:.1f} s while its axes moved)" if waited_s > timeout_s + 0.5 else ""
        )
        return BenchTimeoutError(
            f"{name}: the bench on {self.port} did not answer within {timeout_s:.1f} s"
            f"{moving}{what}." + stopped + advice
        )

    def _reboot_error(self, name: str) -> BenchError:
        """The error for a command cut short by a reboot, after catching up with the bench:
        its latched alarm (a fresh status) and its settings (reloaded from its EEPROM)."""
        self._pending = None
        try:
            self._refresh_status()
            self._load_settings()
        except (BenchError, TimeoutError) as error:
            log.warning("could not query the bench after its reboot: %s", error)
        alarm = self._alarm
        if alarm is not None and alarm.code == "watchdog":
            return AlarmError(
                f"{name}: the bench rebooted while running it: {alarm.message}", code="watchdog"
            )
        return BenchError(
            f"{name}: the bench rebooted while running it and latched no alarm (a reset, a "
            "power dip, or a watchdog reset whose cause the Mega's bootloader cleared: see "
            "docs/HARDWARE.md): motion stopped and the position is lost; home() before moving"
        )

    def _error(self, name: str, reply: wire.Error, collected: list[wire.Message]) -> Exception:
        text = wire.ERRORS.get(reply.code, reply.text)
        if reply.code == 1:
            return _ChecksumRefused(
                f"{name}: the bench refused the frame's check every time it was sent: the "
                "link corrupts lines (check the USB cable), or the firmware speaks another "
                "protocol version"
            )
        if reply.code == 4:
            return OutOfWorkspaceError(
                f"{name}: target outside the bench's soft limits; nothing was moved"
            )
        if reply.code in (5, 10):
            self._refresh_status()
            code = self._alarm.code if self._alarm else text
            hint = (
                "release the E-stop, then unlock()" if reply.code == 10 else "unlock() and home()"
            )
            return AlarmError(f"{name}: the bench is in alarm '{code}'; {hint}", code=code)
        if reply.code == 7:
            return NotHomedError(f"{name}: the stage is not homed: run home() first")
        if reply.code == 11:
            return BenchError("homing failed: a limit switch was not found within the travel")
        if reply.code == 6:
            return BenchError(f"{name}: the bench is busy with another motion command")
        return ProtocolError(f"{name} refused by the bench: error {reply.code} ({text})")

    # -- state -----------------------------------------------------------------------------

    def _refresh_status(self, timeout_s: float = 1.5) -> wire.Status:
        self._status_event.clear()
        self._write(wire.STATUS)
        if not self._status_event.wait(timeout_s) or self._status is None:
            if not self._connected:
                raise DeviceDisconnectedError(f"the bench on {self.port} is disconnected")
            raise BenchTimeoutError(
                f"no status report from the bench on {self.port} within {timeout_s:g} s of "
                f"asking (it answers within a millisecond when its firmware runs; "
                f"{self.malformed_lines} unparsable line(s) so far). Check that it is powered "
                "and its USB cable is in"
            )
        return self._status

    def position(self) -> StagePosition:
        """Current tool position, stage frame, mm (from a fresh status report)."""
        x, y, z = self._refresh_status().position_mm
        return StagePosition(x, y, z)

    def alarm(self) -> AlarmState | None:
        """The latched alarm, or ``None``."""
        self._refresh_status()
        return self._alarm

    @property
    def homed(self) -> bool:
        """Whether the firmware reports the stage homed."""
        return self._refresh_status().homed

    @property
    def safe_z_mm(self) -> float:
        """Travel height: the top of Z less the homing pull-off, mm."""
        return self.settings["travel_z"] - self.settings["home_pulloff"]

    @property
    def connected(self) -> bool:
        """Whether the port is open and the reader alive."""
        return self._connected

    # -- motion ----------------------------------------------------------------------------

    def home(self) -> None:
        """Home Z, X, Y on their switches (clears an alarm on success). A tool left
        pressing into the sample (a force-limit stop) is lifted out first: the firmware's
        Z seek is a pure lift-off."""
        self._command("HOME", timeout_s=self._home_timeout(), motion=True)
        self._alarm = None

    def _home_timeout(self) -> float:
        """The longest HOME can take from here at the bench's homing settings, s: on
        each axis a seek to its switch at ``home_feed`` (the distance left to it, plus
        two pull-offs and a quarter of the travel, on a homed stage; 1.5 times its
        travel, the firmware's own limit, on one that is not), two pull-offs at
        ``home_feed`` and a slow re-approach over two pull-offs at ``home_slow``; plus a
        half and 3 s."""
        feed = self.settings.get("home_feed", 5.0)
        slow = self.settings.get("home_slow", 1.0)
        pulloff = self.settings.get("home_pulloff", 2.0)
        try:
            status = self._refresh_status()
        except BenchTimeoutError:
            status = None
        total = 0.0
        for k, axis in enumerate("xyz"):
            travel = self.settings.get(f"travel_{axis}", 200.0)
            seek = 1.5 * travel
            if status is not None and status.homed:
                at = status.position_mm[k]
                left = travel - at if axis == "z" else at  # Z homes up, X and Y to 0
                # the position is the firmware's belief: steps lost to a stall or a stage
                # pushed by hand leave it off, so a quarter of the travel is kept in hand
                seek = min(seek, max(left, 0.0) + 2 * pulloff + 0.25 * travel)
            total += seek / feed + 2 * pulloff / feed + 2 * pulloff / slow
        return total * 1.5 + 3.0

    def relieve(self) -> StagePosition:
        """Lift the tool straight up out of whatever it presses into, in any state (a
        latched alarm stays latched): at the homing slow rate until the force is off the
        sensor, then one homing pull-off more, or to the top. Never moves down."""
        travel = self.settings.get("travel_z", 80.0)
        slow = self.settings.get("home_slow", 1.0)
        pulloff = self.settings.get("home_pulloff", 2.0)
        self._command("RELIEVE", timeout_s=(1.5 * travel + pulloff) / slow * 1.5 + 3.0, motion=True)
        return self.position()

    def _move_timeout(self, target: tuple[float, float, float], feed: float | None = None) -> float:
        here = self._status.position_mm if self._status else (0.0, 0.0, 0.0)
        worst = 0.0
        for axis, (a, b) in enumerate(zip(here, target)):
            rate = reachable_rate_mm_s(self.settings, "xyz"[axis])
            if feed:
                rate = min(rate, feed)
            worst = max(worst, abs(b - a) / rate)
        return worst * 1.5 + 3.0

    def move_to(self, x_mm: float, y_mm: float, z_mm: float | None = None) -> StagePosition:
        """Absolute move, mm; ``OutOfWorkspaceError`` (nothing moved) outside the soft limits."""
        for name, value in (("X", x_mm), ("Y", y_mm), ("Z", z_mm)):
            if value is not None and not math.isfinite(value):
                raise OutOfWorkspaceError(f"target {name}={value} mm is not a finite number")
        here = self.position()
        z = here.z_mm if z_mm is None else z_mm
        self._check_in_travel(x_mm, y_mm, z)
        self._command(
            "MOVE", x_mm, y_mm, z, timeout_s=self._move_timeout((x_mm, y_mm, z)), motion=True
        )
        return self.position()

    def _check_in_travel(self, x_mm: float, y_mm: float, z_mm: float) -> None:
        """Refuse, before sending, a target the firmware's soft limits would refuse."""
        lows = (SOFT_MARGIN_MM, SOFT_MARGIN_MM, 0.0)
        highs = (
            self.settings.get("travel_x", 200.0),
            self.settings.get("travel_y", 200.0),
            self.settings.get("travel_z", 80.0) - SOFT_MARGIN_MM,
        )
        for axis, value, low, high in zip("XYZ", (x_mm, y_mm, z_mm), lows, highs):
            if not low <= value <= high:
                raise OutOfWorkspaceError(
                    f"target {axis}={value:g} mm is outside the bench's soft limits "
                    f"({low:g}–{high:g} mm); nothing was moved"
                )

    def retract(self, z_mm: float | None = None) -> StagePosition:
        """Lift the tool to ``z_mm`` (default: the safe height)."""
        here = self.position()
        target = self.safe_z_mm if z_mm is None else z_mm
        if not math.isfinite(target):
            raise OutOfWorkspaceError(f"retract height {target} mm is not a finite number")
        timeout = self._move_timeout((here.x_mm, here.y_mm, target))
        self._command("RETRACT", target, timeout_s=timeout, motion=True)
        return self.position()

    def stop(self) -> None:
        """Feed hold: a probe ends ``aborted``; a move decelerates and holds (``resume()``)."""
        self._write(wire.FEED_HOLD)

    def resume(self) -> None:
        """Continue a held move."""
        self._write(wire.RESUME)

    def estop(self) -> None:
        """Stop stepping at once and latch ``host_estop``; bypasses any command in flight."""
        self._write(wire.ESTOP)

    def unlock(self) -> None:
        """Clear the latched alarm (refused while the E-stop input is active)."""
        self._command("UNLOCK", timeout_s=2.0)
        self._alarm = None

    # -- probing ---------------------------------------------------------------------------

    def _run_probe(self, feed: float, threshold: float, depth: float, dwell: float) -> _ProbeRun:
        """One ``PROBE`` (feed mm/s, threshold N, depth mm, dwell s): its samples and end."""
        rate_z = self.settings.get("rate_z", 10.0)
        travel_z = self.settings.get("travel_z", 80.0)
        for what, value, ok in (
            ("feed", feed, 0 < feed <= rate_z),
            ("depth", depth, 0 < depth <= travel_z),
            ("dwell", dwell, 0 <= dwell <= 10.0),
        ):
            if not ok:
                raise ValueError(
                    f"probe {what} {value:g} is outside what the bench accepts (feed up to "
                    f"rate_z={rate_z:g} mm/s, depth up to travel_z={travel_z:g} mm, dwell up "
                    "to 10 s); nothing was moved"
                )
        samples: list[tuple[float, wire.Sample]] = []
        messages: list[wire.Message] = []
        longest_s = depth / feed + dwell
        timeout = longest_s + 5.0
        try:
            self._command(
                "PROBE",
                feed,
                threshold,
                depth,
                dwell,
                timeout_s=timeout,
                motion=True,
                samples=samples,
                sink=messages,
                # the descent and dwell at 1 kHz, a fifth more and a second: counted in the
                # firmware's own time, so a slow host or simulator needs no more
                max_samples=int(longest_s * PROBE_SAMPLE_RATE_HZ * 1.2) + 1000,
            )
        except AlarmError:
            # A probe that tripped the force limit (or was aborted) still reports its samples.
            if not any(isinstance(m, wire.ProbeEnd) for m in messages):
                raise
        ends = [m for m in messages if isinstance(m, wire.ProbeEnd)]
        if not ends:
            raise ProtocolError("the bench ended PROBE without a [PRB ...] line")
        end = ends[0]
        if len(samples) > end.n:
            raise ProtocolError(
                f"the bench says it streamed {end.n} samples for the probe, and "
                f"{len(samples)} arrived: the extra sample lines are not the probe's; its "
                "trace is not trusted. Check the USB cable"
            )
        return _ProbeRun(samples, end)

    def set_force_listener(self, listener: ForceListener | None) -> None:
        """Report each streamed descent sample to ``listener`` as it arrives."""
        self._force_listener = listener

    def _report_sample(self, pending: _Pending, received_s: float, sample: wire.Sample) -> None:
        """Live force for the console, tared on the descent's first sample (the tool is
        in the air then; the stored trace uses the firmware's own tare)."""
        listener = self._force_listener
        if listener is None:
            return
        try:
            tare = pending.samples[0][1].adc
            force = (sample.adc - tare) * float(self.settings["force_n_per_count"])
            z = sample.z_steps / float(self.settings["steps_z"])
            listener(np.array([received_s]), np.array([z]), np.array([force]))
        except Exception:  # a display aid must never break the reader
            log.exception("the force listener failed")

    def probe(self, settings: ProbeSettings | None = None) -> ProbeTrace:
        """Guarded probe at the current (x, y): seek, back off, recorded descent (as the sim)."""
        settings = settings or ProbeSettings()
        force_limit = self.settings.get("force_limit", 4.5)
        floor = self.settings.get("contact_threshold", 0.0)  # the firmware refuses less
        settings.validate(force_limit_n=force_limit, contact_floor_n=floor)
        here = self.position()
        if settings.start_height_mm is not None:
            here = self.move_to(here.x_mm, here.y_mm, settings.start_height_mm)
        seek = self._run_probe(
            settings.seek_feed_mm_s, settings.contact_threshold_n, max(here.z_mm, 0.01), 0.0
        )
        if seek.end.reason != "threshold":
            reason = _REASONS[seek.end.reason]
            if reason in (StopReason.DEPTH_LIMIT, StopReason.SOFT_LIMIT):
                reason = StopReason.NO_CONTACT
            return self._trace(seek, settings, here, reason_override=reason)
        z_contact = seek.end.z_mm
        top = self.settings["travel_z"] - SOFT_MARGIN_MM
        start = min(z_contact + settings.backoff_mm, top)
        self._command("RETRACT", start, timeout_s=10.0, motion=True)
        run = self._run_probe(
            settings.feed_mm_s,
            settings.force_threshold_n,
            (start - z_contact) + settings.depth_limit_mm,
            settings.dwell_s,
        )
        return self._trace(run, settings, here)

    def _trace(
        self,
        run: _ProbeRun,
        settings: ProbeSettings,
        at: StagePosition,
        reason_override: StopReason | None = None,
    ) -> ProbeTrace:
        npc = self.settings["force_n_per_count"]
        steps = self.settings["steps_z"]
        if not run.samples:
            raise ProtocolError("the bench streamed no samples for the probe")
        seqs = _unwrapped_sequence([s.seq for _, s in run.samples])
        stop = _stop_count(seqs, run.end.stop_seq)
        # the stop sample may be lost with the few after it, never more than a full ring
        if not 0 <= stop <= int(seqs[-1]) + FIRMWARE_SAMPLE_RING:
            raise ProtocolError(
                f"the probe's end names sample {run.end.stop_seq} as where the descent "
                f"stopped, outside the samples streamed (counters {int(seqs[0])}–"
                f"{int(seqs[-1])}): the trace is not trusted. Check the USB cable"
            )
        stop_index = max(int(np.searchsorted(seqs, stop, side="right")) - 1, 0)
        dropped = max(int(seqs[-1]), stop) + 1 - seqs.size  # counted from 0 at each PROBE
        t_us = np.unwrap(
            np.array([s.t_us for _, s in run.samples], dtype=np.float64), period=2.0**32
        )
        arrivals = np.array([received for received, _ in run.samples], dtype=np.float64)
        time_s, clock_rate = sample_host_times(t_us / 1e6, arrivals)
        tool_z = np.array([s.z_steps for _, s in run.samples], dtype=np.float64) / steps
        adc = np.array([s.adc for _, s in run.samples], dtype=np.int32)
        force = (adc - run.end.tare).astype(np.float64) * npc
        contact = np.flatnonzero(force[: stop_index + 1] >= settings.contact_threshold_n)
        contact_index = int(contact[0]) if contact.size else None
        reason = reason_override or _REASONS[run.end.reason]
        if reason == StopReason.DEPTH_LIMIT and contact_index is None:
            reason = StopReason.NO_CONTACT
        return ProbeTrace(
            x_mm=at.x_mm,
            y_mm=at.y_mm,
            time_s=time_s,
            tool_z_mm=tool_z,
            force_n=force,
            adc_counts=adc,
            contact_index=contact_index,
            stop_index=stop_index,
            stop_reason=reason,
            settings=settings,
            meta={
                "newtons_per_count": npc,
                "tare_counts": float(run.end.tare),
                "sample_rate_hz": 1000.0,
                "z_steps_per_mm": steps,
                "dropped_samples": float(dropped),
                "firmware_t0_s": float(t_us[0] / 1e6),
                "clock_rate": clock_rate,
                "bench": "serial",
                "firmware": self.firmware_version,
            },
        )


def _unwrapped_sequence(wrapped: list[int]) -> np.ndarray:
    """The firmware's 16-bit sample counters, shape (n,), made monotonic: a counter that
    wrapped past 65535 keeps counting. Gaps (samples the firmware lost) are kept."""
    raw = np.asarray(wrapped, dtype=np.int64)
    steps = np.diff(raw) % 65536
    return raw[0] + np.concatenate(([0], np.cumsum(steps)))


def _stop_count(seqs: np.ndarray, stop_seq: int) -> int:
    """The ``[PRB stop=...]`` counter (16-bit) as a count of ``seqs`` (unwrapped counters):
    the one nearest the last sample, as the dwell after the stop is far shorter than 32 s.
    The firmware may have lost that sample; the trace's stop is then the one before it."""
    return stop_seq + 65536 * round((int(seqs[-1]) - stop_seq) / 65536)
