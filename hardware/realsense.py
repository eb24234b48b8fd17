"""The Intel RealSense D435i through pyrealsense2: aligned depth + color on a capture thread.

``RealSenseCamera`` implements ``hardware.interfaces.Camera``. A capture thread pulls
framesets from a *frame source*, aligns depth to color with ``rs.align(rs.stream.color)``,
converts them at this boundary (depth metres -> float32 millimetres, color -> RGB uint8)
and keeps the newest one. Three sources feed the same thread, so the align and conversion
code is the same whatever the frames come from:

* ``PipelineSource``: a real camera through ``rs.pipeline`` + ``rs.config`` (depth z16,
  color rgb8, 640x480 at 15 fps by default), chosen by serial number;
* ``PlaybackSource``: a recording (``.db3``, or a ROS1 ``.bag``) through the same
  ``rs.pipeline`` with ``rs.config.enable_device_from_file``;
* ``SyncerSource``: the depth and color sensors of any ``rs.device`` (a
  ``software_device``, see ``hardware.realsense_software``, or an ``rs.recorder`` wrapping
  one) opened into an ``rs.syncer``.

Time. ``RgbdFrame.time_s`` is the host ``time.monotonic()`` time of the exposure, mapped
from the device timestamp of the color frame by ``HostClockMapper`` (see there).

Failures. If no frame arrives for ``stall_timeout_s`` (the camera was unplugged, its USB
link reset, or ``wait_for_frames`` keeps raising), the thread stops the source and ends;
``read_latest`` and ``read_next`` then raise ``DeviceDisconnectedError`` saying what to
do. The end of a playback file raises ``PlaybackEndedError`` (a subclass) instead.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from hardware.errors import DeviceDisconnectedError, DeviceMissingError
from hardware.interfaces import CameraIntrinsics, RgbdFrame

try:
    import pyrealsense2 as _pyrealsense2
except ImportError as _error:  # pragma: no cover - depends on the installation
    raise ImportError(
        "hardware.realsense needs pyrealsense2 and its system library (librealsense2): "
        f"{_error}. Install the project's dependencies (`uv sync`); on ARM build librealsense "
        "with its Python bindings"
    ) from _error

rs: Any = _pyrealsense2
"""pyrealsense2 has no type information; every use of it is wrapped in typed code here."""

log = logging.getLogger(__name__)

DEFAULT_WIDTH = 640
DEFAULT_HEIGHT = 480
DEFAULT_FPS = 15
_COLOR_FORMATS = ("rgb8", "bgr8", "rgba8", "bgra8")
_HOST_CLOCK_DOMAINS = ("global_time", "system_time")
_UNPLUG_HINT = (
    "check the USB 3 cable and port (`delineate devices` lists the cameras it sees), "
    "then open the camera again"
)


class PlaybackEndedError(DeviceDisconnectedError):
    """A playback file has no more frames (opened with ``repeat=False``)."""


# -- device discovery -------------------------------------------------------------------


def _info(device: Any, field: str) -> str:
    key = getattr(rs.camera_info, field)
    return str(device.get_info(key)) if device.supports(key) else ""


def _describe(device: Any) -> dict[str, str]:
    return {
        "name": _info(device, "name"),
        "serial": _info(device, "serial_number"),
        "firmware": _info(device, "firmware_version"),
        "usb_type": _info(device, "usb_type_descriptor"),
    }


def list_cameras() -> list[dict[str, str]]:
    """RealSense cameras attached to this machine, sorted by serial.

    Each entry has ``name``, ``serial``, ``firmware`` and ``usb_type`` (e.g. ``"3.2"``; a
    D435i on ``"2.1"`` is on a USB 2 port and cannot stream 640x480 depth + color at
    30 fps). Returns ``[]`` when none is attached.
    """
    try:
        devices = rs.context().query_devices()
        found = [_describe(devices[i]) for i in range(len(devices))]
    except RuntimeError as error:
        raise DeviceMissingError(
            f"librealsense could not enumerate the USB devices: {error}. On Linux install "
            "the librealsense udev rules (99-realsense-libusb.rules) and replug the camera"
        ) from None
    return sorted(found, key=lambda d: d["serial"])


def select_serial(found: list[dict[str, str]], serial: str | None) -> str:
    """Pick the camera to open among ``found`` (as returned by ``list_cameras``).

    ``serial=None`` picks the only camera. Raises ``DeviceMissingError`` naming what was
    found when there is none, several and no serial was given, or the serial is absent.
    """
    listing = ", ".join(f"{d['name']} serial {d['serial']} (USB {d['usb_type']})" for d in found)
    if serial is None:
        if len(found) == 1:
            return found[0]["serial"]
        if not found:
            raise DeviceMissingError(
                "no RealSense camera found: plug the D435i into a USB 3 port "
                "(`delineate devices` lists what this machine sees)"
            )
        raise DeviceMissingError(
            f"{len(found)} RealSense cameras found ({listing}): pass serial= to choose one"
        )
    if any(d["serial"] == serial for d in found):
        return serial
    seen = f"found: {listing}" if found else "no RealSense camera is attached"
    raise DeviceMissingError(
        f"no RealSense camera with serial {serial} ({seen}); check the serial in the "
        "bench configuration and the USB cable"
    )


# -- frame sources ----------------------------------------------------------------------


@dataclass(frozen=True)
class StreamInfo:
    """What a started source streams: the device and the color profile depth aligns to."""

    device: Any
    """The ``rs.device`` (a playback or recorder device for those sources)."""
    color_profile: Any
    """The color ``rs.video_stream_profile``."""
    host_clock: bool
    """Whether ``global_time``/``system_time`` stamps are on this host's clock right now
    (False for a recording, whose stamps are from the time it was made)."""


class FrameSource(Protocol):
    """Where the capture thread gets its framesets from (``rs.composite_frame``)."""

    description: str
    """Says which camera or file this is, for error messages."""

    def start(self) -> StreamInfo:
        """Start streaming; raise ``DeviceMissingError`` when that is impossible."""
        ...

    def poll(self, timeout_s: float) -> Any | None:
        """The next frameset, or ``None`` after ``timeout_s``; raises ``RuntimeError``
        when the library reports a failure."""
        ...

    def finished(self) -> bool:
        """True when a playback file has no more frames."""
        ...

    def stop(self) -> None:
        """Stop streaming and release the device (idempotent, never raises)."""
        ...


class _PipelineBase:
    description = "RealSense pipeline"

    def __init__(self) -> None:
        self._pipeline: Any = None

    def poll(self, timeout_s: float) -> Any | None:
        if self._pipeline is None:
            raise RuntimeError("the pipeline is stopped")
        ok, frames = self._pipeline.try_wait_for_frames(max(1, int(timeout_s * 1000)))
        return frames if ok else None

    def finished(self) -> bool:
        return False

    def stop(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError as error:  # already stopped, or the device is gone
                log.debug("pipeline.stop(): %s", error)

    def _start(self, config: Any, what: str) -> Any:
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as error:
            raise DeviceMissingError(f"cannot start {what}: {error}") from None
        self._pipeline = pipeline
        return profile

    def _color_profile(self, profile: Any, what: str) -> Any:
        try:
            color = profile.get_stream(rs.stream.color).as_video_stream_profile()
            profile.get_stream(rs.stream.depth)
        except RuntimeError:
            self.stop()
            raise DeviceMissingError(f"{what} has no depth and color streams") from None
        return color


class PipelineSource(_PipelineBase):
    """A real camera through ``rs.pipeline``: depth z16 + color rgb8."""

    def __init__(
        self,
        serial: str | None = None,
        *,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        fps: int = DEFAULT_FPS,
    ) -> None:
        super().__init__()
        self.serial = serial
        self.width, self.height, self.fps = width, height, fps
        self.description = f"RealSense camera {serial or '(only one attached)'}"

    def start(self) -> StreamInfo:
        serial = select_serial(list_cameras(), self.serial)
        self.description = f"RealSense camera {serial}"
        config = rs.config()
        config.enable_device(serial)
        size = (self.width, self.height)
        config.enable_stream(rs.stream.depth, *size, rs.format.z16, self.fps)
        config.enable_stream(rs.stream.color, *size, rs.format.rgb8, self.fps)
        what = f"{self.description} at {self.width}x{self.height} {self.fps} fps"
        profile = self._start(config, f"{what} (is another program using it?)")
        return StreamInfo(profile.get_device(), self._color_profile(profile, what), True)


class PlaybackSource(_PipelineBase):
    """A recording played through ``rs.pipeline`` (``enable_device_from_file``).

    ``real_time=False`` delivers every frame as fast as it is read (for tests and batch
    processing); ``repeat=True`` loops the file.
    """

    def __init__(self, path: str | Path, *, repeat: bool = False, real_time: bool = True) -> None:
        super().__init__()
        self.path = Path(path)
        self.repeat, self.real_time = repeat, real_time
        self.description = f"RealSense playback {self.path}"
        self._playback: Any = None

    def start(self) -> StreamInfo:
        if not self.path.is_file():
            raise FileNotFoundError(f"no RealSense recording at {self.path}")
        config = rs.config()
        config.enable_device_from_file(str(self.path), repeat_playback=self.repeat)
        profile = self._start(config, self.description)
        device = profile.get_device()
        self._playback = device.as_playback()
        self._playback.set_real_time(self.real_time)
        return StreamInfo(device, self._color_profile(profile, self.description), False)

    def finished(self) -> bool:
        playback = self._playback
        return playback is not None and playback.current_status() == rs.playback_status.stopped

    def stop(self) -> None:
        super().stop()
        self._playback = None


def _pick_profile(sensor: Any, stream: str, formats: tuple[str, ...], want: dict[str, int]) -> Any:
    candidates = []
    for profile in sensor.get_stream_profiles():
        if profile.stream_type() != getattr(rs.stream, stream):
            continue
        fmt = profile.format().name
        if fmt not in formats or (want.get("fps") and profile.fps() != want["fps"]):
            continue
        video = profile.as_video_stream_profile()
        if want.get("width") and (video.width(), video.height()) != (want["width"], want["height"]):
            continue
        candidates.append((formats.index(fmt), profile))
    return min(candidates, key=lambda c: c[0])[1] if candidates else None


class SyncerSource:
    """The depth and color sensors of an ``rs.device`` opened into an ``rs.syncer``.

    For devices ``rs.pipeline`` cannot open: a ``software_device`` (tests, simulation) or
    an ``rs.recorder`` wrapping one (to record a ``.db3``). ``width``/``height``/``fps``
    restrict the profiles chosen; by default the first depth z16 and color profile
    (rgb8 preferred) are used.
    """

    def __init__(
        self,
        device: Any,
        *,
        width: int | None = None,
        height: int | None = None,
        fps: int | None = None,
        host_clock: bool = True,
    ) -> None:
        self._device: Any = device
        self._want = {"width": width or 0, "height": height or 0, "fps": fps or 0}
        self._host_clock = host_clock
        self._sensors: list[Any] = []
        self._syncer: Any = None
        name, serial = _info(device, "name"), _info(device, "serial_number")
        self.description = f"{name or 'RealSense device'} {serial}".strip()

    def start(self) -> StreamInfo:
        depth = color = None
        chosen: list[tuple[Any, list[Any]]] = []
        for sensor in self._device.query_sensors():
            profiles = []
            d = _pick_profile(sensor, "depth", ("z16",), self._want) if depth is None else None
            c = (
                _pick_profile(sensor, "color", _COLOR_FORMATS, self._want)
                if color is None
                else None
            )
            if d is not None:
                depth = d
                profiles.append(d)
            if c is not None:
                color = c
                profiles.append(c)
            if profiles:
                chosen.append((sensor, profiles))
        if depth is None or color is None:
            raise DeviceMissingError(f"{self.description} has no depth z16 and color streams")
        self._syncer = rs.syncer(2)
        for sensor, profiles in chosen:
            sensor.open(profiles if len(profiles) > 1 else profiles[0])
            sensor.start(self._syncer)
            self._sensors.append(sensor)
        return StreamInfo(self._device, color.as_video_stream_profile(), self._host_clock)

    def poll(self, timeout_s: float) -> Any | None:
        if self._syncer is None:
            raise RuntimeError("the syncer source is stopped")
        ok, frames = self._syncer.try_wait_for_frames(max(1, int(timeout_s * 1000)))
        return frames if ok else None

    def finished(self) -> bool:
        return False

    def stop(self) -> None:
        """Stop and close the sensors and drop every reference to the device (a recorder
        writes its file when the last reference goes). The source cannot be restarted."""
        sensors, self._sensors = self._sensors, []
        for sensor in sensors:
            for step in (sensor.stop, sensor.close):
                try:
                    step()
                except RuntimeError as error:  # already stopped/closed
                    log.debug("%s: %s", step.__name__, error)
        self._syncer = None
        self._device = None


# -- conversion -------------------------------------------------------------------------


def intrinsics_from_profile(profile: Any) -> CameraIntrinsics:
    """``CameraIntrinsics`` (pixels) of an ``rs.video_stream_profile``."""
    raw = profile.as_video_stream_profile().get_intrinsics()
    c = [float(v) for v in raw.coeffs]
    return CameraIntrinsics(
        width=int(raw.width),
        height=int(raw.height),
        fx=float(raw.fx),
        fy=float(raw.fy),
        ppx=float(raw.ppx),
        ppy=float(raw.ppy),
        model=str(raw.model.name),
        coeffs=(c[0], c[1], c[2], c[3], c[4]),
    )


def _float32_decimal(value: float) -> float:
    # librealsense keeps options as float32: 0.001 comes back as 0.0010000000474974513.
    return float(str(np.float32(value)))


def depth_scale_m(device: Any) -> float | None:
    """Metres per z16 depth unit of the device's depth sensor, or ``None`` if it has none.

    The library stores it as float32; it is returned as the shortest decimal that float32
    value stands for (0.001, not 0.0010000000474974513).
    """
    for sensor in device.query_sensors():
        if sensor.supports(rs.option.depth_units):
            return _float32_decimal(sensor.get_option(rs.option.depth_units))
    return None


def depth_z16_to_mm(raw: npt.NDArray[np.uint16], scale_m: float) -> npt.NDArray[np.float32]:
    """z16 depth units (H, W) -> float32 millimetres (H, W); 0 (no depth) stays 0."""
    return raw.astype(np.float32) * np.float32(scale_m * 1000.0)


def color_to_rgb(pixels: npt.NDArray[np.uint8], fmt: str) -> npt.NDArray[np.uint8]:
    """A color frame's pixels in format ``fmt`` -> a new (H, W, 3) uint8 RGB array."""
    if fmt == "rgb8":
        return pixels.copy()
    if fmt == "bgr8":
        return np.ascontiguousarray(pixels[..., ::-1])
    if fmt == "rgba8":
        return np.ascontiguousarray(pixels[..., :3])
    if fmt == "bgra8":
        return np.ascontiguousarray(pixels[..., 2::-1])
    raise ValueError(f"color format {fmt} is not supported; stream or record rgb8 or bgr8")


