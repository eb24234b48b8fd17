"""Named exceptions raised at the hardware boundary.

Every message says what went wrong and what to do about it.
"""

from __future__ import annotations


class BenchError(Exception):
    """Base class for every error raised by a bench device."""


class DeviceMissingError(BenchError):
    """A device (serial port, camera, audio interface) is not present or not reachable."""


class DeviceDisconnectedError(BenchError):
    """A device that was working went away in the middle of a job."""


class OutOfWorkspaceError(BenchError, ValueError):
    """A target lies outside the stage's soft limits; nothing was moved."""


class NotHomedError(BenchError):
    """A move was asked for before the stage was homed."""


class AlarmError(BenchError):
    """The bench is in a latched alarm; it must be unlocked (after homing) before moving."""

    def __init__(self, message: str, *, code: str) -> None:
        super().__init__(message)
        self.code = code


class StallError(BenchError):
    """An axis did not reach its commanded position."""


class ProtocolError(BenchError, ValueError):
    """A line from a device did not parse."""


class SceneError(ValueError):
    """A scene file is malformed; the message names the offending field."""


class BenchTimeoutError(BenchError, TimeoutError):
    """A device did not answer within the bound of what was asked of it."""


class BenchSettingsError(BenchError):
    """The bench's stored settings cannot be used (e.g. 0 steps/mm); nothing was moved."""
