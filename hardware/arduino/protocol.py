"""Pure encode/decode of the bench wire protocol (``firmware/PROTOCOL.md``).

No I/O here: ``frame`` builds the bytes of a command line, ``parse_line`` turns one
received line into a typed message, and malformed lines raise ``ProtocolError``.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

from hardware.errors import ProtocolError

PROTOCOL_VERSION = 2
"""Protocol 2 checks each frame with a CRC-32; protocol 1 used an XOR of its bytes."""
BAUD = 500_000

STATUS = b"?"
FEED_HOLD = b"!"
RESUME = b"~"
ESTOP = b"\x18"

ERRORS = {
    1: "checksum",
    2: "syntax",
    3: "bad_value",
    4: "soft_limit",
    5: "alarm",
    6: "busy",
    7: "not_homed",
    8: "overflow",
    9: "unknown_setting",
    10: "estop_active",
    11: "homing_failed",
}
ALARMS = {
    1: "hard_limit",
    2: "force_limit",
    3: "estop_pin",
    4: "host_estop",
    5: "heartbeat",
    6: "watchdog",
}
PROBE_REASONS = ("threshold", "depth_limit", "soft_limit", "force_limit", "aborted")
MAX_LINE = 96


NUMBER_INT_DIGITS = 6
"""The firmware refuses a number with more digits before its decimal point."""


def checksum(text: str) -> int:
    """The frame check of ``text``: CRC-32 (zlib's, IEEE 802.3) of its ASCII bytes."""
    return zlib.crc32(text.encode("ascii"))


def legacy_checksum(text: str) -> int:
    """Protocol 1's frame check, the XOR of the bytes of ``text``: only to ask an old
    firmware its version, so that it can be named."""
    value = 0
    for byte in text.encode("ascii"):
        value ^= byte
    return value


def frame(seq: int, command: str, *args: float | int | str) -> bytes:
    """The framed line ``N<seq> COMMAND args*HHHHHHHH\\n`` as bytes.

    Numbers are written with up to 4 decimals (mm, mm/s, N). Raises ``ValueError`` for a
    sequence number out of 0–65535, a bad command name, a number the firmware would
    refuse for its length (over 6 digits before the point) or a line over 96 bytes.
    """
    if not 0 <= seq <= 65535:
        raise ValueError(f"sequence number {seq} outside 0..65535")
    if not re.fullmatch(r"[A-Z_]+", command):
        raise ValueError(f"command {command!r} must be upper-case letters")
    parts = [f"N{seq}", command]
    for arg in args:
        if isinstance(arg, str):
            if not re.fullmatch(r"[a-z_0-9]+", arg):
                raise ValueError(f"argument {arg!r} is not a plain name")
            parts.append(arg)
        else:
            number = float(arg)
            if number != number or number in (float("inf"), float("-inf")):
                raise ValueError(f"argument {arg!r} is not a finite number")
            text = f"{number:.4f}".rstrip("0").rstrip(".")
            if len(text.lstrip("-").split(".")[0]) > NUMBER_INT_DIGITS:
                raise ValueError(f"argument {arg!r} has over {NUMBER_INT_DIGITS} digits")
            parts.append("0" if text in ("-0", "") else text)
    body = " ".join(parts)
    line = f"{body}*{checksum(body):08X}"
    if len(line) > MAX_LINE:
        raise ValueError(f"line {line!r} is longer than {MAX_LINE} bytes")
    return (line + "\n").encode("ascii")


def legacy_version_query(seq: int) -> bytes:
    """``VER`` framed as protocol 1 framed it (``*HH``, XOR): a protocol-1 firmware
    refuses every protocol-2 frame as a checksum error, and answers only this."""
    body = f"N{seq} VER"
    return f"{body}*{legacy_checksum(body):02X}\n".encode("ascii")


@dataclass(frozen=True)
class Ok:
    seq: int


@dataclass(frozen=True)
class Error:
    code: int
    seq: int | None
    text: str


@dataclass(frozen=True)
class Status:
    state: str
    position_mm: tuple[float, float, float]
    adc: int
    homed: bool
    alarm: int


@dataclass(frozen=True)
class Sample:
    """One force sample: counter, firmware µs, Z steps, raw ADC count."""

    seq: int
    t_us: int
    z_steps: int
    adc: int


@dataclass(frozen=True)
class ProbeEnd:
    z_mm: float
    reason: str
    n: int
    tare: int
    stop_seq: int


@dataclass(frozen=True)
class Alarm:
    code: int
    text: str


@dataclass(frozen=True)
class Info:
    text: str


@dataclass(frozen=True)
class Version:
    firmware: str
    protocol: int


@dataclass(frozen=True)
class Setting:
    name: str
    value: float


Message = Ok | Error | Status | Sample | ProbeEnd | Alarm | Info | Version | Setting

_OK = re.compile(r"ok N(\d+)")
_ERROR = re.compile(r"error:(\d+) N(\d+|\?) (\w+)")
_STATUS = re.compile(
    r"<(Idle|Run|Hold|Home|Probe|Alarm)\|MPos:(-?\d+\.\d+),(-?\d+\.\d+),(-?\d+\.\d+)"
    r"\|F:(\d+)\|H:([01])\|A:(\d+)>"
)
_SAMPLE = re.compile(r"S ([0-9A-F]{4}) ([0-9A-F]{8}) ([0-9A-F]{6}) ([0-9A-F]{3})")
_PROBE = re.compile(r"\[PRB z=(-?\d+\.\d+) reason=(\w+) n=(\d+) tare=(\d+) stop=(\d+)\]")
_ALARM = re.compile(r"ALARM:(\d+) (\w+)")
_MSG = re.compile(r"\[MSG:(.*)\]")
_VERSION = re.compile(r"\[VER bench (\S+) proto (\d+)\]")
_SETTING = re.compile(r"\[SET (\w+)=(-?\d+\.\d+)\]")


def parse_line(line: str) -> Message:
    """Decode one line (without its newline); ``ProtocolError`` if it is malformed."""
    text = line.rstrip("\r")
    if (m := _SAMPLE.fullmatch(text)) is not None:
        seq, t_us, z, adc = (int(v, 16) for v in m.groups())
        if adc > 1023:
            raise ProtocolError(f"sample out of range: {text!r}")
        if z >= 1 << 23:  # 24-bit two's complement
            z -= 1 << 24
        return Sample(seq, t_us, z, adc)
    if (m := _OK.fullmatch(text)) is not None:
        return Ok(int(m.group(1)))
    if (m := _ERROR.fullmatch(text)) is not None:
        seq = None if m.group(2) == "?" else int(m.group(2))
        return Error(int(m.group(1)), seq, m.group(3))
    if (m := _STATUS.fullmatch(text)) is not None:
        g = m.groups()
        return Status(
            state=g[0],
            position_mm=(float(g[1]), float(g[2]), float(g[3])),
            adc=int(g[4]),
            homed=g[5] == "1",
            alarm=int(g[6]),
        )
    if (m := _PROBE.fullmatch(text)) is not None:
        if m.group(2) not in PROBE_REASONS:
            raise ProtocolError(f"unknown probe stop reason in {text!r}")
        return ProbeEnd(
            float(m.group(1)), m.group(2), int(m.group(3)), int(m.group(4)), int(m.group(5))
        )
    if (m := _ALARM.fullmatch(text)) is not None:
        return Alarm(int(m.group(1)), m.group(2))
    if (m := _VERSION.fullmatch(text)) is not None:
        return Version(m.group(1), int(m.group(2)))
    if (m := _SETTING.fullmatch(text)) is not None:
        return Setting(m.group(1), float(m.group(2)))
    if (m := _MSG.fullmatch(text)) is not None:
        return Info(m.group(1))
    raise ProtocolError(f"unrecognised line from the bench: {text!r}")