class HostClockMapper:
    """Maps device frame timestamps (ms) onto the host ``time.monotonic()`` clock (s).

    By timestamp domain:

    * ``global_time`` (librealsense's hardware clock translated to the host's wall clock,
      the D435i default) and ``system_time`` (host wall clock when the frame reached
      librealsense) are already on the host's wall clock, so they are converted exactly
      with the wall-to-monotonic offset read at arrival: no latency or jitter enters.
      When that is implausible (a recording, or a wall clock step: the result is after the
      arrival or more than ``max_latency_s`` before it) the estimate below is used.
    * ``hardware_clock`` (the device's own clock), recordings and the fallback: the offset
      is the minimum of ``arrival - device_time`` over the frames of the last
      ``window_s``. The minimum is the offset plus the smallest transport latency, so
      jitter (which only ever adds latency) does not move it, and the sliding window
      follows clock drift. It resets when the device time goes backwards (a looped file,
      a device reset). The result is late by that smallest latency (a few ms).

    Mapped times never decrease and are never after the arrival.
    """

    def __init__(
        self, *, host_clock: bool = True, window_s: float = 5.0, max_latency_s: float = 1.0
    ) -> None:
        self.host_clock = host_clock
        self.window_s = window_s
        self.max_latency_s = max_latency_s
        self._window: deque[tuple[float, float]] = deque()  # (arrival_s, offset_s), offsets rising
        self._last_device_s = -math.inf
        self._last_domain = ""
        self._last_host_s = -math.inf
        self.method = ""
        """How the last frame was mapped: ``"wall_clock"`` or ``"min_offset"``."""

    def to_host(
        self, device_ms: float, domain: str, arrival_s: float, arrival_wall_s: float
    ) -> float:
        """Host monotonic time (s) of a frame stamped ``device_ms`` in ``domain`` that
        arrived at monotonic ``arrival_s`` / wall-clock ``arrival_wall_s``."""
        device_s = device_ms / 1000.0
        if device_s < self._last_device_s or domain != self._last_domain:
            self._window.clear()
        self._last_device_s, self._last_domain = device_s, domain
        offset = arrival_s - device_s
        while self._window and self._window[-1][1] >= offset:
            self._window.pop()
        self._window.append((arrival_s, offset))
        while self._window[0][0] < arrival_s - self.window_s:
            self._window.popleft()
        host_s = device_s + self._window[0][1]
        self.method = "min_offset"
        if self.host_clock and domain in _HOST_CLOCK_DOMAINS:
            direct = device_s + (arrival_s - arrival_wall_s)
            if arrival_s - self.max_latency_s <= direct <= arrival_s + 0.002:
                host_s, self.method = direct, "wall_clock"
        host_s = max(min(host_s, arrival_s), self._last_host_s)
        self._last_host_s = host_s
        return host_s


