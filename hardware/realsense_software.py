"""A D435i-like pyrealsense2 ``software_device`` that streams numpy frames you inject.

``SoftwareD435i`` has a "Stereo Module" sensor with a z16 depth stream and an "RGB Camera"
sensor with an rgb8 (or bgr8) color stream, the D435i's camera info, a depth-to-color
extrinsic and a depth scale. Open it with ``hardware.realsense.SyncerSource`` (the
``rs.pipeline`` cannot open software devices) and call ``inject`` for each frame pair;
the frames then go through the same syncer, align and conversion code as a real camera.
Wrap ``device`` in ``rs.recorder(path.db3, device)`` to record a file that
``RealSenseCamera.from_file`` plays back.

Things the library does that matter here (pyrealsense2 2.59.1, measured):

* The syncer pairs depth and color by timestamp and treats a stream that sent nothing
  for five frame periods as inactive: the very first pair, and the first pair after a
  pause, come out as two single frames (the camera skips them). Inject at a steady
  ``fps`` (repeat the last frame when nothing changed) with stamps one period apart.
* Use large stamps: wall-clock milliseconds (the default) or 1e9 ms and more work;
  with stamps below about 1e7 ms the syncer stops pairing after a few frames.
* With identical depth and color intrinsics ``rs.align`` leaves one-pixel-wide rows and
  columns of zeros (about 5 % of the pixels, rounding of the pixel footprints); a
  slightly wider depth field of view (e.g. depth ``fx * 0.99``, as on a real D435i)
  gives a hole-free aligned depth.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from hardware.interfaces import CameraIntrinsics
from hardware.realsense import rs

TimestampDomain = Literal["system_time", "global_time", "hardware_clock"]


def depth_mm_to_z16(depth_mm: npt.ArrayLike, depth_scale_m: float) -> npt.NDArray[np.uint16]:
    """Float depth in millimetres (H, W) -> z16 units at ``depth_scale_m`` metres per unit.

    0 (and NaN) stay 0, meaning no depth. Raises ``ValueError`` for negative depths or
    depths beyond the z16 range at that scale.
    """
    mm = np.nan_to_num(np.asarray(depth_mm, dtype=np.float64), nan=0.0)
    units = np.rint(mm / (depth_scale_m * 1000.0))
    if units.size and (units.min() < 0 or units.max() > np.iinfo(np.uint16).max):
        raise ValueError(
            f"depth must be in [0, {np.iinfo(np.uint16).max * depth_scale_m * 1000:.0f}] mm "
            f"at a depth scale of {depth_scale_m} m"
        )
    return units.astype(np.uint16)


def _rs_intrinsics(intrinsics: CameraIntrinsics) -> Any:
    raw = rs.intrinsics()
    raw.width, raw.height = intrinsics.width, intrinsics.height
    raw.fx, raw.fy, raw.ppx, raw.ppy = intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy
    raw.model = getattr(rs.distortion, intrinsics.model)
    raw.coeffs = list(intrinsics.coeffs)
    return raw


class SoftwareD435i:
    """A software D435i: depth + color sensors fed with numpy frames.

    ``color_intrinsics`` and ``depth_intrinsics`` (default: the color ones) must have the
    same size. ``color_from_depth`` is the 4x4 rigid transform taking points in the depth
    camera frame to the color camera frame, translation in millimetres (default identity).
    Stamps are ``timestamp_domain`` milliseconds; by default the host wall clock at
    ``inject``, as librealsense's ``system_time``.
    """

    def __init__(
        self,
        color_intrinsics: CameraIntrinsics,
        depth_intrinsics: CameraIntrinsics | None = None,
        *,
        depth_scale_m: float = 0.001,
        fps: int = 15,
        color_format: Literal["rgb8", "bgr8"] = "rgb8",
        color_from_depth: npt.ArrayLike | None = None,
        timestamp_domain: TimestampDomain = "system_time",
        serial: str = "000000000001",
        name: str = "Intel RealSense D435I (software)",
        firmware: str = "5.16.0.1",
    ) -> None:
        depth_intrinsics = depth_intrinsics or color_intrinsics
        size = (color_intrinsics.width, color_intrinsics.height)
        if (depth_intrinsics.width, depth_intrinsics.height) != size:
            raise ValueError("depth and color streams must have the same size")
        self.width, self.height = size
        self.depth_scale_m = depth_scale_m
        self.fps = fps
        self.color_format = color_format
        self.domain: Any = getattr(rs.timestamp_domain, timestamp_domain)
        self.serial = serial

        self.device: Any = rs.software_device()
        """The ``rs.software_device``; give it to ``SyncerSource`` or ``rs.recorder``."""
        self.depth_sensor: Any = self.device.add_sensor("Stereo Module")
        self.color_sensor: Any = self.device.add_sensor("RGB Camera")
        self.depth_profile: Any = self._add_stream(
            self.depth_sensor, "depth", "z16", 2, depth_intrinsics, uid=0
        )
        self.color_profile: Any = self._add_stream(
            self.color_sensor, "color", color_format, 3, color_intrinsics, uid=1
        )
        self.depth_sensor.add_read_only_option(rs.option.depth_units, depth_scale_m)

        transform = np.eye(4) if color_from_depth is None else np.asarray(color_from_depth, float)
        if transform.shape != (4, 4):
            raise ValueError("color_from_depth must be a 4x4 transform")
        extrinsics = rs.extrinsics()
        extrinsics.rotation = [float(v) for v in transform[:3, :3].ravel(order="F")]
        extrinsics.translation = [float(v) / 1000.0 for v in transform[:3, 3]]
        self.depth_profile.register_extrinsics_to(self.color_profile, extrinsics)

        self.device.create_matcher(rs.matchers.dlr_c)
        for field, value in (
            ("name", name),
            ("serial_number", serial),
            ("firmware_version", firmware),
            ("usb_type_descriptor", "3.2"),
            ("product_line", "D400"),
            ("product_id", "0B3A"),
        ):
            self.device.register_info(getattr(rs.camera_info, field), value)
        self._frame_number = 0

    def _add_stream(
        self, sensor: Any, kind: str, fmt: str, bpp: int, intr: CameraIntrinsics, uid: int
    ) -> Any:
        stream = rs.video_stream()
        stream.type = getattr(rs.stream, kind)
        stream.index = 0
        stream.uid = uid
        stream.width, stream.height = intr.width, intr.height
        stream.fps = self.fps
        stream.bpp = bpp
        stream.fmt = getattr(rs.format, fmt)
        stream.intrinsics = _rs_intrinsics(intr)
        return sensor.add_video_stream(stream, True).as_video_stream_profile()

    @property
    def period_ms(self) -> float:
        """Nominal frame period, ms."""
        return 1000.0 / self.fps

    def inject(
        self,
        depth_z16: npt.NDArray[np.uint16] | None,
        color_rgb: npt.NDArray[np.uint8] | None,
        *,
        frame_number: int | None = None,
        timestamp_ms: float | None = None,
    ) -> int:
        """Send one depth and/or color frame with the same number and stamp.

        ``depth_z16`` is (H, W) uint16 in depth units (see ``depth_mm_to_z16``; 0 = no
        depth); ``color_rgb`` is (H, W, 3) uint8 RGB (stored as the stream's format).
        ``None`` leaves that stream out (a dropped frame). ``frame_number`` defaults to
        the last one + 1, ``timestamp_ms`` to the host wall clock now. Returns the frame
        number. The sensors must have been started (by ``SyncerSource``).
        """
        number = self._frame_number + 1 if frame_number is None else frame_number
        self._frame_number = number
        stamp = time.time() * 1000.0 if timestamp_ms is None else timestamp_ms
        if depth_z16 is not None:
            depth = np.ascontiguousarray(depth_z16, dtype=np.uint16)
            self._check_shape(depth, (self.height, self.width), "depth_z16")
            self._send(self.depth_sensor, self.depth_profile, depth, 2, number, stamp)
        if color_rgb is not None:
            color = np.asarray(color_rgb, dtype=np.uint8)
            self._check_shape(color, (self.height, self.width, 3), "color_rgb")
            if self.color_format == "bgr8":
                color = color[..., ::-1]
            color = np.ascontiguousarray(color)
            self._send(self.color_sensor, self.color_profile, color, 3, number, stamp)
        return number

    @staticmethod
    def _check_shape(array: np.ndarray, shape: tuple[int, ...], name: str) -> None:
        if array.shape != shape:
            raise ValueError(f"{name} has shape {array.shape}, the stream needs {shape}")

    def _send(
        self, sensor: Any, profile: Any, pixels: np.ndarray, bpp: int, number: int, stamp: float
    ) -> None:
        frame = rs.software_video_frame()
        frame.pixels = pixels  # copied by pyrealsense2
        frame.bpp = bpp
        frame.stride = self.width * bpp
        frame.timestamp = stamp
        frame.domain = self.domain
        frame.frame_number = number
        frame.profile = profile
        if sensor is self.depth_sensor:
            frame.depth_units = self.depth_scale_m
        sensor.on_video_frame(frame)

    def unplug(self) -> None:
        """Stop and close both sensors, as if the camera had been pulled out."""
        for sensor in (self.depth_sensor, self.color_sensor):
            for step in (sensor.stop, sensor.close):
                try:
                    step()
                except RuntimeError:
                    pass
