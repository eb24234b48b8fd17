"""The live feed: camera frames and the tool position, as events for the console.

A thread reads the newest camera frame at the camera's rate, turns it into a cropped,
voxel-decimated cloud in the stage frame (``analysis.geometry``) without the tool's own
points (``app.bench.tool_mask``) and publishes it with the tool's position. It only reads: it
never commands the bench. A camera that goes away ends the feed with a ``DeviceLost``
event; the rest of the application goes on.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from analysis.geometry import Cloud, CloudProjector, voxel_decimate
from app.bench.tool_mask import ToolVolume, inside_tool
from app.recording.bus import CloudFrame, DeviceLost, EventBus, ToolMoved
from hardware.errors import DeviceDisconnectedError
from hardware.interfaces import Camera, StagePosition

log = logging.getLogger(__name__)


class LiveFeed:
    """Publish ``CloudFrame`` and ``ToolMoved`` events at up to ``fps``.

    ``stage_from_camera`` is the calibrated 4x4 pose (mm); ``crop_box_mm`` the stage-frame
    box to keep (default: the stage's travel); ``voxel_mm`` the decimation for
    streaming. ``tool`` returns the tool position (``Motion.position``) or is ``None``.
    With ``tool`` and ``tool_volume``, the points inside the tool's volume at its
    position just before and just after the frame was read are left out.
    """

    def __init__(
        self,
        camera: Camera,
        stage_from_camera: npt.NDArray[np.floating],
        bus: EventBus,
        *,
        tool: Any = None,
        tool_volume: ToolVolume | None = None,
        crop_box_mm: tuple[Sequence[float], Sequence[float]] | None = None,
        voxel_mm: float = 1.5,
        fps: float = 15.0,
    ) -> None:
        self.camera = camera
        self.bus = bus
        self.tool = tool
        self.tool_volume = tool_volume
        self.voxel_mm = voxel_mm
        self.period_s = 1.0 / fps
        self._crop_box_mm = crop_box_mm
        self.projector = CloudProjector(
            camera.intrinsics, stage_from_camera, crop_box_mm=crop_box_mm
        )
        self.frames = 0
        self.last_error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-feed", daemon=True)

    def set_pose(self, stage_from_camera: npt.NDArray[np.floating]) -> None:
        """Use a new calibrated pose (4x4, mm) from the next frame on."""
        self.projector = CloudProjector(
            self.camera.intrinsics, stage_from_camera, crop_box_mm=self._crop_box_mm
        )

    def start(self) -> LiveFeed:
        """Start the thread; returns ``self``."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and wait for it."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def step(self) -> CloudFrame:
        """Read one frame and publish its cloud (and the tool position); the thread's body."""
        before = self._tool_position()
        frame = self.camera.read_latest(max_age_s=1.0)
        after = self._tool_position()
        started = time.perf_counter()
        cloud = voxel_decimate(self.projector.points(frame.depth_mm, frame.color), self.voxel_mm)
        if self.tool_volume is not None and before is not None and after is not None:
            # after the decimation: a third of the points to test and compact, and a voxel
            # of both the tool and the sample is one the tool hides from the camera anyway
            cloud = without_tool(cloud, {before, after}, self.tool_volume)
        event = CloudFrame(
            time_s=frame.time_s,
            job_id=0,
            frame_number=frame.frame_number,
            points_mm=cloud.points_mm,
            colors=cloud.colors,
            render_ms=(time.perf_counter() - started) * 1e3,
        )
        if after is not None:  # first: the console draws the tool with the frame's cloud
            self.bus.publish(ToolMoved(frame.time_s, 0, after.x_mm, after.y_mm, after.z_mm))
        self.bus.publish(event)
        self.frames += 1
        return event

    def _tool_position(self) -> StagePosition | None:
        """The tool's position now, or ``None`` (no ``tool``, or the bench cannot say: the
        cloud then goes out uncropped, and the bench's own errors reach the worker)."""
        if self.tool is None:
            return None
        try:
            return self.tool()
        except Exception as error:
            self.last_error = f"tool position: {error}"
            return None

    def _run(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self.step()
            except DeviceDisconnectedError as error:
                self.last_error = str(error)
                log.error("live feed stopped: %s", error)
                self.bus.publish(DeviceLost(time.monotonic(), 0, "camera", str(error)))
                return
            except TimeoutError as error:  # a late frame: try again at the next tick
                self.last_error = str(error)
            except Exception as error:  # keep the console alive; say what happened
                self.last_error = repr(error)
                log.exception("live feed frame failed")
            self._stop.wait(max(0.0, self.period_s - (time.monotonic() - started)))


def without_tool(cloud: Cloud, tips: Iterable[StagePosition], volume: ToolVolume) -> Cloud:
    """``cloud`` (stage frame, mm) without its points inside ``volume`` at any of the tool
    tip positions ``tips`` (stage frame, mm); colors and pixel indices follow."""
    points = cloud.points_mm
    inside = np.zeros(points.shape[0], dtype=bool)
    for tip in tips:
        inside |= inside_tool(points, (tip.x_mm, tip.y_mm, tip.z_mm), volume)
    if not inside.any():
        return cloud
    keep = ~inside
    # compress along the rows: several times faster than fancy or boolean indexing of an
    # (N, 3) array
    colors = np.compress(keep, cloud.colors, axis=0) if cloud.colors is not None else None
    return Cloud(np.compress(keep, points, axis=0), np.compress(keep, cloud.pixels), colors)
