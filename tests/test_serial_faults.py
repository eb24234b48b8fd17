"""The serial driver against peers that misbehave the ways a real link and firmware can.

Each case asserts the exception (a ``BenchError`` subclass, never a bare ``TimeoutError``),
what its message tells the user, and the time bound it kept: what the driver was waiting
for sets the bound, not a flat timeout. A motion the driver gives up on is E-stopped.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import pytest

from hardware.arduino import protocol as wire
from hardware.arduino.driver import STATUS_SILENCE_S, SerialBench
from hardware.errors import (
    BenchError,
    BenchSettingsError,
    BenchTimeoutError,
    OutOfWorkspaceError,
    ProtocolError,
)
from tests.test_serial_protocol import Handler, ScriptedFirmware

# A 0.1 mm descent at 10 mm/s with no dwell: the PROBE's bound is 0.01 + 5 s.
SHORT_PROBE = (10.0, 1.0, 0.1, 0.0)
SHORT_PROBE_TIMEOUT_S = 5.01


FIVE_SAMPLES = "[PRB z=70.000 reason=threshold n=5 tare=118 stop=4]"
"""The result line of a probe that streamed samples 0-4."""


def sample(i: int, z_mm: float = 70.0, adc: int = 118) -> str:
    return f"S {i % 65536:04X} {1000 * i % 2**32:08X} {round(z_mm * 400) & 0xFFFFFF:06X} {adc:03X}"


def connected(handler: Handler | None = None, **kwargs) -> tuple[ScriptedFirmware, SerialBench]:
    peer = ScriptedFirmware(handler=handler, **kwargs)
    try:
        bench = SerialBench(peer.path, connect_timeout_s=3.0)
    except BaseException:
        peer.close()
        raise
    return peer, bench


@pytest.fixture
def close_after() -> Iterator[list]:
    """Close every (peer, bench) a test made, the bench first."""
    made: list = []
    yield made
    for peer, bench in made:
        bench.close()
        peer.close()


def estopped(peer: ScriptedFirmware, within_s: float = 10.0) -> bool:
    """Whether the E-stop byte reaches the peer (its reader may be behind on a busy machine)."""
    deadline = time.monotonic() + within_s
    while wire.ESTOP not in peer.realtime:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def probe_answer(
    samples: int, result: str, reply: Callable[[str], str | None] = lambda n: f"ok N{n}"
) -> Handler:
    """A peer's PROBE handler: ``samples`` sample lines, the ``[PRB ...]`` line
    ``result``, then ``reply(n)`` (``None``: no reply)."""

    def probe(peer: ScriptedFirmware, n: str, command: str, args: list[str]) -> bool:
        if command != "PROBE":
            return False
        for i in range(samples):
            peer.send(sample(i))
        peer.send(result)
        text = reply(n)
        if text is not None:
            peer.send(text)
        return True

    return probe


def timed(call) -> tuple[BaseException, float]:
    start = time.monotonic()
    with pytest.raises(BenchError) as caught:
        call()
    return caught.value, time.monotonic() - start


def test_a_bench_that_never_answers_status_is_a_timeout_that_says_so(close_after):
    peer, bench = connected()
    close_after.append((peer, bench))
    peer.answer_status = False
    error, took = timed(bench.position)
    assert isinstance(error, BenchTimeoutError) and isinstance(error, TimeoutError)
    assert "no status report from the bench" in str(error) and "powered" in str(error)
    assert took < 1.5 + 3.0  # the status request's own 1.5 s bound (and slack for load)


def test_a_move_answered_with_another_sequence_number_names_the_stray_reply(close_after):
    def wrong_seq(peer: ScriptedFirmware, n: str, command: str, args: list[str]) -> bool:
        if command != "MOVE":
            return False
        peer.send(f"ok N{int(n) + 7}")
        return True

    peer, bench = connected(wrong_seq)
    close_after.append((peer, bench))
    bench.home()
    error, took = timed(lambda: bench.move_to(11.0, 20.0, 78.0))  # 1 mm: a 3.06 s bound
    assert isinstance(error, BenchTimeoutError)
    assert "reply(s) to another command" in str(error) and "ok N" in str(error)
    assert "E-stopped" in str(error) and "USB cable" in str(error)
    assert 3.0 <= took < 3.06 + 5.0  # its bound; far below 4 times it
    assert estopped(peer)  # given up on: the bench is stopped


@pytest.mark.parametrize(
    ("reply", "seen"),
    [
        (lambda n: f"ok N{int(n) + 1}", "reply(s) to another command"),
        (lambda n: f"ok N?{n}x", "did not parse"),
        (lambda n: None, "did not answer within 5.0 s"),
        # a sample line cut in half and run into the reply: the reply is lost in it
        (lambda n: f"S 0005 000013ok N{n}", "did not parse"),
    ],
    ids=["wrong-sequence", "garbage", "never", "cut-sample-line"],
)
def test_a_probe_whose_reply_is_wrong_or_missing_fails_within_its_bound(close_after, reply, seen):
    peer, bench = connected(probe_answer(5, FIVE_SAMPLES, reply))
    close_after.append((peer, bench))
    bench.home()
    error, took = timed(lambda: bench._run_probe(*SHORT_PROBE))
    assert isinstance(error, BenchTimeoutError), error
    assert seen in str(error) and "PROBE" in str(error)
    # the bound, and a second's grace after the last sample showed progress
    assert SHORT_PROBE_TIMEOUT_S - 0.1 <= took < SHORT_PROBE_TIMEOUT_S + 5.0
    assert estopped(peer)


def test_home_on_a_bench_gone_silent_fails_in_seconds_not_minutes(close_after):
    def silent(peer: ScriptedFirmware, n: str, command: str, args: list[str]) -> bool:
        if command != "HOME":
            return False
        peer.answer_status = False  # no reply, no status: the firmware is gone
        return True

    peer, bench = connected(silent)
    close_after.append((peer, bench))
    assert bench._home_timeout() > 200  # what a flat wait would have cost
    error, took = timed(bench.home)
    assert isinstance(error, BenchTimeoutError)
    assert "stopped answering status requests" in str(error) and "HOME" in str(error)
    assert STATUS_SILENCE_S <= took < STATUS_SILENCE_S + 5.0  # not HOME's 240 s
    assert estopped(peer)


def test_homes_bound_follows_from_the_travel_and_homing_rates(close_after):
    fast = {"home_feed": 40.0, "home_slow": 10.0, "home_pulloff": 0.5}
    fast |= {"travel_x": 100.0, "travel_y": 100.0}
    peer, bench = connected(settings=fast)
    close_after.append((peer, bench))
    # per axis 1.5 travel / 40 + 2 * 0.5 / 40 + 2 * 0.5 / 10; x1.5, +3 s
    per_axis = [1.5 * t / 40 + 1 / 40 + 1 / 10 for t in (80.0, 100.0, 100.0)]
    assert bench._home_timeout() == pytest.approx(sum(per_axis) * 1.5 + 3.0)


def test_on_a_homed_stage_homes_bound_follows_from_the_distance_left(close_after):
    """Homed, at x 10, y 20, z 78 of (100, 100, 80) mm: the seeks are 10 + 1 + 25, 20 + 1
    + 25 and 2 + 1 + 20 mm (the distance left, two pull-offs and a quarter of the travel
    for lost steps), not 1.5 times each travel."""
    fast = {"home_feed": 40.0, "home_slow": 10.0, "home_pulloff": 0.5}
    fast |= {"travel_x": 100.0, "travel_y": 100.0, "travel_z": 80.0}
    peer, bench = connected(settings=fast)
    close_after.append((peer, bench))
    peer.homed = True
    per_axis = [seek / 40 + 1 / 40 + 1 / 10 for seek in (36.0, 46.0, 23.0)]
    assert bench._home_timeout() == pytest.approx(sum(per_axis) * 1.5 + 3.0)
    peer.homed = False  # unknown position: the firmware's own seek limit
    assert bench._home_timeout() > 10.0


def test_settings_the_bench_cannot_move_with_are_refused_at_connect():
    peer = ScriptedFirmware(settings={"steps_z": 0.0, "rate_x": -1.0})
    try:
        with pytest.raises(BenchSettingsError) as caught:
            SerialBench(peer.path, connect_timeout_s=3.0)
    finally:
        peer.close()
    message = str(caught.value)
    assert "steps_z=0" in message and "rate_x=-1" in message
    assert "SET" in message and "nothing was moved" in message


def test_stray_samples_outside_a_probe_stay_out_of_its_trace(close_after):
    probes = []

    def strays(peer: ScriptedFirmware, n: str, command: str, args: list[str]) -> bool:
        if command == "RETRACT":  # lines of an earlier probe, late: while no PROBE runs
            for i in range(50):
                peer.send(sample(1000 + i))
        if command == "PROBE":
            probes.append(n)
            if len(probes) == 2:  # ...and ahead of the measured probe's own stream
                for i in range(50):
                    peer.send(sample(300 + i))
        return False  # then answer as usual

    peer, bench = connected(strays)
    close_after.append((peer, bench))
    bench.home()
    plain = ScriptedFirmware()
    try:
        with SerialBench(plain.path, connect_timeout_s=3.0) as reference:
            reference.home()
            expected = reference.probe()
    finally:
        plain.close()
    trace = bench.probe()
    assert trace.time_s.size == expected.time_s.size  # its own samples, none of the strays
    assert trace.force_n.tolist() == expected.force_n.tolist()
    assert bench.stray_samples == 100
    assert trace.meta["dropped_samples"] == 0


def test_more_samples_than_the_bench_says_it_sent_are_refused(close_after):
    peer, bench = connected(probe_answer(8, FIVE_SAMPLES))
    close_after.append((peer, bench))
    bench.home()
    with pytest.raises(ProtocolError, match=r"streamed 5 samples.*8 arrived"):
        bench._run_probe(*SHORT_PROBE)


def test_a_stop_past_the_last_sample_is_refused(close_after):
    past = "[PRB z=70.000 reason=threshold n=300 tare=118 stop=65535]"
    peer, bench = connected(probe_answer(300, past))
    close_after.append((peer, bench))
    bench.home()
    with pytest.raises(ProtocolError, match=r"names sample 65535.*counters 0–299"):
        bench.probe()


def test_an_endless_sample_stream_is_named_as_such_and_stopped(close_after):
    def stream(peer: ScriptedFirmware) -> None:
        i = 0
        while wire.ESTOP not in peer.realtime and i < 200_000 and not peer._stop.is_set():
            peer.send(sample(i))
            i += 1
            if i % 100 == 0:
                time.sleep(0.005)

    def endless(peer: ScriptedFirmware, n: str, command: str, args: list[str]) -> bool:
        if command != "PROBE":
            return False
        streamer = threading.Thread(target=stream, args=(peer,), daemon=True)
        peer._movers.append(streamer)
        streamer.start()
        return True

    peer, bench = connected(endless)
    close_after.append((peer, bench))
    bench.home()
    error, took = timed(lambda: bench._run_probe(*SHORT_PROBE))
    assert isinstance(error, BenchTimeoutError)
    assert "kept streaming force samples past the longest this probe can run" in str(error)
    assert "E-stopped" in str(error)
    assert took < SHORT_PROBE_TIMEOUT_S  # ended by the count, not by the clock
    assert estopped(peer)


def test_a_protocol_1_firmware_is_refused_by_name():
    peer = ScriptedFirmware(protocol=1)
    try:
        start = time.monotonic()
        with pytest.raises(ProtocolError) as caught:
            SerialBench(peer.path, connect_timeout_s=20.0)
        took = time.monotonic() - start
    finally:
        peer.close()
    message = str(caught.value)
    assert "firmware 1.0.0" in message and "protocol 1" in message
    assert "make -C firmware upload" in message
    assert took < 10.0  # named at once, not after the 20 s connect timeout
    # the only protocol-1 frame it was sent is the harmless version query
    legacy = [line for line in peer.received if len(line.partition("*")[2]) == 2]
    assert legacy and all(" VER*" in line for line in legacy)


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (lambda b: b.move_to(250.0, 20.0, 70.0), OutOfWorkspaceError, "X=250"),
        (lambda b: b.move_to(20.0, 20.0, 79.9), OutOfWorkspaceError, "Z=79.9"),
        (lambda b: b._run_probe(11.0, 1.0, 1.0, 0.0), ValueError, "feed 11"),
        (lambda b: b._run_probe(1.0, 1.0, 81.0, 0.0), ValueError, "depth 81"),
        (lambda b: b._run_probe(1.0, 1.0, 1.0, 11.0), ValueError, "dwell 11"),
        (lambda b: b.retract(float("inf")), OutOfWorkspaceError, "finite"),
    ],
    ids=["x", "z-top", "probe-feed", "probe-depth", "probe-dwell", "retract-inf"],
)
def test_the_host_refuses_what_the_firmware_would_before_sending(close_after, call, error, message):
    peer, bench = connected()
    close_after.append((peer, bench))
    bench.home()
    sent = list(peer.received)
    with pytest.raises(error, match=message):
        call(bench)
    assert peer.received == sent  # nothing went out


def test_a_huge_feed_cannot_be_framed():
    with pytest.raises(ValueError, match="over 6 digits"):
        wire.frame(1, "MOVE", 60, 50, 77, 999999999999999)
