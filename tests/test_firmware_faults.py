"""The real firmware (under simavr) against damaged frames, overload and bursts.

A damaged frame must never move the stage; a tool left pressing into the sample after a
force-limit stop must always be liftable; no number may overflow the firmware's
arithmetic; and no burst of bytes may deafen its receive path.
"""

from __future__ import annotations

import itertools
import random
import threading
import time

import pytest

from hardware.arduino import protocol as wire
from hardware.arduino.driver import SerialBench
from hardware.errors import AlarmError
from tests.test_firmware_sim import Mega, _RawLink

pytestmark = pytest.mark.xdist_group("firmware_faults")


def raw_after(bench: SerialBench) -> _RawLink:
    """The bench's port without the driver (closed first), past the boot lines."""
    port = bench.port
    bench.close()
    return _RawLink(port)


def read_lines(link: _RawLink, until: str | tuple[str, ...], timeout_s: float = 60.0) -> list[str]:
    """Lines from the firmware up to and including the first that starts with ``until``."""
    got: list[str] = []
    deadline = time.monotonic() + timeout_s
    buffer = link._buffer
    while time.monotonic() < deadline:
        buffer += link.serial.read(link.serial.in_waiting or 1)
        while b"\n" in buffer:
            raw, buffer = buffer.split(b"\n", 1)
            line = raw.decode("ascii", "replace").rstrip("\r")
            if line.startswith("<") or not line:
                continue
            got.append(line)
            if line.startswith(until):
                link._buffer = buffer
                return got
    raise AssertionError(f"no line starting {until!r} within {timeout_s} s; got {got}")


def damaged_frames(body: str, count: int, seed: int = 0) -> list[str]:
    """``count`` damaged versions of ``body``'s frame: single-byte errors, pairs of byte
    errors and adjacent swaps, none of them a newline, NUL or realtime byte."""
    good = wire.frame(1, *_split(body)).decode().rstrip("\n")
    rng = random.Random(seed)
    printable = [c for c in map(chr, range(0x20, 0x7F)) if c not in "?!~"]
    out: list[str] = []
    while len(out) < count:
        line = list(good)
        kind = len(out) % 3
        i = rng.randrange(len(line) - 1)
        if kind == 0:
            line[i] = rng.choice([c for c in printable if c != line[i]])
        elif kind == 1:
            j = rng.choice([k for k in range(len(line)) if k != i])
            line[i] = rng.choice([c for c in printable if c != line[i]])
            line[j] = rng.choice([c for c in printable if c != line[j]])
        else:
            if line[i] == line[i + 1]:
                continue
            line[i], line[i + 1] = line[i + 1], line[i]
        text = "".join(line)
        if text != good:
            out.append(text)
    return out


def _split(body: str) -> list:
    name, *args = body.split(" ")
    return [name, *(float(a) for a in args)]


def test_a_frame_with_two_swapped_digits_is_refused_and_nothing_moves(mega, bench):
    link = raw_after(bench)
    before = mega.steps_at()[0]
    good = wire.frame(675, "MOVE", 17.446, 84.08, 44.1).decode().rstrip("\n")
    swapped = good.replace("17.446", "17.464")
    link.serial.write(swapped.encode() + b"\n")
    assert read_lines(link, "error:") == ["error:1 N675 checksum"]
    body = swapped[:-9]  # and with protocol 1's check of it (the frame that moved the stage)
    link.serial.write(f"{body}*{wire.legacy_checksum(body):02X}\n".encode())
    assert read_lines(link, "error:") == ["error:1 N675 checksum"]
    assert mega.steps_at()[0] == before
    link.serial.close()


def test_generated_byte_errors_and_swaps_are_all_refused_with_no_motion(mega, bench):
    link = raw_after(bench)
    before = mega.steps_at()[0]
    frames = damaged_frames("MOVE 60 50 77 20", 120) + damaged_frames("PROBE 1 1 5", 60, seed=1)
    for frame in frames:
        link.serial.write(frame.encode() + b"\n")
        reply = read_lines(link, ("error:", "ok"))[-1]
        assert reply.startswith("error:1 "), (frame, reply)  # the check comes first
    assert mega.steps_at()[0] == before
    good = wire.frame(9, "VER").decode()
    link.serial.write(good.encode())
    assert read_lines(link, "ok")[-1] == "ok N9"  # and the link still works
    link.serial.close()