# -- the camera -------------------------------------------------------------------------


@dataclass(frozen=True)
class CaptureStats:
    """Counters of the capture thread."""

    frames: int
    """Aligned frames delivered."""
    dropped: int
    """Color frame numbers skipped between delivered frames (lost on the device or USB,
    or not paired with a depth frame)."""
    unmatched: int
    """Framesets skipped: a stream missing, a repeated frame, depth and color exposures
    more than half a frame apart."""
    errors: int
    """Waits that raised."""
    last_error: str | None
    running: bool
    """Whether the capture thread is running."""
    clock_method: str
    """How device timestamps are mapped (see ``HostClockMapper``)."""


class RealSenseCamera:
    """An RGB-D camera whose depth is aligned to color (implements ``Camera``).

    ``RealSenseCamera(serial)`` opens a real camera (``serial=None``: the only one) at
    ``width`` x ``height`` pixels and ``fps`` Hz; ``RealSenseCamera.from_file(path)`` plays
    a recording; ``source=`` takes any ``FrameSource`` (e.g. ``SyncerSource(device)``;
    then the stream settings come from the source). Raises ``DeviceMissingError`` when the
    camera cannot be opened.

    The camera counts as gone (``DeviceDisconnectedError``) when no frame arrives for
    ``stall_timeout_s`` after the first one, or for ``start_timeout_s`` before it.
    ``on_frame`` is called on the capture thread with every delivered frame (keep it
    short; exceptions are logged and ignored).
    """

    def __init__(
        self,
        serial: str | None = None,
        *,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        fps: int = DEFAULT_FPS,
        source: FrameSource | None = None,
        stall_timeout_s: float = 3.0,
        start_timeout_s: float = 10.0,
        on_frame: Callable[[RgbdFrame], None] | None = None,
    ) -> None:
        if source is not None and serial is not None:
            raise ValueError("pass either serial or source, not both")
        self._source: FrameSource = source or PipelineSource(
            serial, width=width, height=height, fps=fps
        )
        self.stall_timeout_s = stall_timeout_s
        self.start_timeout_s = start_timeout_s
        self._on_frame = on_frame
        info = self._source.start()
        try:
            self._intrinsics = intrinsics_from_profile(info.color_profile)
            self._fps = int(info.color_profile.fps())
            self.name = _info(info.device, "name")
            self.serial = _info(info.device, "serial_number")
            self._depth_scale = depth_scale_m(info.device)
        except Exception:
            self._source.stop()
            raise
        self._clock = HostClockMapper(host_clock=info.host_clock)
        self._align: Any = rs.align(rs.stream.color)
        self._cond = threading.Condition()
        self._latest: RgbdFrame | None = None
        self._failure: tuple[type[DeviceDisconnectedError], str] | None = None
        self._closed = False
        self._frames = self._dropped = self._unmatched = self._errors = 0
        self._last_error: str | None = None
        self._last_numbers: tuple[int, int] | None = None  # (depth, color) last delivered
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="realsense-capture", daemon=True)
        self._thread.start()

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        *,
        repeat: bool = False,
        real_time: bool = True,
        stall_timeout_s: float = 3.0,
        on_frame: Callable[[RgbdFrame], None] | None = None,
    ) -> RealSenseCamera:
        """Play a recording (``.db3``) as if it were the camera (see ``PlaybackSource``)."""
        source = PlaybackSource(path, repeat=repeat, real_time=real_time)
        return cls(source=source, stall_timeout_s=stall_timeout_s, on_frame=on_frame)

    # -- public API -----------------------------------------------------------------------

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the color stream, which depth is aligned to, pixels."""
        return self._intrinsics

    @property
    def depth_scale_m(self) -> float | None:
        """Metres per z16 unit read from the device (``None`` until known for a device
        that does not report it; then the first depth frame's units are used)."""
        return self._depth_scale

    @property
    def fps(self) -> int:
        """Frame rate of the color stream, Hz."""
        return self._fps

    @property
    def stats(self) -> CaptureStats:
        """A snapshot of the capture counters."""
        with self._cond:
            return CaptureStats(
                frames=self._frames,
                dropped=self._dropped,
                unmatched=self._unmatched,
                errors=self._errors,
                last_error=self._last_error,
                running=self._thread.is_alive(),
                clock_method=self._clock.method,
            )

    def read_latest(self, max_age_s: float = 0.5) -> RgbdFrame:
        """The newest frame at once, if exposed at most ``max_age_s`` ago (host clock).

        Raises ``TimeoutError`` when there is none that recent, ``DeviceDisconnectedError``
        when the camera went away or was closed.
        """
        with self._cond:
            self._raise_if_dead()
            frame = self._latest
        if frame is None:
            raise TimeoutError(f"no frame from {self._source.description} yet")
        age = time.monotonic() - frame.time_s
        if age > max_age_s:
            raise TimeoutError(
                f"the newest frame from {self._source.description} is {age:.2f} s old "
                f"(max {max_age_s} s)"
            )
        return frame

    def read_next(self, timeout_s: float = 2.0) -> RgbdFrame:
        """Block until the first frame exposed at or after this call and return it.

        Raises ``TimeoutError`` after ``timeout_s``, ``DeviceDisconnectedError`` when the
        camera goes away or is closed while waiting.
        """
        called = time.monotonic()
        deadline = called + timeout_s
        with self._cond:
            while True:
                self._raise_if_dead()
                frame = self._latest
                if frame is not None and frame.time_s >= called:
                    return frame
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(
                        f"no new frame from {self._source.description} within {timeout_s} s"
                    )
                self._cond.wait(remaining)

    def close(self) -> None:
        """Stop the capture thread and release the camera (idempotent)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)
        self._source.stop()

    def __enter__(self) -> RealSenseCamera:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- capture thread -------------------------------------------------------------------

    def _raise_if_dead(self) -> None:
        if self._failure is not None:
            kind, message = self._failure
            raise kind(message)
        if self._closed:
            raise DeviceDisconnectedError(
                f"{self._source.description} was closed; open a new RealSenseCamera"
            )

    def _run(self) -> None:
        try:
            self._capture()
        except Exception as error:  # a bug must end the thread cleanly, not silently
            log.exception("RealSense capture thread failed")
            self._fail(
                DeviceDisconnectedError,
                f"the capture thread of {self._source.description} failed: {error!r}; "
                "close the camera and open it again",
            )

    def _capture(self) -> None:
        started = last_frame = time.monotonic()
        poll_s = min(0.25, self.stall_timeout_s / 2)
        while not self._stop.is_set():
            try:
                frames = self._source.poll(poll_s)
            except RuntimeError as error:
                if self._stop.is_set():
                    break
                with self._cond:
                    self._errors += 1
                    self._last_error = str(error)
                frames = None
                self._stop.wait(0.05)  # a source that fails at once must not spin
            arrival, arrival_wall = time.monotonic(), time.time()
            if frames is not None:
                try:
                    delivered = self._deliver(frames, arrival, arrival_wall)
                except Exception as error:  # a frame that does not convert: note it, go on
                    log.exception("RealSense frame conversion failed")
                    with self._cond:
                        self._errors += 1
                        self._last_error = f"conversion failed: {error}"
                    delivered = False
                if delivered:
                    last_frame = arrival
                continue
            if self._source.finished():
                self._fail(PlaybackEndedError, f"{self._source.description} has no more frames")
                break
            limit = self.stall_timeout_s if self._frames else self.start_timeout_s
            silent = arrival - (last_frame if self._frames else started)
            if silent > limit:
                with self._cond:
                    reason = self._last_error or "wait_for_frames timed out"
                self._fail(
                    DeviceDisconnectedError,
                    f"{self._source.description} delivered no frame for {silent:.1f} s "
                    f"({reason}): it was probably unplugged or its USB link reset; " + _UNPLUG_HINT,
                )
                break

    def _fail(self, kind: type[DeviceDisconnectedError], message: str) -> None:
        log.error("%s", message)
        self._source.stop()
        with self._cond:
            self._failure = (kind, message)
            self._cond.notify_all()

    def _deliver(self, frames: Any, arrival_s: float, arrival_wall_s: float) -> bool:
        """Align, convert and publish one frameset; False when it is skipped."""
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        if not depth or not color:
            return self._skip()
        numbers = (int(depth.get_frame_number()), int(color.get_frame_number()))
        last = self._last_numbers
        if last is not None and (numbers[0] == last[0] or numbers[1] == last[1]):
            return self._skip()  # the pipeline re-sends the last frame of a late stream
        color_ms = float(color.get_timestamp())
        if abs(float(depth.get_timestamp()) - color_ms) > 500.0 / max(self._fps, 1):
            return self._skip()
        aligned = self._align.process(frames)
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        scale = self._depth_scale
        if scale is None:
            scale = self._depth_scale = _float32_decimal(depth.get_units())
        domain = str(color.get_frame_timestamp_domain().name)
        frame = RgbdFrame(
            color=color_to_rgb(
                np.asanyarray(color.get_data()), str(color.get_profile().format().name)
            ),
            depth_mm=depth_z16_to_mm(np.asanyarray(depth.get_data()), scale),
            intrinsics=self._intrinsics,
            time_s=self._clock.to_host(color_ms, domain, arrival_s, arrival_wall_s),
            frame_number=numbers[1],
            serial=self.serial,
        )
        with self._cond:
            if last is not None and numbers[1] > last[1]:
                self._dropped += numbers[1] - last[1] - 1
            self._last_numbers = numbers
            self._frames += 1
            self._latest = frame
            self._cond.notify_all()
        if self._on_frame is not None:
            try:
                self._on_frame(frame)
            except Exception:
                log.exception("RealSenseCamera on_frame callback failed")
        return True

    def _skip(self) -> bool:
        with self._cond:
            self._unmatched += 1
        return False
