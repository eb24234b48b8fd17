"""The small typed interfaces the worker uses, whatever the bench is.

Frames and units (see the architecture notes):

* Stage frame = world frame. Origin at the homed corner, X and Y along the stages,
  Z up: the height of the tool tip above the table plane, in millimetres. Probing
  moves toward -Z.
* Camera frame = RealSense convention (x right, y down, z forward), millimetres.
* Time = the session's host monotonic clock, in seconds. Every driver maps device
  timestamps onto it.

Records are frozen dataclasses holding numpy arrays; treat the arrays as read-only.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.floating]


class StopReason(str, enum.Enum):
    """Why a guarded probe descent ended."""

    THRESHOLD = "threshold"
    """The force reached the requested threshold (the normal end)."""
    DEPTH_LIMIT = "depth_limit"
    """The tool reached the depth limit below the contact point (or below the start)."""
    NO_CONTACT = "no_contact"
    """The depth limit was reached without the force ever rising above the contact level."""
    FORCE_LIMIT = "force_limit"
    """The safety force limit tripped; the bench is now in alarm."""
    SOFT_LIMIT = "soft_limit"
    """The descent would leave the Z travel."""
    ABORTED = "aborted"
    """Stopped by the host (stop, E-stop) or by a fault."""


@dataclass(frozen=True)
class StagePosition:
    """Tool-tip position in the stage frame, millimetres."""

    x_mm: float
    y_mm: float
    z_mm: float

    def as_array(self) -> FloatArray:
        """Return ``[x, y, z]`` in mm, shape (3,)."""
        return np.array([self.x_mm, self.y_mm, self.z_mm], dtype=np.float64)


@dataclass(frozen=True)
class AlarmState:
    """A latched alarm. It stays until :meth:`Motion.unlock` (GRBL-style)."""

    code: str
    """Machine-readable code, e.g. ``force_limit``, ``estop``, ``hard_limit``, ``heartbeat``."""
    message: str
    """What happened and what to do."""
    time_s: float
    """Host time at which the alarm latched."""


@dataclass(frozen=True)
class ProbeSettings:
    """How a guarded probe descent is run.

    The descent first seeks the surface at ``seek_feed_mm_s`` until the force passes
    ``contact_threshold_n``, backs off ``backoff_mm`` and then descends again at
    ``feed_mm_s``, recording, until ``force_threshold_n`` or ``depth_limit_mm``
    below the point of contact.
    """

    force_threshold_n: float = 1.0
    contact_threshold_n: float = 0.05
    feed_mm_s: float = 1.0
    seek_feed_mm_s: float = 4.0
    backoff_mm: float = 1.0
    depth_limit_mm: float = 10.0
    dwell_s: float = 0.2
    """Time the tool holds at the stop point before retracting (recorded)."""
    start_height_mm: float | None = None
    """Height to start the seek from; ``None`` starts from the current height."""

    def validate(self, *, force_limit_n: float, contact_floor_n: float = 0.0) -> None:
        """Raise ``ValueError`` naming the first setting that is out of range.

        ``force_limit_n``: the bench's force limit (N); ``contact_floor_n``: the smallest
        contact threshold the bench accepts (N; the firmware's ``contact_threshold``).
        """
        checks: list[tuple[bool, str]] = [
            (self.contact_threshold_n > 0, "contact_threshold_n must be > 0"),
            (
                self.contact_threshold_n >= contact_floor_n - 5e-5,  # the wire's 4 decimals
                f"contact_threshold_n is below the bench's contact_threshold "
                f"({contact_floor_n:g} N; SET contact_threshold to lower it)",
            ),
            (
                self.force_threshold_n > self.contact_threshold_n,
                "force_threshold_n must be greater than contact_threshold_n",
            ),
            (
                self.force_threshold_n < force_limit_n,
                f"force_threshold_n must be below the force limit ({force_limit_n} N)",
            ),
            (0 < self.feed_mm_s <= 10, "feed_mm_s must be in (0, 10] mm/s"),
            (0 < self.seek_feed_mm_s <= 20, "seek_feed_mm_s must be in (0, 20] mm/s"),
            (self.backoff_mm >= 0, "backoff_mm must be >= 0"),
            (0 < self.depth_limit_mm <= 40, "depth_limit_mm must be in (0, 40] mm"),
            (0 <= self.dwell_s <= 10, "dwell_s must be in [0, 10] s"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"probe settings: {message}")


@dataclass(frozen=True)
class ProbeTrace:
    """What one guarded descent recorded, sample by sample (all arrays shape (N,)).

    ``tool_z_mm`` is the motor's idea of the tool height (steps / steps-per-mm), not
    the true tip height: bench compliance is part of what is measured.
    """

    x_mm: float
    y_mm: float
    time_s: FloatArray
    """Host time of each sample, s."""
    tool_z_mm: FloatArray
    """Tool height in the stage frame, mm (decreasing while pressing)."""
    force_n: FloatArray
    """Force from the calibrated sensor chain, N (compressive positive)."""
    adc_counts: npt.NDArray[np.int32]
    """Raw 10-bit ADC readings the force was computed from."""
    contact_index: int | None
    """First sample whose force is above the contact threshold; ``None`` if never."""
    stop_index: int
    """Sample at which the descent stopped (dwell samples follow it)."""
    stop_reason: StopReason
    settings: ProbeSettings
    meta: dict[str, float | str] = field(default_factory=dict)
    """Device facts useful for analysis (e.g. ``newtons_per_count``); never ground truth."""

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample, s."""
        return float(self.time_s[-1] - self.time_s[0]) if self.time_s.size else 0.0

    @property
    def peak_force_n(self) -> float:
        """Largest recorded force, N."""
        return float(self.force_n.max()) if self.force_n.size else 0.0


@dataclass(frozen=True)
class AudioClip:
    """Both contact microphones between two host times.

    ``samples`` has shape (N, 2): column 0 is the left microphone, column 1 the
    right one, float32 in [-1, 1] full scale.
    """

    samples: npt.NDArray[np.float32]
    rate_hz: float
    start_s: float
    """Host time of the first sample, s."""
    channel_names: tuple[str, str] = ("left", "right")
    overflowed: bool = False
    """True when the input reported an overflow (samples may be missing) in this window."""

    @property
    def duration_s(self) -> float:
        """Length of the clip, s."""
        return self.samples.shape[0] / self.rate_hz

    def channel(self, name: str) -> npt.NDArray[np.float32]:
        """One channel by name, shape (N,)."""
        try:
            index = self.channel_names.index(name)
        except ValueError:
            raise KeyError(
                f"no microphone channel {name!r}; channels are {self.channel_names}"
            ) from None
        return self.samples[:, index]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the color stream (depth is aligned to it), pixels."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "inverse_brown_conrady"
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RgbdFrame:
    """One aligned color + depth frame.

    ``color`` is (H, W, 3) uint8 RGB; ``depth_mm`` is (H, W) float32 millimetres along
    the camera z axis, 0 where the camera has no depth (holes).
    """

    color: npt.NDArray[np.uint8]
    depth_mm: npt.NDArray[np.float32]
    intrinsics: CameraIntrinsics
    time_s: float
    """Host time of the exposure, s."""
    frame_number: int
    serial: str


@runtime_checkable
class Motion(Protocol):
    """The XYZ stage with the force-sensing end effector."""

    def home(self) -> None:
        """Home all axes (seek the limit switches) and clear the not-homed state."""
        ...

    def move_to(self, x_mm: float, y_mm: float, z_mm: float | None = None) -> StagePosition:
        """Move in a straight line to an absolute target; ``z_mm=None`` keeps Z.

        Raises ``OutOfWorkspaceError`` (nothing moved) for a target outside the soft
        limits, ``AlarmError`` while an alarm is latched.
        """
        ...

    def position(self) -> StagePosition:
        """Current tool position, stage frame, mm."""
        ...

    def probe(self, settings: ProbeSettings) -> ProbeTrace:
        """Guarded descent at the current (x, y); returns the recorded trace."""
        ...

    def retract(self, z_mm: float | None = None) -> StagePosition:
        """Lift the tool to ``z_mm`` (default: the safe height)."""
        ...

    def relieve(self) -> StagePosition:
        """Lift the tool straight up until it is off the sample, in any state (alarm and
        not homed included; a latched alarm stays latched). Never moves down or sideways."""
        ...

    def stop(self) -> None:
        """Decelerate and stop the current motion (a feed hold, not an alarm)."""
        ...

    def estop(self) -> None:
        """Stop at once and latch an ``estop`` alarm."""
        ...

    def alarm(self) -> AlarmState | None:
        """The latched alarm, or ``None``."""
        ...

    @property
    def homed(self) -> bool:
        """Whether the stage has been homed (and has not lost its position since)."""
        ...

    @property
    def safe_z_mm(self) -> float:
        """Height the tool travels at between probes, mm."""
        ...

    def unlock(self) -> None:
        """Clear a latched alarm (the stage must be re-homed if it lost position)."""
        ...


ForceListener = Callable[
    [npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]], None
]
"""Called with samples of a descent as they happen: host time (s), tool Z (mm), force
(N), each shape (K,). It runs on the device's thread and must return quickly."""


@runtime_checkable
class LiveForce(Protocol):
    """A motion device that can report force samples while it probes (both benches)."""

    def set_force_listener(self, listener: ForceListener | None) -> None:
        """Send every descent's samples to ``listener`` as they arrive (``None``: stop)."""
        ...


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera whose depth is aligned to color."""

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the aligned stream."""
        ...

    def read_latest(self, max_age_s: float = 0.5) -> RgbdFrame:
        """Newest frame, no older than ``max_age_s`` (else raises ``TimeoutError``)."""
        ...


@runtime_checkable
class AudioInput(Protocol):
    """The two contact microphones."""

    @property
    def rate_hz(self) -> float:
        """Sample rate, Hz."""
        ...

    def clip(self, t_start_s: float, t_end_s: float) -> AudioClip:
        """Both channels between two host times, s."""
        ...