def _press_into_the_surface(mega: Mega, bench: SerialBench) -> float:
    """A plain move into the 5 N/mm surface at 70 mm: the force limit stops the tool
    pressing with ~4.5 N. Returns the height it stopped at, mm."""
    bench.move_to(5.0, 5.0, 72.0)
    with pytest.raises(AlarmError, match="force_limit"):
        bench.move_to(5.0, 5.0, 68.5)
    stopped = mega.where()[2]
    assert stopped < 70.0 - 4.0 / 5.0  # still pressing with over 4 N
    return stopped


def _watch_z(mega: Mega) -> tuple[list[float], threading.Event, threading.Thread]:
    heights: list[float] = []
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            heights.append(mega.where()[2])
            time.sleep(0.01)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return heights, done, thread


def test_relieve_lifts_an_overloaded_tool_out_in_alarm_and_home_follows(mega, bench):
    stopped = _press_into_the_surface(mega, bench)
    heights, done, watcher = _watch_z(mega)
    bench.relieve()  # allowed in alarm
    done.set()
    watcher.join()
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(heights))  # never down
    z = mega.where()[2]
    # unloaded at the surface, then one pull-off (0.5 mm) more
    assert 70.0 <= z <= 70.0 + 0.5 + 0.1, (stopped, z)
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "force_limit"  # still latched
    bench.unlock()
    bench.home()
    assert bench.alarm() is None and bench.homed


def test_home_right_after_a_loaded_force_limit_stop_lifts_the_tool_and_homes(mega, bench):
    _press_into_the_surface(mega, bench)
    bench.home()  # in alarm, with the tool still pressing: no new ALARM:2
    assert bench.alarm() is None and bench.homed
    assert mega.where()[2] == pytest.approx(80.0 - 0.5, abs=0.01)
    bench.move_to(5.0, 5.0, 72.0)  # and it moves again


def test_relieve_works_unhomed_after_an_estop(mega, bench):
    bench.move_to(5.0, 5.0, 72.0)
    bench.estop()
    deadline = time.monotonic() + 30
    while bench.alarm() is None:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert not bench.homed and mega.drivers_disabled()
    before = mega.where()[2]
    bench.relieve()  # in the air: unloaded at once, so one pull-off up
    assert mega.where()[2] == pytest.approx(before + 0.5, abs=0.01)
    alarm = bench.alarm()
    assert alarm is not None and alarm.code == "host_estop"  # still latched
    assert not bench.homed


def test_a_huge_or_too_fast_feed_and_overlong_numbers_are_refused(mega, bench):
    link = raw_after(bench)
    before = mega.steps_at()[0]
    for seq, body in enumerate(
        ("MOVE 60 50 77 999999999999999", "MOVE 60 50 77 1000", "MOVE 1000000 50 77"), start=20
    ):
        text = f"N{seq} {body}"
        link.serial.write(f"{text}*{wire.checksum(text):08X}\n".encode())
        assert read_lines(link, "error:") == [f"error:3 N{seq} bad_value"], body
    assert mega.steps_at()[0] == before
    link.serial.close()


@pytest.mark.parametrize("size", [511, 512, 2048, 8192])
def test_an_unpaced_burst_gets_one_overflow_error_and_the_next_frame_is_answered(mega, size):
    link = _RawLink(mega.port)
    link.serial.write(b"N5 " + b"A" * (size - 4) + b"\n")  # one write: no pacing at all
    assert read_lines(link, "error:") == ["error:8 N? overflow"]
    start = mega.sim_time()
    link.serial.write(wire.frame(6, "VER"))
    lines = read_lines(link, "ok")
    assert lines == ["[VER bench 2.0.0 proto 2]", "ok N6"]
    assert mega.sim_time() - start < 0.5  # at once, in the firmware's own time
    link.serial.close()


def test_the_driver_still_talks_after_raw_abuse(mega, bench):
    link = raw_after(bench)
    link.serial.write(bytes(random.Random(3).randrange(0x20, 0x7F) for _ in range(3000)) + b"\n")
    link.serial.close()
    again = SerialBench(mega.port, connect_timeout_s=10.0)
    try:
        assert again.firmware_version == "2.0.0"
    finally:
        again.close()
